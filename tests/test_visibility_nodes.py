"""Visibility-grid nodes inside geometry move out, as probes do: the survey's first hits and the moves."""

import numpy as np
import pytest

from sh_probes_addon import visibility_grid


def _survey_of_slab_top(depth, spacing):
    """Survey of a node ``depth`` below the top face (z = 0) of a thick slab: rays going up leave
    through the top's back face at depth / z; the others hit the slab's far faces, also back faces."""
    up = visibility_grid.SURVEY_DIRECTIONS[:, 2]
    distances = np.where(up > 0.0, depth / np.maximum(up, 1e-300), 10.0 * spacing)
    return np.ones((1, len(up)), dtype=bool), distances[None]


def test_a_node_just_inside_moves_out_past_the_nearest_surface():
    spacing = 0.1
    backfacing, distances = _survey_of_slab_top(0.03, spacing)
    move = visibility_grid.node_relocations(backfacing, distances, spacing, threshold=0.25)
    nearest = np.argmin(np.where(backfacing[0], distances[0], np.inf))
    direction = visibility_grid.SURVEY_DIRECTIONS[nearest]
    assert np.allclose(move[0], (distances[0, nearest] + 0.05 * spacing) * direction)
    assert 0.03 + 0.0 < move[0, 2] and np.linalg.norm(move[0]) <= spacing  # above the top face, within a spacing


def test_free_nodes_and_deep_nodes_stay():
    spacing = 0.1
    deep = _survey_of_slab_top(0.5, spacing)
    assert np.all(visibility_grid.node_relocations(*deep, spacing, threshold=0.25) == 0.0)
    free_distances = np.full((1, 16), np.inf)
    free_distances[0, :3] = 0.01  # three near back faces (an edge), under the threshold's quarter
    backfacing = np.zeros((1, 16), dtype=bool)
    backfacing[0, :3] = True
    assert np.all(visibility_grid.node_relocations(backfacing, free_distances, spacing, threshold=0.25) == 0.0)


def test_a_node_on_a_surface_moves_off_it():
    spacing = 0.1
    backfacing, distances = _survey_of_slab_top(0.0, spacing)  # every upward ray hits the top at distance 0
    move = visibility_grid.node_relocations(backfacing, distances, spacing, threshold=0.25)
    assert 0.0 < np.linalg.norm(move[0]) <= 0.05 * spacing + 1e-9 and move[0, 2] > 0.0


def test_node_spacing_is_the_smallest_per_axis_step():
    world_from_grid = np.diag([0.6, 0.3, 0.9, 1.0])
    assert visibility_grid.node_spacing(world_from_grid, (2, 1, 4)) == pytest.approx(0.225)


def test_first_hits_report_distance_and_facing(blender):
    from sh_probes_addon.blender import scene_building
    from sh_probes_addon.blender.lamps import Occluders

    material = scene_building.diffuse_material("grey", (0.5, 0.5, 0.5))
    collection = blender.context.scene.collection
    scene_building.slab(collection, "slab", (-1.0, -1.0, -0.5), (1.0, 1.0, 0.5), material)
    scaled = scene_building.slab(collection, "scaled", (3.0, -1.0, -0.5), (5.0, 1.0, 0.5), material)
    scaled.scale = (1.0, 1.0, 2.0)  # z from -1 to 1: a matrix with a scale, distances still in metres
    depsgraph = blender.context.evaluated_depsgraph_get()
    for budget in (None, 0):  # merged BVH, and one BVH per object
        occluders = Occluders(blender.context.scene, depsgraph, **({} if budget is None else {"merge_budget": 0}))
        origins = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [4.0, 0.0, 3.0]])
        directions = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
        distances, backfacing = occluders.first_hits(origins, directions, np.full(4, 10.0))
        assert np.allclose(distances, [0.3, 1.5, np.inf, 2.0]) and backfacing.tolist() == [True, False, False, False]


def test_occluded_rays_say_whether_they_may_leave_a_solid(blender):
    """A ray from inside a closed slab first hits its back face: it may leave a solid. A ray from outside
    hits a front face, or nothing. With one BVH per object the first hit is unknown, so every hit counts."""
    from sh_probes_addon.blender import scene_building
    from sh_probes_addon.blender.lamps import Occluders

    material = scene_building.diffuse_material("grey", (0.5, 0.5, 0.5))
    collection = blender.context.scene.collection
    scene_building.slab(collection, "slab", (-1.0, -1.0, -0.5), (1.0, 1.0, 0.5), material)
    scene_building.slab(collection, "roof", (-1.0, -1.0, 2.0), (1.0, 1.0, 2.2), material)
    depsgraph = blender.context.evaluated_depsgraph_get()
    # Inside the slab up and down, outside under the roof, outside seeing nothing, outside onto the slab.
    origins = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.2], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [3.0, 0.0, 0.0]])
    directions = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    merged = Occluders(blender.context.scene, depsgraph)
    assert len(merged.instances) == 1
    hit, leaving = merged.occluded(origins, directions, np.full(5, 10.0))
    assert hit.tolist() == [True, True, True, False, True]
    assert leaving.tolist() == [True, True, False, False, False]
    separate = Occluders(blender.context.scene, depsgraph, merge_budget=0)
    assert len(separate.instances) == 2
    hit, leaving = separate.occluded(origins, directions, np.full(5, 10.0))
    assert hit.tolist() == leaving.tolist() == [True, True, True, False, True]
