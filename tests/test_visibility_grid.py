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
