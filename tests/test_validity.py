"""Validity classification, dilation, probe states and relocation on small synthetic grids."""

import numpy as np
import pytest

from sh_probes_addon import validity
from sh_probes_addon.validity import dilate, invalid_mask, probe_states, relocation_offsets


def random_grid(shape=(5, 4, 3), k=4, c=3, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=shape + (k, c)).astype(np.float32),
            rng.normal(size=shape + (3, k, c)).astype(np.float32))


def test_invalid_mask_is_strictly_over_the_threshold():
    fraction = np.array([0.0, 0.25, 0.2500001, 1.0]).reshape(1, 1, 4)
    np.testing.assert_array_equal(invalid_mask(fraction, 0.25), [[[False, False, True, True]]])


@pytest.mark.parametrize("fraction,threshold,name", [
    (np.full((2, 2, 2), np.nan), 0.25, "backface_fraction"),
    (np.zeros((2, 2, 2)), 1.5, "threshold"),
])
def test_invalid_mask_rejects_bad_input(fraction, threshold, name):
    with pytest.raises(ValueError, match=name):
        invalid_mask(fraction, threshold)


def test_all_valid_grid_is_unchanged():
    coefficients, gradients = random_grid()
    valid = np.ones(coefficients.shape[:3], dtype=bool)
    out, out_gradients, filled = dilate(coefficients, valid, 3, gradients)
    np.testing.assert_array_equal(out, coefficients)
    np.testing.assert_array_equal(out_gradients, gradients)
    assert out.dtype == np.float32 and out_gradients.dtype == np.float32
    assert not filled.any()
    np.testing.assert_array_equal(probe_states(valid, dilated=filled), 0)


def test_single_invalid_probe_gets_its_face_neighbours_average():
    coefficients, gradients = random_grid()
    valid = np.ones(coefficients.shape[:3], dtype=bool)
    valid[2, 1, 1] = False
    before = coefficients.copy()
    out, out_gradients, filled = dilate(coefficients, valid, 2, gradients)
    neighbours = [(1, 1, 1), (3, 1, 1), (2, 0, 1), (2, 2, 1), (2, 1, 0), (2, 1, 2)]
    expected = np.mean([coefficients[n].astype(np.float64) for n in neighbours], axis=0)
    expected_gradient = np.mean([gradients[n].astype(np.float64) for n in neighbours], axis=0)
    np.testing.assert_allclose(out[2, 1, 1], expected, rtol=1e-6, atol=1e-6)
    # Gradients are filled with the same weights as the coefficients.
    np.testing.assert_allclose(out_gradients[2, 1, 1], expected_gradient, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.delete(out.reshape(60, 4, 3), 2 * 12 + 1 * 3 + 1, axis=0),
                                  np.delete(before.reshape(60, 4, 3), 2 * 12 + 4, axis=0))
    np.testing.assert_array_equal(coefficients, before)  # inputs untouched
    assert filled.sum() == 1 and filled[2, 1, 1]


def test_corner_probe_uses_distance_weights_when_only_diagonals_are_valid():
    """Face neighbours invalid too: the search grows to radius 2, weights 1/d^2 over every valid probe within 2."""
    coefficients = np.zeros((3, 3, 3, 1, 1))
    valid = np.zeros((3, 3, 3), dtype=bool)
    valid[1, 1, 0] = True  # distance sqrt(2) from the corner (0, 0, 0)
    valid[2, 0, 0] = True  # distance 2
    coefficients[1, 1, 0] = 1.0
    coefficients[2, 0, 0] = 4.0
    out, _, filled = dilate(coefficients, valid, 2)
    expected = (1.0 / 2.0 * 1.0 + 1.0 / 4.0 * 4.0) / (1.0 / 2.0 + 1.0 / 4.0)
    assert out[0, 0, 0, 0, 0] == pytest.approx(expected, rel=1e-14)
    assert filled[0, 0, 0]


def test_radius_limits_the_search():
    coefficients = np.zeros((6, 1, 1, 1, 1))
    coefficients[0] = 5.0
    valid = np.zeros((6, 1, 1), dtype=bool)
    valid[0] = True
    out, _, filled = dilate(coefficients, valid, 3)
    np.testing.assert_array_equal(filled[:, 0, 0], [False, True, True, True, False, False])
    np.testing.assert_allclose(out[1:4, 0, 0, 0, 0], 5.0, rtol=1e-15)
    np.testing.assert_array_equal(out[4:, 0, 0, 0, 0], 0.0)  # beyond the radius: values kept
    _, _, nothing = dilate(coefficients, valid, 0)
    assert not nothing.any()


