"""Auto mode's decision maths (sh_probes_addon/quality.py), bpy-free, against independent truth: direct
quadrature over the sphere, closed forms, Monte-Carlo noise and synthetic volumes with known answers."""

import math
import os

import numpy as np
import pytest

from sh_probes_addon import auto_plan, auto_sentences, capture, environment, grid_refinement, quality, sh
from sh_probes_addon.errors import BakeError
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.validity import INVALID
from sh_probes_addon.volume import ProbeVolume, local_from_grid

SQRT_4PI = math.sqrt(4.0 * math.pi)
SUN_DIRECTION = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])


def fibonacci(count=20000):
    z = 1.0 - (2.0 * np.arange(count) + 1.0) / count
    phi = np.arange(count) * math.pi * (3.0 - math.sqrt(5.0))
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def grey(coefficients):
    """(K,) -> (K, 3) with equal channels (their luminance is the function itself)."""
    return np.repeat(np.asarray(coefficients)[:, None], 3, axis=1)


def sun_and_sky(lmax, sky=0.3):
    return grey(sh.directional(SUN_DIRECTION, lmax)) + environment.constant_environment((sky,) * 3, lmax)


def quadrature_error(truncated, exact_irradiance, normals):
    """The measure by brute force: RMS over normals of the irradiance difference over its mean."""
    difference = sh.irradiance(truncated[:, 0], normals) - exact_irradiance
    return math.sqrt(np.mean(difference**2)) / np.mean(exact_irradiance)


def test_truncation_error_matches_direct_quadrature_of_the_clamped_cosine():
    """A Dirac sun over a sky: the error of order L against E(n) = max(0, n.d) + pi sky, by quadrature;
    the coefficients stop at order 8, so orders near 8 lean on the tail extrapolation."""
    normals = fibonacci()
    exact = np.maximum(normals @ SUN_DIRECTION, 0.0) + math.pi * 0.3
    errors = quality.truncation_errors(sun_and_sky(8)[None])[0]
    for order in (0, 1, 2, 4, 6, 8):
        direct = quadrature_error(sun_and_sky(order), exact, normals)
        assert errors[order] == pytest.approx(direct, rel=0.03), order
    # Measured: 0.0303 at order 2, 0.0151 at 4, 0.0066 at 8.
    assert errors[2] == pytest.approx(0.0303, abs=2e-4) and errors[8] == pytest.approx(0.0066, abs=2e-4)
    assert errors[3] == errors[2]  # odd bands above 1 carry no irradiance


def test_a_dirac_alone_meets_its_closed_form_and_a_smooth_sky_has_no_tail():
    errors = quality.truncation_errors(grey(sh.directional(SUN_DIRECTION, 16))[None])[0]
    band = np.arange(2001)
    lobe = sh.cosine_lobe(2000)
    closed = [math.sqrt(np.sum((lobe**2 * (2 * band + 1))[order + 1:])) / math.pi for order in range(17)]
    np.testing.assert_allclose(errors, closed, rtol=2e-3)  # tail cut at 4 L + 64 bands
    assert errors[2] == pytest.approx(0.1443, abs=1e-4) and errors[8] == pytest.approx(0.0316, abs=1e-4)
    sky = np.zeros((9, 3))
    sky[0], sky[2] = 1.0, 0.3  # constant plus a vertical gradient: bands 0 and 1 only
    errors = quality.truncation_errors(sky[None])[0]
    assert errors[0] > 0.05 and np.all(errors[1:] == 0.0)


def test_choose_order_meets_the_median_and_the_p90_aim_not_the_worst_probe():
    """Order 1 leaves 0.0149 on a sun over a bright sky (3.0), order 2 0.0303 and order 4 0.0151 over a sky
    of 0.3, a bare Dirac 0.0451 at 6 and 0.0316 at 8 (docs/quality.md's table). Against 0.0173: the median
    decides when most probes need more, the p90 / 3 when a tail of them does, and one outlier alone does
    not count (per probe max, as before, it asked for order 14, capped at 8)."""
    bright, dim, dirac = sun_and_sky(16, sky=3.0), sun_and_sky(16, sky=0.3), grey(sh.directional(SUN_DIRECTION, 16))
    target = 0.0173
    order, needed, per_probe, errors = quality.choose_order(np.stack([bright] * 19 + [dirac]), target)
    assert order == needed == 1 and per_probe[-1] == 14 and errors[0, 1] < target < errors[0, 0]
    order, *_ = quality.choose_order(np.stack([dim] * 11 + [bright] * 9), target)
    assert order == 4  # the median probe is a dim-sky one: 0.0303 at order 2
    order, *_ = quality.choose_order(np.stack([bright] * 17 + [dirac] * 3), target)
    assert order == 6  # the p90 is a Dirac's: 0.0451 / 3 <= 0.0173 < 0.0722 / 3 at order 4
    # The mask: the tail is invalid, so the bright probes alone count.
    order, *_ = quality.choose_order(np.stack([bright] * 17 + [dirac] * 3), target, mask=[True] * 17 + [False] * 3)
    assert order == 1
    # A target no order meets: the reference order is needed, capped.
    order, needed, *_ = quality.choose_order(np.stack([dirac] * 3), 0.01)
    assert order == quality.AUTO_MAX_ORDER and needed == 16


def test_budget_statistic_is_the_median_or_a_third_of_the_p90():
    assert quality.budget_statistic([]) == 0.0
    assert quality.budget_statistic([0.01] * 7) == pytest.approx(0.01)
    assert quality.budget_statistic(0.01 * np.arange(10)) == pytest.approx(0.045)  # median over p90 / 3 = 0.027
    # A tail of one in ten: the median is 0.001, the p90 (linear between the ninth and tenth) 0.1009.
    assert quality.budget_statistic([0.001] * 9 + [1.0]) == pytest.approx(0.1009 / quality.SURFACE_P90_AIM)


def test_relative_error_is_parseval_of_the_irradiance_difference(rng):
    delta = rng.standard_normal((sh.coeff_count(6), 3))
    reference = np.zeros_like(delta)
    reference[0] = 5.0
    normals = fibonacci()
    difference = sh.irradiance(delta, normals) @ capture.LUMINANCE
    mean = math.pi * 5.0 / SQRT_4PI
    direct = math.sqrt(np.mean(difference**2)) / mean
    assert quality.relative_irradiance_error(delta, reference) == pytest.approx(direct, rel=1e-3)


def test_error_budget_splits_the_probes_share_of_the_tolerance_in_quadrature():
    truncation, noise, resolution = quality.error_budget(0.02)
    share = quality.AT_PROBE_SHARE * 0.02
    assert quality.at_probe_target(0.02) == pytest.approx(share) and share < 0.02
    assert noise == pytest.approx(share / 2) and resolution == pytest.approx(share / 2)
    assert math.sqrt(truncation**2 + noise**2 + resolution**2) == pytest.approx(share)
    with pytest.raises(ValueError):
        quality.error_budget(0.0)


