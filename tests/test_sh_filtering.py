"""sh.filtering: cosine lobe, irradiance, windows, minima."""

import math

import mpmath
import numpy as np
import pytest

from sh_probes_addon import sh

AXES = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
UNITY_L2_WINDOW = (1.0, 0.922066, 0.731864)  # /work/shared/ANCHORS.md


def zonal_irradiance_of_dirac(lmax, cosine):
    """Irradiance of c = Y(d) at a normal with n.d = cosine: sum_l A_l (2l+1)/(4pi) P_l(cosine),
    with P_l from numpy's Legendre series (independent of sh.evaluate)."""
    per_band = sh.cosine_lobe(lmax) * (2 * np.arange(lmax + 1) + 1) / (4 * math.pi)
    return np.polynomial.legendre.legval(cosine, per_band)


def test_cosine_lobe_closed_values():
    lobe = sh.cosine_lobe(6)
    np.testing.assert_allclose(
        lobe, [math.pi, 2 * math.pi / 3, math.pi / 4, 0, -math.pi / 24, 0, math.pi / 64], rtol=1e-15, atol=0
    )


def test_cosine_lobe_against_quadrature():
    """A_l = 2 pi int_0^1 t P_l(t) dt; Gauss-Legendre on [0, 1] is exact for this degree."""
    t, w = np.polynomial.legendre.leggauss(16)
    t, w = 0.5 * (t + 1), 0.5 * w
    brute = [2 * math.pi * np.sum(w * t * np.polynomial.legendre.Legendre.basis(l)(t)) for l in range(9)]
    np.testing.assert_allclose(sh.cosine_lobe(8), brute, rtol=0, atol=1e-10)


@mpmath.workdps(40)
def test_cosine_lobe_finite_and_exact_at_l1000():
    lobe = sh.cosine_lobe(1000)
    assert np.all(np.isfinite(lobe))
    for l in (998, 1000):
        central_binomial = mpmath.binomial(l, l // 2) / mpmath.mpf(2) ** l
        truth = 2 * mpmath.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1)) * central_binomial
        assert lobe[l] == pytest.approx(float(truth), rel=1e-12)
    assert lobe[999] == 0


def test_directional_light_irradiance_sign_pattern():
    """A Dirac at d (light arriving from d): full at n = d, little at n = -d and sideways.
    For lmax 2 the values are 17/16, 1/16 and 3/32 exactly."""
    for d in AXES:
        coeffs = sh.evaluate(d, 2)
        irradiance = sh.irradiance(coeffs, AXES)
        cosine = AXES @ d
        expected = np.where(cosine > 0.5, 17 / 16, np.where(cosine < -0.5, 1 / 16, 3 / 32))
        np.testing.assert_allclose(irradiance, expected, rtol=1e-13)
    # Higher bands converge to max(0, n.d); the floor under a sun pointing down (+Z Dirac) is lit.
    coeffs = sh.evaluate([0, 0, 1], 24)
    irradiance = sh.irradiance(coeffs, AXES)
    np.testing.assert_allclose(irradiance, zonal_irradiance_of_dirac(24, AXES[:, 2]), rtol=1e-12, atol=1e-14)
    assert irradiance[4] == pytest.approx(1.0, abs=2e-2) and np.all(np.abs(irradiance[:4]) < 2e-2)


def test_grazing_normals_are_finite():
    d = np.array([0.0, 0.0, 1.0])
    tilt = 1e-12  # n.d = sin(tilt) ~ 1e-12
    normals = np.array([[1.0, 0.0, tilt], [0.0, -1.0, tilt], [1.0, 1.0, -tilt * math.sqrt(2)]])
    for lmax in (2, 8, 32):
        irradiance = sh.irradiance(sh.evaluate(d, lmax), normals)
        assert np.all(np.isfinite(irradiance))
        cosine = normals @ d / np.linalg.norm(normals, axis=1)
        np.testing.assert_allclose(irradiance, zonal_irradiance_of_dirac(lmax, cosine), rtol=1e-12)


def test_white_furnace_irradiance(rng):
    radiance = np.array([0.5, 2.0, 7.0])
    coeffs = np.zeros((sh.coeff_count(4), 3))
    coeffs[0] = radiance * math.sqrt(4 * math.pi)
    normals = rng.normal(size=(200, 3))
    np.testing.assert_allclose(sh.irradiance(coeffs, normals), np.pi * radiance * np.ones((200, 1)), rtol=1e-12)
    np.testing.assert_allclose(sh.irradiance(coeffs[:, 1], normals), np.pi * 2.0, rtol=1e-12)


