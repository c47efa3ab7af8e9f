"""The preview atlas (bpy-free): its texels hold what the node group reads, and the node group's lookup
(8 closest-texel corner fetches blended in the graph) reproduces ``ProbeVolume.sample`` everywhere,
on cell boundaries, on the outer probes and beyond the box."""

import math

import numpy as np
import pytest

from sh_probes_addon import preview_atlas, sh, visibility_grid
from sh_probes_addon.errors import SHProbesError
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.preview_atlas import TILE_BORDER
from sh_probes_addon.volume import ProbeVolume, local_from_grid


def _volume(resolution=(3, 4, 2), lmax=2, lamp_count=5, seed=1, refinement=(1, 1, 1)):
    """A sheared, rotated volume with random coefficients, gradients and lamp visibility (on a grid
    ``refinement`` times finer than the probes')."""
    rng = np.random.default_rng(seed)
    matrix = np.eye(4)
    angle = math.radians(25.0)
    matrix[:3, :3] = np.array([[math.cos(angle), -math.sin(angle), 0.1], [math.sin(angle), math.cos(angle), 0.0],
                               [0.1, 0.0, 1.0]]) @ np.diag([1.1, 0.9, 0.8])
    matrix[:3, 3] = (0.3, -0.2, 0.1)
    count = sh.coeff_count(lmax)
    lamps = [Lamp("POINT", f"lamp {n}", (1.0, 1.0, 1.0), 10.0, np.eye(4).tolist(), radius=0.1, mode="ON_THE_FLY")
             for n in range(lamp_count)]
    return ProbeVolume(resolution, matrix @ local_from_grid(resolution, 1.0), lmax,
                       rng.normal(size=resolution + (count, 3)), rng.normal(size=resolution + (3, count, 3)),
                       lamps=lamps, visibility_refinement=refinement,
                       lamp_visibility=rng.uniform(0.0, 1.0, (lamp_count,)
                                                   + visibility_grid.fine_resolution(resolution, refinement)))


def _texel(pixels, layout, name, i, j, k):
    """RGB of probe (i, j, k) in tile column ``name`` (rows bottom to top, as atlas_pixels returns them)."""
    tile_width, tile_height = layout.tile_size
    return pixels[k * tile_height + TILE_BORDER + j, layout.column(name) * tile_width + TILE_BORDER + i, :3]


def _node_group_lookup(pixels, layout, name, grid):
    """What the node group computes for tile column ``name`` at grid coordinates ``grid`` (N, 3), clamped to
    the outer probes: the cell's lower corner (at most n - 2), 8 fetches of the texel under each corner's
    texel centre (closest-texel, edges extended), blended with the fractions. (N, 3)."""
    resolution = np.array(layout.resolution)
    lower = np.where(resolution > 1, np.minimum(np.floor(grid), resolution - 2), 0.0)
    fraction = grid - lower
    tile_width, tile_height = layout.tile_size
    height, width = pixels.shape[:2]
    value = np.zeros((len(grid), 3))
    for corner in np.ndindex(2, 2, 2):
        x = layout.column(name) * tile_width + TILE_BORDER + lower[:, 0] + corner[0] + 0.5
        y = (lower[:, 2] + corner[2]) * tile_height + TILE_BORDER + lower[:, 1] + corner[1] + 0.5
        rows, columns = np.clip(np.floor(y).astype(int), 0, height - 1), np.clip(np.floor(x).astype(int), 0, width - 1)
        texels = pixels[rows, columns, :3]
        weight = np.prod(np.where(np.array(corner) == 1, fraction, 1.0 - fraction), axis=1)
        value += weight[:, None] * texels
    return value