def test_shared_budget_gives_truncation_only_what_the_highest_order_needs():
    """After the first pass: truncation keeps 1.5x what order 8 leaves, within [a/4, the fixed share] of the
    probes' share a; noise and resolution split the rest equally, and the three add up to a in quadrature."""
    t = 0.05
    share = quality.AT_PROBE_SHARE * t
    fixed = quality.error_budget(t)
    for needed, truncation in ((0.0, 0.25 * share), (0.006, 0.009), (0.04, fixed[0]), (1.0, fixed[0])):
        shares = quality.shared_budget(t, needed)
        assert shares[0] == pytest.approx(truncation) and shares[1] == shares[2]
        assert math.sqrt(sum(value**2 for value in shares)) == pytest.approx(share)
    np.testing.assert_allclose(quality.shared_budget(t, 1.0), fixed)  # the cap is the fixed split itself
    assert quality.shared_budget(t, 0.006)[1] == pytest.approx(math.sqrt((share**2 - 0.009**2) / 2))


def test_resolved_budget_gives_noise_what_the_capture_left():
    """Once the first render batch's capture is measured under its share, resolution keeps 1.5x that and
    noise takes the rest of the probes' share a in quadrature; a capture that frees too little to raise
    the noise target by 10% (or nothing: at 2/3 of its share and above) keeps the split as it was."""
    t = 0.03
    share = quality.AT_PROBE_SHARE * t
    shared = quality.shared_budget(t, 0.001)
    truncation, noise, resolution = shared
    kept = quality.resolved_budget(t, *shared, 0.004)
    assert kept[0] == truncation and kept[2] == pytest.approx(0.006)
    assert kept[1] == pytest.approx(math.sqrt(share**2 - truncation**2 - 0.006**2)) and kept[1] > 1.1 * noise
    assert math.sqrt(sum(value**2 for value in kept)) == pytest.approx(share)
    # Resolution keeping 0.95 of its share frees under 10% more noise: nothing moves.
    assert quality.resolved_budget(t, *shared, 0.95 * resolution / 1.5) == shared
    assert quality.resolved_budget(t, *shared, resolution) == shared


CAP_AXIS = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
CAP_SKY = 0.05


def cap_capture(resolution, half_angle, fine=768):
    """A unit-radiance cap about CAP_AXIS over a sky of CAP_SKY as a tile would hold it: each pixel the
    mean over its area, by the midpoint rule on (fine / R)^2 points of the equal-area map. (1, R*R, 3)."""
    sub = fine // resolution
    directions = capture.tile_directions(resolution * sub).reshape(resolution, sub, resolution, sub, 3)
    inside = (directions @ CAP_AXIS >= math.cos(half_angle)).mean(axis=(1, 3)).reshape(-1)
    return np.repeat((inside + CAP_SKY)[:, None], 3, axis=1)[None]


def cap_truth(half_angle, lmax=quality.AUTO_REFERENCE_ORDER):
    """The same light by sh's closed form, (1, K, 3)."""
    return grey(sh.disc(CAP_AXIS, half_angle, lmax) + CAP_SKY * sh.disc(CAP_AXIS, math.pi, lmax))[None]


