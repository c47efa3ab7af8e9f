"""SH rotation: against evaluation at rotated directions, group identities and edge cases."""

import numpy as np
import pytest

from sh_probes_addon import sh
from sh_probes_addon.sh import rotation as rotation_module

BAND1_SCALE = np.sqrt(3.0 / (4.0 * np.pi))


def axis_rotation(axis, angle):
    """Right-handed rotation by ``angle`` about coordinate axis 0, 1 or 2."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    matrix = np.eye(3)
    matrix[i, i], matrix[i, j], matrix[j, i], matrix[j, j] = c, -s, s, c
    return matrix


def euler_zyz(alpha, beta, gamma):
    return axis_rotation(2, alpha) @ axis_rotation(1, beta) @ axis_rotation(2, gamma)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.sign(np.linalg.det(q))


def random_directions(rng, count):
    d = rng.normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def named_rotations(rng):
    cases = {
        "identity": np.eye(3),
        "euler beta=0": euler_zyz(0.7, 0.0, -1.9),
        "euler beta=pi": euler_zyz(0.7, np.pi, -1.9),
        "euler beta=pi alpha=gamma=0": euler_zyz(0.0, np.pi, 0.0),
        "half turn x": axis_rotation(0, np.pi),
        "half turn y": axis_rotation(1, np.pi),
        "half turn z": axis_rotation(2, np.pi),
        "tiny angle": axis_rotation(0, 1e-9) @ axis_rotation(2, 3e-10),
    }
    for k in range(4):
        cases[f"random {k}"] = random_rotation(rng)
    return cases


@pytest.mark.parametrize("lmax", [0, 1, 2, 3, 4, 8, 16])
def test_rotate_matches_evaluation_at_rotated_directions(rng, lmax):
    directions = random_directions(rng, 300)
    basis = sh.evaluate(directions, lmax)
    for name, R in named_rotations(rng).items():
        coeffs = rng.normal(size=(lmax + 1) ** 2)
        expected = sh.evaluate(directions @ R, lmax) @ coeffs  # rows of directions @ R are R^T w
        got = basis @ sh.rotate(coeffs, R)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10, err_msg=name)


def test_recurrence_reproduces_explicit_band2(rng):
    # The Ivanic-Ruedenberg step from band 1 must give the independently built band 2.
    for R in named_rotations(rng).values():
        blocks = sh.rotation_blocks(2, R)
        from_recurrence = rotation_module.recurrence_block(blocks[1], blocks[1], 2)
        np.testing.assert_allclose(from_recurrence, blocks[2], rtol=0, atol=1e-14)


@pytest.mark.parametrize("lmax", [3, 16])
def test_composition(rng, lmax):
    for _ in range(3):
        R1, R2 = random_rotation(rng), random_rotation(rng)
        product = sh.rotation_matrix(lmax, R1) @ sh.rotation_matrix(lmax, R2)
        np.testing.assert_allclose(sh.rotation_matrix(lmax, R1 @ R2), product, rtol=0, atol=1e-10)
    gimbal = euler_zyz(0.3, np.pi, 1.1)
    np.testing.assert_allclose(
        sh.rotation_matrix(lmax, gimbal),
        sh.rotation_matrix(lmax, axis_rotation(2, 0.3))
        @ sh.rotation_matrix(lmax, axis_rotation(1, np.pi))
        @ sh.rotation_matrix(lmax, axis_rotation(2, 1.1)),
        rtol=0, atol=1e-10)


@pytest.mark.parametrize("lmax, tolerance", [(16, 1e-12), (32, 1e-9)])
def test_every_band_block_is_orthogonal(rng, lmax, tolerance):
    for name, R in named_rotations(rng).items():
        blocks = sh.rotation_blocks(lmax, R)
        assert [b.shape for b in blocks] == [(2 * l + 1, 2 * l + 1) for l in range(lmax + 1)]
        for l, block in enumerate(blocks):
            error = np.max(np.abs(block @ block.T - np.eye(2 * l + 1)))
            assert error < tolerance, f"{name}, band {l}: {error:.3g}"


def test_lmax32_still_rotates_functions(rng):
    directions = random_directions(rng, 100)
    R = random_rotation(rng)
    coeffs = rng.normal(size=33 ** 2) / 33.0
    expected = sh.evaluate(directions @ R, 32) @ coeffs
    got = sh.evaluate(directions, 32) @ sh.rotate(coeffs, R)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)


def test_rotation_matrix_is_block_diagonal_of_blocks(rng):
    R = random_rotation(rng)
    matrix = sh.rotation_matrix(5, R)
    assert matrix.shape == (36, 36)
    expected = np.zeros((36, 36))
    for l, block in enumerate(sh.rotation_blocks(5, R)):
        expected[l * l:(l + 1) ** 2, l * l:(l + 1) ** 2] = block
    np.testing.assert_array_equal(matrix, expected)
    coeffs = rng.normal(size=(36, 3))
    np.testing.assert_allclose(sh.rotate(coeffs, R), matrix @ coeffs, rtol=0, atol=1e-13)


def test_rotating_a_zonal_vector_equals_rotate_zonal(rng):
    zonal = rng.normal(size=(7, 3))
    about_z = sh.rotate_zonal(zonal, [0.0, 0.0, 1.0])
    for name, R in named_rotations(rng).items():
        expected = sh.rotate_zonal(zonal, R[:, 2])
        np.testing.assert_allclose(sh.rotate(about_z, R), expected, rtol=0, atol=1e-12,
                                   err_msg=name)


@pytest.mark.parametrize("axis, source, target", [(2, 0, 1), (0, 1, 2), (1, 2, 0)])
def test_band1_quarter_turn_carries_each_axis(axis, source, target):
    # A quarter turn about Z takes +X to +Y (and cyclically): the directional function follows.
    start, end = np.zeros(3), np.zeros(3)
    start[source], end[target] = 1.0, 1.0
    dirac = sh.evaluate(start, 1)
    rotated = sh.rotate(dirac, axis_rotation(axis, np.pi / 2))
    np.testing.assert_allclose(rotated, sh.evaluate(end, 1), rtol=0, atol=1e-15)
    band1 = {0: 3, 1: 1, 2: 2}  # flat index of the band-1 coefficient reading each axis
    assert rotated[band1[target]] == pytest.approx(BAND1_SCALE, abs=1e-15)
    assert abs(rotated[band1[source]]) < 1e-15


def test_band_norms_preserved_and_inverse_round_trips(rng):
    lmax = 12
    coeffs = rng.normal(size=((lmax + 1) ** 2, 3))
    l, _ = sh.degree_order(lmax)
    for name, R in named_rotations(rng).items():
        rotated = sh.rotate(coeffs, R)
        for band in range(lmax + 1):
            np.testing.assert_allclose(np.linalg.norm(rotated[l == band], axis=0),
                                       np.linalg.norm(coeffs[l == band], axis=0),
                                       rtol=1e-12, err_msg=f"{name}, band {band}")
        np.testing.assert_allclose(sh.rotate(rotated, R.T), coeffs, rtol=0, atol=1e-12,
                                   err_msg=name)


def test_rotate_shapes_and_axis(rng):
    R = random_rotation(rng)
    batch = rng.normal(size=(2, 4, 16, 3))
    rotated = sh.rotate(batch, R)
    assert rotated.shape == batch.shape and rotated.dtype == np.float64
    np.testing.assert_allclose(rotated[1, 2], sh.rotate(batch[1, 2], R), rtol=0, atol=1e-15)
    np.testing.assert_allclose(rotated[1, 2, :, 0], sh.rotate(batch[1, 2, :, 0], R),
                               rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="coeffs"):
        sh.rotate(np.zeros(15), R)
    with pytest.raises(ValueError, match="coeffs"):
        sh.rotate([np.nan, 0.0, 0.0, 0.0], R)


def test_float32_rotation_is_accepted_and_stays_orthogonal(rng):
    # Blender hands out float32 matrices, orthogonal only to ~1e-7.
    R = random_rotation(rng).astype(np.float32)
    assert np.max(np.abs(R.T.astype(np.float64) @ R - np.eye(3))) > 1e-9
    for l, block in enumerate(sh.rotation_blocks(16, R)):
        assert np.max(np.abs(block @ block.T - np.eye(2 * l + 1))) < 1e-12
    np.testing.assert_allclose(sh.rotation_blocks(1, R)[1], R[np.ix_([1, 2, 0], [1, 2, 0])],
                               rtol=0, atol=1e-6)


@pytest.mark.parametrize("bad", [
    np.full((3, 3), np.nan),
    np.diag([1.0, 1.0, np.inf]),
    np.eye(3) * 1.01,
    np.eye(3) + 1e-4 * np.triu(np.ones((3, 3)), 1),
    np.diag([1.0, 1.0, -1.0]),
    -np.eye(3),
    np.eye(2),
    np.zeros(9),
])
def test_invalid_rotation_raises_naming_R(bad):
    with pytest.raises(ValueError, match=r"\bR\b"):
        sh.rotation_matrix(3, bad)
    with pytest.raises(ValueError, match=r"\bR\b"):
        sh.rotate(np.zeros(16), bad)


def test_invalid_lmax_raises():
    with pytest.raises(ValueError, match="lmax"):
        sh.rotation_matrix(-1, np.eye(3))
    with pytest.raises(ValueError, match="lmax"):
        sh.rotation_blocks(2.5, np.eye(3))


def check_minimal_rotation(a, b, R):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    np.testing.assert_allclose(R @ a, b, rtol=0, atol=4e-15)
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=4e-15)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=4e-15)
    # Minimal: the angle between a and b, about an axis orthogonal to both.
    cosine = np.clip(a @ b, -1.0, 1.0)
    assert np.trace(R) == pytest.approx(1.0 + 2.0 * cosine, abs=1e-14)
    normal = np.cross(a, b)
    np.testing.assert_allclose(R @ normal, normal, rtol=0, atol=4e-15)


def test_rotation_between_random_pairs(rng):
    for a, b in zip(random_directions(rng, 50), random_directions(rng, 50)):
        check_minimal_rotation(a, b, sh.rotation_between(a * 3.0, b * 0.5))


def test_rotation_between_near_limits(rng):
    for a in list(np.eye(3)) + list(-np.eye(3)) + list(random_directions(rng, 10)):
        perpendicular = np.cross(a, random_directions(rng, 1)[0])
        perpendicular /= np.linalg.norm(perpendicular)
        for epsilon in (1e-4, 1e-9, 1e-13):
            near = a * np.sqrt(1.0 - epsilon ** 2) + epsilon * perpendicular
            check_minimal_rotation(a, near, sh.rotation_between(a, near))
            check_minimal_rotation(a, -near, sh.rotation_between(a, -near))
    # Antiparallel up to rounding noise: still a rotation taking a to b.
    for a in random_directions(rng, 300):
        b = -a + rng.normal(size=3) * 10.0 ** rng.uniform(-18.0, -14.0)
        R = sh.rotation_between(a, b)
        np.testing.assert_allclose(R @ a, b / np.linalg.norm(b), rtol=0, atol=4e-15)
        np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=4e-15)


def test_rotation_between_equal_and_opposite(rng):
    for a in list(np.eye(3)) + list(-np.eye(3)) + list(random_directions(rng, 10)):
        same = sh.rotation_between(a, a)
        np.testing.assert_allclose(same, np.eye(3), rtol=0, atol=1e-15)
        opposite = sh.rotation_between(a, -a)
        np.testing.assert_allclose(opposite @ a, -a, rtol=0, atol=1e-15)
        np.testing.assert_allclose(opposite @ opposite, np.eye(3), rtol=0, atol=1e-15)
        assert np.linalg.det(opposite) == pytest.approx(1.0, abs=1e-15)
        assert np.trace(opposite) == pytest.approx(-1.0, abs=1e-15)
    np.testing.assert_array_equal(sh.rotation_between([0, 0, 1], [0, 0, 1]), np.eye(3))


def test_rotation_between_orients_a_zonal_light(rng):
    zonal = rng.normal(size=5)
    axis = random_directions(rng, 1)[0]
    R = sh.rotation_between([0.0, 0.0, 1.0], axis)
    np.testing.assert_allclose(sh.rotate(sh.rotate_zonal(zonal, [0.0, 0.0, 1.0]), R),
                               sh.rotate_zonal(zonal, axis), rtol=0, atol=1e-13)


def test_rotation_between_rejects_bad_vectors():
    with pytest.raises(ValueError, match=r"\ba\b"):
        sh.rotation_between([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"\bb\b"):
        sh.rotation_between([0.0, 0.0, 1.0], [np.nan, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"\ba\b"):
        sh.rotation_between(np.ones((2, 3)), [0.0, 0.0, 1.0])
