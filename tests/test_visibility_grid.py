"""The shadow-visibility grid finer than the SH grid: geometry, block layout and interpolation (bpy-free)."""

import numpy as np
import pytest

from sh_probes_addon import visibility_grid
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.volume import ProbeVolume, local_from_grid


@pytest.mark.parametrize("refinement", [(1, 1, 1), (2, 3, 1), (4, 4, 4)])
def test_blocks_round_trip_and_own_the_probe_cell(refinement):
    resolution = (3, 2, 4)
    fine = visibility_grid.fine_resolution(resolution, refinement)
    field = np.random.default_rng(1).random((2,) + fine)
    blocks = visibility_grid.blocks_from_fine(field, refinement)
    assert blocks.shape == (2,) + resolution + (int(np.prod(refinement)),)
    assert np.array_equal(visibility_grid.fine_from_blocks(blocks, refinement), field)
    kx, ky, kz = refinement
    # Node (k i + a, k j + b, k l + c) is entry (a ky + b) kz + c of probe (i, j, l)'s block.
    assert blocks[1, 2, 1, 3, (1 % kx * ky + 0) * kz + 0] == field[1, 2 * kx + 1 % kx, 1 * ky, 3 * kz]


@pytest.mark.parametrize("refinement", [(1, 1, 1), (2, 2, 2), (3, 1, 2)])
def test_node_positions_map_back_to_their_indices(refinement):
    resolution = (3, 4, 2)
    matrix = np.array([[0.5, 0.1, 0.0, 0.0], [0.0, 0.7, 0.2, 0.0], [0.1, 0.0, 0.9, 0.0], [0.0, 0.0, 0.0, 1.0]])
    world_from_grid = matrix @ local_from_grid(resolution, 2.0)
    volume = ProbeVolume(resolution, world_from_grid, 0, np.zeros(resolution + (1, 3)),
                         visibility_refinement=refinement)
    positions = volume.visibility_positions()
    fine = visibility_grid.fine_from_grid(volume.grid_coordinates(positions), refinement)
    assert np.allclose(fine, np.moveaxis(np.indices(volume.visibility_resolution), 0, -1), atol=1e-10)
    # Every node of a probe's block lies inside that probe's cell: offsets within half a cell.
    offsets = visibility_grid.block_offsets(refinement)
    assert np.all(np.abs(offsets) < 0.5)
    blocks = visibility_grid.blocks_from_fine(np.moveaxis(positions, -1, 0), refinement)
    expected = volume.probe_positions()[..., None, :] + offsets @ world_from_grid[:3, :3].T
    assert np.allclose(np.moveaxis(blocks, 0, -1), expected, atol=1e-10)


def test_irradiance_interpolates_visibility_on_the_fine_grid():
    """A visibility linear in x is reproduced exactly between fine nodes; a step is resolved k times sharper."""
    resolution, refinement = (2, 1, 1), (4, 1, 1)
    world_from_grid = local_from_grid(resolution, 1.0)
    sun = Lamp("SUN", name="sun", power=2.0)  # straight down: 2 W/m^2 on an upward surface
    volume = ProbeVolume(resolution, world_from_grid, 0, np.zeros(resolution + (1, 3)), lamps=[sun],
                         visibility_refinement=refinement)
    x = volume.visibility_positions()[:, 0, 0, 0]
    step = (x > 0.0).astype(np.float64)
    stepped = volume.replace(lamp_visibility=step.reshape(1, 8, 1, 1))
    points = np.array([[-0.9, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.9, 0.0, 0.0]])
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    irradiance = stepped.irradiance(points, up)[:, 0]
    assert np.allclose(irradiance, [0.0, 0.0, 2.0, 2.0], atol=1e-12)
    coarse = ProbeVolume(resolution, world_from_grid, 0, np.zeros(resolution + (1, 3)), lamps=[sun],
                         lamp_visibility=np.array([0.0, 1.0]).reshape(1, 2, 1, 1))
    assert np.allclose(coarse.irradiance(points, up)[:, 0], [0.0, 0.6, 1.4, 2.0], atol=1e-12)