def cap_batch(resolution, count=16, fine=480, seed=3):
    """A render batch of ``count`` caps (random axes, half angles 0.08-0.6) over CAP_SKY as tiles would hold
    them, each pixel the mean over its area by the midpoint rule on (fine / R)^2 points: (tiles (n, R*R, 3),
    their closed-form SH (n, K, 3))."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(count, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.08, 0.6, count)
    sub = fine // resolution
    directions = capture.tile_directions(resolution * sub)
    inside = (directions @ axes.T >= np.cos(angles)).reshape(resolution, sub, resolution, sub, count)
    tiles = inside.mean(axis=(1, 3)).reshape(resolution * resolution, count).T + CAP_SKY
    truth = [grey(sh.disc(axis, angle, quality.AUTO_REFERENCE_ORDER) + CAP_SKY * sh.disc(axis, math.pi,
                                                                                          quality.AUTO_REFERENCE_ORDER))
             for axis, angle in zip(axes, angles)]
    return np.repeat(tiles[..., None], 3, axis=-1), np.stack(truth)


def batch_errors(resolution, **caps):
    """(true errors (n,), estimates (n,), measured order, first-order estimates (n,)) of ``cap_batch``."""
    tiles, truth = cap_batch(resolution, **caps)
    basis = capture.pixel_basis(resolution, quality.AUTO_REFERENCE_ORDER)
    true = quality.relative_irradiance_error(capture.project(tiles, basis) - truth, truth)
    estimate, _, order = quality.resolution_errors(tiles, tiles, resolution, resolution, basis)
    first_order = quality.level_changes(tiles, tiles, resolution, resolution, basis, levels=1)[0][:, 0]
    return true, estimate, order, first_order


def test_binned_pixels_are_the_half_resolution_capture(rng):
    """2 x 2 binning nests on both layouts: the four fine pixels' basis integrals sum to the coarse pixel's
    (each by its own quadrature, within its 1e-5), so a binned capture projected through the fine basis is
    the half-resolution capture projected through its own basis; binning keeps every block's mean, and
    binning twice is binning 4 x 4."""
    for fine, coarse, shape in ((capture.pixel_basis(16, 8), capture.pixel_basis(8, 8), (8, 8)),
                                (capture.panorama_basis(32, 64, 8), capture.panorama_basis(16, 32, 8), (16, 32))):
        summed = fine.reshape(shape[0], 2, shape[1], 2, -1).sum(axis=(1, 3)).reshape(coarse.shape)
        np.testing.assert_allclose(summed, coarse, atol=1e-5)
        low = rng.uniform(0.0, 2.0, (2, coarse.shape[0], 3))
        high = np.repeat(np.repeat(low.reshape(2, shape[0], 1, shape[1], 1, 3), 2, axis=2), 2, axis=4).reshape(2, -1, 3)
        np.testing.assert_array_equal(quality.binned(high, 2 * shape[0], 2 * shape[1]), high)
        np.testing.assert_allclose(capture.project(high, fine), capture.project(low, coarse), atol=1e-3)
        jittered = high + rng.normal(0.0, 0.1, high.shape)
        blocks = (2, shape[0], 2, shape[1], 2, 3)
        binned = quality.binned(jittered, 2 * shape[0], 2 * shape[1])
        np.testing.assert_allclose(binned.reshape(blocks).mean(axis=(2, 4)),
                                   jittered.reshape(blocks).mean(axis=(2, 4)))
        np.testing.assert_allclose(quality.binned(binned, 2 * shape[0], 2 * shape[1]), binned)
        twice = jittered.reshape(2, shape[0] // 2, 4, shape[1] // 2, 4, 3).mean(axis=(2, 4))
        np.testing.assert_allclose(quality.binned(jittered, 2 * shape[0], 2 * shape[1], 4).reshape(
            2, shape[0] // 2, 4, shape[1] // 2, 4, 3)[:, :, 0, :, 0], twice)
    with pytest.raises(ValueError, match="multiples of 2"):
        quality.binned(np.zeros((1, 7 * 16, 3)), 7, 16)


def test_resolution_error_tracks_the_true_error_of_captured_caps():
    """A batch of 16 caps rendered exactly into tiles at several R, projected, against sh's closed-form
    disc: from the pixels alone (binned to R/2 and R/4, the batch's order) the estimate's median and p90
    are within 0.85x-1.6x of the true ones at R = 12-24 (measured 0.94-1.52; at 8 px the 2 px level reads
    order 1.2, 2.35x). The first-order estimate it replaced, c_R - c_(R/2) itself, reads 2.6-2.9x."""
    for resolution in (12, 16, 24):
        true, estimate, order, first_order = batch_errors(resolution)
        assert quality.CONVERGENCE_ORDER_MIN < order <= quality.CONVERGENCE_ORDER_MAX
        for statistic in (np.median, lambda values: np.percentile(values, 90)):
            assert 0.85 * statistic(true) <= statistic(estimate) <= 1.6 * statistic(true), (resolution, order)
            assert statistic(first_order) > 2.4 * statistic(true), resolution
    # The true error converges at about the order measured from the pixels (1.9 at 16 and 24).
    true_16, true_24 = batch_errors(16)[0], batch_errors(24)[0]
    assert 1.6 < math.log(np.median(true_16) / np.median(true_24)) / math.log(1.5) < 2.4


def test_convergence_order_is_the_ratio_of_successive_changes():
    """Changes that shrink 2^p from R/4 to R/2 give p (pooled over probes by their squares), clamped to
    [CONVERGENCE_ORDER_MIN, CONVERGENCE_ORDER_MAX]; a batch that does not change at all reads the minimum."""
    fine = np.array([1.0, 2.0, 0.5])
    for order in (1.3, 1.7, 2.0):
        assert quality.convergence_order(np.stack([fine, 2.0**order * fine], axis=-1)) == pytest.approx(order)
    assert quality.convergence_order(np.stack([fine, 8.0 * fine], axis=-1)) == quality.CONVERGENCE_ORDER_MAX
    assert quality.convergence_order(np.stack([fine, 0.5 * fine], axis=-1)) == quality.CONVERGENCE_ORDER_MIN
    assert quality.convergence_order(np.zeros((3, 2))) == quality.CONVERGENCE_ORDER_MIN
    mixed = np.array([[1.0, 4.0], [1.0, 100.0]])  # an invalid probe does not count
    assert quality.convergence_order(mixed, valid=[True, False]) == pytest.approx(2.0)
    # Where R is not a multiple of 4 the order cannot be measured: first order, the old bound.
    tiles, _ = cap_batch(12, count=4)  # a 12 x 12 tile's pixels read as 6 rows of 24: 6 is not a multiple of 4
    errors, _, order = quality.resolution_errors(tiles, tiles, 6, 24, capture.pixel_basis(12, 4))
    assert order == quality.CONVERGENCE_ORDER_MIN and np.all(errors > 0.0)


def test_the_resolution_chosen_from_the_estimate_meets_the_target():
    """From R = 12, resolution_for's R' (the measured order) brings the caps' true error statistic under the
    target; at first order it asks for far more pixels."""
    true, estimate, order, _ = batch_errors(12)
    for target in (0.01, 0.005):
        chosen, capped = quality.resolution_for(quality.budget_statistic(estimate), 12, target, order=order)
        assert not capped and chosen % quality.RESOLUTION_STEP == 0 and chosen > 12
        assert quality.budget_statistic(batch_errors(chosen)[0]) <= target < quality.budget_statistic(true)
        first, _ = quality.resolution_for(quality.budget_statistic(estimate) * (2.0**order - 1.0), 12, target,
                                          requested=96)
        assert first > 1.5 * chosen, (first, chosen)
    assert quality.resolution_for(0.01, 12, 0.02) == (12, False)
    assert quality.resolution_for(0.2, 12, 0.025) == (48, True)  # 96 wanted, 4 x 12 = 48 allowed
    assert quality.resolution_for(0.2, 12, 0.1) == (24, False)  # exactly 24, despite rounding
    assert quality.resolution_for(0.04, 12, 0.01, order=2.0) == (24, False)  # second order: twice, not four times
    assert quality.resolution_for(0.02, 12, 0.01, order=2.0) == (20, False)  # 17.0, up to a multiple of 4
    assert quality.resolution_for(0.5, 20, 0.025) == (48, True)  # 48 is the cap below 4 x 20
    assert quality.resolution_for(0.5, 64, 0.025, requested=64) == (64, True)  # never below the request


def test_resolution_error_takes_the_noise_out(rng):
    """White noise in the copies adds to the binned differences in quadrature; the two copies' half
    difference measures that and the estimate removes it: over a batch of 80 noisy copies of one cap (one
    order for the batch) the mean square stays near the noise-free estimate (clipping at 0 lifts it a
    little), where leaving the noise in almost triples it."""
    resolution, basis = 12, capture.pixel_basis(12, quality.AUTO_REFERENCE_ORDER)
    image = cap_capture(resolution, 0.4)
    clean, _, clean_order = quality.resolution_errors(image, image, resolution, resolution, basis)
    clean = clean[0]
    a, b = (image + 0.2 * rng.standard_normal((80, image.shape[1]))[..., None] for _ in range(2))
    noisy, _, order = quality.resolution_errors(a, b, resolution, resolution, basis)
    assert order == pytest.approx(clean_order, abs=0.15)
    mean = 0.5 * (a + b)
    residual = mean - quality.binned(mean, resolution, resolution)
    naive = quality.relative_irradiance_error(capture.project(residual, basis),
                                              capture.project(mean, basis)) / (2.0**clean_order - 1.0)
    assert 0.8 * clean**2 <= np.mean(np.square(noisy)) <= 1.45 * clean**2
    assert np.mean(np.square(naive)) > 2.2 * clean**2
    # One estimate is noisy (it falls under the noise-free value about half the time), their median is not:
    # Auto holds the median and p90 over probes against the target.
    assert np.mean(noisy < clean) > 0.25 and 0.8 * clean <= np.median(noisy) <= 1.25 * clean


def test_samples_at_a_finer_resolution_keep_the_rays_the_noise_needs():
    target = 0.01
    # Twice the target at 12 px and 16 per copy: (2 / 0.9)^2 x 16 = 80 per copy, 11520 rays, 20 per 24 px pixel.
    assert quality.samples_at_resolution(0.02, 16, 12, 24, target, 1e9) == 20
    assert quality.samples_at_resolution(0.005, 16, 12, 48, target, 1e9) == quality.MIN_SAMPLES_PER_COPY
    assert quality.samples_at_resolution(1.0, 16, 12, 24, target, 16 * 16 * 144) == 64  # the ray ceiling


def test_auto_plan_captures_again_only_the_probes_the_median_and_the_p90_need():
    """Render chunks at 12 px of a small cap (too coarse: error 0.0059 against the resolution target 0.0009 at
    T = 0.002), smooth skies (exact) and an invalid probe with the cap (does not count). Where the median
    misses the target, every probe above the target goes again (the cap, not the sky: the old rule sent every
    valid probe); where only the p90 misses 3x it, the probes above 3x go; where a lone cap among nine skies
    leaves the median and the p90 within, nothing goes again although the cap misses the target."""
    settings = BakeSettings(resolution=(20, 1, 1), quality="AUTO", tolerance=0.002, samples=32, capture_resolution=12)
    plan = auto_plan.AutoPlan(settings)
    cap, sky = cap_capture(12, 0.15)[0], np.full((144, 3), CAP_SKY)
    copies = np.stack([cap, sky, cap])
    basis = capture.pixel_basis(12, quality.AUTO_REFERENCE_ORDER)
    solid_angles = np.full(144, capture.pixel_solid_angle(12))
    again, resolution, samples = plan.choose_capture(
        np.arange(3), (copies, copies, copies), 12, 12, basis, solid_angles, [True, True, False], 16)
    expected, _, order = quality.resolution_errors(copies, copies, 12, 12, basis)
    target = plan.resolution_target
    assert expected[0] / 2 > target and expected[1] < 1e-12  # the median of the two valid probes misses
    assert again.tolist() == [True, False, False] and plan.captures[0]["limit"] == target
    assert plan.captures[0]["order"] == order and 1.5 < order < 2.0  # the cap's pixels: 1.87
    # The statistic (here the median, 0.0029) sets the resolution at the measured order: 12 (0.0029 / 0.0009)^(1 /
    # 1.87) = 22, up to 24; first order would have asked for 12 x 0.0029 x (2^1.87 - 1) / 0.0009, capped at 48.
    assert (resolution, False) == quality.resolution_for(quality.budget_statistic(expected[:2]), 12, target,
                                                         order=order)
    assert resolution == 24 < quality.resolution_for(quality.budget_statistic(expected[:2]) * (2.0**order - 1.0),
                                                     12, target)[0] == 48
    # Noiseless copies: the first pass's rays, spread, at least MIN_SAMPLES_PER_COPY a pixel.
    assert samples == max(quality.MIN_SAMPLES_PER_COPY, math.ceil(16 * 12**2 / resolution**2))
    np.testing.assert_allclose(plan.resolution_error[:3], expected)
    fine = cap_capture(resolution, 0.15)
    fine_basis = capture.pixel_basis(resolution, quality.AUTO_REFERENCE_ORDER)
    plan.record_capture(np.array([0]), fine, fine, resolution, resolution, fine_basis)
    assert plan.resolution_error[0] == quality.resolution_errors(fine, fine, resolution, resolution, fine_basis)[0][0]
    assert plan.resolution_error[0] < expected[0] and plan.captures[0]["error_max_after"] == plan.resolution_error[0]
    # Four skies and the cap: median 0, p90 0.6 x 0.0059 = 0.0035 > 3 x 0.0009; the cap alone goes again.
    chunk = np.stack([sky] * 4 + [cap])
    again, resolution, _ = plan.choose_capture(np.arange(3, 8), (chunk, chunk, chunk), 12, 12, basis, solid_angles,
                                               [True] * 5, 16)
    assert again.tolist() == [False] * 4 + [True] and plan.captures[1]["limit"] == quality.SURFACE_P90_AIM * target
    # At 12 (0.0012 / 0.0009)^(1 / 1.87) = 14, up to 16 px, the cap's error falls to about 3 x the target: the p90
    # aim. Its own error would have asked for 12 (0.0059 / 0.0009)^(1 / 1.87) = 33, up to 36.
    assert resolution == 16 == quality.resolution_for(0.6 * expected[0] / quality.SURFACE_P90_AIM, 12, target,
                                                      order=order)[0]
    assert quality.resolution_for(expected[0], 12, target, order=order)[0] == 36
    # Nine skies and the cap: p90 0.00059, a third of it under the target; nothing goes again.
    chunk = np.stack([sky] * 9 + [cap])
    again, kept, _ = plan.choose_capture(np.arange(8, 18), (chunk, chunk, chunk), 12, 12, basis, solid_angles,
                                         [True] * 10, 16)
    assert not again.any() and kept == 12 and plan.captures[2]["again"] == 0
    assert plan.resolution_error[17] == pytest.approx(expected[0]) and expected[0] > target


def test_auto_plan_gives_noise_the_budget_a_fine_enough_capture_leaves():
    """A first render batch of smooth skies at 12 px leaves no resolution error: resolution keeps 0 and
    noise takes the whole rest of the probes' share besides truncation, sqrt(2) times the equal split; the
    report records the measured level and the budget's sentence says so."""
    settings = BakeSettings(resolution=(4, 1, 1), quality="AUTO", tolerance=0.03, samples=32, capture_resolution=12)
    plan = auto_plan.AutoPlan(settings)
    skies = np.full((4, 144, 3), CAP_SKY)
    basis = capture.pixel_basis(12, quality.AUTO_REFERENCE_ORDER)
    solid_angles = np.full(144, capture.pixel_solid_angle(12))
    again, _, _ = plan.choose_capture(np.arange(4), (skies, skies, skies), 12, 12, basis, solid_angles, [True] * 4, 4)
    truncation, shared_noise, _ = quality.shared_budget(0.03, plan.report["budget"]["truncation_needed_first_pass"])
    assert not again.any() and plan.resolution_target == 0.0
    assert plan.noise_target == pytest.approx(math.sqrt(quality.at_probe_target(0.03) ** 2 - truncation**2))
    assert plan.noise_target == pytest.approx(math.sqrt(2.0) * shared_noise)
    assert plan.report["budget"]["resolution_measured_first_pass"] == 0.0
    plan.report.update(truncation_target=plan.truncation_target, noise_target=plan.noise_target,
                       resolution_target=plan.resolution_target)
    sentence = auto_sentences.budget_sentence(plan.report)
    assert "noise the rest" in sentence and f"{plan.noise_target:.3g}" in sentence


def test_irradiance_noise_gain_matches_monte_carlo_on_a_tile(rng):
    """White pixel noise on a constant tile: relative RMS irradiance noise over relative L00 noise."""
    resolution, lmax = 32, 4
    basis = capture.pixel_basis(resolution, lmax)
    trials = rng.normal(1.0, 0.2, (400, resolution * resolution))
    coefficients = trials @ basis  # (trials, K)
    c00 = SQRT_4PI
    l00_noise = np.std(coefficients[:, 0]) / c00
    lobe = sh.cosine_lobe(lmax)[sh.degree_order(lmax)[0]]
    spread = np.sqrt(np.mean(np.sum(((coefficients - coefficients.mean(0)) * lobe) ** 2, axis=1)))
    irradiance_noise = spread / (math.pi * c00)
    assert irradiance_noise / l00_noise == pytest.approx(quality.irradiance_noise_gain(lmax), rel=0.05)
    assert quality.irradiance_noise_gain(16) == pytest.approx(1.633, abs=1e-3)


def test_adaptive_sampling_reaches_the_noise_target(rng):
    """A chunk whose pixels carry noise 1/sqrt(samples): the loop adds independent passes until the probes'
    ``budget_statistic`` meets the target, with the 1/sqrt law predicting the count."""
    pixels, weights = 256, np.full(256, 4.0 * np.pi / 256)

    def render(samples, number=0):
        sigma = 2.0 / math.sqrt(samples)
        a, b = (1.0 + sigma * rng.standard_normal((2, 4, pixels, 1)) * np.ones(3) for _ in range(2))
        return 0.5 * (a + b), a, b

    first = render(8)
    start = quality.budget_statistic(capture.noise_estimate(first[1], first[2], weights))
    target = start / 4.0
    calls = []
    (mean, a, b), total, noise = quality.sample_to_target(
        lambda samples, number: calls.append(samples) or render(samples, number), first, 8, weights, target, 4096)
    assert quality.budget_statistic(noise) <= target
    assert 8 * 16 <= total <= 8 * 32  # about (4 / NOISE_AIM)^2 = 20 times the first pass
    assert calls[0] == quality.samples_for_noise(start, 8, target, 4096) - 8
    np.testing.assert_allclose(mean, 0.5 * (a + b))
    assert quality.samples_for_noise(0.01, 10, 0.02, 100) == 10
    assert quality.samples_for_noise(1.0, 10, 0.01, 100) == 100
    assert quality.samples_for_noise(0.02, 10, 0.01, 1000) == math.ceil(40 / quality.NOISE_AIM**2)


def test_adaptive_sampling_follows_the_median_not_one_noisy_probe(rng):
    """Ten probes, one ten times noisier: the median sets the samples (twice the target's noise needs about
    (2 / NOISE_AIM)^2 = 5x the first pass), and the outlier is left above the target; sampling to the worst
    probe, as before, would have asked for 500x (capped at 4096 / 8)."""
    pixels, weights = 256, np.full(256, 4.0 * np.pi / 256)
    scale = np.array([10.0] + [1.0] * 9)[:, None, None]

    def render(samples, number=0):
        sigma = 0.5 * scale / math.sqrt(samples)
        a, b = (1.0 + sigma * rng.standard_normal((10, pixels, 1)) * np.ones(3) for _ in range(2))
        return 0.5 * (a + b), a, b

    first = render(8)
    noise = capture.noise_estimate(first[1], first[2], weights)
    target = 0.5 * float(np.median(noise))
    _, total, noise = quality.sample_to_target(render, first, 8, weights, target, 4096)
    assert total <= 8 * 10 and quality.budget_statistic(noise) <= target < noise[0]


def test_interpolation_leaves_the_surface_noise_gain_of_independent_probe_noise(rng):
    """Independent L00 noise at every probe of 6x6x6 volumes: its RMS irradiance noise at points uniform in
    the probes' box, over the same at the probes (irradiance_noise_gain), is INTERPOLATED_NOISE = 0.544."""
    shape, count = (6, 6, 6), sh.coeff_count(2)
    between, at_probes = [], []
    for _ in range(6):
        noise = np.zeros(shape + (count, 3))
        noise[..., 0, :] = rng.standard_normal(shape + (1,))
        volume = ProbeVolume(shape, local_from_grid(shape, 2.0), 2, noise)
        corners = volume.probe_positions().reshape(-1, 3)
        points = corners.min(axis=0) + rng.random((5000, 3)) * (corners.max(axis=0) - corners.min(axis=0))
        between.append(volume.irradiance(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)))[:, 0])
        at_probes.append(volume.irradiance(corners, np.tile([0.0, 0.0, 1.0], (len(corners), 1)))[:, 0])
    ratio = math.sqrt(np.mean(np.square(between)) / np.mean(np.square(at_probes)))
    assert ratio == pytest.approx(quality.INTERPOLATED_NOISE, rel=0.06)
    assert quality.surface_noise_gain(16) == pytest.approx(1.633 * 0.5443, rel=1e-3)


