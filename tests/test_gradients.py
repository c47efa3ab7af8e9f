"""Analytic capture gradients against central differences of brute-force scene integrals."""

import numpy as np
import pytest

from sh_probes_addon import sh, validity
from sh_probes_addon.gradients import (
    DEFAULT_GRAZING_COSINE,
    SLOPE_BOUND,
    analytic_gradient,
    finite_difference_gradient,
    limit_gradients,
    neighbour_limited_gradients,
)
from sh_probes_addon.volume import ProbeVolume

SKY = 0.5  # radiance of rays that leave the scene (distance inf): must not change any gradient


def frame(axis):
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    helper = [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]
    t = np.cross(a, helper)
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(a, t), a], axis=1)


def direction_grid(axis, cos_low, cos_high, n_cos, n_phi, cluster_low=False):
    """Directions and solid angles: Gauss-Legendre in cos(theta) about ``axis`` times uniform phi.

    ``cluster_low`` substitutes cos = cos_low + (cos_high - cos_low) s^2, which makes an inverse
    square-root singularity at cos_low (a sphere's rim seen at grazing) smooth in s.
    """
    nodes, weights = np.polynomial.legendre.leggauss(n_cos)
    if cluster_low:
        s = 0.5 * (nodes + 1.0)
        cosine = cos_low + (cos_high - cos_low) * s**2
        w_cos = (cos_high - cos_low) * s * weights
    else:
        cosine = cos_low + 0.5 * (cos_high - cos_low) * (nodes + 1.0)
        w_cos = 0.5 * (cos_high - cos_low) * weights
    phi = (np.arange(n_phi) + 0.5) * 2.0 * np.pi / n_phi
    c, p = np.meshgrid(cosine, phi, indexing="ij")
    s = np.sqrt(1.0 - c**2)
    local = np.stack([s * np.cos(p), s * np.sin(p), c], axis=-1).reshape(-1, 3)
    return local @ frame(axis).T, np.repeat(w_cos, n_phi) * (2.0 * np.pi / n_phi)


# --- a unit-radiance sphere: sh.sphere_light is the closed-form truth ------------------------------

CENTER, RADIUS, PROBE = np.array([0.3, -0.2, 0.5]), 0.4, np.array([0.1, 0.4, -0.3])


def sphere_capture(n_cos):
    """Samples of the sphere's cap (hits) and of the rest of the sphere of directions (sky)."""
    to_center = CENTER - PROBE
    d2 = to_center @ to_center
    cos_rim = np.sqrt(d2 - RADIUS**2) / np.sqrt(d2)
    lit, lit_weights = direction_grid(to_center, cos_rim, 1.0, n_cos, 2 * n_cos, cluster_low=True)
    b = lit @ to_center
    t = b - np.sqrt(np.maximum(b * b - (d2 - RADIUS**2), 0.0))
    normals = (PROBE + t[:, None] * lit - CENTER) / RADIUS
    sky, sky_weights = direction_grid(to_center, -1.0, cos_rim, n_cos, 2 * n_cos)
    return (np.vstack([lit, sky]), np.concatenate([lit_weights, sky_weights]),
            np.concatenate([np.ones(len(lit)), np.full(len(sky), SKY)])[:, None],
            np.concatenate([t, np.full(len(sky), np.inf)]), np.vstack([normals, np.zeros_like(sky)]))


def test_sphere_gradient_matches_closed_form():
    lmax = 4
    capture = sphere_capture(96)
    gradient = analytic_gradient(*capture, lmax, grazing_cosine=1e-9)
    _, truth = sh.sphere_light(CENTER, RADIUS, PROBE, lmax)
    assert gradient.shape == (3, 25, 1)
    np.testing.assert_allclose(gradient[..., 0], truth, rtol=0, atol=1e-9 * np.abs(truth).max())


def test_sphere_gradient_bias_of_the_default_grazing_clamp():
    """The clamp trims the rim's integrable 1/cos: measured bias 1.1% of the largest entry at 0.05."""
    lmax = 4
    gradient = analytic_gradient(*sphere_capture(96), lmax)
    _, truth = sh.sphere_light(CENTER, RADIUS, PROBE, lmax)
    error = np.abs(gradient[..., 0] - truth).max() / np.abs(truth).max()
    assert DEFAULT_GRAZING_COSINE == 0.05 and 1e-3 < error < 0.02


# --- a textured quad: central differences of an area integral are the truth -------------------