def test_irradiance_broadcasting(rng):
    coeffs = rng.normal(size=(5, sh.coeff_count(3), 2))  # one function per point
    normals = rng.normal(size=(5, 3))
    per_point = sh.irradiance(coeffs, normals)
    assert per_point.shape == (5, 2)
    for i in range(5):
        np.testing.assert_allclose(per_point[i], sh.irradiance(coeffs[i], normals[i]), rtol=1e-13)
    grid = sh.irradiance(coeffs[:, None], rng.normal(size=(1, 4, 3)))  # (5, 1) x (1, 4) -> (5, 4)
    assert grid.shape == (5, 4, 2)
    assert sh.irradiance(coeffs[0, :, 0], normals.reshape(5, 1, 3)).shape == (5, 1)
    np.testing.assert_allclose(  # linear in the coefficients: E = Y(n) . (A_l c)
        sh.irradiance(coeffs[0], normals), sh.evaluate(normals, 3) @ sh.cosine_convolve(coeffs[0]), rtol=1e-13
    )


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: sh.irradiance([np.nan, 0, 0, 0], [[0, 0, 1]]), "coeffs"),
        (lambda: sh.irradiance(np.ones(4), [[0, 0, np.inf]]), "normals"),
        (lambda: sh.irradiance(np.ones(4), [[0, 0, 0]]), "normals"),
        (lambda: sh.irradiance(np.ones(5), [[0, 0, 1]]), "coeffs"),
        (lambda: sh.window(np.ones(4), "gaussian"), "kind"),
        (lambda: sh.window(np.ones(4), "min_ringing", strength=-1.0), "strength"),
        (lambda: sh.window_factors(3, "hanning", width=0.0), "width"),
        (lambda: sh.minimum(np.full(4, np.inf)), "coeffs"),
        (lambda: sh.min_ringing_strength(-sh.evaluate([0, 0, 1], 2)), "coeffs"),
    ],
)
def test_bad_input_raises_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_window_factors():
    for kind in sh.WINDOW_KINDS:
        factors = sh.window_factors(6, kind, strength=0.01)
        assert factors[0] == 1.0 and factors.shape == (7,)
        assert np.all(np.diff(factors) <= 0) and np.all(factors > 0)  # default width lmax + 1 keeps every band
    half = math.sqrt(0.5)
    np.testing.assert_allclose(sh.window_factors(4, "hanning", width=4), [1, (1 + half) / 2, 0.5, (1 - half) / 2, 0])
    np.testing.assert_allclose(sh.window_factors(3, "lanczos", width=2), [1, 2 / math.pi, 0, 0])
    np.testing.assert_allclose(sh.window_factors(2, "min_ringing", strength=0.5), [1, 1 / 3, 1 / 19])
    # BakeSettings spells the kinds in upper case.
    np.testing.assert_allclose(sh.window_factors(2, "HANNING"), sh.window_factors(2, "hanning"))


def test_window_applies_per_band(rng):
    coeffs = rng.normal(size=(3, sh.coeff_count(2), 3))
    windowed = sh.window(coeffs, "hanning", width=3)
    l, _ = sh.degree_order(2)
    np.testing.assert_allclose(windowed, coeffs * sh.window_factors(2, "hanning", width=3)[l][:, None], rtol=1e-15)
    np.testing.assert_array_equal(sh.window(coeffs[0, :, 0], "none"), coeffs[0, :, 0])


def test_unity_l2_window_is_not_one_of_ours():
    """Unity's L2 window (1, 0.922066, 0.731864) fixed by band 1 gives, at band 2: Hanning
    (width 5.552) 0.7126, Lanczos (width 4.539) 0.7099, min-ringing (lambda 0.02113) 0.5680;
    the band-2 value alone is matched by Hanning width 5.772 (band 1 then 0.9277).
    None of our windows reproduces both bands to better than 0.019."""
    _, band1, band2 = UNITY_L2_WINDOW
    fitted = {
        "hanning": math.pi / math.acos(2 * band1 - 1),
        "lanczos": float(mpmath.findroot(lambda w: mpmath.sinc(mpmath.pi / w) - band1, 4.5)),
    }
    for kind, width in fitted.items():
        factors = sh.window_factors(2, kind, width=width)
        assert factors[1] == pytest.approx(band1, abs=1e-9)
        assert factors[2] == pytest.approx({"hanning": 0.71256, "lanczos": 0.70993}[kind], abs=1e-5)
    assert sh.window_factors(2, "min_ringing", strength=(1 / band1 - 1) / 4)[2] == pytest.approx(0.56796, abs=1e-5)
    width = math.pi / (0.5 * math.acos(2 * band2 - 1))
    assert sh.window_factors(2, "hanning", width=width)[1] == pytest.approx(0.92775, abs=1e-5)


