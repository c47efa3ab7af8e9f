"""The error at surfaces (sh_probes_addon/surface_error.py and AutoPlan.check_surfaces), bpy-free, against
closed forms: a box's margin, a point lamp's inverse-square irradiance, and the interpolation error of a
known field between two probes."""

import math

import numpy as np
import pytest

from sh_probes_addon import auto_plan, auto_visibility, environment, quality, sh, surface_error, visibility_grid
from sh_probes_addon.grid_refinement import GRID_FACTOR_MAX, axis_disagreement, refined_grid, surface_misses
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.volume import ProbeVolume, local_from_grid

SQRT_4PI = math.sqrt(4.0 * math.pi)


def box(resolution, half_extents):
    """world_from_grid of a box centred at the origin with these half extents."""
    return np.diag(list(half_extents) + [1.0]) @ local_from_grid(resolution)


def test_margin_is_a_share_of_the_boxs_shortest_side():
    world_from_grid = box((4, 3, 2), (2.0, 1.5, 1.0))
    assert surface_error.surface_margin(world_from_grid, (4, 3, 2)) == pytest.approx(
        surface_error.SURFACE_MARGIN_FRACTION * 2.0)


def test_check_strata_split_the_longest_strata_first():
    """A 4 x 3 x 2 m box into 16: x (4 m) halves, then y (3 m), then x (2 m) before z (2 m, a tie: the first
    axis), then z: 4 x 2 x 2 strata of 1 x 1.5 x 1 m. 12 = 3 x 2 x 2 splits x in three first."""
    world_from_grid = box((4, 3, 2), (2.0, 1.5, 1.0))
    np.testing.assert_array_equal(surface_error.check_strata(world_from_grid, (4, 3, 2), 16), [4, 2, 2])
    np.testing.assert_array_equal(surface_error.check_strata(world_from_grid, (4, 3, 2), 12), [3, 2, 2])
    np.testing.assert_array_equal(surface_error.check_strata(world_from_grid, (4, 3, 2), 1), [1, 1, 1])


def test_check_count_is_one_per_eight_grid_probes_within_16_and_32_in_eights():
    grids = [(4, 4, 3), (5, 7, 4), (6, 6, 4), (7, 7, 5), (8, 8, 4), (8, 8, 6), (2, 1, 1)]
    assert [surface_error.check_count(grid) for grid in grids] == [16, 16, 16, 24, 32, 32, 16]


def test_check_positions_put_each_candidate_in_its_stratum_and_fill_the_box(rng):
    world_from_grid = box((4, 3, 2), (2.0, 1.5, 1.0))
    candidates = surface_error.check_positions(world_from_grid, (4, 3, 2), 16, rng, candidates=1000)
    assert candidates.shape == (1000, 16, 3) and np.all(np.abs(candidates) <= [2.0, 1.5, 1.0])
    strata = surface_error.check_stratum(world_from_grid, (4, 3, 2), 16, candidates.reshape(-1, 3))
    np.testing.assert_array_equal(strata.reshape(1000, 16), np.broadcast_to(np.arange(16), (1000, 16)))
    # Stratum 0 is the corner box [-2, -1] x [-1.5, 0] x [-1, 0]; uniform in the whole box: mean 0, each
    # axis's variance a^2 / 3.
    assert np.all(candidates[:, 0] <= [-1.0, 0.0, 0.0])
    # Multi-jittered: along each axis every set has one point in each 1/16 of the box.
    slabs = np.floor((candidates / [2.0, 1.5, 1.0] + 1.0) / 2.0 * 16).astype(int)
    np.testing.assert_array_equal(np.sort(slabs, axis=1), np.broadcast_to(np.arange(16)[:, None], (1000, 16, 3)))
    points = candidates.reshape(-1, 3)
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=0.03)
    np.testing.assert_allclose(points.var(axis=0), np.array([2.0, 1.5, 1.0]) ** 2 / 3.0, rtol=0.03)


def test_a_stratified_set_of_16_estimates_a_median_closer_than_random_points(rng):
    """An error field that grows 20x across the box along x (e = exp(3 x), x in [-1, 1]): its median over
    the box is 1. Over 400 sets, the median of 16 stratified points lands within 1.5x of it 97% of the time
    (measured over 2000), 16 uniform random points (the sampling before) 42% of the time."""
    world_from_grid = box((4, 4, 3), (1.0, 1.0, 1.0))

    def within(points):
        return abs(3.0 * np.median(points[:, 0])) <= math.log(1.5)  # log of the median of exp(3 x)

    stratified = [within(surface_error.check_positions(world_from_grid, (4, 4, 3), 16, rng)[0]) for _ in range(400)]
    uniform = [within(surface_error.check_positions(world_from_grid, (4, 4, 3), 1, rng, candidates=16)[:, 0])
               for _ in range(400)]
    assert np.mean(stratified) > 0.92 and np.mean(uniform) < 0.55


def test_choose_checks_takes_each_strata_first_clear_candidate_then_fills_the_blocked_strata():
    """Three candidates of four strata; stratum 2 lies inside a solid (no clear candidate), so the next
    clear candidate in order (stratum 0's second) takes its place."""
    clear = np.array([[False, True, False, True],
                      [True, True, False, False],
                      [True, False, False, True]])
    np.testing.assert_array_equal(surface_error.choose_checks(clear, 4), [1, 3, 4, 5])
    np.testing.assert_array_equal(surface_error.choose_checks(clear, 3), [1, 3, 4])
    assert len(surface_error.choose_checks(np.zeros((3, 4), dtype=bool), 4)) == 0


