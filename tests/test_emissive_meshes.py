"""Flat emissive meshes as area lamps (docs/lamps.md, "Emissive meshes"): shape recognition, the lamp's
irradiance against the closed form of a rectangle, and a bake next to an emissive card against Cycles'
plane truth, with the scene restored exactly."""

import math

import numpy as np
import pytest

from sh_probes_addon.emissive_meshes import emitter_lamps, emitter_shape


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _rectangle_irradiance(radiance, half_x, half_y, height):
    """E at a point facing a parallel rectangle straight above its centre: pi L times the view factor
    (2 / pi) [X / sqrt(1 + X^2) atan(Y / sqrt(1 + X^2)) + (X <-> Y)], X = half_x / h, Y = half_y / h."""
    x, y = half_x / height, half_y / height
    factor = 2.0 / math.pi * (x / math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))
                              + y / math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y)))
    return math.pi * radiance * factor


def test_a_rotated_rectangle_is_recognised_with_its_size_and_facing(rng):
    rotation, centre = _rotation(rng), np.array([0.3, -1.2, 2.0])
    local = np.array([[-0.45, -0.2, 0.0], [0.45, -0.2, 0.0], [0.45, 0.2, 0.0], [-0.45, 0.2, 0.0]])
    vertices = local[[2, 0, 3, 1]] @ rotation.T + centre  # any vertex order
    shape = emitter_shape(vertices, 0.9 * 0.4, facing=-rotation[:, 2])
    assert shape.shape == "RECTANGLE"
    np.testing.assert_allclose(shape.centre, centre, atol=1e-8)
    np.testing.assert_allclose(sorted([shape.size, shape.size_y]), [0.4, 0.9], rtol=1e-8)
    np.testing.assert_allclose(shape.normal, -rotation[:, 2], atol=1e-8)
    np.testing.assert_allclose(np.cross(shape.x_axis, shape.y_axis), shape.normal, atol=1e-12)


def test_a_regular_polygon_is_a_disc_of_equal_area(rng):
    count, radius = 32, 0.3
    angles = 2.0 * np.pi * np.arange(count) / count
    rim = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(count)], axis=1)
    vertices = np.vstack([rim, [[0.0, 0.0, 0.0]]]) @ _rotation(rng).T
    area = 0.5 * count * radius**2 * math.sin(2.0 * math.pi / count)
    shape = emitter_shape(vertices, area)
    assert shape.shape == "DISK"
    assert math.isclose(shape.area, area, rel_tol=1e-8)


@pytest.mark.parametrize("case", ["parallelogram", "bent", "triangle", "half filled", "irregular"])
def test_other_shapes_are_refused(case):
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    vertices, area = square, 1.0
    if case == "parallelogram":
        vertices = square + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    elif case == "bent":
        vertices = square + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.0]])
    elif case == "triangle":
        vertices, area = square[:3], 0.5
    elif case == "half filled":  # four corners but one triangle of faces
        area = 0.5
    else:
        angles = np.sort(np.random.default_rng(3).uniform(0.0, 2.0 * np.pi, 12))
        vertices, area = np.stack([np.cos(angles), np.sin(angles), np.zeros(12)], axis=1), 3.0
    assert emitter_shape(vertices, area) is None