def test_atlas_holds_coefficients_offsets_gradients_and_visibility_in_bordered_slices():
    volume = _volume()
    layout, pixels = preview_atlas.atlas_pixels(volume)
    nx, ny, nz = volume.resolution
    count = sh.coeff_count(2)
    assert len(layout.columns) == count * 5 + 2  # c, d, g_x, g_y, g_z per coefficient; 5 lamps in 2 tiles
    assert pixels.shape == (nz * (ny + 2), len(layout.columns) * (nx + 2), 4) and pixels.dtype == np.float32
    gradients = preview_atlas.grid_gradients(volume)
    # Per grid unit: moving one probe along grid axis a changes a coefficient by g_grid[a].
    step = volume.world_from_grid[:3, 0]
    np.testing.assert_allclose(gradients[0, 0, 0, 0], np.einsum("a,akc->kc", step, volume.gradients[0, 0, 0]),
                               rtol=1e-6)
    for i, j, k in ((0, 0, 0), (2, 3, 1), (1, 2, 0)):
        c = volume.coefficients[i, j, k].astype(np.float64)
        half = 0.5 * gradients[i, j, k]  # ProbeVolume.sample steps half the gradient inside the lattice
        for index in (0, 4, 8):
            np.testing.assert_allclose(_texel(pixels, layout, ("c", index), i, j, k), c[index], rtol=1e-6)
            offset = c[index] - np.array([i, j, k]) @ half[:, index]  # d = c - h . u_i in grid-local units
            np.testing.assert_allclose(_texel(pixels, layout, ("d", index), i, j, k), offset, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(_texel(pixels, layout, ("g", 2, index), i, j, k), half[2, index], rtol=1e-6)
        np.testing.assert_allclose(_texel(pixels, layout, ("vis", 1), i, j, k)[:2],
                                   volume.lamp_visibility[3:5, i, j, k], rtol=1e-6)
    # Each tile's border repeats its edge texels: a cell's upper corner fetch stays in the tile.
    tile_width, tile_height = layout.tile_size
    column = layout.column(("c", 0)) * tile_width
    tile = pixels[tile_height:2 * tile_height, column:column + tile_width, :3]  # slice z = 1
    np.testing.assert_array_equal(tile[0], tile[1])
    np.testing.assert_array_equal(tile[-1], tile[-2])
    np.testing.assert_array_equal(tile[:, 0], tile[:, 1])
    np.testing.assert_array_equal(tile[:, -1], tile[:, -2])


def _query_grid(resolution, refinement=(1, 1, 1)):
    """Grid coordinates (N, 3): random inside the lattice, on its edge and beyond the box, and exactly on
    nodes of the lattice ``refinement`` times finer (the probes' own at 1), one axis at a time."""
    n = np.array(resolution, dtype=np.float64)
    rng = np.random.default_rng(4)
    grid = rng.uniform(-1.0, n, (200, 3))  # u in probe units: inside, on the lattice's edge and beyond the box
    boundaries = rng.uniform(-0.5, n - 0.5, (60, 3))
    for axis, k in enumerate(refinement):  # exactly on cell boundaries and outer nodes, one axis at a time
        nodes = rng.integers(0, resolution[axis] * k, 20)
        boundaries[20 * axis:20 * (axis + 1), axis] = (nodes - 0.5 * (k - 1)) / k
    return np.concatenate([grid, boundaries, np.array([[0.0, 0.0, 0.0], n - 1.0])])


@pytest.mark.parametrize("resolution, lmax", [((3, 4, 2), 2), ((1, 3, 1), 2), ((2, 1, 4), 2), ((3, 2, 2), 4)])
def test_node_group_lookup_reproduces_the_volume_everywhere(resolution, lmax):
    """The node group's arithmetic (in float64 here) on the atlas equals ProbeVolume.sample with and
    without gradients, at random points, on every cell boundary, on the outer probes and beyond the box,
    for every previewed coefficient (an order-4 volume's bands 0-2 and 4)."""
    volume = _volume(resolution, lmax)
    layout, pixels = preview_atlas.atlas_pixels(volume)
    n = np.array(resolution, dtype=np.float64)
    grid = _query_grid(resolution)
    points = grid @ volume.world_from_grid[:3, :3].T + volume.world_from_grid[:3, 3]
    weights_at = np.clip(grid, 0.0, n - 1.0)
    taylor = 2.0 * np.clip(grid, -0.5, n - 0.5) - weights_at  # the Coefficient group's Taylor input
    previewed = preview_atlas.preview_coefficients(lmax)
    assert len(previewed) == layout.coefficient_count == {2: 9, 4: 18}[lmax]
    expected_plain = volume.sample(points, use_gradients=False)[:, previewed]
    expected = volume.sample(points, use_gradients=True)[:, previewed]
    assert np.max(np.abs(expected - expected_plain)) > 0.1  # the gradients matter here
    for k in range(layout.coefficient_count):
        plain = _node_group_lookup(pixels, layout, ("c", k), weights_at)
        np.testing.assert_allclose(plain, expected_plain[:, k], atol=1e-5)
        expanded = _node_group_lookup(pixels, layout, ("d", k), weights_at) + sum(
            taylor[:, [axis]] * _node_group_lookup(pixels, layout, ("g", axis, k), weights_at) for axis in range(3))
        np.testing.assert_allclose(expanded, expected[:, k], atol=1e-4)


def test_atlas_refuses_what_a_gpu_cannot_sample():
    volume = _volume((40, 40, 2), lmax=2, lamp_count=0)  # 45 tiles of 42 texels: 1890 wide, fine
    preview_atlas.atlas_pixels(volume)
    too_wide = _volume((400, 2, 2), lmax=2, lamp_count=0)
    with pytest.raises(SHProbesError, match="16384"):
        preview_atlas.atlas_pixels(too_wide)
    # The visibility grid's own atlas: 8 x 8 nodes per cell of a 20^3 grid stack 160 slices of 162 texels.
    too_tall = _volume((20, 20, 20), lmax=1, lamp_count=1, refinement=8)
    preview_atlas.atlas_pixels(too_tall)  # the probes' atlas is fine
    with pytest.raises(SHProbesError, match="visibility refinement"):
        preview_atlas.visibility_atlas_pixels(too_tall)


def test_refinement_one_keeps_the_visibility_in_the_main_atlas():
    volume = _volume()
    layout, pixels = preview_atlas.atlas_pixels(volume)
    assert preview_atlas.visibility_layout(volume) is None and preview_atlas.visibility_atlas_pixels(volume) is None
    assert layout.columns[-2:] == (("vis", 0), ("vis", 1))
    refined = _volume(refinement=(3, 2, 1))
    layout, _ = preview_atlas.atlas_pixels(refined)
    assert not any(name[0] == "vis" for name in layout.columns) and layout.resolution == (3, 4, 2)
    fine = preview_atlas.visibility_layout(refined)
    assert fine.resolution == (9, 8, 2) and fine.columns == (("vis", 0), ("vis", 1))


@pytest.mark.parametrize("refinement", [(3, 2, 1), (2, 1, 3)])
def test_visibility_lookup_on_the_finer_grid_reproduces_visibility_at(refinement):
    """The node group's visibility lookup on the fine atlas, at v = k u + (k - 1) / 2 clamped to the fine
    lattice, equals ProbeVolume.visibility_at inside, on fine nodes and beyond the box; the probe grid's
    coordinates (what the single atlas used) would not."""
    volume = _volume(refinement=refinement)
    layout, pixels = preview_atlas.visibility_atlas_pixels(volume)
    grid = _query_grid(volume.resolution, refinement)
    points = grid @ volume.world_from_grid[:3, :3].T + volume.world_from_grid[:3, 3]
    fine = np.clip(visibility_grid.fine_from_grid(grid, refinement), 0.0, np.array(layout.resolution) - 1.0)
    expected = volume.visibility_at(points)  # (lamps, N)
    looked_up = np.concatenate([_node_group_lookup(pixels, layout, ("vis", tile), fine) for tile in range(2)],
                               axis=1)[:, :len(volume.lamps)]
    np.testing.assert_allclose(looked_up, expected.T, atol=1e-6)
    coarse = np.clip(grid, 0.0, np.array(volume.resolution) - 1.0)
    wrong = _node_group_lookup(pixels, layout, ("vis", 0), coarse)
    assert np.max(np.abs(wrong - expected[:3].T)) > 0.2


@pytest.mark.parametrize("lmax", [1, 2, 4])
def test_basis_polynomials_follow_the_one_sh_convention(rng, lmax):
    directions = rng.normal(size=(50, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    weights = preview_atlas.basis_weights(lmax)
    polynomials = np.stack([preview_atlas.polynomial_values(directions, p)
                            for p in preview_atlas.BASIS_POLYNOMIALS[:len(weights)]], axis=1)
    previewed = preview_atlas.preview_coefficients(lmax)
    np.testing.assert_allclose(polynomials @ weights.T, sh.evaluate(directions, lmax)[:, previewed], atol=1e-12)


def test_previewed_bands_give_the_whole_irradiance_up_to_order_5(rng):
    """Bands 3 and 5 have a zero cosine lobe, so bands 0-2 and 4 are an order-5 volume's whole irradiance;
    band 6 is not (order 6 says so)."""
    assert [preview_atlas.preview_bands(lmax) for lmax in (1, 2, 3, 4, 5, 6)] == [
        (0, 1), (0, 1, 2), (0, 1, 2), (0, 1, 2, 4), (0, 1, 2, 4), (0, 1, 2, 4)]
    assert [preview_atlas.omitted_bands(lmax) for lmax in (3, 5, 6, 8)] == [(), (), (6,), (6, 8)]
    assert preview_atlas.preview_bands(4, preview_lmax=2) == (0, 1, 2)
    assert preview_atlas.omitted_bands(4, preview_lmax=2) == (4,)
    directions = rng.normal(size=(40, 3))
    coefficients = rng.normal(size=(sh.coeff_count(5), 3))
    previewed = preview_atlas.preview_coefficients(5)
    lobe = sh.cosine_lobe(5)[sh.degree_order(5)[0][previewed]]
    normals = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    partial = sh.evaluate(normals, 5)[:, previewed] @ (lobe[:, None] * coefficients[previewed])
    np.testing.assert_allclose(partial, sh.irradiance(coefficients, normals), atol=1e-12)
    without_band_4 = preview_atlas.preview_coefficients(5, preview_lmax=2)
    assert np.max(np.abs(partial - sh.evaluate(normals, 5)[:, without_band_4] @ (
        sh.cosine_lobe(2)[sh.degree_order(2)[0]][:, None] * coefficients[without_band_4]))) > 0.01