def test_isolated_invalid_region_beyond_radius_stays_invalid():
    coefficients, gradients = random_grid(shape=(7, 7, 7), k=1, c=1)
    valid = np.ones((7, 7, 7), dtype=bool)
    valid[1:6, 1:6, 1:6] = False  # a 5^3 block: its centre is 3 steps from the nearest valid probe
    out, out_gradients, filled = dilate(coefficients, valid, 2, gradients)
    states = probe_states(valid, dilated=filled)
    assert states[3, 3, 3] == validity.INVALID and not filled[3, 3, 3]
    assert states[1, 3, 3] == validity.DILATED and states[2, 3, 3] == validity.DILATED
    assert states[0, 3, 3] == validity.VALID
    np.testing.assert_array_equal(out[3, 3, 3], coefficients[3, 3, 3])
    np.testing.assert_array_equal(out_gradients[3, 3, 3], gradients[3, 3, 3])
    assert set(np.unique(states)) == {0, 2, 3}


def test_values_come_only_from_originally_valid_probes():
    """A chain of invalid probes does not relay values: the probe at distance 2 averages valid ones only."""
    coefficients = np.zeros((3, 1, 1, 1, 1))
    coefficients[0] = 2.0
    coefficients[1] = 100.0  # invalid: its capture is garbage and must not leak
    valid = np.array([True, False, False]).reshape(3, 1, 1)
    out, _, _ = dilate(coefficients, valid, 2)
    np.testing.assert_allclose(out[:, 0, 0, 0, 0], [2.0, 2.0, 2.0], rtol=1e-15)


def test_probe_states_codes():
    valid = np.array([True, True, False, False]).reshape(1, 1, 4)
    relocated = np.array([False, True, True, False]).reshape(1, 1, 4)
    dilated = np.array([False, False, True, False]).reshape(1, 1, 4)
    states = probe_states(valid, relocated, dilated)
    assert states.dtype == np.uint8
    np.testing.assert_array_equal(states, [[[0, 1, 2, 3]]])


@pytest.mark.parametrize("call,name", [
    (lambda c, v: dilate(c, v.astype(int), 1), "valid"),
    (lambda c, v: dilate(c[:2], v, 1), "coefficients"),
    (lambda c, v: dilate(c, v, 1.5), "radius"),
    (lambda c, v: dilate(c, v, 1, gradients=np.zeros(c.shape)), "gradients"),
    (lambda c, v: dilate(np.full(c.shape, np.inf), v, 1), "coefficients"),
])
def test_dilate_rejects_bad_input(call, name):
    coefficients, _ = random_grid(shape=(3, 3, 3))
    with pytest.raises(ValueError, match=name):
        call(coefficients, np.ones((3, 3, 3), dtype=bool))


# --- relocation --------------------------------------------------------------------------------