def linear_volume(gradient_scale, rng, noise=0.0, shape=(3, 3, 2)):
    """A volume whose lighting is c0 + G x exactly, gradients G plus ``noise`` times a random field."""
    lmax = 2
    count = sh.coeff_count(lmax)
    c0 = np.zeros((count, 3))
    c0[0] = 10.0
    slope = gradient_scale * rng.standard_normal((3, count, 3))
    world_from_grid = local_from_grid(shape, 2.0)
    positions = ProbeVolume(shape, world_from_grid, lmax, np.zeros(shape + (count, 3))).probe_positions()
    coefficients = c0 + np.einsum("...a,akc->...kc", positions, slope)
    gradients = np.broadcast_to(slope, shape + slope.shape) + noise * rng.standard_normal(shape + slope.shape)
    return coefficients, gradients, world_from_grid


def test_gradients_are_kept_only_when_they_predict_neighbours_and_lighting_changes(rng):
    target = 0.0173
    coefficients, gradients, matrix = linear_volume(1.0, rng)
    constant, taylor = quality.neighbour_errors(coefficients, gradients, matrix)
    assert len(constant) == 2 * 3 * 2 + 3 * 2 * 2 + 3 * 3 * 1
    np.testing.assert_allclose(taylor, 0.0, atol=1e-12)  # exact gradients predict a linear field exactly
    keep, reason = quality.gradient_decision(constant, taylor, target)
    assert keep and reason.startswith("kept")
    wrong = quality.neighbour_errors(coefficients, gradients + 2.0 * rng.standard_normal(gradients.shape), matrix)
    assert quality.gradient_decision(*wrong, target)[0] is False
    flat = quality.neighbour_errors(*linear_volume(1e-4, rng)[:2], matrix)
    keep, reason = quality.gradient_decision(*flat, target)
    assert not keep and "within the target" in reason
    invalid = np.ones((3, 3, 2), dtype=bool)
    invalid[1, 1, :] = False
    assert len(quality.neighbour_errors(coefficients, gradients, matrix, invalid)[0]) < len(constant)
    keep, reason = quality.gradient_decision(np.zeros(0), np.zeros(0), target)
    assert keep and "single probe" in reason