def test_refinement_is_checked():
    assert visibility_grid.checked_refinement(2) == (2, 2, 2)
    for bad in (0, 9, (1, 2), (1.5, 1, 1), True, "2"):
        with pytest.raises(ValueError, match="visibility refinement"):
            visibility_grid.checked_refinement(bad)


def test_visibility_at_reads_the_nodes_and_clamps_outside():
    resolution, refinement = (2, 2, 1), (2, 2, 1)
    volume = ProbeVolume(resolution, local_from_grid(resolution, 1.0), 0, np.zeros(resolution + (1, 3)),
                         lamps=[Lamp("SUN", name="a"), Lamp("SUN", name="b")], visibility_refinement=refinement,
                         lamp_visibility=np.random.default_rng(3).random((2, 4, 4, 1)))
    nodes = volume.visibility_positions()
    assert np.allclose(volume.visibility_at(nodes), volume.lamp_visibility, atol=1e-7)
    far = volume.visibility_at(np.array([[5.0, -5.0, 0.0]]))
    assert np.allclose(far[:, 0], volume.lamp_visibility[:, -1, 0, 0], atol=1e-7)
    # One lamp's read alone equals its row of the full read, with or without normals (the open side).
    points = np.random.default_rng(4).uniform(-1.0, 1.0, (6, 3))
    normals = np.random.default_rng(5).normal(size=(6, 3))
    for lamp in (0, 1, -1):
        for facing in (None, normals):
            np.testing.assert_array_equal(volume.visibility_at(points, facing, lamp=lamp),
                                          volume.visibility_at(points, facing)[lamp])
    with pytest.raises(IndexError):
        volume.visibility_at(points, lamp=2)


def test_open_side_coordinates_step_to_the_node_layer_the_normal_faces():
    fine = np.array([[2.3, 1.7, 3.2]] * 4 + [[2.0, 1.7, 3.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -0.5], [2.0, -1.0, 0.0], [0.3, 0.0, -0.9], [0.0, 0.0, 1.0]])
    moved = visibility_grid.open_side_coordinates(fine, normals)
    expected = [[2.3, 1.7, 4.0],  # up: the layer above, along the tangent axes nothing
                [2.3, 1.7, 3.0],  # down: the layer below
                [3.0, 1.7 - 0.5 * 0.7, 3.2],  # x dominant: all the way to ceil; y half way to floor
                [2.3 + 0.7 / 3.0, 1.7, 3.0],
                [2.0, 1.7, 3.0]]  # on a node layer: it stays
    np.testing.assert_allclose(moved, expected, atol=1e-12)