def test_check_irradiance_adds_the_shadowed_on_the_fly_lamp_at_the_point_itself(rng):
    """A constant sky of radiance 0.2 gives pi * 0.2 on every surface; a point lamp of power P at distance d
    adds P cos / (4 pi d^2) (radius 0), times the visibility."""
    sky = environment.constant_environment((0.2, 0.2, 0.2), 4)
    lamp = Lamp("POINT", power=100.0, matrix_world=np.eye(4), radius=0.0, soft_falloff=False, mode="ON_THE_FLY")
    points = np.array([[0.0, 0.0, -2.0], [1.0, 0.0, 0.0]])
    normals = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], [[-1.0, 0.0, 0.0], [0.0, 0.6, 0.8]]])
    visibility = np.array([[0.5, 1.0]])
    result = surface_error.check_irradiance(np.stack([sky, sky]), [lamp], visibility, points, normals)
    expected = np.full((2, 2), math.pi * 0.2)
    expected[0, 0] += 0.5 * 100.0 / (4.0 * math.pi * 4.0)  # facing the lamp at 2 m, half shadowed
    expected[1, 0] += 100.0 / (4.0 * math.pi)  # facing it at 1 m
    np.testing.assert_allclose(result, np.repeat(expected[..., None], 3, axis=-1), rtol=1e-9)


def test_check_view_reads_the_volume_as_its_irradiance_does_at_every_normal(rng):
    """CheckView samples the grid once per check point; what it returns must be ProbeVolume.irradiance at each
    (point, normal) pair, gradients, an on-the-fly lamp and a finer visibility grid read on the open side
    included (per normal: two normals at one point read different nodes)."""
    resolution, refinement = (3, 2, 2), (2, 1, 2)
    world_from_grid = local_from_grid(resolution, 1.5)
    count = sh.coeff_count(2)
    placed = np.eye(4)
    placed[:3, 3] = (0.3, -2.0, 0.4)
    lamp = Lamp("POINT", power=50.0, matrix_world=placed, radius=0.1, soft_falloff=False, mode="ON_THE_FLY")
    coefficients = rng.normal(size=resolution + (count, 3))
    coefficients[..., 0, :] += 5.0
    nodes = visibility_grid.fine_resolution(resolution, refinement)
    volume = ProbeVolume(resolution, world_from_grid, 2, coefficients,
                         gradients=0.3 * rng.normal(size=resolution + (3, count, 3)), lamps=[lamp],
                         lamp_visibility=rng.uniform(size=(1,) + nodes), visibility_refinement=refinement)
    points = rng.uniform(-1.5, 1.5, size=(5, 3))
    normals = surface_error.random_normals(5 * 7, rng).reshape(5, 7, 3)
    checks = surface_error.CheckProbes(points, np.zeros((5, count, 3)), np.ones((1, 5)), np.zeros(5))
    view = auto_plan.CheckView(checks, [lamp], normals, np.ones((5, 7, 3)), np.zeros(5), np.ones((2, 5, 7, 3)))
    expected = volume.irradiance(np.repeat(points, 7, axis=0), normals.reshape(-1, 3)).reshape(5, 7, 3)
    seen = volume.visibility_at(np.repeat(points, 7, axis=0), normals.reshape(-1, 3)).reshape(5, 7)
    assert np.ptp(seen, axis=1).max() > 0.05  # the normals do read different visibility at one point
    np.testing.assert_allclose(view.irradiance(volume), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(view.irradiance(volume.replace(lamps=[], lamp_visibility=None)),
                               volume.irradiance(np.repeat(points, 7, axis=0), normals.reshape(-1, 3),
                                                 include_lamps=False).reshape(5, 7, 3), rtol=1e-12, atol=1e-12)


def test_estimate_of_noise_free_checks_is_their_plain_error(rng):
    """With both halves the truth itself (no noise) the estimate is the plain relative error's median,
    p90 and max, and so is its raw median."""
    truth = rng.uniform(0.5, 2.0, size=(20, 8, 3))
    predicted = truth * (1.0 + rng.uniform(-0.1, 0.1, size=(20, 8, 1)))
    errors = surface_error.surface_errors(predicted, truth)
    estimate = surface_error.surface_estimate(predicted, np.stack([truth, truth]), np.zeros(20))
    assert estimate["median"] == pytest.approx(np.median(errors), rel=1e-12)
    assert estimate["p90"] == pytest.approx(np.percentile(errors, 90), rel=1e-12)
    assert estimate["max"] == pytest.approx(errors.max(), rel=1e-12)
    assert estimate["median_raw"] == estimate["median"] and estimate["points"] == 20


def test_split_half_errors_follow_the_error_where_quadrature_removal_collapses(rng):
    """Errors of median 1 % in random directions, seen through two halves whose mean has a noise RMS of
    2 %, uneven as a capture's is over the normals (a quarter of the samples carry most of it): the
    split-half estimate's median and p90 are the errors' (within their sampling), while removing the RMS
    noise in quadrature, sample by sample, leaves 0 at most samples."""
    count, noise = 40000, 0.02
    truth = rng.uniform(0.5, 2.0, size=(count, 3))
    size = 0.01 * np.abs(rng.normal(size=(count, 1))) / 0.6745  # half-normal, median 1 %
    predicted = truth + size * np.linalg.norm(truth, axis=1, keepdims=True) * surface_error.random_normals(count, rng)
    uneven = np.where(rng.uniform(size=(count, 1)) < 0.25, 1.8, 0.4)
    uneven *= noise / np.sqrt(np.mean(uneven**2))
    # Each half has twice the mean's variance; noise per RGB component, relative to |truth|.
    halves = truth + uneven * math.sqrt(2.0 / 3.0) * np.linalg.norm(truth, axis=1, keepdims=True) * rng.normal(
        size=(2, count, 3))
    errors = surface_error.surface_errors(predicted, truth)
    split = surface_error.split_half_errors(predicted, halves)
    assert np.median(split) == pytest.approx(np.median(errors), rel=0.1)
    assert np.percentile(split, 90) == pytest.approx(np.percentile(errors, 90), rel=0.35)
    raw = surface_error.surface_errors(predicted, halves.mean(axis=0))
    assert np.median(raw) > 1.4 * np.median(errors)
    assert np.median(surface_error.removed_in_quadrature(raw, noise)) < 0.5 * np.median(errors)


def test_split_half_errors_check_shapes_and_black_truth():
    """The halves carry one more leading axis of 2; a black truth gives 0 for a black prediction and at most 1."""
    with pytest.raises(ValueError, match="halves"):
        surface_error.split_half_errors(np.ones((4, 3)), np.ones((4, 3)))
    black = np.zeros((2, 2, 3))
    np.testing.assert_array_equal(surface_error.split_half_errors(np.array([[0.0, 0, 0], [5.0, 0, 0]]), black),
                                  [0.0, 1.0])


def test_auto_estimates_the_interpolation_error_of_a_known_field(rng):
    """Two probes along x of a constant-radiance field f(x) = 1 + x + 4 x^2 on x in [-1, 1] (probes at +-1/2,
    no gradients): the volume interpolates linearly between them, 2 + x, and holds their values beyond them,
    so at a check point x the error is |2 + clip(x) - f(x)| / f(x), whatever the normal. Auto's estimate
    is its median and max."""
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.02, gradient_mode="NONE")
    plan = auto_plan.AutoPlan(settings)
    world_from_grid = local_from_grid((2, 1, 1))

    def field(x):
        return 1.0 + np.asarray(x) + 4.0 * np.asarray(x) ** 2

    def radiance_sh(values):
        coefficients = np.zeros((len(values), sh.coeff_count(16), 3))
        coefficients[:, 0, :] = SQRT_4PI * np.asarray(values)[:, None]  # constant radiance f: c00 = sqrt(4 pi) f
        return coefficients

    baked = ProbeVolume((2, 1, 1), world_from_grid, 16, radiance_sh(field([-0.5, 0.5])).reshape(2, 1, 1, -1, 3),
                        settings=plan.working_settings.to_dict())
    points = surface_error.check_positions(world_from_grid, (2, 1, 1), 16, rng)[0]
    checks = surface_error.CheckProbes(points, radiance_sh(field(points[:, 0])), np.ones((0, 16)), np.zeros(16))
    plan.decide(baked, checks)
    held = 2.0 + np.clip(points[:, 0], -0.5, 0.5)
    expected = np.abs(held - field(points[:, 0])) / field(points[:, 0])
    surface = plan.report["surface"]
    assert surface["median"] == pytest.approx(np.median(expected), rel=1e-6)
    assert surface["max"] == pytest.approx(expected.max(), rel=1e-6)
    assert surface["points"] == 16 and surface["met"] == (surface["median"] <= 0.02)
    assert any("surface error" in line for line in plan.report["modelled"] + plan.report["skipped"])


