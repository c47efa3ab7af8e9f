"""Analytic lights against high-precision truth, brute-force quadrature and irradiance sign checks."""

import math

import mpmath
import numpy as np
import pytest

from sh_probes_addon import sh

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)


def cosine_lobe_factor(l):
    """Ramamoorthi-Hanrahan A_l, computed here independently of sh.filtering."""
    if l == 0:
        return math.pi
    if l == 1:
        return 2.0 * math.pi / 3.0
    if l % 2:
        return 0.0
    return 2.0 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1)) * math.factorial(l) / (
        2**l * math.factorial(l // 2) ** 2)


def frame(axis):
    """Orthonormal columns (t, b, axis)."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    helper = [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]
    t = np.cross(a, helper)
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(a, t), a], axis=1)


def cap_quadrature(axis, half_angle, n_theta=64, n_phi=128):
    """Directions and weights integrating smooth functions over a cap exactly to ~1e-14 (GL in theta, sin weight)."""
    nodes, weights = np.polynomial.legendre.leggauss(n_theta)
    theta = 0.5 * half_angle * (nodes + 1.0)
    w_theta = 0.5 * half_angle * weights * np.sin(theta)
    phi = (np.arange(n_phi) + 0.5) * 2.0 * np.pi / n_phi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    local = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    return local @ frame(axis).T, np.repeat(w_theta, n_phi) * (2.0 * np.pi / n_phi)


def cap_coefficients_mp(half_angle, lmax):
    """High-precision zonal truth: 2 pi K_l0 int_{cos tau}^1 P_l, via (P_{l-1} - P_{l+1}) / (2l+1) at 60 digits."""
    with mpmath.workdps(60):
        x = mpmath.cos(mpmath.mpf(half_angle))
        out = []
        for l in range(lmax + 1):
            integral = 1 - x if l == 0 else (mpmath.legendre(l - 1, x) - mpmath.legendre(l + 1, x)) / (2 * l + 1)
            out.append(float(2 * mpmath.pi * mpmath.sqrt((2 * l + 1) / (4 * mpmath.pi)) * integral))
    return np.array(out)


def band_limited_irradiance(zonal, axis, normal):
    """E(n) of a zonal function about ``axis``: sum_l A_l sqrt(4pi/(2l+1)) z_l (2l+1)/(4pi) P_l(a.n)."""
    cosine = float(np.dot(axis, normal))
    legendre = np.polynomial.legendre.legval(cosine, np.eye(len(zonal)))
    return sum(cosine_lobe_factor(l) * math.sqrt(4 * math.pi / (2 * l + 1)) * z * (2 * l + 1) / (4 * math.pi) * p
               for l, (z, p) in enumerate(zip(zonal, legendre)))


def irradiance_from_coefficients(coefficients, normal, lmax):
    """Cosine-lobe convolution with the independent A_l, evaluated with sh.evaluate."""
    l, _ = sh.degree_order(lmax)
    factors = np.array([cosine_lobe_factor(band) for band in l])
    return float(np.sum(factors * coefficients * sh.evaluate(normal, lmax)))


# --- directional ---------------------------------------------------------------------------------

def test_directional_is_basis_at_direction_and_normalises():
    direction = np.array([0.3, -0.5, 0.8])
    expected = sh.evaluate(direction / np.linalg.norm(direction), 4)
    np.testing.assert_allclose(sh.directional(3.0 * direction, 4), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("axis", AXES)
def test_directional_irradiance_per_axis_sign(axis):
    """Light arriving from +axis lights a normal +axis; the opposite normal gets only the ringing."""
    lmax = 8
    coefficients = sh.directional(axis, lmax)
    dirac_zonal = np.sqrt((2 * np.arange(lmax + 1) + 1) / (4 * np.pi))  # c_l0 of a Dirac at +Z
    for normal in AXES:
        expected = band_limited_irradiance(dirac_zonal, axis, normal)
        assert irradiance_from_coefficients(coefficients, normal, lmax) == pytest.approx(expected, abs=1e-12)
    lit, opposite = (irradiance_from_coefficients(coefficients, s * axis, lmax) for s in (1, -1))
    assert lit == pytest.approx(1.0, abs=0.05) and abs(opposite) < 0.05
    # Band 1 alone carries the sign: its coefficient along the axis is positive.
    assert np.dot(coefficients[[3, 1, 2]], axis) > 0


# --- disc_zonal ----------------------------------------------------------------------------------

HALF_ANGLES = np.concatenate([np.geomspace(1e-8, 1.0, 17), [1.3, 1.5707963267948966, 2.0, 2.5, 3.0,
                                                             np.pi - 1e-6, np.pi]])


@pytest.mark.parametrize("half_angle", HALF_ANGLES)
def test_disc_zonal_matches_high_precision_truth(half_angle):
    """|z_l - truth_l| <= 1e-9 max(|truth_l|, 1e-6 max_l |truth_l|) for l <= 32.

    Pointwise relative error, except for coefficients within a millionth of the largest (a
    coefficient crossing zero), which are held to 1e-15 of the largest magnitude.
    """
    lmax = 32
    truth = cap_coefficients_mp(half_angle, lmax)
    zonal = sh.disc_zonal(half_angle, lmax)
    scale = np.maximum(np.abs(truth), 1e-6 * np.abs(truth).max())
    assert np.all(np.abs(zonal - truth) <= 1e-9 * scale)


def seed_bands_0_to_4(tau):
    c = math.cos(tau)
    return np.array([-1.772453851 * c + 1.772453851, 1.534990062 * math.sin(tau) ** 2,
                     -1.981663648 * c**3 + 1.981663648 * c,
                     -2.930920064 * c**4 + 3.517104076 * c**2 - .5861840127,
                     -4.652691359 * c**5 + 6.646701941 * c**3 - 1.994010582 * c])


@pytest.mark.parametrize("half_angle", [0.3, 0.7, 1.2, 2.0, 2.8])
def test_disc_zonal_reproduces_seed_polynomials(half_angle):
    zonal = sh.disc_zonal(half_angle, 4)
    # The seed's constants have 10 significant digits.
    np.testing.assert_allclose(zonal, seed_bands_0_to_4(half_angle), rtol=0, atol=1e-8 * np.abs(zonal).max())


def test_seed_polynomials_lose_digits_where_closed_form_does_not():
    half_angle = 1e-4
    truth = cap_coefficients_mp(half_angle, 4)
    seed_error = np.abs(seed_bands_0_to_4(half_angle) - truth).max() / np.abs(truth).max()
    ours_error = np.abs(sh.disc_zonal(half_angle, 4) - truth).max() / np.abs(truth).max()
    assert seed_error > 1e-3 and ours_error < 1e-13


def test_disc_zonal_accepts_arrays_of_half_angles():
    taus = np.array([[0.1, 0.2], [1.0, 3.0]])
    stacked = sh.disc_zonal(taus, 5)
    assert stacked.shape == (2, 2, 6)
    np.testing.assert_array_equal(stacked[1, 0], sh.disc_zonal(1.0, 5))


@pytest.mark.parametrize("bad", [-0.1, np.pi + 1e-9])
def test_disc_zonal_rejects_half_angles_outside_zero_pi(bad):
    with pytest.raises(ValueError, match="half_angle"):
        sh.disc_zonal(bad, 2)


# --- disc ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("axis,half_angle", [([0, 0, 1], 0.4), ([0.3, -0.8, 0.2], 1.1), ([-1, 0.2, -0.4], 2.6),
                                             ([0.1, 0.2, -1.0], 1e-3)])
def test_disc_against_brute_force_quadrature(axis, half_angle):
    lmax = 8
    directions, weights = cap_quadrature(axis, half_angle)
    brute = weights @ sh.evaluate(directions, lmax)
    np.testing.assert_allclose(sh.disc(axis, half_angle, lmax), brute, rtol=0, atol=1e-12 * np.abs(brute).max())


@pytest.mark.parametrize("axis", AXES)
def test_disc_irradiance_per_axis_sign(axis):
    lmax, half_angle = 16, 0.5
    coefficients = sh.disc(axis, half_angle, lmax)
    zonal = sh.disc_zonal(half_angle, lmax)
    for normal in AXES:
        expected = band_limited_irradiance(zonal, axis, normal)
        assert irradiance_from_coefficients(coefficients, normal, lmax) == pytest.approx(expected, abs=1e-12)
    # The exact cap irradiance facing the axis is pi sin^2(tau); facing away it is 0.
    lit, opposite = (irradiance_from_coefficients(coefficients, s * axis, lmax) for s in (1, -1))
    assert lit == pytest.approx(np.pi * np.sin(half_angle) ** 2, rel=1e-2)
    assert abs(opposite) < 1e-2 * lit


@pytest.mark.parametrize("half_angle,tolerance", [(1e-4, 1e-6), (1e-8, 1e-12)])
def test_tiny_disc_per_solid_angle_tends_to_directional(half_angle, tolerance):
    axis, lmax = np.array([0.2, 0.9, -0.3]), 8
    solid_angle = 4.0 * np.pi * np.sin(0.5 * half_angle) ** 2
    scaled = sh.disc(axis, half_angle, lmax) / solid_angle
    dirac = sh.directional(axis, lmax)
    np.testing.assert_allclose(scaled, dirac, rtol=0, atol=tolerance * np.abs(dirac).max())
    for normal in AXES:  # so do the irradiances
        e_disc = irradiance_from_coefficients(scaled, normal, lmax)
        assert e_disc == pytest.approx(irradiance_from_coefficients(dirac, normal, lmax), abs=tolerance * 10)


def test_disc_of_half_angle_pi_is_the_whole_sphere():
    coefficients = sh.disc([0.3, 0.4, -0.5], np.pi, 6)
    expected = np.zeros(49)
    expected[0] = np.sqrt(4 * np.pi)
    np.testing.assert_allclose(coefficients, expected, rtol=0, atol=1e-14)


# --- disc_with_gradient ------------------------------------------------------------------------

SOFT_DISC_CENTER = np.array([0.2, 0.1, -0.3])


def soft_disc(points, center=SOFT_DISC_CENTER, radius=0.5):
    """A cap facing each point with tan(tau) = r/d, with its axis and half-angle derivatives."""
    offset = center - points
    d = np.linalg.norm(offset, axis=-1)
    axis = offset / d[:, None]
    jacobian = -(np.eye(3) - axis[:, :, None] * axis[:, None, :]) / d[:, None, None]
    return axis, np.arctan2(radius, d), jacobian, (radius / (d**2 + radius**2))[:, None] * axis


def test_disc_with_gradient_matches_disc_and_central_differences():
    lmax = 5
    points = np.array([[1.0, 0.5, 0.7], [-0.4, 0.3, -0.1], [0.25, 0.1, 2.0]])
    def field(x):
        axis, tau, jacobian, tau_gradient = soft_disc(x)
        return sh.disc_with_gradient(axis, tau, lmax, jacobian, tau_gradient)

    coefficients, gradient = field(points)
    for point, got in zip(points, coefficients):
        axis, tau, _, _ = soft_disc(point[None])
        np.testing.assert_allclose(got, sh.disc(axis[0], tau[0], lmax), rtol=0, atol=1e-15)
    step = 1e-6
    difference = np.stack([(field(points + step * e)[0] - field(points - step * e)[0]) / (2 * step)
                           for e in np.eye(3)], axis=-2)
    np.testing.assert_allclose(gradient, difference, rtol=0, atol=1e-7 * np.abs(gradient).max())


# --- sphere_light ----------------------------------------------------------------------------------

CENTER, RADIUS = np.array([0.3, -0.2, 0.5]), 0.7


def points_at(distance_ratio, count=5, seed=7):
    u = np.random.default_rng(seed).normal(size=(count, 3))
    return CENTER + RADIUS * distance_ratio * u / np.linalg.norm(u, axis=1, keepdims=True)


@pytest.mark.parametrize("ratio", [1.001, 1.5, 10.0, 1e6])
def test_sphere_light_against_cap_quadrature(ratio):
    lmax = 6
    points = points_at(ratio, count=3)
    coefficients, _ = sh.sphere_light(CENTER, RADIUS, points, lmax)
    for point, got in zip(points, coefficients):
        distance = np.linalg.norm(CENTER - point)
        directions, weights = cap_quadrature(CENTER - point, math.asin(RADIUS / distance))
        brute = weights @ sh.evaluate(directions, lmax)
        np.testing.assert_allclose(got, brute, rtol=0, atol=1e-11 * np.abs(brute).max())


def test_sphere_light_far_away_keeps_every_digit():
    """At d = 1e6 r, L00 = sqrt(pi) (1 - cos tau) ~ 9e-13; 1 - sqrt(1 - x^2) would keep about 4 digits."""
    point = CENTER + np.array([0.0, 0.0, 1e6 * RADIUS])
    coefficients, _ = sh.sphere_light(CENTER, RADIUS, point, 2)
    with mpmath.workdps(40):
        tau = mpmath.asin(mpmath.mpf(1) / mpmath.mpf(10) ** 6)
        expected = float(mpmath.sqrt(mpmath.pi) * 2 * mpmath.sin(tau / 2) ** 2)
    assert coefficients[0] == pytest.approx(expected, rel=1e-12)
    assert coefficients[2] < 0  # the light is below the point: band-1 z coefficient negative


@pytest.mark.parametrize("ratio", [1.001, 1.01, 1.2, 3.0, 100.0, 1e6])
def test_sphere_light_gradient_matches_central_differences(ratio):
    lmax = 4
    points = points_at(ratio)
    _, gradient = sh.sphere_light(CENTER, RADIUS, points, lmax)
    step = 1e-6 * RADIUS * ratio
    difference = np.stack([
        (sh.sphere_light(CENTER, RADIUS, points + step * e, lmax)[0]
         - sh.sphere_light(CENTER, RADIUS, points - step * e, lmax)[0]) / (2 * step) for e in np.eye(3)], axis=-2)
    assert gradient.shape == (5, 3, 25)
    np.testing.assert_allclose(gradient, difference, rtol=0, atol=1e-6 * np.abs(gradient).max())


def test_sphere_light_inside_and_on_surface_is_the_whole_sphere():
    points = np.array([CENTER, CENTER + [0.2, 0.1, 0.0], CENTER + [0.0, RADIUS, 0.0]])
    coefficients, gradient = sh.sphere_light(CENTER, RADIUS, points, 3)
    expected = np.zeros((3, 16))
    expected[:, 0] = np.sqrt(4 * np.pi)
    np.testing.assert_allclose(coefficients, expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(gradient, 0.0)


def test_sphere_light_just_outside_is_the_hemisphere():
    """From outside the cap tends continuously to the hemisphere (tau -> pi/2), finite to the last ulp.

    At d = r the exact function jumps to the whole sphere (see the docstring), so continuity is
    checked from the outside only.
    """
    direction = np.array([0.6, 0.0, -0.8])
    hemisphere = sh.disc(-direction, np.pi / 2, 6)
    for gap in (1e-6, 1e-10, 1e-14):
        coefficients, gradient = sh.sphere_light(CENTER, RADIUS, CENTER + RADIUS * (1 + gap) * direction, 6)
        assert np.all(np.isfinite(gradient))
        np.testing.assert_allclose(coefficients, hemisphere, rtol=0, atol=10 * math.sqrt(2 * gap))


def test_sphere_light_broadcasts_point_shapes():
    points = points_at(2.0, count=4).reshape(2, 2, 3)
    coefficients, gradient = sh.sphere_light(CENTER, RADIUS, points, 2)
    single, single_gradient = sh.sphere_light(CENTER, RADIUS, points[1, 0], 2)
    assert coefficients.shape == (2, 2, 9) and gradient.shape == (2, 2, 3, 9)
    np.testing.assert_allclose(coefficients[1, 0], single, rtol=1e-15)
    np.testing.assert_allclose(gradient[1, 0], single_gradient, rtol=1e-15)


# --- input checks ----------------------------------------------------------------------------------

@pytest.mark.parametrize("call,name", [
    (lambda: sh.directional([np.nan, 0, 1], 2), "direction"),
    (lambda: sh.disc_zonal(np.inf, 2), "half_angle"),
    (lambda: sh.disc([0, np.inf, 1], 0.3, 2), "axis"),
    (lambda: sh.disc([0, 0, 1], np.nan, 2), "half_angle"),
    (lambda: sh.sphere_light([np.nan, 0, 0], 1.0, [0, 0, 5], 2), "center"),
    (lambda: sh.sphere_light([0, 0, 0], np.inf, [0, 0, 5], 2), "radius"),
    (lambda: sh.sphere_light([0, 0, 0], 0.0, [0, 0, 5], 2), "radius"),
    (lambda: sh.sphere_light([0, 0, 0], 1.0, [[0, 0, 5], [np.nan, 0, 1]], 2), "point"),
    (lambda: sh.disc([0, 0, 1], 0.3, -1), "lmax"),
])
def test_non_finite_or_invalid_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()
