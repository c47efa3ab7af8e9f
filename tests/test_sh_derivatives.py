"""Surface gradient of the SH basis: finite differences, tangency, an addition theorem, poles."""

import numpy as np
import pytest

from sh_probes_addon import sh

POLES = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)


def directions(count=40, seed=11):
    d = np.random.default_rng(seed).normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Also points a hair away from the poles, where theta/phi derivatives would divide by ~0.
    near_pole = np.array([[1e-9, 2e-9, 1.0], [-3e-9, 1e-9, -1.0]])
    return np.vstack([d, POLES, near_pole / np.linalg.norm(near_pole, axis=1, keepdims=True)])


def central_difference(w, lmax, step=1e-6):
    """d Y(w/|w|) / dw by central differences; sh.evaluate normalises, so this is the surface gradient."""
    return np.stack([(sh.evaluate(w + step * e, lmax) - sh.evaluate(w - step * e, lmax)) / (2 * step)
                     for e in np.eye(3)], axis=-1)


@pytest.mark.parametrize("lmax", [1, 2, 5, 8])
def test_matches_central_differences_including_poles(lmax):
    w = directions()
    gradient = sh.evaluate_gradient(w, lmax)
    assert gradient.shape == (len(w), (lmax + 1) ** 2, 3)
    np.testing.assert_allclose(gradient, central_difference(w, lmax), rtol=0, atol=1e-8 * np.abs(gradient).max())


def test_high_band_matches_central_differences():
    w = directions(count=10)
    gradient = sh.evaluate_gradient(w, 32)
    assert np.all(np.isfinite(gradient))
    np.testing.assert_allclose(gradient, central_difference(w, 32, step=1e-5), rtol=0,
                               atol=1e-6 * np.abs(gradient).max())


@pytest.mark.parametrize("lmax", [3, 32])
def test_tangent_to_the_sphere(lmax):
    w = directions()
    gradient = sh.evaluate_gradient(w, lmax)
    normal_part = np.einsum("pka,pa->pk", gradient, w)
    assert np.abs(normal_part).max() < 1e-13 * np.abs(gradient).max()


def test_gradient_addition_theorem_up_to_band_32():
    """sum_m |grad Y_lm|^2 = l (l+1) (2l+1) / (4 pi) everywhere, in any real orthonormal convention."""
    lmax = 32
    w = directions()
    gradient = sh.evaluate_gradient(w, lmax)
    l, _ = sh.degree_order(lmax)
    per_band = np.zeros((len(w), lmax + 1))
    np.add.at(per_band.T, l, np.sum(gradient**2, axis=-1).T)
    bands = np.arange(lmax + 1)
    expected = bands * (bands + 1) * (2 * bands + 1) / (4 * np.pi)
    np.testing.assert_allclose(per_band, np.broadcast_to(expected, per_band.shape), rtol=1e-10, atol=1e-12)


def test_band_one_is_the_projected_axis():
    """Y_1 = sqrt(3/4pi) (y, z, x), so its surface gradient is sqrt(3/4pi) (e - (e.w) w)."""
    w = directions()
    gradient = sh.evaluate_gradient(w, 1)
    scale = np.sqrt(3 / (4 * np.pi))
    for k, axis in ((1, 1), (2, 2), (3, 0)):
        e = np.eye(3)[axis]
        np.testing.assert_allclose(gradient[:, k], scale * (e - w[:, axis:axis + 1] * w), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(gradient[:, 0], 0.0)


def test_unnormalised_input_and_batch_shapes():
    w = directions()[:8].reshape(2, 4, 3)
    np.testing.assert_allclose(sh.evaluate_gradient(5.0 * w, 3), sh.evaluate_gradient(w, 3), rtol=0, atol=1e-15)
    assert sh.evaluate_gradient(w, 3).shape == (2, 4, 16, 3)
    assert sh.evaluate_gradient([0.0, 0.0, 1.0], 0).shape == (1, 3)


@pytest.mark.parametrize("bad", [[np.nan, 0, 1], [0, 0, 0]])
def test_bad_directions_raise(bad):
    with pytest.raises(ValueError, match="directions"):
        sh.evaluate_gradient(bad, 2)