def test_axis_disagreement_is_the_median_neighbour_change_along_each_axis():
    """A constant-radiance field doubling from one probe to the next along x, unchanged along y and z:
    err(c_j - c_i) over the pair's mean irradiance is |2 - 1| / 1.5 along x and 0 elsewhere."""
    coefficients = np.zeros((3, 2, 2, 1, 3))
    coefficients[..., 0, :] = (2.0 ** np.arange(3))[:, None, None, None]
    np.testing.assert_allclose(axis_disagreement(coefficients), [1.0 / 1.5, 0.0, 0.0], rtol=1e-12)
    assert axis_disagreement(coefficients[:1])[0] == 1.0  # one probe along x: unknown, refinable


def test_axis_disagreement_from_gradients_is_the_change_over_one_cell():
    """Gradient 0.5 per metre along y on a field of 1, cells 0.25 m along y (8 probes over 2 m): the change
    over a cell is 0.125 of the probe's value, along every axis of one probe too."""
    coefficients = np.ones((1, 8, 1, 1, 3))
    gradients = np.zeros((1, 8, 1, 3, 1, 3))
    gradients[:, :, :, 1] = 0.5
    world_from_grid = local_from_grid((1, 8, 1))  # box [-1, 1]^3
    np.testing.assert_allclose(axis_disagreement(coefficients, gradients, world_from_grid),
                               [0.0, 0.125, 0.0], atol=1e-12)


def test_refined_grid_shrinks_the_spacing_where_neighbours_disagree():
    # The median misses the tolerance; the p90 (0.05) keeps within its aim, 3 x 0.02.
    surface = {"median": 0.05, "at_probe_median": 0.006, "interpolation_median": 0.048,
               "p90": 0.05, "at_probe_p90": 0.01, "interpolation_p90": 0.049}
    left = math.sqrt(0.02**2 - 0.006**2)  # what interpolation may use: 0.0191, so F = 2.5, capped at 2
    assert 0.048 / left > GRID_FACTOR_MAX
    assert refined_grid((4, 4, 3), surface, 0.02, [0.2, 0.1, 0.02], 1000) == ((8, 4, 3), False, ("median",))
    # A smaller miss: F = 0.03 / 0.0191 = 1.57 along x, 1.57 / 2 < 1 along y.
    surface = dict(surface, median=0.031, interpolation_median=0.03)
    assert refined_grid((4, 4, 3), surface, 0.02, [0.2, 0.1, 0.02], 1000) == ((7, 4, 3), False, ("median",))
    # The probe cap scales the whole grid down; within the tolerance, or an at-probe miss, nothing changes.
    assert refined_grid((4, 4, 3), dict(surface, interpolation_median=0.048), 0.02, [1, 1, 1], 100) == (
        (5, 5, 3), True, ("median",))  # 8 x 8 x 6 scaled by (100 / 384)^(1/3) = 0.64, rounded down
    assert refined_grid((4, 4, 3), dict(surface, median=0.019), 0.02, [1, 1, 1], 1000) is None
    assert refined_grid((4, 4, 3), dict(surface, at_probe_median=0.019), 0.02, [1, 1, 1], 1000) is None


