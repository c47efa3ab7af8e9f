"""sh.basis: identities, hard-coded low bands, an independent mpmath construction, extremes."""

import math

import mpmath
import numpy as np
import pytest

from sh_probes_addon import sh

POLES = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-12, 0.0, 1.0], [0.0, -1e-300, -1.0]])


def random_directions(rng, count):
    d = rng.normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def sphere_quadrature(n_theta, n_phi):
    """Gauss-Legendre in cos(theta) times uniform phi: exact for polynomials of degree
    < 2 n_theta in z and trigonometric degree < n_phi in phi."""
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = 2.0 * np.pi * np.arange(n_phi) / n_phi
    s = np.sqrt(1.0 - z * z)[:, None]
    directions = np.stack(np.broadcast_arrays(s * np.cos(phi), s * np.sin(phi), z[:, None]), axis=-1)
    weights = np.broadcast_to(wz[:, None] * (2.0 * np.pi / n_phi), directions.shape[:2])
    return directions.reshape(-1, 3), weights.ravel()


def test_index_coeff_count_degree_order():
    assert [sh.coeff_count(n) for n in (0, 1, 2, 8)] == [1, 4, 9, 81]
    assert [sh.index(0, 0), sh.index(1, -1), sh.index(1, 0), sh.index(1, 1), sh.index(2, -2)] == [0, 1, 2, 3, 4]
    assert sh.index(32, 32) == sh.coeff_count(32) - 1
    l, m = sh.degree_order(32)
    assert all(sh.index(a, b) == k for k, (a, b) in enumerate(zip(l, m)))
    for bad in ((1, 2), (-1, 0), (3, -4)):
        with pytest.raises(ValueError):
            sh.index(*bad)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="lmax"):
            sh.coeff_count(bad)


def test_addition_theorem_to_l32(rng):
    directions = np.concatenate([random_directions(rng, 200), POLES])
    basis = sh.evaluate(directions, 32)
    l, _ = sh.degree_order(32)
    for band in range(33):
        total = np.sum(basis[:, l == band] ** 2, axis=1)
        np.testing.assert_allclose(total, (2 * band + 1) / (4 * np.pi), rtol=0, atol=1e-10)


def test_orthonormal_on_exact_quadrature():
    lmax = 20  # products have degree <= 40: 21 nodes in z and 41 in phi suffice
    directions, weights = sphere_quadrature(24, 48)
    basis = sh.evaluate(directions, lmax)
    gram = basis.T @ (basis * weights[:, None])
    assert np.max(np.abs(gram - np.eye(sh.coeff_count(lmax)))) < 1e-10


def test_band1_has_the_sign_of_its_axis():
    k = math.sqrt(3.0 / (4.0 * math.pi))
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    for axis, coefficient in zip(axes, (sh.index(1, 1), sh.index(1, -1), sh.index(1, 0))):
        for sign in (1.0, -1.0):
            band1 = sh.evaluate(sign * axis, 1)[1:4]
            expected = np.zeros(3)
            expected[coefficient - 1] = sign * k
            np.testing.assert_allclose(band1, expected, atol=1e-15)


def test_hard_coded_bands_0_to_2(rng):
    d = np.concatenate([random_directions(rng, 100), POLES])
    x, y, z = d.T
    c1 = math.sqrt(3 / (4 * math.pi))
    c2 = 0.5 * math.sqrt(15 / math.pi)
    expected = np.stack(
        [
            np.full_like(x, 0.5 / math.sqrt(math.pi)),
            c1 * y,
            c1 * z,
            c1 * x,
            c2 * x * y,
            c2 * y * z,
            0.25 * math.sqrt(5 / math.pi) * (3 * z * z - 1),
            c2 * x * z,
            0.5 * c2 * (x * x - y * y),
        ],
        axis=1,
    )
    np.testing.assert_allclose(sh.evaluate(d, 2), expected, rtol=0, atol=1e-12)