def test_zonal_fit_recovers_axis_and_rejects_non_zonal_lighting(rng):
    axis = np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])
    zonal = np.abs(rng.standard_normal((5, 3))) + np.array([[3.0, 3.0, 3.0]] + [[0.0, 0.0, 0.0]] * 4)
    zonal[1] = 1.0  # band 1 along +axis
    coefficients = sh.rotate_zonal(zonal, axis)
    found, part, residual = quality.zonal_fit(coefficients[None])
    np.testing.assert_allclose(found[0], axis, atol=1e-12)
    np.testing.assert_allclose(part[0], coefficients, atol=1e-12)
    assert residual[0] < 1e-12
    constant = environment.constant_environment((1.0, 2.0, 3.0), 4)
    assert quality.zonal_fit(constant[None])[2][0] < 1e-15
    general = coefficients + 0.5 * rng.standard_normal(coefficients.shape)
    assert quality.zonal_fit(general[None])[2][0] > 0.02  # measured 0.038


def test_auto_plan_on_distant_sun_and_sky(rng):
    """Auto on a 2x2x2 volume of distant light: order from the truncation error, no gradients (the light
    does not change), zonal about the sun, and the user's window applied last with its cost reported."""
    settings = BakeSettings(resolution=(2, 2, 2), quality="AUTO", tolerance=0.025, window="MIN_RINGING")
    plan = auto_plan.AutoPlan(settings)
    assert plan.working_settings.lmax == quality.AUTO_REFERENCE_ORDER and plan.working_settings.window == "NONE"
    sun = Lamp("SUN", power=3.0, matrix_world=np.eye(4), mode="BAKED")  # light arrives from +Z
    plan.distant = environment.constant_environment((0.2, 0.3, 0.5), plan.working_settings.lmax)
    world_from_grid = local_from_grid((2, 2, 2))
    positions = ProbeVolume((2, 2, 2), world_from_grid, 0, np.zeros((2, 2, 2, 1, 3))).probe_positions().reshape(-1, 3)
    coefficients, gradients = plan.distant_light(positions, [sun], with_gradient=True)
    np.testing.assert_allclose(coefficients[3], sun.sh(positions[:1], 16)[0] + plan.distant, rtol=1e-12)
    assert np.all(gradients == 0.0)
    baked = ProbeVolume((2, 2, 2), world_from_grid, 16, coefficients.reshape(2, 2, 2, -1, 3),
                        gradients=gradients.reshape(2, 2, 2, 3, -1, 3), settings=plan.working_settings.to_dict())
    kept = plan.decide(baked)
    report = plan.report
    # A point-like sun over a dim sky: 0.0145 at order 8, 0.0207 at 6, against the truncation share of the
    # probes' 0.7 t = 0.0175 (error_budget: 0.0124), which no supported order meets. Nothing was rendered, so
    # no noise or resolution error: the at-probe error is truncation's, within the probes' share.
    assert kept.lmax == report["order"]["chosen"] == 8 < report["order"]["needed"]
    target = report["order"]["target"]
    assert target == pytest.approx(quality.error_budget(0.025)[0]) == pytest.approx(0.012374, rel=1e-4)
    assert report["order"]["at_probe_median"] == pytest.approx(report["order"]["truncation_error_max"])
    assert report["order"]["target"] < report["order"]["truncation_error_max"] <= report["order"]["at_probe_target"]
    assert report["order"]["truncation_error_by_order_max"][6] > 0.0175
    assert any("orders above 8" in line for line in report["skipped"])
    assert kept.gradients is None and report["gradients"]["kept"] is False
    assert report["zonal"]["zonal"] and report["zonal"]["shared_axis"] == pytest.approx([0.0, 0.0, 1.0])
    # The sky lifts the sun's ringing lobe above zero, so min-ringing has nothing to remove and costs nothing.
    assert report["window"]["min_before"] > 0.0 and report["window"]["peak_loss"] == 0.0
    assert kept.settings["quality"] == "AUTO" and kept.settings["lmax"] == 8
    assert any("distant light" in line for line in report["modelled"])
    assert kept.metadata["auto"]["order"]["chosen"] == 8