def test_minimum_of_known_functions(rng):
    coeffs = np.zeros(4)
    coeffs[sh.index(1, 0)] = 2.0  # 2 sqrt(3 / 4 pi) z: minimum at -Z
    value, direction = sh.minimum(coeffs)
    assert value == pytest.approx(-2 * math.sqrt(3 / (4 * math.pi)), rel=1e-13)
    np.testing.assert_allclose(direction, [0, 0, -1], atol=1e-7)

    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    band1 = np.zeros((4, 3))
    band1[1:] = (0.7 * axes[:, [1, 2, 0]]).T  # f_c(w) = 0.7 sqrt(3/4pi) axes[c] . w
    band1[0] = 0.1
    values, directions = sh.minimum(band1)
    np.testing.assert_allclose(values, 0.1 / math.sqrt(4 * math.pi) - 0.7 * math.sqrt(3 / (4 * math.pi)), rtol=1e-12)
    np.testing.assert_allclose(directions, -axes, atol=1e-6)  # a flat minimum fixes its place to ~sqrt(eps)


def test_irradiance_minimum_of_a_directional_light():
    """Band-limited to lmax 2 the Dirac's irradiance is 3/32 + t/2 + 15 t^2/32 with t = n.d:
    minimum -19/480 at t = -8/15."""
    d = np.array([0.3, -0.2, 0.9])
    d /= np.linalg.norm(d)
    value, normal = sh.irradiance_minimum(sh.evaluate(d, 2))
    assert value == pytest.approx(-19 / 480, rel=1e-12)
    assert normal @ d == pytest.approx(-8 / 15, abs=1e-7)


@pytest.mark.parametrize("lmax", [2, 4])
def test_min_ringing_removes_negative_irradiance(lmax):
    light = sh.evaluate([0.2, 0.5, -0.8], lmax)
    assert sh.irradiance_minimum(light)[0] < -1e-3
    strength = sh.min_ringing_strength(light, "irradiance")
    windowed = sh.window(light, "min_ringing", nonnegative="irradiance")
    np.testing.assert_allclose(windowed, sh.window(light, "min_ringing", strength=strength))
    lowest = sh.irradiance_minimum(windowed, samples=50_000)[0]
    assert -1e-9 <= lowest < 1e-3  # non-negative, and not blurred much further than needed
    assert sh.irradiance_minimum(sh.window(light, "min_ringing", strength=0.9 * strength))[0] < 0

    radiance_safe = sh.window(light, "min_ringing")
    assert sh.minimum(radiance_safe, samples=50_000)[0] >= -1e-9
    assert sh.min_ringing_strength(light, "radiance") > strength  # radiance >= 0 is the stronger demand
    assert sh.min_ringing_strength(sh.window(light, "min_ringing", strength=strength), "irradiance") == 0.0


def test_window_probes_solves_min_ringing_per_probe_for_the_quantity_asked(rng):
    """Two probes, a sharp light and a constant: min-ringing gets a strength per probe, the one that
    keeps the quantity asked for non-negative; the constant probe is left as it was."""
    lmax = 4
    sharp = (np.repeat(sh.evaluate([0.2, 0.5, -0.8], lmax)[:, None], 3, axis=1)
             + 0.01 * sh.evaluate([0, 0, 1], lmax)[:, None])
    flat = np.zeros_like(sharp)
    flat[0] = 1.0
    probes = np.stack([sharp, flat])
    gradient = rng.normal(size=(2, 3) + sharp.shape)
    for nonnegative, lowest in (("radiance", sh.minimum), ("irradiance", sh.irradiance_minimum)):
        windowed, windowed_gradient, factors = sh.window_probes(probes, gradient, "MIN_RINGING",
                                                                nonnegative=nonnegative)
        assert np.min(lowest(windowed[0], samples=20_000)[0]) >= -1e-9 > np.min(lowest(sharp, samples=20_000)[0])
        np.testing.assert_array_equal(windowed[1], flat)
        np.testing.assert_array_equal(factors[1], 1.0)
        np.testing.assert_allclose(windowed_gradient, gradient * factors[:, None, :, None], rtol=0)
    radiance_factors = sh.window_probes(probes, None, "min_ringing", nonnegative="radiance")[2]
    assert np.all(radiance_factors[0, 1:] < factors[0, 1:])  # radiance >= 0 is the stronger demand: more blur
    hanning = sh.window_probes(probes, None, "hanning", width=3.0)[2]
    l, _ = sh.degree_order(lmax)
    np.testing.assert_allclose(hanning, np.broadcast_to(0.5 * (1 + np.cos(np.pi * l / 3.0)) * (l < 3), (2, len(l))))
    same = sh.window_probes(probes, gradient, "none")
    assert same[0] is probes and same[1] is gradient