def test_refined_grid_refines_for_the_p90_at_three_times_the_tolerance():
    """T = 0.01: the median (0.008) meets it but the p90 (0.06) misses its aim 0.03; what interpolation may
    use of that aim is sqrt(0.03^2 - 0.012^2) = 0.0275, so F = 0.04 / 0.0275 = 1.45 along x (4 -> 6)."""
    surface = {"median": 0.008, "at_probe_median": 0.004, "interpolation_median": 0.007,
               "p90": 0.06, "at_probe_p90": 0.012, "interpolation_p90": 0.04}
    left = math.sqrt((quality.SURFACE_P90_AIM * 0.01) ** 2 - 0.012**2)
    assert 0.04 / left == pytest.approx(1.4548, abs=1e-4)
    assert surface_misses(surface, 0.01) == {"p90": (pytest.approx(0.03), True)}
    assert refined_grid((4, 4, 3), surface, 0.01, [0.2, 0.1, 0.02], 1000) == ((6, 4, 3), False, ("p90",))
    # Both miss: the median's F, 0.0145 / sqrt(0.01^2 - 0.004^2) = 1.58 (4 -> 7), is the larger ...
    both = dict(surface, median=0.015, interpolation_median=0.0145)
    assert refined_grid((4, 4, 3), both, 0.01, [0.2, 0.1, 0.02], 1000) == (
        (7, 4, 3), False, ("median", "p90"))
    # ... until the p90's is: 0.05 / 0.0275 = 1.82 (4 -> 8).
    assert refined_grid((4, 4, 3), dict(both, interpolation_p90=0.05), 0.01, [0.2, 0.1, 0.02], 1000) == (
        (8, 4, 3), False, ("median", "p90"))
    # A probe at the check points would leave a p90 of 0.028, within NOISE_AIM of the aim: no grid helps it.
    at_probe = dict(surface, at_probe_p90=0.028)
    assert surface_misses(at_probe, 0.01) == {"p90": (pytest.approx(0.03), False)}
    assert refined_grid((4, 4, 3), at_probe, 0.01, [0.2, 0.1, 0.02], 1000) is None
    # ... while the median still may ask, with its own factor.
    assert refined_grid((4, 4, 3), dict(both, at_probe_p90=0.028), 0.01, [0.2, 0.1, 0.02], 1000) == (
        (7, 4, 3), False, ("median",))
    # Within both aims nothing changes.
    assert surface_misses(dict(surface, p90=0.029), 0.01) == {}
    assert refined_grid((4, 4, 3), dict(surface, p90=0.029), 0.01, [1, 1, 1], 1000) is None


def test_auto_bakes_a_sun_and_keeps_a_near_point_lamp_on_the_fly(rng):
    """A 2 x 2 x 2 volume under a constant sky with a wide sun and a point lamp just inside the box, both
    unshadowed: the sun's SH hardly changes across the box, so baking it costs the check probes almost
    nothing (order 8 keeps a 10-degree sun to under 1%), while the point lamp's 1/d^2 falls by 10x across a
    cell and does not interpolate. Auto bakes the sun and keeps the point lamp on the fly."""
    settings = BakeSettings(resolution=(2, 2, 2), quality="AUTO", tolerance=0.05, gradient_mode="NONE")
    plan = auto_plan.AutoPlan(settings)
    assert plan.working_settings.lamp_mode == "ON_THE_FLY"  # Auto decides the storage after the bake
    world_from_grid = local_from_grid((2, 2, 2))
    sky = environment.constant_environment((0.1, 0.1, 0.1), 16)
    point = Lamp("POINT", name="point", power=20.0, radius=0.05, matrix_world=np.array(
        [[1, 0, 0, 0.0], [0, 1, 0, 0.0], [0, 0, 1, 0.9], [0, 0, 0, 1]]), mode="ON_THE_FLY")
    sun = Lamp("SUN", name="sun", power=1.0, angle=math.radians(10.0), matrix_world=np.eye(4), mode="ON_THE_FLY")
    volume = ProbeVolume((2, 2, 2), world_from_grid, 16, np.broadcast_to(sky, (2, 2, 2) + sky.shape),
                         lamps=[point, sun], settings=plan.working_settings.to_dict())
    points = surface_error.check_positions(world_from_grid, (2, 2, 2), 16, rng)[0]
    points = points[np.linalg.norm(points - [0.0, 0.0, 0.9], axis=1) > 0.2]  # the margin from the lamp
    checks = surface_error.CheckProbes(points, np.broadcast_to(sky, (len(points),) + sky.shape),
                                       np.ones((2, len(points))), np.zeros(len(points)))
    kept = plan.decide(volume, checks)
    modes = {entry["name"]: entry["mode"] for entry in plan.report["lamps"]}
    assert modes == {"point": "ON_THE_FLY", "sun": "BAKED"}
    assert [lamp.name for lamp in kept.lamps] == ["point"]
    entry = plan.report["lamps"][0]
    assert entry["surface_median_baked"] > 3 * entry["surface_median_on_the_fly"]
    sun = plan.report["lamps"][1]  # order 8 truncates it near the terminator: within the slack 0.5 T = 2.5%
    assert 0.01 < sun["surface_change_rms"] < 0.02 < sun["slack"] == pytest.approx(0.025)
    # The sun is in the SH now: the probe's irradiance facing it is the sky's plus the sun's (1 W/m^2), to
    # within the tolerance (the order Auto chose truncates the sun).
    facing = kept.irradiance(np.array([[0.5, 0.5, -0.5]]), np.array([[0.0, 0.0, 1.0]]), include_lamps=False)
    np.testing.assert_allclose(facing[0], math.pi * 0.1 + 1.0, rtol=0.05)
    assert abs(facing[0, 0] - (math.pi * 0.1 + 1.0)) > 1e-3  # it is the truncated SH, not the lamp's closed form


