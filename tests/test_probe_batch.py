"""The bpy-free numerics of one render batch (probe_batch), against closed forms."""

import math

import numpy as np
import pytest

from sh_probes_addon import capture, probe_batch, sh
from sh_probes_addon.settings import BakeSettings

Y00 = 1.0 / math.sqrt(4.0 * math.pi)


@pytest.mark.parametrize("path", ["TILED", "PANORAMA"])
def test_layouts_cover_the_sphere_and_project_a_white_furnace(path):
    layout = probe_batch.CaptureLayout(path, 8, 2)
    assert (layout.width, layout.height) == ((8, 8) if path == "TILED" else (16, 8))
    assert len(layout.directions) == len(layout.solid_angles) == layout.width * layout.height
    np.testing.assert_allclose(np.linalg.norm(layout.directions, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(layout.solid_angles.sum(), 4.0 * math.pi, rtol=1e-9)
    constant = np.full((1, len(layout.directions), 3), 0.7)
    coefficients = capture.project(constant, layout.basis)
    np.testing.assert_allclose(coefficients[0, 0], 0.7 * math.sqrt(4.0 * math.pi), rtol=1e-6)
    np.testing.assert_allclose(coefficients[0, 1:], 0.0, atol=1e-6)


def _sphere_capture(layout, slope, radius, copies_differ=0.0):
    """Captures at the centre of a sphere of ``radius`` whose diffuse wall emits slope * p_x at p."""
    radiance = slope * radius * layout.directions[:, 0:1] * np.ones(3) + 1.0
    mean = radiance[None]
    survey = capture.Survey(np.full((1, len(radiance)), radius), -layout.directions[None],
                            np.zeros((1, len(radiance))))
    return survey, (mean, mean + copies_differ, mean - copies_differ)


def test_project_captures_places_each_group_and_its_gradient():
    """Two groups on different layouts, in interleaved probe order. At a sphere's centre the wall
    emitting slope * p_x gives dL/dx = slope (1 - w_x^2) along w, so dc00/dx = slope sqrt(4 pi) 2/3."""
    coarse, fine = probe_batch.CaptureLayout("TILED", 16, 1), probe_batch.CaptureLayout("TILED", 32, 1)
    slope, radius = 0.5, 2.0
    survey_c, captures_c = _sphere_capture(coarse, slope, radius)
    survey_f, captures_f = _sphere_capture(fine, 2.0 * slope, radius, copies_differ=0.1)
    groups = [(np.array([1]), coarse, survey_c, captures_c), (np.array([0]), fine, survey_f, captures_f)]
    coefficients, noise, gradient = probe_batch.project_captures(groups, 2, 1, True)
    assert coefficients.shape == (2, 4, 3) and gradient.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(coefficients[:, 0], math.sqrt(4.0 * math.pi), rtol=1e-6)
    np.testing.assert_allclose(gradient[1, 0, 0], slope * math.sqrt(4.0 * math.pi) * 2.0 / 3.0, rtol=1e-2)
    np.testing.assert_allclose(gradient[0, 0, 0], 2.0 * slope * math.sqrt(4.0 * math.pi) * 2.0 / 3.0, rtol=1e-2)
    np.testing.assert_allclose(gradient[:, 1:, 0], 0.0, atol=1e-6)  # nothing changes along y and z
    assert noise[1] == 0.0 and noise[0] > 0.0  # identical copies have no noise
    assert probe_batch.project_captures(groups, 2, 1, False)[2] is None


def test_finite_difference_gradients_of_a_linear_field():
    layout = probe_batch.CaptureLayout("TILED", 4, 1)
    base, slope, step = 0.3, np.array([0.2, -0.1, 0.05]), 0.25
    shifted = [np.full((1, len(layout.directions), 3), base + sign * step * slope[axis])
               for axis in range(3) for sign in (1.0, -1.0)]
    gradient = probe_batch.finite_difference_gradients(shifted, layout.basis, step)
    np.testing.assert_allclose(gradient[0, :, 0, 0], slope * math.sqrt(4.0 * math.pi), rtol=1e-9)
    np.testing.assert_allclose(gradient[0, :, 1:], 0.0, atol=1e-9)


class _Lamp:
    def __init__(self, mode, level):
        self.mode, self.level = mode, level

    def sh(self, positions, lmax):
        return np.full((len(positions), sh.coeff_count(lmax), 3), self.level)

    def sh_and_gradient(self, positions, lmax):
        return self.sh(positions, lmax), np.full((len(positions), 3, sh.coeff_count(lmax), 3), 2.0 * self.level)


def test_baked_lamps_add_their_shadowed_light_and_on_the_fly_lamps_nothing():
    positions = np.zeros((2, 3))
    lamps = [_Lamp("BAKED", 1.0), _Lamp("ON_THE_FLY", 100.0), _Lamp("BAKED", 0.5)]
    visibility = np.array([[1.0, 0.25], [1.0, 1.0], [0.0, 1.0]])
    start = np.zeros((2, 4, 3))
    coefficients, gradient = probe_batch.add_baked_lamps(start, None, lamps, visibility, positions, 1)
    np.testing.assert_allclose(coefficients[:, 0, 0], [1.0, 0.25 + 0.5])
    assert gradient is None
    coefficients, gradient = probe_batch.add_baked_lamps(start, np.zeros((2, 3, 4, 3)), lamps, visibility,
                                                         positions, 1)
    np.testing.assert_allclose(gradient[:, 0, 0, 0], [2.0, 2.0 * (0.25 + 0.5)])


def test_window_scales_every_band_and_its_gradient_alike():
    lmax = 2
    coefficients = np.ones((3, sh.coeff_count(lmax), 3))
    gradient = np.ones((3, 3, sh.coeff_count(lmax), 3))
    none = BakeSettings(lmax=lmax, window="NONE")
    assert probe_batch.apply_window(coefficients, gradient, none) == (coefficients, gradient)
    hanning = BakeSettings(lmax=lmax, window="HANNING", window_width=4.0)
    windowed, windowed_gradient = probe_batch.apply_window(coefficients, gradient, hanning)
    l, _ = sh.degree_order(lmax)
    expected = 0.5 * (1.0 + np.cos(np.pi * l / 4.0))  # 1, 0.854, 0.5
    np.testing.assert_allclose(windowed[0, :, 0], expected)
    np.testing.assert_allclose(windowed_gradient[2, 1, :, 2], expected)


def test_min_ringing_window_is_solved_per_probe():
    lmax = 2
    sharp = np.zeros((2, sh.coeff_count(lmax), 3))
    sharp[:, 0] = 1.0
    sharp[0] += sh.evaluate(np.array([[0.0, 0.0, 1.0]]), lmax)[0][:, None] * 4.0  # a strong lobe: rings
    settings = BakeSettings(lmax=lmax, window="MIN_RINGING")
    windowed, _ = probe_batch.apply_window(sharp, None, settings)
    np.testing.assert_allclose(windowed[1], sharp[1])  # a constant has nothing to de-ring
    band1, band2 = windowed[0, 2, 0] / sharp[0, 2, 0], windowed[0, 6, 0] / sharp[0, 6, 0]
    strength = (1.0 / band2 - 1.0) / 36.0  # Sloan's 1 / (1 + lambda l^2 (l+1)^2) at l = 2 ...
    assert 0.0 < band2 < 1.0 and band1 == pytest.approx(1.0 / (1.0 + 4.0 * strength))  # ... and at l = 1