QUAD_CENTER = np.array([0.2, -0.1, 0.0])
QUAD_EDGES = np.array([[1.2, 0.3, 0.0], [-0.2, 0.9, 0.4]])  # half extents
QUAD_NORMAL = np.cross(*QUAD_EDGES) / np.linalg.norm(np.cross(*QUAD_EDGES))
QUAD_PROBE = np.array([0.1, 0.3, 0.6])


def constant_texture(points):
    return np.ones(points.shape[:-1] + (2,))


def varying_texture(points):
    """Two colour channels of diffuse emission varying over the quad (so the direction term matters)."""
    return np.stack([1.0 + 0.5 * np.sin(3 * points[..., 0]) * np.cos(2 * points[..., 1]),
                     0.7 + 0.3 * np.cos(4 * points[..., 1] + points[..., 2])], axis=-1)


def quad_nodes(n):
    nodes, weights = np.polynomial.legendre.leggauss(n)
    u, v = np.meshgrid(nodes, nodes, indexing="ij")
    points = QUAD_CENTER + u.reshape(-1, 1) * QUAD_EDGES[0] + v.reshape(-1, 1) * QUAD_EDGES[1]
    return points, np.outer(weights, weights).reshape(-1) * np.linalg.norm(np.cross(*QUAD_EDGES))


def quad_coefficients(probe, texture, lmax, n=300):
    """c(x) = int_quad L(p) Y(w) cos / r^2 dA by Gauss-Legendre over the quad's area."""
    points, areas = quad_nodes(n)
    offset = points - probe
    r = np.linalg.norm(offset, axis=1)
    w = offset / r[:, None]
    solid_angles = areas * np.abs(w @ QUAD_NORMAL) / r**2
    return (sh.evaluate(w, lmax) * solid_angles[:, None]).T @ texture(points)


def quad_truth(texture, lmax, step=1e-4):
    return np.stack([(quad_coefficients(QUAD_PROBE + step * e, texture, lmax)
                      - quad_coefficients(QUAD_PROBE - step * e, texture, lmax)) / (2 * step) for e in np.eye(3)])


def quad_capture(n_cos):
    """A capture-like global direction grid ray-cast against the quad; misses see the sky at inf."""
    w, solid_angles = direction_grid([0.0, 0.0, 1.0], -1.0, 1.0, n_cos, 2 * n_cos)
    facing = w @ QUAD_NORMAL
    t = ((QUAD_CENTER - QUAD_PROBE) @ QUAD_NORMAL) / np.where(facing == 0.0, 1.0, facing)
    local = np.linalg.lstsq(QUAD_EDGES.T, (QUAD_PROBE + t[:, None] * w - QUAD_CENTER).T, rcond=None)[0].T
    hit = (facing != 0.0) & (t > 0.0) & np.all(np.abs(local) <= 1.0, axis=1)
    points = QUAD_PROBE + np.where(hit, t, 0.0)[:, None] * w
    distances = np.where(hit, t, np.inf)
    normals = np.where(hit[:, None], QUAD_NORMAL, 0.0)
    return w, solid_angles, points, distances, normals, hit


@pytest.mark.parametrize("texture", [constant_texture, varying_texture])
def test_quad_gradient_exact_on_area_samples(texture):
    """Fed the area quadrature's own nodes (smooth in direction), the formula matches to FD accuracy."""
    lmax = 4
    points, areas = quad_nodes(120)
    offset = points - QUAD_PROBE
    r = np.linalg.norm(offset, axis=1)
    w = offset / r[:, None]
    solid_angles = areas * np.abs(w @ QUAD_NORMAL) / r**2
    gradient = analytic_gradient(w, solid_angles, texture(points), r, np.broadcast_to(QUAD_NORMAL, w.shape),
                                 lmax, grazing_cosine=1e-6)
    truth = quad_truth(texture, lmax)
    np.testing.assert_allclose(gradient, truth, rtol=0, atol=1e-7 * np.abs(truth).max())


@pytest.mark.parametrize("texture", [constant_texture, varying_texture])
def test_quad_gradient_from_capture_like_direction_grid(texture):
    """200 x 400 directions (80k rays): measured 1.0e-3 of the largest entry; the quad's edges dominate."""
    lmax = 2
    w, solid_angles, points, distances, normals, hit = quad_capture(200)
    radiance = np.where(hit[:, None], texture(points), SKY)
    gradient = analytic_gradient(w, solid_angles, radiance, distances, normals, lmax)
    truth = quad_truth(texture, lmax)
    scale = np.abs(truth).max()
    error = np.abs(gradient - truth).max()
    assert error < 3e-3 * scale

    # Each of the two terms matters far beyond that error: drop one and the test would fail.
    weighted = (solid_angles / distances)[:, None] * radiance
    direction_part = -np.einsum("pka,pc->akc", sh.evaluate_gradient(w, lmax), weighted)
    assert np.abs(direction_part).max() > 0.2 * scale
    facing_the_probe = analytic_gradient(w, solid_angles, radiance, distances, None, lmax)
    assert np.abs(facing_the_probe - truth).max() > 30 * error