def test_auto_plan_counts_valid_probes_and_refuses_split_bakes():
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO")
    plan = auto_plan.AutoPlan(settings)
    probes = np.stack([sun_and_sky(16, sky=3.0), sun_and_sky(16, sky=0.0)]).reshape(2, 1, 1, -1, 3)
    state = np.array([0, INVALID], dtype=np.uint8).reshape(2, 1, 1)
    volume = ProbeVolume((2, 1, 1), local_from_grid((2, 1, 1)), 16, probes, probe_state=state)
    kept = plan.decide(volume)
    assert kept.lmax == plan.report["order"]["chosen"] < 8  # the bare-Dirac probe is invalid: it does not count
    with pytest.raises(BakeError, match="one part"):
        auto_plan.AutoPlan(BakeSettings(quality="AUTO", part=(0, 2)))
    with pytest.raises(BakeError, match="tolerance"):
        BakeSettings(quality="AUTO", tolerance=0.0)


# The bake's hook (bpy) -----------------------------------------------------------------------------------


def test_auto_bake_of_a_world_only_scene_projects_the_view_layers_world_override(blender):
    """The render lights a world-only scene with the view layer's world override, so the projection does."""
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    hidden = scenes.world(scene, (5.0, 0.0, 0.0))
    override = scenes.world(scene, (0.2, 0.3, 0.5))
    scene.world, blender.context.view_layer.world_override = hidden, override
    settings = BakeSettings(resolution=(1, 1, 1), quality="AUTO", tolerance=0.05)
    result = bake_volume(scene, scenes.volume(scene), settings)
    assert result.report["renders"] == 0 and "no geometry" in result.report["auto"]["distant_light"]
    expected = environment.constant_environment((0.2, 0.3, 0.5), result.volume.lmax)
    np.testing.assert_allclose(result.volume.coefficients[0, 0, 0], expected, rtol=1e-6, atol=1e-7)


def test_auto_bake_of_a_world_only_scene_renders_nothing(blender):
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    scenes.world(scene, (0.2, 0.3, 0.5), 1.0)
    light = blender.data.lights.new("sun", 'SUN')
    light.energy, light.angle = 3.0, 0.0
    scene.collection.objects.link(blender.data.objects.new("sun", light))
    volume_object = scenes.volume(scene)
    # the sun's Dirac in the SH
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05, lamp_mode="BAKED")
    result = bake_volume(scene, volume_object, settings)
    report = result.report["auto"]
    assert result.report["renders"] == 0 and result.report["rendered_rays"] == 0
    assert "no geometry" in report["distant_light"]
    order = result.volume.lmax
    # A Dirac sun over the sky: 0.0722 at order 2, 0.0325 at 4, less at 6, against the truncation share
    # 0.0247 of the probes' 0.035 (t = 0.05).
    assert report["order"]["truncation_error_by_order_max"][4] > report["order"]["target"] == pytest.approx(0.024749,
                                                                                                       rel=1e-4)
    assert order == report["order"]["chosen"] == 6
    sun = Lamp("SUN", power=3.0, matrix_world=np.eye(4), mode="BAKED")
    expected = sun.sh(np.zeros((1, 3)), order)[0] + environment.constant_environment((0.2, 0.3, 0.5), order)
    np.testing.assert_allclose(result.volume.coefficients[0, 0, 0], expected, rtol=1e-6, atol=1e-7)
    assert result.volume.gradients is None and report["zonal"]["zonal"]
    assert result.report["settings"]["lmax"] == 6 and result.report["settings"]["quality"] == "AUTO"