def test_the_lamp_gives_the_rectangles_closed_form_on_the_side_probes_face():
    half_x, half_y, radiance, height = 0.45, 0.2, np.array([6.0, 5.4, 4.5]), 0.7
    vertices = np.array([[-half_x, -half_y, 2.0], [half_x, -half_y, 2.0], [half_x, half_y, 2.0],
                         [-half_x, half_y, 2.0]])
    shape = emitter_shape(vertices, 4 * half_x * half_y, facing=(0.0, 0.0, -1.0))
    below = np.array([[0.0, 0.0, 2.0 - height]])
    (lamp,) = emitter_lamps(shape, radiance, "card", below, "AUTO")
    assert lamp.name == "card (front)" and lamp.kind == "AREA" and lamp.mode == "ON_THE_FLY"
    expected = np.array([_rectangle_irradiance(value, half_x, half_y, height) for value in radiance])
    np.testing.assert_allclose(lamp.exact_irradiance(below, [[0.0, 0.0, 1.0]])[0], expected, rtol=1e-6)
    np.testing.assert_allclose(lamp.direct_irradiance(below, [[0.0, 0.0, 1.0]])[0], expected, rtol=1e-6)
    assert lamp.exact_irradiance(below, [[0.0, 0.0, -1.0]])[0].max() == 0.0
    sides = emitter_lamps(shape, radiance, "card", np.vstack([below, [[0.1, 0.0, 2.5]]]), "BAKED")
    assert [lamp.name for lamp in sides] == ["card (front)", "card (back)"]
    assert {lamp.mode for lamp in sides} == {"BAKED"}
    above = sides[1].exact_irradiance([[0.0, 0.0, 2.0 + height]], [[0.0, 0.0, -1.0]])[0]
    np.testing.assert_allclose(above, expected, rtol=1e-6)


@pytest.mark.render
@pytest.mark.parametrize("capture_path", ["TILED", "PANORAMA"])
def test_a_bake_next_to_an_emissive_card_matches_plane_truth_and_restores_the_scene(blender, capture_path):
    """A bright card over a grey floor in a black world: facing the card a surface receives its direct
    light (the area lamp) and a little floor bounce; facing the floor only the bounce (the capture).
    Without the holdout the card would be counted twice (+90 % facing up); without the lamp, once less."""
    import scenes
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings
    from sh_probes_truth.plane import plane_truth

    scene = blender.context.scene
    scene.render.image_settings.linear_colorspace_settings.name = 'sRGB'  # a value restore can repeat
    scene.cycles.max_bounces = scene.cycles.diffuse_bounces = 2
    scenes.world(scene)
    scenes.quad(scene, "floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 6.0, scenes.material("grey", (0.5,) * 3))
    card = scenes.quad(scene, "card", (0.0, 0.0, 1.6), (0.0, 0.0, -1.0), 0.5,
                       scenes.material("card", emission=(8.0,) * 3))
    point = np.array([0.15, -0.1, 0.9])
    volume_object = scenes.volume(scene, location=tuple(point), scale=(0.01, 0.01, 0.01))
    before = scene_state.snapshot(scene)
    settings = BakeSettings(resolution=(1, 1, 1), lmax=2, samples=64, capture_resolution=16, gradient_mode="NONE")
    result = bake_volume(scene, volume_object, settings, capture_path=capture_path)
    assert result.report["capture_path"] == capture_path
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    assert card.is_holdout is False
    assert [lamp["name"] for lamp in result.report["lamps"]] == ["card (front)"]

    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]])
    points = np.tile(point, (3, 1))
    truth = plane_truth(scene, points, normals, samples=512, pixels=4)
    baked = result.volume.irradiance(points, normals)
    np.testing.assert_allclose(baked[:, 0], truth[:, 0], rtol=0.03)
    card_only = result.volume.lamps[0].exact_irradiance(point[None], normals[:1])[0, 0]
    assert card_only > 0.8 * truth[0, 0]  # the card dominates facing up: a double count would show


def test_an_emissive_mesh_that_links_its_light_stays_in_the_capture(blender):
    """Light Linking picks which objects an emitter lights: as an area lamp it would light every probe, so
    a linked emissive card is left to the capture, where Cycles applies its links to what it lights."""
    import scenes
    from sh_probes_addon.blender.emissive_meshes import collect_emissive_meshes

    scene = blender.context.scene
    card = scenes.quad(scene, "card", (0.0, 0.0, 1.6), (0.0, 0.0, -1.0), 0.5,
                       scenes.material("card", emission=(8.0,) * 3))
    probes = np.zeros((1, 3))
    assert [mesh.object.name for mesh in collect_emissive_meshes(blender.context.evaluated_depsgraph_get(), probes)] \
        == ["card"]
    card.light_linking.receiver_collection = blender.data.collections.new("receivers")
    assert collect_emissive_meshes(blender.context.evaluated_depsgraph_get(), probes) == []
