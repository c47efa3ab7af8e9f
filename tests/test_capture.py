"""bpy-free capture maths: the equal-area tile map, pixel integrals, layout, render batches, noise, survey."""

import math

import numpy as np
import pytest

from sh_probes_addon import capture, sh
from sh_probes_addon.volume import ProbeVolume, local_from_grid


def _spherical_polygon_area(points):
    """Solid angle of a spherical polygon (M, 3) of unit vectors, by a fan of triangles about its centroid
    (Van Oosterom and Strackee's formula for each triangle)."""
    centre = points.mean(axis=0)
    centre /= np.linalg.norm(centre)
    a, b = points, np.roll(points, -1, axis=0)
    numerator = np.einsum("ij,ij->i", np.cross(a, b), np.broadcast_to(centre, a.shape))
    denominator = 1.0 + np.einsum("ij,ij->i", a, b) + a @ centre + b @ centre
    return float(np.sum(2.0 * np.arctan2(numerator, denominator)))


def test_axes_land_where_documented():
    u = np.array([0.0, 1.0, 0.0, -1.0, 0.0, 1.0, -1.0])
    v = np.array([0.0, 0.0, 1.0, 0.0, -1.0, 1.0, -1.0])
    expected = [(0, 0, 1), (1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1)]
    np.testing.assert_allclose(capture.square_to_sphere(u, v), expected, atol=1e-15)


def test_every_pixel_has_the_same_solid_angle():
    resolution, steps = 8, 64
    edge = np.linspace(0.0, 1.0, steps, endpoint=False)
    areas = []
    for row in range(resolution):
        for column in range(resolution):
            u0, v1 = 2.0 * column / resolution - 1.0, 1.0 - 2.0 * row / resolution
            side = 2.0 / resolution
            # The pixel's boundary, counter-clockwise in (u, v), finely sampled: edges map to curves.
            u = np.concatenate([u0 + side * edge, np.full(steps, u0 + side), u0 + side * (1 - edge),
                                np.full(steps, u0)])
            v = np.concatenate([np.full(steps, v1 - side), v1 - side + side * edge, np.full(steps, v1),
                                v1 - side * edge])
            areas.append(_spherical_polygon_area(capture.square_to_sphere(u, v)))
    np.testing.assert_allclose(areas, 4.0 * np.pi / resolution**2, rtol=2e-4)
    assert math.isclose(capture.pixel_solid_angle(resolution) * resolution**2, 4.0 * np.pi, rel_tol=1e-15)


def test_mapping_is_bijective(rng):
    u, v = rng.uniform(-1.0, 1.0, (2, 20000))
    directions = capture.square_to_sphere(u, v)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-15)
    back_u, back_v = capture.sphere_to_square(directions)
    np.testing.assert_allclose(back_u, u, atol=1e-13)
    np.testing.assert_allclose(back_v, v, atol=1e-13)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(capture.square_to_sphere(*capture.sphere_to_square(d)), d, atol=1e-13)
    # Pixel centres are all different directions, and each lies inside its own pixel's preimage.
    centres = capture.tile_directions(16)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + 10.0 * np.eye(len(centres))
    assert gaps.min() > 0.05


def test_inverse_is_exact_near_the_poles():
    tiny = 1e-12
    u, v = capture.sphere_to_square(np.array([[tiny, 0.0, 1.0], [tiny, 0.0, -1.0]]))
    # r = sqrt(1 - |z|) ~ tiny / sqrt(2): a naive 1 - z would round to 0 and lose it.
    np.testing.assert_allclose(u, [tiny / math.sqrt(2.0), 2.0 - tiny / math.sqrt(2.0) - 1.0], rtol=1e-9, atol=1e-15)
    assert u[0] > 0.0 and v[0] == 0.0


def test_square_to_sphere_rejects_points_outside():
    with pytest.raises(ValueError, match="u and v"):
        capture.square_to_sphere(np.array([1.5]), np.array([0.0]))