def legendre_explicit(l, m, z):
    """P_l^m(z) without Condon-Shortley phase from the explicit polynomial of P_l, differentiated
    m times in exact integers and evaluated in mpmath (independent of any recurrence)."""
    total = mpmath.mpf(0)
    for k in range((l - m) // 2 + 1):
        power = l - 2 * k
        integer = (-1) ** k * math.comb(l, k) * math.comb(2 * l - 2 * k, l) * math.perm(power, m)
        total += integer * z ** (power - m)
    return total / 2**l * (1 - z * z) ** (mpmath.mpf(m) / 2)


@mpmath.workdps(60)  # the alternating sum cancels about 20 digits at l = 32
def test_against_independent_mpmath_construction():
    directions = np.array([[0.3, -0.5, 0.81], [-0.7, 0.1, -0.2], [0.05, 0.02, -0.99], [0.6, 0.8, 0.0]])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    basis = sh.evaluate(directions, 32)
    assert mpmath.legenp(5, 2, 0.3) == pytest.approx(float(legendre_explicit(5, 2, mpmath.mpf(0.3))), rel=1e-14)
    worst = 0.0
    for d, ours in zip(directions, basis):
        z, phi = mpmath.mpf(d[2]), mpmath.atan2(d[1], d[0])
        for l in range(33):
            for m in range(l + 1):
                norm = mpmath.sqrt((2 * l + 1) / (4 * mpmath.pi) * mpmath.factorial(l - m) / mpmath.factorial(l + m))
                value = norm * legendre_explicit(l, m, z)
                if m == 0:
                    worst = max(worst, abs(ours[sh.index(l, 0)] - float(value)))
                else:
                    value *= mpmath.sqrt(2)
                    worst = max(worst, abs(ours[sh.index(l, m)] - float(value * mpmath.cos(m * phi))))
                    worst = max(worst, abs(ours[sh.index(l, -m)] - float(value * mpmath.sin(m * phi))))
    assert worst < 1e-12


def test_finite_and_normalised_at_lmax_100(rng):
    directions = np.concatenate([random_directions(rng, 50), POLES])
    basis = sh.evaluate(directions, 100)
    assert np.all(np.isfinite(basis))
    l, _ = sh.degree_order(100)
    for band in (50, 100):
        np.testing.assert_allclose(np.sum(basis[:, l == band] ** 2, axis=1), (2 * band + 1) / (4 * np.pi), rtol=1e-10)


@pytest.mark.parametrize("bad", [[np.nan, 0, 1], [0, np.inf, 0], [0, 0, 0], [[1, 0, 0], [0, 0, 0]]])
def test_bad_directions_raise_naming_the_argument(bad):
    with pytest.raises(ValueError, match="directions"):
        sh.evaluate(bad, 2)


def test_shapes_broadcast(rng):
    directions = random_directions(rng, 12).reshape(3, 4, 3)
    assert sh.evaluate(directions, 3).shape == (3, 4, 16)
    assert sh.evaluate([0.0, 0.0, 2.0], 0).shape == (1,)
    np.testing.assert_allclose(sh.evaluate(5.0 * directions, 3), sh.evaluate(directions, 3), atol=1e-15)


def test_rotate_zonal_matches_brute_force_projection():
    """f(w) = exp(2 a.w) about a tilted axis a, projected on a converged product quadrature."""
    lmax = 8
    axis = np.array([0.4, -0.3, 0.85])
    axis /= np.linalg.norm(axis)
    t, wt = np.polynomial.legendre.leggauss(40)
    zonal_basis = sh.evaluate(np.stack([np.sqrt(1 - t * t), 0 * t, t], axis=1), lmax)
    zonal = 2 * np.pi * (np.exp(2 * t) * wt) @ zonal_basis[:, [sh.index(l, 0) for l in range(lmax + 1)]]

    directions, weights = sphere_quadrature(40, 80)
    brute = sh.evaluate(directions, lmax).T @ (weights * np.exp(2 * directions @ axis))
    np.testing.assert_allclose(sh.rotate_zonal(zonal, axis), brute, rtol=0, atol=1e-12)

    rgb = sh.rotate_zonal(np.stack([zonal, 2 * zonal, -zonal], axis=1), np.stack([axis, -axis]))
    assert rgb.shape == (2, sh.coeff_count(lmax), 3)
    np.testing.assert_allclose(rgb[0, :, 1], 2 * brute, atol=1e-12)
    parity = (-1.0) ** sh.degree_order(lmax)[0]
    np.testing.assert_allclose(rgb[1, :, 2], -parity * brute, atol=1e-12)
