"""Auto mode's decision maths (sh_probes_addon/quality.py), bpy-free, against independent truth: direct
quadrature over the sphere, closed forms, Monte-Carlo noise and synthetic volumes with known answers."""

import math

import numpy as np
import pytest

from sh_probes_addon import capture, environment, quality, sh
from sh_probes_addon.errors import BakeError
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.volume import PROBE_INVALID, ProbeVolume, local_from_grid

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


def test_choose_order_is_the_lowest_meeting_the_target_and_counts_valid_probes_only():
    probes = np.stack([sun_and_sky(16, sky=0.3), sun_and_sky(16, sky=3.0), sun_and_sky(16, sky=0.0)])
    target = quality.error_budget(0.02)[0]
    order, per_probe, errors = quality.choose_order(probes, target, mask=[True, True, False])
    assert errors[0, order] <= target < errors[0, order - 2]
    assert per_probe[1] < per_probe[0] == order == 4
    assert per_probe[2] == 14  # a bare Dirac needs order 14 for 0.0173 (0.0186 at 12), above the cap of 8
    capped, _, _ = quality.choose_order(probes, target)
    assert capped == quality.AUTO_MAX_ORDER


def test_relative_error_is_parseval_of_the_irradiance_difference(rng):
    delta = rng.standard_normal((sh.coeff_count(6), 3))
    reference = np.zeros_like(delta)
    reference[0] = 5.0
    normals = fibonacci()
    difference = sh.irradiance(delta, normals) @ capture.LUMINANCE
    mean = math.pi * 5.0 / SQRT_4PI
    direct = math.sqrt(np.mean(difference**2)) / mean
    assert quality.relative_irradiance_error(delta, reference) == pytest.approx(direct, rel=1e-3)


def test_error_budget_splits_the_tolerance_in_quadrature():
    truncation, noise = quality.error_budget(0.02)
    assert noise == pytest.approx(0.01) and math.hypot(truncation, noise) == pytest.approx(0.02)
    with pytest.raises(ValueError):
        quality.error_budget(0.0)


def test_irradiance_noise_gain_matches_monte_carlo_on_a_tile(rng):
    """White pixel noise on a constant tile: relative RMS irradiance noise over relative L00 noise."""
    resolution, lmax = 32, 4
    basis = capture.pixel_basis(resolution, lmax)
    trials = rng.normal(1.0, 0.2, (400, resolution * resolution))
    coefficients = trials @ basis  # (trials, K)
    c00 = SQRT_4PI
    l00_noise = np.std(coefficients[:, 0]) / c00
    lobe = sh.cosine_lobe(lmax)[sh.degree_order(lmax)[0]]
    irradiance_noise = np.sqrt(np.mean(np.sum(((coefficients - coefficients.mean(0)) * lobe) ** 2, axis=1))) / (math.pi * c00)
    assert irradiance_noise / l00_noise == pytest.approx(quality.irradiance_noise_gain(lmax), rel=0.05)
    assert quality.irradiance_noise_gain(16) == pytest.approx(1.633, abs=1e-3)


def test_adaptive_sampling_reaches_the_noise_target(rng):
    """A chunk whose pixels carry noise 1/sqrt(samples): the loop adds independent passes until the worst
    probe meets the target, with the 1/sqrt law predicting the count."""
    pixels, weights = 256, np.full(256, 4.0 * np.pi / 256)

    def render(samples, number=0):
        sigma = 2.0 / math.sqrt(samples)
        a, b = (1.0 + sigma * rng.standard_normal((2, 4, pixels, 1)) * np.ones(3) for _ in range(2))
        return 0.5 * (a + b), a, b

    first = render(8)
    start = capture.noise_estimate(first[1], first[2], weights).max()
    target = start / 4.0
    calls = []
    (mean, a, b), total, noise = quality.sample_to_target(
        lambda samples, number: calls.append(samples) or render(samples, number), first, 8, weights, target, 4096)
    assert noise.max() <= target
    assert 8 * 16 <= total <= 8 * 32  # about (4 / NOISE_AIM)^2 = 20 times the first pass
    assert calls[0] == quality.samples_for_noise(start, 8, target, 4096) - 8
    np.testing.assert_allclose(mean, 0.5 * (a + b))
    assert quality.samples_for_noise(0.01, 10, 0.02, 100) == 10
    assert quality.samples_for_noise(1.0, 10, 0.01, 100) == 100
    assert quality.samples_for_noise(0.02, 10, 0.01, 1000) == math.ceil(40 / quality.NOISE_AIM**2)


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
    settings = BakeSettings(resolution=(2, 2, 2), quality="AUTO", tolerance=0.02, window="MIN_RINGING")
    plan = quality.AutoPlan(settings)
    assert plan.working_settings.lmax == quality.AUTO_REFERENCE_ORDER and plan.working_settings.window == "NONE"
    sun = Lamp("SUN", power=3.0, matrix_world=np.eye(4))  # light arrives from +Z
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
    assert kept.lmax == report["order"]["chosen"] == 8  # a point-like sun over a dim sky: 0.0145 at order 8
    assert report["order"]["truncation_error_max"] <= plan.truncation_target
    assert kept.gradients is None and report["gradients"]["kept"] is False
    assert report["zonal"]["zonal"] and report["zonal"]["shared_axis"] == pytest.approx([0.0, 0.0, 1.0])
    # The sky lifts the sun's ringing lobe above zero, so min-ringing has nothing to remove and costs nothing.
    assert report["window"]["min_before"] > 0.0 and report["window"]["peak_loss"] == 0.0
    assert kept.settings["quality"] == "AUTO" and kept.settings["lmax"] == 8
    assert any("distant light" in line for line in report["modelled"])
    assert kept.metadata["auto"]["order"]["chosen"] == 8