def test_pixel_basis_matches_brute_force_quadrature():
    resolution, lmax, fine = 4, 3, 128
    basis = capture.pixel_basis(resolution, lmax)
    centres = (np.arange(fine) + 0.5) / fine
    side = 2.0 / resolution
    for row, column in [(0, 0), (1, 2), (3, 1), (2, 2)]:
        u = 2.0 * column / resolution - 1.0 + side * centres
        v = 1.0 - 2.0 * row / resolution - side * centres
        grid_u, grid_v = np.meshgrid(u, v)
        values = sh.evaluate(capture.square_to_sphere(grid_u, grid_v), lmax).reshape(-1, (lmax + 1) ** 2)
        expected = values.mean(axis=0) * capture.pixel_solid_angle(resolution)
        # (3, 1) is bisected by the diamond's kink and (0, 0) has the -Z pole at a corner; the brute-force
        # midpoint rule itself is good to ~1e-5 of the pixel's solid angle here.
        np.testing.assert_allclose(basis[row * resolution + column], expected,
                                   atol=5e-5 * capture.pixel_solid_angle(resolution))


@pytest.mark.parametrize("resolution", [4, 8, 16])
def test_constant_tile_projects_exactly(resolution):
    basis = capture.pixel_basis(resolution, 4)
    total = basis.sum(axis=0)
    assert math.isclose(total[0], math.sqrt(4.0 * np.pi), rel_tol=1e-13)
    assert np.max(np.abs(total[1:])) < 1e-5  # the -Z pole at the tile's corners is the least smooth spot
    with pytest.raises(ValueError):
        basis[0, 0] = 1.0  # cached and shared: read-only


def test_panorama_basis_is_the_exact_pixel_integral():
    height, width = 8, 16
    basis = capture.panorama_basis(height, width, 4)
    np.testing.assert_allclose(basis[:, 0], sh.equirect_solid_angles(height, width).ravel() / math.sqrt(4 * np.pi),
                               rtol=1e-12)
    total = basis.sum(axis=0)
    assert math.isclose(total[0], math.sqrt(4.0 * np.pi), rel_tol=1e-12)
    assert np.max(np.abs(total[1:])) < 1e-6
    # A linear function z: each pixel row's integral of Y_10 has the closed form
    # sqrt(3 / 4 pi) * (2 pi / W) * (sin^2(theta_1) - sin^2(theta_0)) / 2.
    edges = np.pi * np.arange(height + 1) / height
    ring = (math.sqrt(3.0 / (4.0 * np.pi)) * (2.0 * np.pi / width) * 0.5
            * (np.sin(edges[1:]) ** 2 - np.sin(edges[:-1]) ** 2))
    np.testing.assert_allclose(basis[:, 2].reshape(height, width), np.repeat(ring[:, None], width, axis=1), atol=1e-6)


def test_tile_layout_round_trip(rng):
    resolution, tiles = 3, 7
    columns, rows = capture.tile_grid(tiles)
    assert (columns, rows) == (3, 3) and capture.image_size(tiles, resolution) == (9, 9)
    assert capture.tile_grid(1) == (1, 1) and capture.tile_grid(2) == (2, 1) and capture.tile_grid(10) == (4, 3)
    image = rng.normal(size=(rows * resolution, columns * resolution, 2))
    split = capture.split_tiles(image, resolution, tiles)
    assert split.shape == (tiles, resolution * resolution, 2)
    # Tile 5 is row 1, column 2; its pixel 4 is the tile's centre.
    np.testing.assert_array_equal(split[5, 4], image[1 * resolution + 1, 2 * resolution + 1])
    with pytest.raises(ValueError, match="image must be"):
        capture.split_tiles(image[:-1], resolution, tiles)