@pytest.mark.render
def test_auto_bake_with_geometry_renders_and_reports_its_choices(blender):
    from sh_probes_addon.blender.bake import bake_volume

    scene, volume_object = card_scene(blender)
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05, samples=64, capture_resolution=8,
                            emissive_lamps=False)  # the card in the capture: its edges are what Auto resolves
    result = bake_volume(scene, volume_object, settings)
    report = result.report["auto"]
    assert result.report["renders"] >= 2 and "geometry ('floor')" in report["distant_light"]
    assert report["samples"]["noise_level"] <= report["samples"]["noise_target_l00"]
    # The card's edges are too coarse at 8 px: the median misses the target, so the probes above it go again,
    # at the resolution the batch's statistic asks at its measured order, where the worst is within the
    # first-order prediction (the measured order is at least 1).
    resolution = report["resolution"]
    probes = int(np.prod(result.volume.resolution))
    chunks = [record for record in resolution["chunks"] if record["again"]]
    assert resolution["error_median_first"] > resolution["target"] and probes // 2 < resolution["probes_again"]
    assert all(record["limit"] == resolution["target"] for record in chunks)
    chosen = max(quality.resolution_for(record["error_level"], 8, resolution["target"], order=record["order"])[0]
                 for record in chunks)
    assert resolution["chosen_max"] == report["samples"]["at_resolution"] == chosen
    assert resolution["error_max_again"] <= resolution["error_max_first"] * 8 / chosen
    # Its rays are what the noise needs, spread over the finer pixels.
    assert report["samples"]["used_max"] * chosen**2 <= quality.MAX_SAMPLE_FACTOR * 64 * 8**2
    assert result.volume.lmax == report["order"]["chosen"] <= quality.AUTO_MAX_ORDER
    order = report["order"]  # the order meets the truncation target in budget_statistic (noise is not in it)
    truncation_level = max(order["truncation_median"], order["truncation_p90"] / quality.SURFACE_P90_AIM)
    assert truncation_level <= order["target"] or order["needed"] > quality.AUTO_MAX_ORDER
    assert report["modelled"] and "gradients" in report
    # Between the floor and the card light changes fast: the surface error at 2 x 1 x 1 (0.26 measured) misses
    # the tolerance, so Auto bakes finer grids, refining the axes of one probe too (the gradients see them).
    rounds = report["grid"]["rounds"]
    assert rounds[0]["resolution"] == [2, 1, 1] and rounds[0]["surface_median"] > 0.05
    assert len(rounds) == 1 + grid_refinement.GRID_ROUNDS_MAX and probes > 2 and result.volume.resolution[2] > 1
    assert min(entry["surface_median"] for entry in rounds[1:]) < rounds[0]["surface_median"]
    # Each grid refined records the statistics that asked (the first: its median, 0.26 against 0.05), as the
    # grid's sentence says.
    assert "median" in rounds[0]["refined_for"] and all(entry["refined_for"] for entry in rounds[:-1])
    assert "refined_for" not in rounds[-1]
    assert any("(median" in line and "asked for a finer grid" in line for line in report["modelled"])
    assert report["surface"]["median"] == rounds[-1]["surface_median"] and report["surface"]["points"] > 0



@pytest.mark.render
def test_auto_renders_its_first_pass_at_few_samples_and_adds_only_what_the_noise_needs(blender):
    """A furnace (a constant world around a white convex box: every ray carries L) has no path noise, so
    Auto asked for 256 spp renders its first pass at FIRST_PASS_SAMPLES_PER_COPY per copy and no more;
    the request is no floor. The probes still hold pi L for every normal."""
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    radiance = np.array([0.5, 0.25, 1.0])
    scenes.world(scene, tuple(radiance))
    scenes.box(scene, "white", (0.0, 0.0, 0.0), 0.25, scenes.material("white", (1.0, 1.0, 1.0)))
    volume_object = scenes.volume(scene, (0.1, 0.0, 0.0), (0.8, 0.6, 0.5))
    settings = BakeSettings(resolution=(2, 2, 2), quality="AUTO", tolerance=0.05, samples=256, capture_resolution=8)
    result = bake_volume(scene, volume_object, settings)
    assert result.report["auto"]["samples"]["used_max"] == 2 * quality.FIRST_PASS_SAMPLES_PER_COPY < 256
    probes = result.volume.probe_positions().reshape(-1, 3)
    normals = np.random.default_rng(7).normal(size=(len(probes), 3))
    irradiance = result.volume.irradiance(probes, normals)
    np.testing.assert_allclose(irradiance, np.broadcast_to(np.pi * radiance, irradiance.shape), rtol=5e-3)


@pytest.mark.render
def test_auto_bake_that_refines_its_grid_resumes_the_first_grid_from_the_checkpoint(blender, tmp_path):
    """The checkpoint keeps the first grid's chunks only: a finer grid's chunks never land beside them, and
    a resume takes the first grid up and bakes the finer grids again, to the same bits."""
    from sh_probes_addon.blender.bake import bake_volume

    scene, volume_object = card_scene(blender)
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05, samples=16, capture_resolution=8,
                            emissive_lamps=False)  # the card in the capture: its edges are what Auto resolves
    folder = tmp_path / "checkpoint"
    truth = bake_volume(scene, volume_object, settings, checkpoint_folder=str(folder))
    assert len(truth.report["auto"]["grid"]["rounds"]) > 1 and int(np.prod(truth.volume.resolution)) > 2
    assert sorted(name for name in os.listdir(folder) if name.startswith("chunk_")) == ["chunk_000000.bin"]
    resumed = bake_volume(scene, volume_object, settings, checkpoint_folder=str(folder), resume=True)
    assert resumed.report["chunks"]["resumed_render_chunks"] == [0]
    assert resumed.volume.resolution == truth.volume.resolution
    for name in ("coefficients", "gradients", "backface_fraction", "probe_state", "noise", "lamp_visibility"):
        ours, theirs = getattr(resumed.volume, name), getattr(truth.volume, name)
        assert (ours is None and theirs is None) or ours.tobytes() == theirs.tobytes(), name
    assert resumed.report["auto"] == truth.report["auto"]