def sun_over_sky(visibility_of, rng, tolerance, resolution=(4, 2, 2), checks=64, within_probes=False,
                 lamp_mode="ON_THE_FLY", suns=1):
    """An AutoPlan, its working volume and check probes for a box [-1, 1]^3 under a constant sky with an
    on-the-fly sun whose visibility at world points is ``visibility_of(points)`` (n, 3) -> (n,); the
    volume holds it at its probes (refinement 1), the check probes at their points, and the bake's
    ``node_visibility`` callable casts it at the block nodes of the probes asked for (recorded in
    ``asked``). ``within_probes`` keeps the check points between the outer probes (beyond them the
    visibility is held, not interpolated). ``suns`` alike suns share that visibility."""
    settings = BakeSettings(resolution=resolution, quality="AUTO", tolerance=tolerance, gradient_mode="NONE",
                            lamp_mode=lamp_mode)
    plan = auto_plan.AutoPlan(settings)
    assert plan.working_settings.visibility_refinement == (1, 1, 1)  # Auto chooses it after the bake
    world_from_grid = local_from_grid(resolution)
    sky = environment.constant_environment((0.1, 0.1, 0.1), 16)
    lamps = [Lamp("SUN", name="sun" if number == 0 else f"sun {number}", power=1.0, angle=math.radians(0.5),
                  matrix_world=np.eye(4), mode="ON_THE_FLY") for number in range(suns)]
    positions = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1) @ world_from_grid[:3, :3].T \
        + world_from_grid[:3, 3]
    volume = ProbeVolume(resolution, world_from_grid, 16, np.broadcast_to(sky, resolution + sky.shape),
                         lamps=lamps, lamp_visibility=np.repeat(
                             visibility_of(positions.reshape(-1, 3)).reshape((1,) + resolution), suns, axis=0),
                         settings=plan.working_settings.to_dict())
    # Uniform random check points in the box [-1, 1]^3: the shadow edge's blur, not the sampling, is tested here.
    points = rng.uniform(-1.0, 1.0, size=(checks, 3))
    if within_probes:
        grid = volume.grid_coordinates(points)
        points = points[np.all((grid >= 0.0) & (grid <= np.asarray(resolution) - 1.0), axis=1)]
    check_probes = surface_error.CheckProbes(points, np.broadcast_to(sky, (len(points),) + sky.shape),
                                             np.repeat(visibility_of(points)[None], suns, axis=0),
                                             np.zeros(len(points)))
    asked = []

    def node_visibility(probes, nodes, refinement, rows):
        asked.extend((tuple(refinement), probe, node) for probe, node in zip(probes, nodes))
        offsets = visibility_grid.block_offsets(refinement)[nodes]
        grid = np.stack(np.unravel_index(probes, resolution), axis=-1) + offsets
        seen = visibility_of(grid @ world_from_grid[:3, :3].T + world_from_grid[:3, 3])
        return np.repeat(seen[None], len(rows), axis=0)

    return plan, volume, check_probes, node_visibility, asked


def test_auto_refines_the_visibility_grid_where_interpolation_misses_a_shadow_edge(rng):
    """The sun's shadow edge at x = 0.1 (visible for x < 0.1) crosses a cell of the probe grid: trilinear
    visibility between probes blurs it over the cell, which at the check points adds far more than the
    tolerance. Auto refines the visibility grid to the cheapest k that meets VISIBILITY_SHARE x T there,
    and the kept volume, cast everywhere coarse to fine (the grid of k / 2 at every node, k's own nodes in
    the cells the step crosses), holds the step itself at every node of that grid."""
    def step(points):
        return (np.asarray(points)[:, 0] < 0.1).astype(np.float64)

    plan, volume, checks, node_visibility, asked = sun_over_sky(step, rng, 0.03)
    kept = plan.visibility_everywhere(plan.decide(volume, checks, node_visibility), node_visibility)
    section = plan.report["visibility"]
    refinement = kept.visibility_refinement
    assert refinement[0] > 1 and section["met"] and list(refinement) == section["chosen"]
    assert kept.settings["visibility_refinement"] == list(refinement)
    assert kept.lamp_visibility.shape == (1,) + kept.visibility_resolution
    np.testing.assert_array_equal(kept.lamp_visibility[0], step(kept.visibility_positions().reshape(-1, 3)).reshape(
        kept.visibility_resolution))
    # The closed form at the check points: the sun (1 W/m^2, shining down -z) over the sky's pi 0.1.
    normals = plan.check_view(volume, checks).normals
    cosine = np.maximum(normals[..., 2], 0.0)
    truth = math.pi * 0.1 + step(checks.points)[:, None] * cosine
    # Read per normal on the surface's open side, as irradiance reads a finer grid.
    seen = kept.visibility_at(np.broadcast_to(checks.points[:, None, :], normals.shape), normals)[0]
    errors = np.abs(seen - step(checks.points)[:, None]) * cosine / truth
    trial = next(trial for trial in section["trials"] if trial["refinement"] == section["chosen"])
    assert trial["rms"] == pytest.approx(np.sqrt(np.mean(errors**2)), rel=1e-3)
    assert trial["rms"] <= quality.VISIBILITY_SHARE * 0.03 < section["trials"][0]["rms"]
    assert all(earlier["rms"] > section["target_rms"] for earlier in section["trials"][:-1])
    assert len(set(asked)) == len(asked)  # each node's rays are cast once
    assert refinement == (4, 4, 4) and auto_visibility.COARSE_TO_FINE == 4
    assert sum(chosen == (2, 2, 2) for chosen, _, _ in asked) == 16 * 8  # the coarser grid at every node
    assert 0 < sum(chosen == refinement for chosen, _, _ in asked) < 16 * 64 / 2  # the finer at the step
    assert any("shadow-visibility grid" in line for line in plan.report["modelled"])


