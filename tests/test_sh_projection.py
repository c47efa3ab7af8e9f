"""sh.projection: solid angles, layouts, reprojection of the basis, white furnace, dynamic range."""

import math

import numpy as np
import pytest

from sh_probes_addon import sh
from sh_probes_addon.sh import projection

FOUR_PI = 4.0 * math.pi
EPS = np.finfo(np.float64).eps


@pytest.mark.parametrize("n", [1, 2, 1024])
def test_cubemap_solid_angles_sum_to_4pi(n):
    texel = sh.cubemap_solid_angles(n)
    assert texel.shape == (n, n) and np.all(texel > 0)
    assert abs(6.0 * texel.sum() - FOUR_PI) < 1e-12
    np.testing.assert_allclose(texel, texel.T, rtol=1e-12)
    np.testing.assert_allclose(texel, texel[::-1], rtol=1e-12)


def test_cubemap_solid_angles_closed_forms():
    assert sh.cubemap_solid_angles(1)[0, 0] == pytest.approx(FOUR_PI / 6, rel=1e-15)
    # n = 2: a quarter face spans [0,1]^2, which subtends A(1, 1) = atan2(1, sqrt(3)) = pi / 6.
    np.testing.assert_allclose(sh.cubemap_solid_angles(2), math.pi / 6, rtol=1e-15)


def test_cubemap_approximation_converges_to_exact():
    ratio = {n: sh.cubemap_solid_angles_approx(n) / sh.cubemap_solid_angles(n) for n in (8, 64, 512)}
    errors = {n: np.max(np.abs(r - 1)) for n, r in ratio.items()}
    # Measured: 1.399e-2 at n = 8, 2.437e-4 at n = 64 (second order: x 1/64 per x 8 in n).
    assert errors[8] == pytest.approx(1.3987e-2, rel=1e-3)
    assert errors[64] == pytest.approx(2.4371e-4, rel=1e-3)
    assert errors[512] < errors[64] / 50


def test_equirect_solid_angles():
    assert abs(sh.equirect_solid_angles(256, 512).sum() - FOUR_PI) < 1e-12
    assert abs(sh.equirect_solid_angles(3, 7).sum() - FOUR_PI) < 1e-13
    np.testing.assert_allclose(sh.equirect_solid_angles(1, 1), FOUR_PI, rtol=1e-15)
    np.testing.assert_allclose(sh.equirect_solid_angles(2, 4), math.pi / 2, rtol=1e-15)  # hemisphere in quarters
    # The polar ring of a tall image: 2 pi (1 - cos(pi / h)), without cancellation.
    h = 10**7
    polar_ring = sh.equirect_solid_angles(h, 1)[0, 0]
    assert polar_ring == pytest.approx(2 * math.pi * 2 * math.sin(math.pi / (2 * h)) ** 2, rel=1e-14)