def test_a_face_between_node_layers_reads_the_layer_in_front_of_it_alone():
    """Node layers z = 0.25 (dark: under a thin solid) and 0.75 (lit) of a 1 x 1 x 2 probe grid at refinement
    (1, 1, 2): the solid's top face at z = 0.4 reads the lit layer whole with its normal up (at the point:
    the blend 0.3), whatever its tilt, and a face at the same z facing down reads the dark layer. At
    refinement 1 the same four values on four probes are read at the point, bit for bit as before."""
    resolution, refinement = (1, 1, 2), (1, 1, 2)
    sun = Lamp("SUN", name="sun", power=2.0)  # straight down
    layers = np.array([0.0, 0.0, 1.0, 1.0]).reshape(1, 1, 1, 4)
    volume = ProbeVolume(resolution, local_from_grid(resolution, 0.5), 0, np.zeros(resolution + (1, 3)),
                         lamps=[sun], visibility_refinement=refinement, lamp_visibility=layers)
    assert np.allclose(volume.visibility_positions()[0, 0, 1:3, 2], [-0.125, 0.125])
    points = np.array([[0.0, 0.0, -0.05]] * 3)
    normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(volume.visibility_at(points, normals)[0], [1.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(volume.visibility_at(points)[0], 0.3, atol=1e-12)
    lit = sun.direct_irradiance(points, normals)
    np.testing.assert_allclose(volume.irradiance(points, normals), lit * [[1.0], [1.0], [0.0]], atol=1e-12)

    coarse = ProbeVolume((1, 1, 4), local_from_grid((1, 1, 4), 0.5), 0, np.zeros((1, 1, 4, 1, 3)), lamps=[sun],
                         lamp_visibility=layers)
    assert not visibility_grid.reads_open_side(coarse.visibility_refinement)
    at_point = visibility_grid.interpolate(coarse.lamp_visibility, coarse.grid_coordinates(points))
    assert np.array_equal(coarse.irradiance(points, normals), at_point[0][:, None] * lit)


def test_block_nodes_list_every_node_of_each_block_in_block_order():
    probes, nodes = visibility_grid.block_nodes([5, 2], (2, 1, 3))
    np.testing.assert_array_equal(probes, [5] * 6 + [2] * 6)
    np.testing.assert_array_equal(nodes, list(range(6)) * 2)
    assert len(visibility_grid.block_offsets((2, 1, 3))) == 6


@pytest.mark.parametrize("refinement", [(1, 1, 1), (2, 2, 2), (4, 2, 3)])
def test_read_nodes_are_every_node_an_interpolation_on_any_open_side_reads(rng, refinement):
    """A field that is 1 at ``read_nodes`` and 0 elsewhere reads exactly 1 at the points, whatever the
    normal (the weights there sum to 1 on the nodes returned alone), and no point asks for more than its
    cell's 8 corners: the open side is read inside the cell."""
    resolution = (5, 3, 4)
    grid = rng.uniform(-0.3, np.array(resolution) - 0.7, size=(6, 3))
    probes, nodes = visibility_grid.read_nodes(grid, resolution, refinement)
    count = int(np.prod(refinement))
    blocks = np.zeros((1, int(np.prod(resolution)), count))
    blocks[0, probes, nodes] = 1.0
    field = visibility_grid.fine_from_blocks(blocks.reshape((1,) + resolution + (count,)), refinement)
    fine = np.repeat(visibility_grid.fine_from_grid(grid, refinement), 32, axis=0)
    if visibility_grid.reads_open_side(refinement):
        normals = rng.normal(size=fine.shape)
        fine = visibility_grid.open_side_coordinates(fine, normals)
    np.testing.assert_allclose(visibility_grid.interpolate(field, fine), 1.0, atol=1e-12)
    assert len(probes) <= 8 * len(grid) < field.size
    if refinement == (1, 1, 1):
        assert np.all(nodes == 0)


def test_bent_nodes_mark_both_sides_of_a_step_but_not_a_ramp():
    """A step of visibility between nodes 3 and 4 along x bends at both (second difference 1), and only
    there; a straight ramp, however steep, and a constant bend nowhere."""
    x = np.arange(8, dtype=np.float64)[:, None, None] * np.ones((8, 3, 3))
    step = (x < 3.5).astype(np.float64)
    marked = visibility_grid.bent_nodes(step[None])
    np.testing.assert_array_equal(np.flatnonzero(marked.any(axis=(1, 2))), [3, 4])
    assert marked[3:5].all()
    ramp = np.clip(x / 7.0, 0.0, 1.0)  # from 0 to 1 over the whole lattice
    assert not visibility_grid.bent_nodes(np.stack([ramp, np.ones_like(ramp)])).any()
    # A lamp's bend marks the nodes whatever the other lamps do.
    np.testing.assert_array_equal(visibility_grid.bent_nodes(np.stack([ramp, step])), marked)


def test_edge_cells_are_the_cells_a_step_crosses_not_a_ramps():
    x = np.arange(8, dtype=np.float64)[:, None, None] * np.ones((8, 3, 1))
    step, ramp = (x < 3.5).astype(np.float64), x / 7.0
    cells = visibility_grid.edge_cells(np.stack([ramp, step]))
    assert cells.shape == (7, 2, 1)  # one cell along an axis of one node
    np.testing.assert_array_equal(np.flatnonzero(cells.any(axis=(1, 2))), [3])
    assert cells[3].all() and not visibility_grid.edge_cells(ramp[None]).any()
    # A penumbra two cells wide (1, 0.5, 0 at nodes 2, 3, 4) bends at its ends, not at its middle: both
    # its cells count.
    soft = np.clip(0.5 * (3.0 - x) + 0.5, 0.0, 1.0)
    np.testing.assert_array_equal(np.flatnonzero(visibility_grid.edge_cells(soft[None]).any(axis=(1, 2))), [2, 3])


def test_uneven_cells_are_every_cell_whose_corners_differ_for_some_lamp():
    """A ramp's cells are uneven (the fill would be exact there, but not by the corners' one value), a step's
    only where it steps, and a uniform lamp's none: a lamp uneven in a cell makes the cell uneven."""
    x = np.arange(8, dtype=np.float64)[:, None, None] * np.ones((8, 3, 1))
    step, ramp, lit = (x < 3.5).astype(np.float64), x / 7.0, np.ones_like(x)
    assert visibility_grid.uneven_cells(ramp[None]).all()
    assert not visibility_grid.uneven_cells(lit[None]).any()
    np.testing.assert_array_equal(np.flatnonzero(visibility_grid.uneven_cells(np.stack([lit, step])).any(axis=(1, 2))),
                                  [3])
    assert visibility_grid.uneven_cells(np.stack([lit, step])).shape == (7, 2, 1)


def test_nodes_in_cells_are_the_finer_nodes_inside_the_coarse_cells():
    """The finer nodes of an edge cell of refinement 2 at refinement 4 are those whose coordinates on the
    coarse lattice lie inside it: 2 per axis; a cell at the lattice's start also holds the finer nodes
    beyond the outer coarse node, which read as clamped to it."""
    resolution, coarse, finer = (4, 3, 3), (2, 2, 2), (4, 4, 4)
    cells = np.zeros(tuple(m - 1 for m in visibility_grid.fine_resolution(resolution, coarse)), dtype=bool)
    cells[3, 2, 3] = True
    probes, nodes = visibility_grid.nodes_in_cells(cells, resolution, coarse, finer)
    grid = np.stack(np.unravel_index(probes, resolution), axis=-1) + visibility_grid.block_offsets(finer)[nodes]
    on_coarse = visibility_grid.fine_from_grid(grid, coarse)
    assert len(probes) == 2**3 and np.all((on_coarse > [3, 2, 3]) & (on_coarse < [4, 3, 4]))
    cells[:] = False
    cells[0, 0, 0] = True
    probes, nodes = visibility_grid.nodes_in_cells(cells, resolution, coarse, finer)
    assert len(probes) == 3**3  # -0.25, 0.25 and 0.75 along each axis


def test_refined_field_keeps_a_uniform_field_and_a_linear_one_inside_the_outer_nodes():
    resolution, coarse, finer = (3, 2, 4), (2, 2, 2), (4, 4, 4)
    shape = visibility_grid.fine_resolution(resolution, coarse)
    linear = np.moveaxis(np.indices(shape, dtype=np.float64), 0, -1) @ [0.1, -0.05, 0.02] + 0.3
    refined = visibility_grid.refined_field(np.stack([np.full(shape, 0.25), linear]), resolution, coarse, finer)
    assert refined.shape == (2,) + visibility_grid.fine_resolution(resolution, finer)
    np.testing.assert_allclose(refined[0], 0.25, atol=1e-15)
    fine = np.moveaxis(np.indices(refined.shape[1:], dtype=np.float64), 0, -1)
    on_coarse = visibility_grid.fine_from_grid(visibility_grid.grid_from_fine(fine, finer), coarse)
    inside = np.all((on_coarse >= 0.0) & (on_coarse <= np.array(shape) - 1.0), axis=-1)
    np.testing.assert_allclose(refined[1][inside], (on_coarse @ [0.1, -0.05, 0.02] + 0.3)[inside], atol=1e-12)