def test_auto_visibility_trials_cast_only_the_nodes_the_check_points_read(rng):
    """A few check points in a large grid: a trial refinement casts the nodes around them (at most the 8
    trilinear corners of each point's node cell, where any normal reads), not the grid, and so does the kept
    one, until ``visibility_everywhere`` casts every node of its grid (the bake's last grid only: a grid Auto
    refines again costs no more shadow rays)."""
    def stripes(points):  # shadow edges 0.05 m apart: no refinement meets the tolerance, so every one is tried
        return (np.sin(60.0 * np.asarray(points)[:, 0]) > 0.0).astype(np.float64)

    plan, volume, checks, node_visibility, asked = sun_over_sky(stripes, rng, 0.01, resolution=(8, 4, 4), checks=4)
    kept = plan.decide(volume, checks, node_visibility)
    tried = [tuple(trial["refinement"]) for trial in plan.report["visibility"]["trials"]]
    assert len(tried) == 4 and kept.visibility_refinement in tried

    def cast_at(refinement):
        return sum(chosen == refinement for chosen, _, _ in asked)

    every_node = 128 * int(np.prod(kept.visibility_refinement))
    for refinement in tried[1:]:
        assert 0 < cast_at(refinement) <= 8 * len(checks.points) < every_node
    everywhere = plan.visibility_everywhere(kept, node_visibility)
    assert cast_at(kept.visibility_refinement) == every_node and len(set(asked)) == len(asked)
    nodes = everywhere.visibility_positions().reshape(-1, 3)
    np.testing.assert_array_equal(everywhere.lamp_visibility[0].reshape(-1), stripes(nodes))
    assert everywhere.metadata == kept.metadata and everywhere.settings == kept.settings


def checks_away_from(checks, x, distance):
    """The check probes of ``checks`` farther than ``distance`` from the plane at ``x``."""
    away = np.abs(checks.points[:, 0] - x) > distance
    return surface_error.CheckProbes(checks.points[away], checks.coefficients[away], checks.visibility[:, away],
                                     checks.noise[away])


def points_visibility(visibility_of, cast):
    """A ``Bake.visibility_at_points`` stand-in: every point clear, the sun's visibility there, the points
    recorded in ``cast``."""
    def visibility_at_points(points, rows, margin):
        assert margin > 0.0
        cast.append(len(points))
        return np.ones(len(points), dtype=bool), np.repeat(visibility_of(points)[None], len(rows), axis=0)
    return visibility_at_points


def test_auto_sharpens_the_visibility_at_a_shadow_edge_its_check_points_miss(rng):
    """The sun's shadow edge at x = 0.03 lies between probes, and every check point is at least 0.4 m from
    it, where the probes' own visibility interpolates exactly: Auto keeps refinement 1 there. The points
    drawn through the box see the edge, so the grid is refined twice over in the node cells it crosses, up
    to refinement 8, each level casting the 2 of its 4k nodes along x inside that cell; the level with the
    least RMS is kept (here 8: refinements 2 and 4 read worse than 1, their open-side read
    reaching across the edge from up to a node spacing away), and every node of it holds the step exactly:
    the nodes cast, and the others, interpolated where the coarser grid is uniform."""
    def step(points):
        return (np.asarray(points)[:, 0] < 0.03).astype(np.float64)

    plan, volume, checks, node_visibility, asked = sun_over_sky(step, rng, 0.01, checks=128)
    kept = plan.decide(volume, checks_away_from(checks, 0.03, 0.4), node_visibility)
    kept = plan.visibility_everywhere(kept, node_visibility)
    assert plan.report["visibility"]["chosen"] == [1, 1, 1]
    cast = []
    sharpened = plan.sharpen_visibility(kept, node_visibility, points_visibility(step, cast))
    edges = plan.report["visibility"]["edges"]
    assert cast == [auto_plan.EDGE_POINTS] and edges["points"] == auto_plan.EDGE_POINTS
    levels = edges["levels"]
    assert [level["refinement"] for level in levels] == [[k] * 3 for k in (1, 2, 4, 8)]
    rms = [level["rms"] for level in levels]
    assert rms[0] > edges["target_rms"] == 0.01 and rms[3] < 0.5 * min(rms[:3])
    assert edges["chosen"] == [8, 8, 8] == sharpened.settings["visibility_refinement"]
    assert sharpened.visibility_refinement == (8, 8, 8) and edges["stopped"] == "finest"
    for level in levels[1:]:  # the 2 of the 4k nodes along x inside the cell the edge crosses, of 16 k^3
        k = level["refinement"][0]
        assert level["nodes_cast"] == sum(chosen == (k,) * 3 for chosen, _, _ in asked) == 8 * k**2
    np.testing.assert_array_equal(sharpened.lamp_visibility[0], step(
        sharpened.visibility_positions().reshape(-1, 3)).reshape(sharpened.visibility_resolution))
    assert any(line.startswith("shadow edges: the visibility grid refined 8x8x8")
               for line in auto_plan.auto_sentences(plan.report, plan.settings)[0])