def sphere_directions(count=400):
    """Fibonacci directions: a capture's ray set."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5.0**0.5) * i
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def slab_capture(w, depth, thickness):
    """A probe inside a slab |z - z0| < thickness/2, ``depth`` below its top face: every ray hits a back face."""
    up = w[:, 2] > 0
    with np.errstate(divide="ignore"):
        distances = np.where(up, depth / w[:, 2], (thickness - depth) / -w[:, 2])
    distances = np.where(w[:, 2] == 0, np.inf, distances)
    return np.isfinite(distances), distances


def test_relocation_moves_a_probe_out_through_the_nearest_face():
    w = sphere_directions()
    backface, distances = slab_capture(w, depth=0.03, thickness=0.2)
    offset = relocation_offsets(w, backface, distances, cell_size=1.0)
    assert offset.shape == (3,)
    # Out through the top face (0.03 away), past it by the margin, and no further than half a cell.
    assert 0.03 < offset[2] <= 0.5 and offset[2] == pytest.approx(0.03 + 0.05, abs=0.01)
    assert np.hypot(offset[0], offset[1]) < 0.01


def test_relocation_leaves_free_and_unreachable_probes_in_place():
    w = sphere_directions()
    free_backface = np.zeros(len(w), dtype=bool)
    free_distances = np.full(len(w), np.inf)
    deep_backface, deep_distances = slab_capture(w, depth=0.9, thickness=2.0)  # 0.9 m > half a cell
    offsets = relocation_offsets(w, np.stack([free_backface, deep_backface]),
                                 np.stack([free_distances, deep_distances]), cell_size=1.0)
    np.testing.assert_array_equal(offsets, 0.0)


def test_relocation_batches_over_a_grid_with_shared_directions():
    w = sphere_directions(200)
    backface, distances = slab_capture(w, depth=0.1, thickness=0.3)
    grid_backface = np.broadcast_to(backface, (2, 3, 1, 200))
    grid_distances = np.broadcast_to(distances, (2, 3, 1, 200))
    offsets = relocation_offsets(w, grid_backface, grid_distances, cell_size=0.5)
    assert offsets.shape == (2, 3, 1, 3)
    np.testing.assert_allclose(offsets, np.broadcast_to(relocation_offsets(w, backface, distances, 0.5), offsets.shape))
    assert offsets[0, 0, 0, 2] == pytest.approx(0.1 + 0.025, abs=0.01)


@pytest.mark.parametrize("kwargs,name", [
    (dict(cell_size=0.0), "cell_size"),
    (dict(distances=np.full(10, np.nan)), "distances"),
    (dict(backface=np.zeros(9, dtype=bool)), "backface and distances"),
    (dict(directions=np.zeros((10, 3))), "directions"),
])
def test_relocation_rejects_bad_input(kwargs, name):
    args = dict(directions=sphere_directions(10), backface=np.ones(10, dtype=bool), distances=np.ones(10),
                cell_size=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        relocation_offsets(**args)


# Side factors of relocated probes ----------------------------------------------------------------

SHEARED = np.array([[0.5, 0.1, 0.0, -1.0], [0.0, 0.7, 0.2, 2.0], [0.1, 0.0, 0.9, 0.5], [0.0, 0.0, 0.0, 1.0]])


def _factor_at(world_points, probe, move, shape=(3, 3, 3), world_from_grid=SHEARED):
    """Side factors of probe ``probe`` moved by ``move`` (world) at ``world_points`` (N, 3)."""
    relocation = np.zeros(shape + (3,))
    relocation[probe] = move
    covectors, offsets = validity.side_planes(relocation, world_from_grid)
    grid = (world_points - world_from_grid[:3, 3]) @ np.linalg.inv(world_from_grid[:3, :3]).T
    return validity.side_factors(grid, np.broadcast_to(covectors[probe], grid.shape),
                                 np.broadcast_to(offsets[probe], len(grid)))


def test_side_factor_ramps_from_the_grid_position_to_the_capture_position_along_the_move():
    """On a sheared grid: 0 (the floor) on the plane through the grid position across the move and behind it,
    (x - x_i) . d / |d|^2 between, 1 from the capture position's plane on; along the plane it is constant."""
    probe, move = (1, 2, 0), np.array([0.12, -0.3, 0.05])
    position = SHEARED[:3, :3] @ np.array(probe, dtype=float) + SHEARED[:3, 3]
    across = np.cross(move, [0.3, 0.7, -0.2])  # a direction in the planes
    points = position + np.array([t * move for t in (-1.0, -1e-9, 0.0, 0.25, 0.5, 0.999, 1.0, 3.0)])
    factors = _factor_at(points, probe, move)
    np.testing.assert_allclose(factors, [validity.SIDE_FACTOR_FLOOR] * 3 + [0.25, 0.5, 0.999, 1.0, 1.0],
                               rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(_factor_at(points + 5.0 * across, probe, move), factors, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("axis", range(3))
@pytest.mark.parametrize("sign", (1.0, -1.0))
def test_side_factor_follows_the_sign_of_the_move_on_each_axis(axis, sign):
    """On an axis-aligned grid a probe moved by +-0.2 along one axis lights the points 0.1 and 0.3 along the
    move (factors 0.5 and 1) and not the points 0.1 behind it."""
    world_from_grid = np.diag([0.8, 1.1, 0.9, 1.0])
    move = np.zeros(3)
    move[axis] = 0.2 * sign
    position = np.diag(world_from_grid)[:3] * 1.0
    step = np.sign(move)
    points = np.array([position + 0.5 * move, position + 1.5 * move, position - 0.5 * move])
    assert step @ (points[0] - position) > 0  # the first point lies the move's way
    np.testing.assert_allclose(_factor_at(points, (1, 1, 1), move, world_from_grid=world_from_grid),
                               [0.5, 1.0, validity.SIDE_FACTOR_FLOOR], rtol=0.0, atol=1e-12)


def test_probes_that_were_not_moved_have_factor_one_everywhere():
    relocation = np.zeros((2, 3, 2, 3))
    covectors, offsets = validity.side_planes(relocation, SHEARED)
    assert np.all(covectors == 0.0) and np.all(offsets == -1.0)
    grid = np.random.default_rng(0).uniform(-5.0, 5.0, (50, 3))
    np.testing.assert_array_equal(validity.side_factors(grid, np.zeros((50, 3)), np.full(50, -1.0)), 1.0)


def test_side_planes_reject_bad_input():
    with pytest.raises(ValueError, match="relocation must be"):
        validity.side_planes(np.zeros((2, 2, 3)), SHEARED)
    with pytest.raises(ValueError, match="relocation"):
        validity.side_planes(np.full((1, 1, 1, 3), np.nan), SHEARED)