def test_tile_coordinates_rows_top_to_bottom():
    u, v = capture.tile_coordinates(4)
    np.testing.assert_allclose(u[0], [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(v[:, 0], [0.75, 0.25, -0.25, -0.75])
    np.testing.assert_allclose(capture.tile_directions(4)[0], capture.square_to_sphere(-0.75, 0.75))


def test_project_is_the_basis_product(rng):
    radiance = rng.uniform(size=(3, 64, 3))
    basis = capture.pixel_basis(8, 2)
    np.testing.assert_allclose(capture.project(radiance, basis), np.einsum("pk,npc->nkc", basis, radiance), atol=1e-14)
    furnace = capture.project(np.full((1, 64, 3), 0.5), basis)
    np.testing.assert_allclose(sh.irradiance(furnace[0], np.eye(3)), np.pi * 0.5, rtol=1e-5)


def test_probes_per_render_depends_only_on_its_arguments():
    assert capture.probes_per_render(16, probes_per_render=7) == 7
    assert capture.probes_per_render(16) == capture.MAX_PROBES_PER_RENDER
    budget = 64  # MB
    expected = budget * 2**20 // capture.BYTES_PER_CAPTURE_PIXEL // (capture.COPIES * 64 * 64)
    assert capture.probes_per_render(64, 0, budget) == expected == 32
    assert capture.probes_per_render(128, 0, 1) == 1


def test_render_seeds_are_distinct_and_valid():
    seeds = {capture.render_seed(5, index) for index in range(10000)}
    assert len(seeds) == 10000 and all(0 <= seed < 2**31 for seed in seeds)
    assert capture.render_seed(5, 3) == capture.render_seed(5, 3) != capture.render_seed(6, 3)


def test_grid_positions_match_the_volume():
    resolution = (3, 2, 4)
    matrix = np.array([[0.0, -2.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 3.0, -1.0], [0, 0, 0, 1]])
    world_from_grid = matrix @ local_from_grid(resolution, 1.5)
    flat = np.arange(24)
    positions = capture.grid_positions(world_from_grid, capture.grid_indices(resolution, flat))
    volume = ProbeVolume(resolution, world_from_grid, 0, np.zeros(resolution + (1, 3)))
    np.testing.assert_allclose(positions, volume.probe_positions().reshape(-1, 3), rtol=1e-14)
    # Cells: 2 * 1.5 / n along each local axis, scaled by the matrix's columns (1, 2, 3).
    assert math.isclose(capture.smallest_cell_size(world_from_grid), min(1.0 * 1.0, 2.0 * 1.5, 3.0 * 0.75))


def test_noise_estimate_recovers_the_standard_error(rng):
    probes, pixels, sigma = 2000, 64, 0.2
    signal = rng.uniform(0.5, 1.5, size=(probes, pixels, 1)) * np.ones(3)
    copy_a = signal + rng.normal(scale=sigma, size=(probes, pixels, 1))  # grey noise: luminance noise sigma
    copy_b = signal + rng.normal(scale=sigma, size=(probes, pixels, 1))
    weights = np.full(pixels, 4.0 * np.pi / pixels)
    estimate = capture.noise_estimate(copy_a, copy_b, weights)
    # The mean of the two copies has sigma / sqrt(2) per pixel, the probe's mean over 64 pixels
    # sigma / sqrt(128), relative to the mean luminance.
    truth = sigma / math.sqrt(2.0 * pixels) / (signal @ capture.LUMINANCE).mean(axis=1)
    assert abs(np.median(estimate / truth) - 1.0) < 0.03
    assert np.all(capture.noise_estimate(signal, signal, weights) == 0.0)
    assert capture.noise_estimate(np.zeros((1, 4, 3)), np.zeros((1, 4, 3)), np.ones(4))[0] == 0.0


def test_decode_survey():
    directions = capture.tile_directions(2)  # 4 pixels
    # Pixel 0 all hits at 2 m, front; pixel 1 misses; pixel 2 three-quarters hits at 4 m, half back faces;
    # pixel 3 hits with a zero normal.
    color = np.array([[[2.0, 0.0, 1.0], [0.0, 0.0, 0.0], [3.0, 0.5, 0.75], [1.0, 1.0, 1.0]]])
    mist = np.array([[0.0, 1.0, 0.25 + 0.75 * 0.1, 0.3]])  # 1 where rays miss, the hits' own fog elsewhere
    normal = np.array([[[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.75, 0.0], [0.0, 0.0, 0.0]]])
    survey = capture.decode_survey(color, normal, directions)
    np.testing.assert_allclose(survey.distances, [[2.0, np.inf, 4.0, 1.0]])
    np.testing.assert_allclose(survey.normals[0, [0, 2, 3]], [[0, 0, 1], [0, 1, 0], -directions[3]])
    np.testing.assert_allclose(survey.normals[0, 1], -directions[1])
    np.testing.assert_allclose(survey.backfacing, [[0.0, 0.0, 0.5, 1.0]])
    np.testing.assert_allclose(survey.backface_fraction, [0.375])
    assert capture.survey_traced(color, mist) and not capture.survey_traced(np.zeros_like(color), np.zeros_like(mist))
    assert not capture.survey_traced(color, mist - 0.01)  # the partly hit pixel falls short: not traced
    merged = survey.take(np.array([True]), capture.decode_survey(color[:, ::-1], normal[:, ::-1], directions))
    np.testing.assert_allclose(merged.backfacing, [[1.0, 0.5, 0.0, 0.0]])
    assert survey.subset(np.array([False])).distances.shape == (0, 4)


def test_bake_cost():
    cost = capture.bake_cost((4, 4, 4), 16, 63, False, 4096)
    assert cost["probes"] == 64
    assert cost["rays"] == 64 * 256 * capture.COPIES * (32 + capture.GEOMETRY_SAMPLES)
    shifted = capture.bake_cost((4, 4, 4), 16, 64, True, 4096)
    assert shifted["rays"] == 64 * 256 * capture.COPIES * (32 * 7 + capture.GEOMETRY_SAMPLES)
    assert math.isclose(cost["peak_mb"], 64 * capture.COPIES * 256 * capture.BYTES_PER_CAPTURE_PIXEL / 2**20)


# Light paths -------------------------------------------------------------------------------------


def _paths(**values):
    return {"max_bounces": 12, "diffuse_bounces": 4, "use_fast_gi": False, "ao_bounces_render": 1} | values


def test_radiance_light_paths_spend_the_surfaces_own_diffuse_bounce():
    assert capture.radiance_light_paths(_paths()) == ({"max_bounces": 11, "diffuse_bounces": 3}, False)
    assert capture.radiance_light_paths(_paths(max_bounces=1, diffuse_bounces=1)) == (
        {"max_bounces": 0, "diffuse_bounces": 0}, False)


@pytest.mark.parametrize("total, diffuse", [(0, 4), (4, 0), (0, 0)])
def test_no_bounce_left_for_the_surface_keeps_only_what_it_sees_emitted(total, diffuse):
    assert capture.radiance_light_paths(_paths(max_bounces=total, diffuse_bounces=diffuse)) == (
        {"max_bounces": 0}, True)


def test_fast_gi_starts_one_bounce_earlier_where_it_can():
    assert capture.radiance_light_paths(_paths(use_fast_gi=True, ao_bounces_render=3))[0]["ao_bounces_render"] == 2
    for kept in (0, 1):  # 0 is off; 1 cannot become 0, which would turn it off
        assert "ao_bounces_render" not in capture.radiance_light_paths(
            _paths(use_fast_gi=True, ao_bounces_render=kept))[0]
    assert "ao_bounces_render" not in capture.radiance_light_paths(_paths(ao_bounces_render=3))[0]


def test_lamp_capture_bounces():
    assert capture.lamp_capture_bounces(1024) == 1023
    assert capture.lamp_capture_bounces(1) == 0
    assert capture.lamp_capture_bounces(0) is None