def test_auto_casts_no_edge_ray_where_the_visibility_does_not_bend(rng):
    """A penumbra that ramps linearly across the box does not bend on the probe grid: nothing a finer grid
    would change, so no point is drawn and no node cast."""
    def ramp(points):
        return np.clip(0.5 - 0.4 * np.asarray(points)[:, 0], 0.0, 1.0)

    plan, volume, checks, node_visibility, asked = sun_over_sky(ramp, rng, 0.01)
    kept = plan.visibility_everywhere(plan.decide(volume, checks, node_visibility), node_visibility)
    cast, before = [], len(asked)
    assert plan.sharpen_visibility(kept, node_visibility, points_visibility(ramp, cast)) is kept
    assert cast == [] and len(asked) == before and plan.report["visibility"]["edges"] is None


def field_volume(field, slope, rng, tolerance=0.01, resolution=(4, 2, 2)):
    """An AutoPlan, its working volume and check probes for a box [-1, 1]^3 under isotropic radiance
    ``field(x)`` (x the world x) with gradients ``slope(x)`` at the probes; the check points lie between
    the outer probes, their truth the field itself."""
    settings = BakeSettings(resolution=resolution, quality="AUTO", tolerance=tolerance, gradient_mode="ANALYTIC")
    plan = auto_plan.AutoPlan(settings)
    world_from_grid = local_from_grid(resolution)
    sky = environment.constant_environment((0.1, 0.2, 0.3), 16)
    positions = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1) @ world_from_grid[:3, :3].T \
        + world_from_grid[:3, 3]
    x = positions[..., 0]
    gradients = np.zeros(resolution + (3,) + sky.shape)
    gradients[..., 0, :, :] = slope(x)[..., None, None] * sky
    volume = ProbeVolume(resolution, world_from_grid, 16, field(x)[..., None, None] * sky, gradients=gradients,
                         settings=plan.working_settings.to_dict())
    points = rng.uniform(-0.75, 0.75, size=(32, 3))  # between the outer probes at +-0.75
    check_probes = surface_error.CheckProbes(points, field(points[:, 0])[:, None, None] * sky, np.ones((0, 32)),
                                             np.zeros(32))
    return plan, volume, check_probes


def test_auto_keeps_gradients_where_they_lower_the_surface_error_at_the_check_probes(rng):
    """A quadratic field is what the volume's half-step gradient blend reproduces exactly, and trilinear
    interpolation alone misses between probes: the check probes see the gradients help, so they stay. A
    linear field needs none (both read it exactly) and gradients twice too steep hurt: dropped, both."""
    plan, volume, checks = field_volume(lambda x: 1.0 + x**2, lambda x: 2.0 * x, rng)
    kept = plan.decide(volume, checks)
    section = plan.report["gradients"]
    assert kept.gradients is not None and section["kept"]
    assert section["surface_median_with"] < 1e-6 < 0.01 < section["surface_median_without"]
    for slope in (0.3, 0.6):
        plan, volume, checks = field_volume(lambda x: 1.0 + 0.3 * x, lambda x, slope=slope: np.full_like(x, slope), rng)
        kept = plan.decide(volume, checks)
        assert kept.gradients is None and not plan.report["gradients"]["kept"]
        assert plan.report["gradients"]["surface_median_without"] < 1e-6


def test_auto_keeps_the_probe_grid_for_visibility_that_interpolates_exactly(rng):
    """Visibility linear in position (a soft penumbra wider than the box) is what trilinear interpolation
    reproduces: refinement 1 adds nothing at the check points, and no shadow ray is cast."""
    def ramp(points):
        return 0.5 + 0.3 * np.asarray(points)[:, 0] - 0.1 * np.asarray(points)[:, 2]

    plan, volume, checks, node_visibility, asked = sun_over_sky(ramp, rng, 0.01, within_probes=True)
    kept = plan.decide(volume, checks, node_visibility)
    assert kept.visibility_refinement == (1, 1, 1) and not asked
    assert len(checks.points) > 8 and plan.report["visibility"]["trials"][0]["rms"] < 1e-6


def test_auto_keeps_a_sun_on_the_fly_when_baking_blurs_its_shadow_edge(rng):
    """The same step-shadowed sun with the lamp storage Auto's: baked into the SH, its edge is blurred over a
    probe cell whatever the visibility grid; on the fly, at the refinement Auto chooses for it first, the
    edge stays sharp. The paired change at the check probes tells them apart, so the sun stays on the fly and
    the kept volume carries the refined grid."""
    def step(points):
        return (np.asarray(points)[:, 0] < 0.1).astype(np.float64)

    plan, volume, checks, node_visibility, _ = sun_over_sky(step, rng, 0.03, lamp_mode="AUTO")
    kept = plan.decide(volume, checks, node_visibility)
    entry = plan.report["lamps"][0]
    assert entry["mode"] == "ON_THE_FLY" and [lamp.name for lamp in kept.lamps] == ["sun"]
    assert entry["surface_change_rms"] > entry["slack"] == pytest.approx(quality.LAMP_BAKE_SLACK * 0.03)
    assert entry["surface_p90_baked"] > entry["surface_p90_on_the_fly"] + 0.03
    assert kept.visibility_refinement[0] > 1 and plan.report["visibility"]["met"]
    assert kept.settings["visibility_refinement"] == list(kept.visibility_refinement)