def test_none_normals_mean_surfaces_facing_the_probe_and_orientation_is_irrelevant():
    rng = np.random.default_rng(5)
    w = rng.normal(size=(50, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    args = (w, rng.uniform(0.01, 0.1, 50), rng.uniform(0, 2, (50, 3)), rng.uniform(0.5, 3, 50))
    facing = analytic_gradient(*args, -w, 3)
    np.testing.assert_allclose(analytic_gradient(*args, None, 3), facing, rtol=0, atol=1e-14)
    normals = rng.normal(size=(50, 3))
    np.testing.assert_allclose(analytic_gradient(*args, normals, 3), analytic_gradient(*args, -normals, 3),
                               rtol=0, atol=1e-14)


def test_rays_to_infinity_contribute_nothing():
    w = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    gradient = analytic_gradient(w, [0.5, 0.5], [[3.0], [1.0]], [np.inf, np.inf], np.zeros((2, 3)), 2)
    np.testing.assert_array_equal(gradient, 0.0)


def test_probe_batches_broadcast_against_a_shared_tile_layout():
    rng = np.random.default_rng(9)
    w = rng.normal(size=(30, 3))
    solid_angles = rng.uniform(0.1, 0.4, 30)
    radiance = rng.uniform(0, 1, (4, 30, 3))
    distances = rng.uniform(0.5, 2, (4, 30))
    distances[:, ::7] = np.inf
    normals = rng.normal(size=(4, 30, 3))
    batched = analytic_gradient(w, solid_angles, radiance, distances, normals, 2)
    assert batched.shape == (4, 3, 9, 3)
    for probe in range(4):
        single = analytic_gradient(w, solid_angles, radiance[probe], distances[probe], normals[probe], 2)
        np.testing.assert_allclose(batched[probe], single, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("name,change", [
    ("radiance", lambda a: a.update(radiance=[[np.nan], [1.0]])),
    ("distances", lambda a: a.update(distances=[0.0, 1.0])),
    ("distances", lambda a: a.update(distances=[np.nan, 1.0])),
    ("solid_angles", lambda a: a.update(solid_angles=[np.inf, 1.0])),
    ("normals", lambda a: a.update(normals=[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])),
    ("directions", lambda a: a.update(directions=[[np.nan, 0.0, 1.0], [0.0, 0.0, 1.0]])),
])
def test_bad_capture_input_names_the_argument(name, change):
    args = dict(directions=[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], solid_angles=[0.1, 0.1], radiance=[[1.0], [1.0]],
                distances=[1.0, 2.0], normals=[[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], lmax=2)
    change(args)
    with pytest.raises(ValueError, match=name):
        analytic_gradient(**args)


# --- finite differences -------------------------------------------------------------------------

def test_finite_difference_gradient_is_exact_for_a_quadratic_field():
    rng = np.random.default_rng(2)
    offset, linear, quadratic = rng.normal(size=(9, 3)), rng.normal(size=(3, 9, 3)), rng.normal(size=(3, 3, 9, 3))

    def field(x):
        return offset + np.einsum("a,akc->kc", x, linear) + np.einsum("a,b,abkc->kc", x, x, quadratic)

    x, step = np.array([0.3, -1.2, 0.7]), 0.25
    plus = np.stack([field(x + step * e) for e in np.eye(3)])
    minus = np.stack([field(x - step * e) for e in np.eye(3)])
    expected = linear + np.einsum("b,abkc->akc", x, quadratic) + np.einsum("a,abkc->bkc", x, quadratic)
    np.testing.assert_allclose(finite_difference_gradient(plus, minus, step), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("plus,minus,step,name", [
    (np.zeros((3, 4, 3)), np.zeros((3, 4, 3)), 0.0, "step"),
    (np.zeros((3, 4, 3)), np.zeros((3, 4, 1)), 0.1, "plus and minus"),
    (np.zeros((2, 4, 3)), np.zeros((2, 4, 3)), 0.1, "plus and minus"),
    (np.full((3, 4, 3), np.nan), np.zeros((3, 4, 3)), 0.1, "plus"),
])
def test_finite_difference_rejects_bad_input(plus, minus, step, name):
    with pytest.raises(ValueError, match=name):
        finite_difference_gradient(plus, minus, step)


# Slope limiter ---------------------------------------------------------------------------------------

# A rotated, non-uniformly scaled and sheared grid: the limiter works along grid axes, the gradients
# are in world axes.
WORLD_FROM_GRID = np.array([[0.5, 0.1, 0.0, -1.0],
                            [-0.2, 0.6, 0.05, 0.3],
                            [0.0, 0.1, 0.4, 2.0],
                            [0.0, 0.0, 0.0, 1.0]])


def _grid_points(resolution):
    indices = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1)
    return indices @ WORLD_FROM_GRID[:3, :3].T + WORLD_FROM_GRID[:3, 3]


def _sphere_field(points, lmax=2):
    """Coefficients (..., K, 2) and exact gradients (..., 3, K, 2) of a unit sphere light just beside the grid:
    steep (1/d^2) near it, far from linear over a cell."""
    centre = np.array([-1.6, 0.2, 1.9])
    value, slope = sh.sphere_light(centre, 0.3, points, lmax)
    return np.stack([value, 2.0 * value], axis=-1), np.stack([slope, 2.0 * slope], axis=-1)


def test_limiter_keeps_the_exact_gradient_of_a_linear_field():
    resolution = (4, 3, 5)
    points = _grid_points(resolution)
    rng = np.random.default_rng(3)
    slope = rng.normal(size=(3, 4, 2))  # d c[k, c] / d x_a, the same everywhere
    coefficients = np.einsum("...a,akc->...kc", points, slope) + rng.normal(size=(4, 2))
    gradients = np.broadcast_to(slope, resolution + slope.shape)
    limited = limit_gradients(coefficients, gradients, WORLD_FROM_GRID)
    assert np.array_equal(limited, gradients)  # within the bounds: the input's exact bits


def test_limited_taylor_step_of_a_cell_stays_between_the_neighbours():
    resolution = (5, 4, 4)
    coefficients, gradients = _sphere_field(_grid_points(resolution))
    limited = limit_gradients(coefficients, gradients, WORLD_FROM_GRID)
    grid_slopes = np.einsum("ba,...bkc->...akc", WORLD_FROM_GRID[:3, :3], limited)
    raw_slopes = np.einsum("ba,...bkc->...akc", WORLD_FROM_GRID[:3, :3], gradients)
    clipped = 0
    for axis in range(3):
        for side in (1, -1):
            here = [slice(None)] * 3
            there = [slice(None)] * 3
            here[axis], there[axis] = (slice(0, -1), slice(1, None)) if side == 1 else (slice(1, None), slice(0, -1))
            c, neighbour = coefficients[tuple(here)], coefficients[tuple(there)]
            step = side * grid_slopes[tuple(here)][:, :, :, axis] / SLOPE_BOUND  # a 1 / bound cell step
            low, high = np.minimum(c, neighbour), np.maximum(c, neighbour)
            slack = 1e-4 * np.max(np.abs(grid_slopes[tuple(here)]), axis=3) + 1e-12
            assert np.all(c + step >= low - slack) and np.all(c + step <= high + slack)
            clipped += np.count_nonzero(np.abs(raw_slopes[tuple(here)][:, :, :, axis] / SLOPE_BOUND)
                                        > np.abs(neighbour - c) + slack)
    assert clipped > 100  # the field is steep enough that the raw gradients overshoot


def test_limiter_zeroes_an_extremum_and_keeps_an_axis_without_neighbours():
    # Three probes along x with a peak in the middle; y and z have one probe each.
    coefficients = np.array([1.0, 3.0, 2.0]).reshape(3, 1, 1, 1, 1)
    gradients = np.zeros((3, 1, 1, 3, 1, 1))
    gradients[:, 0, 0, 0, 0, 0] = [5.0, 4.0, -0.5]  # d/dx: too steep, at the peak, within bounds
    gradients[:, 0, 0, 1, 0, 0] = 7.0  # d/dy: no neighbours along y
    limited = limit_gradients(coefficients, gradients, np.diag([2.0, 1.0, 1.0, 1.0]))
    assert SLOPE_BOUND == 2.0  # the half steps of ProbeVolume.sample
    # Grid slope = 2 * d/dx: probe 0 is clipped to twice its difference 2, the peak to 0, probe 2 keeps -1.
    assert np.allclose(limited[:, 0, 0, 0, 0, 0], [2.0, 0.0, -0.5])
    assert np.array_equal(limited[:, 0, 0, 1, 0, 0], np.full(3, 7.0))
    # An unusable neighbour bounds nothing: with probe 1 unusable the ends have no neighbour.
    unusable = limit_gradients(coefficients, gradients, np.diag([2.0, 1.0, 1.0, 1.0]),
                               usable=np.array([True, False, True]).reshape(3, 1, 1))
    assert np.allclose(unusable[:, 0, 0, 0, 0, 0], [5.0, 0.0, -0.5])


def test_neighbour_step_keeps_only_measured_gradients_and_are_idempotent_in_float32():
    resolution = (4, 3, 3)
    coefficients, gradients = _sphere_field(_grid_points(resolution))
    state = np.full(resolution, validity.VALID)
    state[1, 1, 1], state[2, 1, 1], state[3, 2, 2] = validity.RELOCATED, validity.DILATED, validity.INVALID
    coefficients, gradients = coefficients.astype(np.float32), gradients.astype(np.float32)
    once = neighbour_limited_gradients(coefficients, gradients, WORLD_FROM_GRID, state).astype(np.float32)
    assert not np.any(once[state != validity.VALID])
    twice = neighbour_limited_gradients(coefficients, once, WORLD_FROM_GRID, state).astype(np.float32)
    assert np.array_equal(once, twice)


def _sphere_sampling_errors(resolution, coefficients, fields):
    """Relative errors of ProbeVolume.sample against the closed-form sphere light at 400 points inside the
    lattice, per gradient field in ``fields`` (None: the coefficients alone)."""
    rng = np.random.default_rng(5)
    grid = rng.uniform(0.0, np.array(resolution) - 1.0, size=(400, 3))
    points = grid @ WORLD_FROM_GRID[:3, :3].T + WORLD_FROM_GRID[:3, 3]
    truth, _ = _sphere_field(points)
    errors = []
    for field in fields:
        gradients = None if field is None else np.concatenate([field, field[..., :1]], -1)
        volume = ProbeVolume(resolution, WORLD_FROM_GRID, 2, np.concatenate([coefficients, coefficients[..., :1]], -1),
                             gradients=gradients)
        sampled = volume.sample(points)[..., :2]
        errors.append(np.linalg.norm(sampled - truth, axis=(1, 2)) / np.linalg.norm(truth, axis=(1, 2)))
    return errors


def test_exact_gradients_beat_the_plain_blend_on_a_steep_field():
    # The half-step blend cancels the interpolation's second-order error (docs/gradients.md). Measured median
    # 0.27% against 2.5% for the coefficients alone; whole steps gave 2.6%, no better than none.
    resolution = (5, 4, 4)
    coefficients, gradients = _sphere_field(_grid_points(resolution))
    plain, exact = _sphere_sampling_errors(resolution, coefficients, [None, gradients])
    assert np.median(exact) < 0.2 * np.median(plain), (np.median(exact), np.median(plain))
    assert np.percentile(exact, 95) < 0.3 * np.percentile(plain, 95)


def test_limited_gradients_cut_the_overshoot_of_too_steep_gradients():
    # Gradients three times too steep, as measured next to geometry (docs/gradients.md), overshoot over a half
    # cell; the limiter cuts the worst of it. Measured p95 18% raw, 7.2% limited.
    resolution = (5, 4, 4)
    coefficients, gradients = _sphere_field(_grid_points(resolution))
    steep = 3.0 * gradients
    raw, capped = _sphere_sampling_errors(resolution, coefficients,
                                          [steep, limit_gradients(coefficients, steep, WORLD_FROM_GRID)])
    assert np.percentile(capped, 95) < 0.6 * np.percentile(raw, 95), (np.percentile(capped, 95), np.percentile(raw, 95))


@pytest.mark.parametrize("change, name", [
    ({"gradients": np.zeros((2, 1, 1, 3, 4, 2))}, "gradients"),
    ({"world_from_grid": np.eye(2)}, "world_from_grid"),
    ({"usable": np.ones((2, 1, 1), dtype=int)}, "usable"),
    ({"bound": 0.0}, "bound"),
])
def test_limiter_rejects_bad_input(change, name):
    arguments = {"coefficients": np.zeros((2, 1, 1, 1, 2)), "gradients": np.zeros((2, 1, 1, 3, 1, 2)),
                 "world_from_grid": np.eye(4), "usable": None, "bound": 1.0}
    arguments.update(change)
    with pytest.raises(ValueError, match=name):
        limit_gradients(**arguments)