def test_auto_plan_counts_valid_probes_and_refuses_chunked_bakes():
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO")
    plan = quality.AutoPlan(settings)
    probes = np.stack([sun_and_sky(16, sky=3.0), sun_and_sky(16, sky=0.0)]).reshape(2, 1, 1, -1, 3)
    state = np.array([0, PROBE_INVALID], dtype=np.uint8).reshape(2, 1, 1)
    volume = ProbeVolume((2, 1, 1), local_from_grid((2, 1, 1)), 16, probes, probe_state=state)
    kept = plan.decide(volume)
    assert kept.lmax == plan.report["order"]["chosen"] < 8  # the bare-Dirac probe is invalid: it does not count
    with pytest.raises(BakeError, match="one part"):
        quality.AutoPlan(BakeSettings(quality="AUTO", chunk=(0, 2)))
    with pytest.raises(BakeError, match="tolerance"):
        BakeSettings(quality="AUTO", tolerance=0.0)


# The bake's hook (bpy) -----------------------------------------------------------------------------------


def test_auto_bake_of_a_world_only_scene_renders_nothing(blender):
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    scenes.world(scene, (0.2, 0.3, 0.5), 1.0)
    light = blender.data.lights.new("sun", 'SUN')
    light.energy, light.angle = 3.0, 0.0
    scene.collection.objects.link(blender.data.objects.new("sun", light))
    volume_object = scenes.volume(scene)
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05)
    result = bake_volume(scene, volume_object, settings)
    report = result.report["auto"]
    assert result.report["renders"] == 0 and result.report["rendered_rays"] == 0
    assert "no geometry" in report["distant_light"]
    order = result.volume.lmax
    assert order == report["order"]["chosen"] == 4  # a Dirac sun over the sky: 0.0325 at order 4 <= 0.0433
    sun = Lamp("SUN", power=3.0, matrix_world=np.eye(4))
    expected = sun.sh(np.zeros((1, 3)), order)[0] + environment.constant_environment((0.2, 0.3, 0.5), order)
    np.testing.assert_allclose(result.volume.coefficients[0, 0, 0], expected, rtol=1e-6, atol=1e-7)
    assert result.volume.gradients is None and report["zonal"]["zonal"]
    assert result.report["settings"]["lmax"] == 4 and result.report["settings"]["quality"] == "AUTO"


@pytest.mark.render
def test_auto_bake_with_geometry_renders_and_reports_its_choices(blender):
    import scenes
    from sh_probes_addon.blender.bake import bake_volume

    scene = blender.context.scene
    scenes.world(scene, (0.05, 0.05, 0.05), 1.0)
    scenes.quad(scene, "floor", (0.0, 0.0, -1.5), (0.0, 0.0, 1.0), 6.0, scenes.material("grey"))
    scenes.quad(scene, "card", (0.0, 0.0, 1.5), (0.0, 0.0, -1.0), 0.5, scenes.material("card", emission=(40.0,) * 3))
    volume_object = scenes.volume(scene)
    settings = BakeSettings(resolution=(2, 1, 1), quality="AUTO", tolerance=0.05, samples=64, capture_resolution=8)
    result = bake_volume(scene, volume_object, settings)
    report = result.report["auto"]
    assert result.report["renders"] >= 2 and "geometry ('floor')" in report["distant_light"]
    assert report["samples"]["noise_max"] <= report["samples"]["noise_target_l00"]
    assert report["samples"]["used_max"] > 64  # too noisy for 0.05: adaptive sampling added passes (measured 758)
    assert result.volume.lmax == report["order"]["chosen"] <= quality.AUTO_MAX_ORDER
    assert report["order"]["truncation_error_max"] <= quality.error_budget(0.05)[0]
    assert report["modelled"] and "gradients" in report


def test_cli_quality_flags_reach_the_settings(blender):
    import argparse

    from sh_probes_addon.commands import bake as bake_command

    parser = argparse.ArgumentParser()
    bake_command.add_arguments(parser)
    args = parser.parse_args(["scene.blend", "--out", "v.exr", "--bounds", "0", "0", "0", "1", "1", "1",
                              "--quality", "auto", "--tolerance", "0.02"])
    settings = bake_command._settings(None, args, None, BakeSettings)
    assert settings.quality == "AUTO" and settings.tolerance == 0.02