def test_auto_keeps_a_sun_on_the_fly_whose_patch_the_p90_of_the_check_probes_misses(rng):
    """A sun patch on a few check points only (lit for x > 0.8, a tenth of the box; most normals there face
    away from the sun or are lit either way): baked, its edge is blurred over the outer cell, far off at
    those points and nowhere else, so the pooled median and p90 barely move (as the benchmark room's sun
    through its window did: docs/quality.md, "Lamp storage"). The paired RMS of the change sees the points
    the patch crosses: the sun stays on the fly."""
    def patch(points):
        return (np.asarray(points)[:, 0] > 0.8).astype(np.float64)

    plan, volume, checks, node_visibility, _ = sun_over_sky(patch, rng, 0.03, lamp_mode="AUTO")
    kept = plan.decide(volume, checks, node_visibility)
    entry = plan.report["lamps"][0]
    # What the median and p90 alone allowed before (0.25 T on the median, 0.75 T on the p90) would bake it.
    assert entry["surface_median_baked"] - entry["surface_median_on_the_fly"] <= 0.25 * 0.03
    assert entry["surface_p90_baked"] - entry["surface_p90_on_the_fly"] <= 0.75 * 0.03
    assert entry["surface_change_rms"] > 2 * entry["slack"]
    assert entry["mode"] == "ON_THE_FLY" and [lamp.name for lamp in kept.lamps] == ["sun"]


def test_auto_lamp_storage_slack_is_one_for_all_the_lamps(rng, monkeypatch):
    """Two alike suns whose shadow edge crosses the cells: baking either changes the irradiance at the check
    probes by some RMS, baking both by about twice that. With the slack between the two, the first sun is
    baked and the second stays on the fly: it is judged against every lamp on the fly, not against the
    volume with the first already baked, so lamp by lamp the slack cannot add up."""
    def step(points):
        return (np.asarray(points)[:, 0] < 0.1).astype(np.float64)

    monkeypatch.setattr(auto_plan, "LAMP_BAKE_SLACK", 100.0)
    plan, volume, checks, node_visibility, _ = sun_over_sky(step, rng, 0.03, lamp_mode="AUTO", suns=2)
    plan.decide(volume, checks, node_visibility)
    first, both = plan.report["lamps"]
    one, two = first["surface_change_rms"], both["surface_change_rms"]
    assert 0.0 < one and two == pytest.approx(2 * one, rel=1e-6) and [first["mode"], both["mode"]] == ["BAKED"] * 2
    monkeypatch.setattr(auto_plan, "LAMP_BAKE_SLACK", 0.5 * (one + two) / 0.03)
    plan, volume, checks, node_visibility, _ = sun_over_sky(step, rng, 0.03, lamp_mode="AUTO", suns=2)
    kept = plan.decide(volume, checks, node_visibility)
    assert [entry["mode"] for entry in plan.report["lamps"]] == ["BAKED", "ON_THE_FLY"]
    assert [lamp.name for lamp in kept.lamps] == ["sun 1"]


def test_auto_keeps_lamps_on_the_fly_when_the_volume_with_them_baked_misses_the_tolerance(rng, monkeypatch):
    """Lamp storage is compared at order 8 and may bake a lamp the kept volume cannot hold; here a slack so
    wide that it bakes a sun whose shadow edge crosses the cells. The kept volume then misses T (0.0025
    against 0.002 at the check points), so Auto keeps the sun on the fly (its visibility grid refined),
    where the estimate is lower, and says so."""
    def step(points):
        return (np.asarray(points)[:, 0] < 0.1).astype(np.float64)

    monkeypatch.setattr(auto_plan, "LAMP_BAKE_SLACK", 100.0)
    plan, volume, checks, node_visibility, _ = sun_over_sky(step, rng, 0.002, lamp_mode="AUTO")
    kept = plan.decide(volume, checks, node_visibility)
    report = plan.report
    fallback = report["lamps_on_the_fly"]
    assert fallback["baked_surface_median"] > 0.002 >= fallback["surface_median"] == report["surface"]["median"]
    assert [lamp.name for lamp in kept.lamps] == [lamp.name for lamp in volume.lamps]
    assert [entry["mode"] for entry in report["lamps"]] == ["ON_THE_FLY"] and kept.visibility_refinement[0] > 1
    assert any(line.startswith("every lamp kept on the fly") for line in report["modelled"])


def test_removed_in_quadrature_takes_independent_parts_out():
    """0.05 with 0.03 taken out is the 3-4-5 triangle's 0.04; two parts subtract both squares; an error
    smaller than its noise leaves 0, never an imaginary number."""
    assert surface_error.removed_in_quadrature(0.05, 0.03) == pytest.approx(0.04, abs=1e-15)
    assert surface_error.removed_in_quadrature(0.13, 0.05, 0.0) == pytest.approx(0.12, abs=1e-15)
    assert surface_error.removed_in_quadrature(0.05, 0.04, 0.04) == 0.0
    np.testing.assert_array_equal(surface_error.removed_in_quadrature(np.array([[0.01, 0.02]]), np.array([[0.02]])),
                                  [[0.0, 0.0]])