def test_equirect_layout_matches_blender_panorama():
    h, w = 8, 16
    d = sh.equirect_directions(h, w)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-15)
    centre = d[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].sum(axis=(0, 1))
    quarter = d[h // 2 - 1 : h // 2 + 1, w // 4 - 1 : w // 4 + 1].sum(axis=(0, 1))
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(quarter / np.linalg.norm(quarter), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(d[0, :, 2], math.cos(math.pi / (2 * h)), rtol=1e-15)
    np.testing.assert_allclose(d[-1, :, 2], -math.cos(math.pi / (2 * h)), rtol=1e-15)


@pytest.mark.parametrize(
    "where, axis",
    [("centre", sh.index(1, 1)), ("quarter", sh.index(1, -1)), ("top", sh.index(1, 0))],
)
def test_equirect_bright_pixel_lands_on_its_axis(where, axis):
    h, w = 32, 64
    image = np.zeros((h, w))
    rows, cols = {
        "centre": (slice(h // 2 - 1, h // 2 + 1), slice(w // 2 - 1, w // 2 + 1)),
        "quarter": (slice(h // 2 - 1, h // 2 + 1), slice(w // 4 - 1, w // 4 + 1)),
        "top": (slice(0, 1), slice(None)),
    }[where]
    image[rows, cols] = 1.0
    band1 = sh.project_equirect(image, 1)[1:]
    assert band1[axis - 1] > 0
    assert np.max(np.abs(np.delete(band1, axis - 1))) < 1e-15 * band1[axis - 1]


def test_cubemap_layout():
    n = 4
    d = sh.cubemap_directions(n)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-15)
    centres = d[:, n // 2 - 1 : n // 2 + 1, n // 2 - 1 : n // 2 + 1].sum(axis=(1, 2))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    face_axes = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    np.testing.assert_allclose(centres, face_axes, atol=1e-15)
    # Documented orientation: side faces have +Z up; +X has -Y to its right; +Z has -X up.
    assert np.all(d[:4, 0, :, 2] > 0) and np.all(d[:4, -1, :, 2] < 0)
    assert np.all(d[0, :, -1, 1] < 0) and np.all(d[1, :, -1, 1] > 0)
    assert np.all(d[2, :, -1, 0] > 0) and np.all(d[3, :, -1, 0] < 0)
    assert np.all(d[4, 0, :, 0] < 0) and np.all(d[5, 0, :, 0] > 0)
    assert np.all(d[4, :, -1, 1] < 0) and np.all(d[5, :, -1, 1] < 0)
    # Neighbouring faces meet: the top row of +X mirrors the bottom row of +Z across their edge (x = z).
    np.testing.assert_allclose(d[0, 0][:, ::-1], d[4, -1], atol=1e-15)


def test_reprojecting_the_basis_gives_unit_vectors():
    """Midpoint quadrature with exact cell areas: error ~ (l * cell angle)^2 / 24 for the
    highest band l, with cell angle pi / h (equirect rows) or 2 / n (cube texels)."""
    lmax = 4
    identity = np.eye(sh.coeff_count(lmax))
    h = 128
    coeffs = sh.project_equirect(sh.evaluate(sh.equirect_directions(h, 2 * h), lmax), lmax)
    error = np.max(np.abs(coeffs - identity))  # measured 2.0e-4
    assert 1e-5 < error < (lmax * math.pi / h) ** 2 / 24
    n = 64
    coeffs = sh.project_cubemap(sh.evaluate(sh.cubemap_directions(n), lmax), lmax)
    error = np.max(np.abs(coeffs - identity))  # measured 1.5e-4
    assert 1e-5 < error < (lmax * 2 / n) ** 2 / 24


def test_white_furnace_cubemap(rng):
    radiance = 2.5
    coeffs = sh.project_cubemap(np.full((6, 32, 32, 3), radiance), 4)
    np.testing.assert_allclose(coeffs[0], radiance * math.sqrt(FOUR_PI), rtol=1e-14)
    # Bands 1-3 vanish by the cube's symmetry; band 4 holds the cubic harmonic (midpoint error).
    assert np.max(np.abs(coeffs[1:16])) < 1e-13
    assert np.max(np.abs(coeffs[16:])) < radiance * math.sqrt(FOUR_PI) * (4 * 2 / 32) ** 2 / 24
    normals = rng.normal(size=(50, 3))
    np.testing.assert_allclose(sh.irradiance(coeffs[:9], normals), math.pi * radiance, rtol=1e-13)


def test_white_furnace_equirect(rng):
    radiance, h = 2.5, 128
    coeffs = sh.project_equirect(np.full((h, 2 * h), radiance), 2)
    np.testing.assert_allclose(coeffs[0], radiance * math.sqrt(FOUR_PI), rtol=1e-13)
    # Rows are a midpoint rule in theta: only m = 0 leaks, at the quadrature's order.
    assert np.max(np.abs(np.delete(coeffs, [0, sh.index(1, 0), sh.index(2, 0)]))) < 1e-13
    assert np.max(np.abs(coeffs[1:])) < radiance * math.sqrt(FOUR_PI) * (2 * math.pi / h) ** 2 / 24
    irradiance = sh.irradiance(coeffs, rng.normal(size=(50, 3)))
    np.testing.assert_allclose(irradiance, math.pi * radiance, rtol=(2 * math.pi / h) ** 2 / 24)


def test_high_dynamic_range_stays_accurate(rng):
    """1e6 next to 1e-6: by linearity the dim part is what remains when the bright part is
    subtracted; its error must stay a few float64 roundings of the bright coefficients."""
    h, w = 64, 128
    dim = 1e-6 * (1 + rng.random((h, w, 3)))
    bright = np.zeros((h, w, 3))
    bright[20:23, 40:44] = 1e6
    mixed = np.where(bright > 0, bright, dim)
    full, bright_only = sh.project_equirect(mixed, 8), sh.project_equirect(bright, 8)
    dim_only = sh.project_equirect(np.where(bright > 0, 0, dim), 8)
    assert np.all(np.isfinite(full))
    error = np.max(np.abs(full - bright_only - dim_only))
    assert error < 64 * EPS * np.max(np.abs(bright_only))
    assert error / np.max(np.abs(dim_only)) < 1e-4  # measured 4.5e-6: float64's limit at 1e12 contrast


def test_project_samples_matches_explicit_sum_and_blocks(rng, monkeypatch):
    directions = rng.normal(size=(37, 3))
    values = rng.normal(size=(37, 2))
    weights = rng.random(37)
    expected = sum(w * np.outer(sh.evaluate(d, 3), v) for d, v, w in zip(directions, values, weights))
    np.testing.assert_allclose(sh.project_samples(directions, values, weights, 3), expected, atol=1e-14)
    monkeypatch.setattr(projection, "BLOCK_BYTES", 8 * 16 * 5)  # blocks of 5 samples
    np.testing.assert_allclose(sh.project_samples(directions, values, weights, 3), expected, atol=1e-14)
    np.testing.assert_allclose(sh.project_samples(directions, values[:, 1], weights, 3), expected[:, 1], atol=1e-14)


def test_monte_carlo_projection_of_a_known_function(rng):
    """Uniform random directions with weight 4 pi / N reproduce the coefficients of a band-2
    function to Monte Carlo accuracy."""
    truth = rng.normal(size=9)
    directions = rng.normal(size=(200_000, 3))
    values = sh.evaluate(directions, 2) @ truth
    coeffs = sh.project_samples(directions, values, np.full(len(values), FOUR_PI / len(values)), 2)
    np.testing.assert_allclose(coeffs, truth, atol=5e-2 * np.abs(truth).max())


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: sh.project_samples([[0, 0, 1]], [np.nan], [1.0], 2), "values"),
        (lambda: sh.project_samples([[0, 0, np.inf]], [1.0], [1.0], 2), "directions"),
        (lambda: sh.project_samples([[0, 0, 1]], [1.0], [np.nan], 2), "weights"),
        (lambda: sh.project_samples([[0, 0, 1]], [1.0], [1.0, 2.0], 2), "weights"),
        (lambda: sh.project_samples([[0, 0, 1]], [1.0], [1.0], -1), "lmax"),
        (lambda: sh.project_samples([0, 0, 1], [1.0], [1.0], 2), "directions"),
        (lambda: sh.project_samples([[0, 0, 1]], [1.0, 2.0], [1.0], 2), "values"),
        (lambda: sh.project_equirect(np.full((4, 8), np.inf), 2), "image"),
        (lambda: sh.project_equirect(np.ones(8), 2), "image"),
        (lambda: sh.project_cubemap(np.full((6, 2, 2, 3), np.nan), 2), "faces"),
        (lambda: sh.project_cubemap(np.ones((5, 2, 2)), 2), "faces"),
    ],
)
def test_bad_input_raises_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()