@pytest.mark.render
def test_auto_bake_refines_the_visibility_grid_across_a_sun_shadow_edge(blender):
    """A sun straight down and a roof over x > 0.1: the shadow edge is the plane x = 0.1, between the
    2 x 1 x 1 grid's probes at x = -0.5 and 0.5, so visibility interpolated between them misses it at the
    check points. Auto refines the visibility grid (shadow rays only): the kept volume holds the edge,
    lit just left of it and shadowed just right, where the probe grid alone would blend the two."""
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    scenes.world(scene, (0.05, 0.05, 0.05), 1.0)
    scenes.quad(scene, "floor", (0.0, 0.0, -1.5), (0.0, 0.0, 1.0), 6.0, scenes.material("grey"))
    scenes.quad(scene, "roof", (1.6, 0.0, 1.5), (0.0, 0.0, -1.0), 3.0, scenes.material("grey"))
    light = blender.data.lights.new("sun", 'SUN')
    light.energy, light.angle = 3.0, math.radians(0.5)
    scene.collection.objects.link(blender.data.objects.new("sun", light))  # identity: shining down -z
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.2, samples=8, capture_resolution=8,
                            lamp_mode="ON_THE_FLY", gradient_mode="NONE")
    result = bake_volume(scene, scenes.volume(scene), settings)
    volume, section = result.volume, result.report["auto"]["visibility"]
    assert volume.visibility_refinement[0] > 1 and section["met"] and section["trials"][0]["rms"] > 0.2
    assert list(volume.visibility_refinement) == section["chosen"] == volume.settings["visibility_refinement"]
    assert volume.lamp_visibility.shape == (1,) + volume.visibility_resolution
    k = volume.visibility_refinement[0]
    lit, shadowed = volume.visibility_at(np.array([[0.1 - 2.0 / k, 0.0, 0.0], [0.1 + 2.0 / k, 0.0, 0.0]]))[0]
    assert lit == pytest.approx(1.0) and shadowed == pytest.approx(0.0)
    # Every node of the kept grid holds the edge: lit left of it only.
    nodes = volume.visibility_positions().reshape(-1, 3)
    np.testing.assert_allclose(volume.lamp_visibility[0].reshape(-1), nodes[:, 0] < 0.1, atol=1e-6)
    assert any("shadow-visibility grid" in line for line in result.report["auto"]["modelled"])
    # The edge is judged again at points drawn through the box, each surveyed with 16 rays for geometry
    # (the floor and the roof lie 0.5 m outside the box, so every point is clear) and casting the sun's 16.
    edges, rays = section["edges"], result.report["visibility"]["shadow_rays"]
    assert rays["point_survey"] == 16 * 1024 and edges["points"] == 1024 and rays["points"] == 16 * 1024
    assert edges["levels"][0]["refinement"] == [k] * 3 and edges["chosen"] == section["chosen"]


def card_scene(blender):
    """A dim room-sized floor under a small bright card: at 8 px the card's edges need a finer capture."""
    import scenes

    scene = blender.context.scene
    scenes.world(scene, (0.05, 0.05, 0.05), 1.0)
    scenes.quad(scene, "floor", (0.0, 0.0, -1.5), (0.0, 0.0, 1.0), 6.0, scenes.material("grey"))
    scenes.quad(scene, "card", (0.0, 0.0, 1.5), (0.0, 0.0, -1.0), 0.5, scenes.material("card", emission=(40.0,) * 3))
    return scene, scenes.volume(scene)


@pytest.mark.render
def test_auto_capture_again_restores_the_scene_when_it_fails_or_finishes(blender, monkeypatch):
    """The finer capture renders inside the chunk's scene changes: a fault in it, or the end of the bake,
    leaves the scene exactly as it was."""
    from sh_probes_addon.blender import bake as bake_module
    from sh_probes_addon.blender import capture_render, scene_state

    scene, volume_object = card_scene(blender)
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05, samples=8, capture_resolution=8)
    before = scene_state.snapshot(scene)
    original = capture_render.CaptureRenderer.render
    sizes = []

    def failing_render(self, width, height, seed, samples):
        sizes.append((width, height))
        if self.layout.resolution > 8:
            raise RuntimeError("injected failure in the finer capture")
        return original(self, width, height, seed, samples)

    monkeypatch.setattr(capture_render.CaptureRenderer, "render", failing_render)
    with pytest.raises(BakeError, match="injected failure"):
        bake_module.bake_volume(scene, volume_object, settings)
    assert sizes[-1][0] > sizes[0][0]  # it was the finer capture that failed (two tiles a row, wider than 8 px)
    assert scene_state.snapshot(scene) == before
    monkeypatch.setattr(capture_render.CaptureRenderer, "render", original)
    result = bake_module.bake_volume(scene, volume_object, settings)
    assert result.report["auto"]["resolution"]["chosen_max"] > 8
    assert scene_state.snapshot(scene) == before


def test_cli_quality_flags_reach_the_settings(blender):
    import argparse

    from sh_probes_addon.commands import bake as bake_command

    parser = argparse.ArgumentParser()
    bake_command.add_arguments(parser)
    args = parser.parse_args(["scene.blend", "--out", "v.exr", "--bounds", "0", "0", "0", "1", "1", "1",
                              "--quality", "auto", "--tolerance", "0.02"])
    settings = bake_command.settings_from_args(None, args, None)
    assert settings.quality == "AUTO" and settings.tolerance == 0.02


def test_visibility_refinement_candidates_keep_to_the_node_budget():
    """One k for every axis, doubling from 1 to visibility_grid.MAX_REFINEMENT, while the grid's nodes
    (probes x k^3) stay within the budget; a grid that the budget stops says so."""
    assert quality.refinement_candidates((4, 4, 3)) == ([(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8)], False)
    assert 48 * 8**3 <= quality.VISIBILITY_NODES_MAX
    assert quality.refinement_candidates((8, 8, 6), max_nodes=384 * 64) == ([(1, 1, 1), (2, 2, 2), (4, 4, 4)], True)
    assert quality.refinement_candidates((100, 100, 100), max_nodes=10) == ([(1, 1, 1)], True)


def test_auto_refuses_the_zonal_model_beyond_the_truncation_share():
    """The zonal residual is a bias like truncation: a broad sun overhead with a faint one from the side,
    over a grey sky, is zonal to within 0.0124, which on top of order 2's 0.0242 (in quadrature: 0.027) is
    within the probes' share 0.035 of T = 0.05 but not the truncation share 0.0247. No zonal model."""
    settings = BakeSettings(resolution=(2, 2, 2), quality="AUTO", tolerance=0.05)
    plan = auto_plan.AutoPlan(settings)
    side = np.eye(4)
    side[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    suns = [Lamp("SUN", power=power, angle=math.radians(30.0), matrix_world=matrix, mode="BAKED")
            for power, matrix in ((1.0, np.eye(4)), (0.06, side))]
    plan.distant = environment.constant_environment((0.3, 0.3, 0.3), 16)
    world_from_grid = local_from_grid((2, 2, 2))
    positions = ProbeVolume((2, 2, 2), world_from_grid, 0, np.zeros((2, 2, 2, 1, 3))).probe_positions().reshape(-1, 3)
    coefficients, gradients = plan.distant_light(positions, suns, with_gradient=True)
    plan.decide(ProbeVolume((2, 2, 2), world_from_grid, 16, coefficients.reshape(2, 2, 2, -1, 3),
                            gradients=gradients.reshape(2, 2, 2, 3, -1, 3), settings=plan.working_settings.to_dict()))
    order = plan.report["order"]
    residual = quality.zonal_fit(coefficients[:, :sh.coeff_count(order["chosen"])])[2]
    combined = np.hypot(residual, order["truncation_median"])
    assert order["chosen"] == 2 and not plan.report["zonal"]["zonal"]
    assert order["target"] < np.median(combined) <= order["at_probe_target"]
