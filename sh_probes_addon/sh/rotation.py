"""Rotation of real SH coefficients (docs/conventions.md, "Rotation").

A 3x3 rotation R acts on a coefficient vector band by band: ``rotate(c, R)`` gives the
coefficients of g(w) = f(R^T w), the function carried along by R. Band 1 is R itself in the
(y, z, x) ordering of our basis, band 2 is an explicit quadratic-form construction and bands
from 3 up follow the Ivanic & Ruedenberg recurrences (1996, with the 1998 errata for V), which
hold unchanged for our basis without Condon-Shortley phase.
"""

import functools

import numpy as np

from .checks import band_limit, finite_array, unit_vectors

__all__ = ["rotation_blocks", "rotation_matrix", "rotate", "rotation_between"]

_ORTHOGONALITY_TOLERANCE = 1e-6

# Band 1 is proportional to (y, z, x): coefficient m = -1, 0, 1 reads axis 1, 2, 0.
_BAND1_AXES = np.array([1, 2, 0])

# Band 2 functions are w^T Q w with Q symmetric and traceless; these Q_m (m = -2..2) are
# orthonormal under the Frobenius product and proportional to xy, yz, 3z^2 - 1, xz, x^2 - y^2.
_BAND2_FORMS = np.zeros((5, 3, 3))
_BAND2_FORMS[0, 0, 1] = _BAND2_FORMS[0, 1, 0] = 1.0 / np.sqrt(2.0)
_BAND2_FORMS[1, 1, 2] = _BAND2_FORMS[1, 2, 1] = 1.0 / np.sqrt(2.0)
_BAND2_FORMS[2] = np.diag([-1.0, -1.0, 2.0]) / np.sqrt(6.0)
_BAND2_FORMS[3, 0, 2] = _BAND2_FORMS[3, 2, 0] = 1.0 / np.sqrt(2.0)
_BAND2_FORMS[4] = np.diag([1.0, -1.0, 0.0]) / np.sqrt(2.0)


def _checked_rotation(R):
    """Validate ``R`` and return its nearest rotation (the polar factor).

    Matrices within 1e-6 of orthogonal are accepted (float32 object matrices are); replacing
    them by the exact polar factor keeps every band block orthogonal to rounding.
    """
    matrix = finite_array("R", R)
    if matrix.shape != (3, 3):
        raise ValueError(f"R must be a 3x3 matrix, got shape {matrix.shape}")
    deviation = np.max(np.abs(matrix.T @ matrix - np.eye(3)))
    if deviation > _ORTHOGONALITY_TOLERANCE:
        raise ValueError(f"R is not orthogonal: max |R^T R - I| = {deviation:.3g}")
    determinant = np.linalg.det(matrix)
    if abs(determinant - 1.0) > _ORTHOGONALITY_TOLERANCE:
        raise ValueError(f"R must be a rotation (det +1), got det = {determinant:.6g}")
    u, _, vt = np.linalg.svd(matrix)
    return u @ vt


def _band2_block(R):
    """Band 2: M[a, b] = <Q_a, R Q_b R^T>, since f(R^T w) = sum_b c_b w^T (R Q_b R^T) w."""
    carried = R @ _BAND2_FORMS @ R.T
    return np.einsum("aij,bij->ab", _BAND2_FORMS, carried)


@functools.lru_cache(maxsize=None)
def _recurrence_tables(l):
    """Per-band constants of the Ivanic-Ruedenberg recurrence, flattened into gathers.

    Band l's block is sum_t coefficient_t * P[source_t][row_t, :], where P[i] (i = -1, 0, 1
    stored at 0, 1, 2) is the (2l-1, 2l+1) array of the paper's functions P^i_{a, m'}. Each
    term's coefficient folds u, v, w with the row factors of U, V and W.
    Returns (sources, rows, coefficients): tuples of 5 ints, 5 (2l+1,) index arrays and 5
    (2l+1, 2l+1) arrays.
    """
    m = np.arange(-l, l + 1)
    m_col = m[:, None].astype(np.float64)
    m_prime = m[None, :].astype(np.float64)
    abs_m = np.abs(m_col)
    is_zero = (m_col == 0.0).astype(np.float64)
    denominator = np.where(np.abs(m_prime) == l, 2.0 * l * (2.0 * l - 1.0),
                           (l + m_prime) * (l - m_prime))
    u = np.sqrt((l + m_col) * (l - m_col) / denominator)
    v = 0.5 * np.sqrt((1.0 + is_zero) * (l + abs_m - 1.0) * (l + abs_m) / denominator)
    v = v * (1.0 - 2.0 * is_zero)
    w = -0.5 * np.sqrt(np.maximum((l - abs_m - 1.0) * (l - abs_m), 0.0) / denominator)
    w = w * (1.0 - is_zero)

    one = (np.abs(m) == 1).astype(np.float64)
    positive, negative = m > 0, m < 0
    # V = alpha P^1[a1] + beta P^-1[a2], the 1998 errata's form (the defaults are m = 0).
    a1 = np.select([positive, negative], [m - 1, m + 1], 1)
    alpha = np.select([positive, negative], [np.sqrt(1.0 + one), 1.0 - one], 1.0)
    a2 = np.select([positive, negative], [1 - m, -m - 1], -1)
    beta = np.select([positive, negative], [-(1.0 - one), np.sqrt(1.0 + one)], 1.0)
    # W = P^1[b1] + gamma P^-1[b2]; its coefficient w vanishes for m = 0 and |m| >= l - 1,
    # where the rows fall outside band l - 1 and are clipped to any valid row.
    b1 = np.where(positive, m + 1, m - 1)
    b2 = np.where(positive, -m - 1, 1 - m)
    gamma = np.where(positive, 1.0, -1.0)

    def row(a):
        return np.clip(a, -(l - 1), l - 1) + (l - 1)

    sources = (1, 2, 0, 2, 0)
    rows = (row(m), row(a1), row(a2), row(b1), row(b2))
    coefficients = (u, v * alpha[:, None], v * beta[:, None], w, w * gamma[:, None])
    for array in rows + coefficients:
        array.setflags(write=False)
    return sources, rows, coefficients


def recurrence_block(band1, previous, l):
    """Band ``l`` (>= 2) from band 1 and band l - 1 by the Ivanic-Ruedenberg recurrence."""
    # P[i][a, m'] for |m'| < l is R1[i, 0] * previous[a, m']; the two edge columns mix the
    # first and last columns of the previous band with R1[i, +1] and R1[i, -1].
    first, last = previous[:, 0], previous[:, -1]
    p = np.empty((3, 2 * l - 1, 2 * l + 1))
    p[:, :, 1:-1] = band1[:, 1, None, None] * previous
    p[:, :, -1] = band1[:, 2, None] * last - band1[:, 0, None] * first
    p[:, :, 0] = band1[:, 2, None] * first + band1[:, 0, None] * last
    sources, rows, coefficients = _recurrence_tables(l)
    block = np.zeros((2 * l + 1, 2 * l + 1))
    for source, row, coefficient in zip(sources, rows, coefficients):
        block += coefficient * p[source][row]
    return block


def rotation_blocks(lmax, R):
    """Per-band rotation blocks for the 3x3 rotation ``R``.

    Returns a list of lmax + 1 float64 arrays, block l of shape (2l+1, 2l+1) acting on the
    coefficients l^2 .. (l+1)^2 - 1, so that block_l @ c_l are the band-l coefficients of
    f(R^T w). ``R`` must be finite and orthogonal with det +1 within 1e-6 (else ValueError).
    """
    lmax = band_limit("lmax", lmax)
    rotation = _checked_rotation(R)
    blocks = [np.ones((1, 1))]
    if lmax >= 1:
        blocks.append(rotation[np.ix_(_BAND1_AXES, _BAND1_AXES)])
    if lmax >= 2:
        blocks.append(_band2_block(rotation))
    for l in range(3, lmax + 1):
        blocks.append(recurrence_block(blocks[1], blocks[-1], l))
    return blocks


def rotation_matrix(lmax, R):
    """Block-diagonal SH rotation matrix ((lmax+1)^2, (lmax+1)^2) float64 for the rotation ``R``.

    ``rotation_matrix(lmax, R) @ c`` are the coefficients of f(R^T w). Composition holds:
    rotation_matrix(lmax, R1 @ R2) = rotation_matrix(lmax, R1) @ rotation_matrix(lmax, R2).
    """
    blocks = rotation_blocks(lmax, R)
    size = len(blocks) ** 2
    matrix = np.zeros((size, size))
    for l, block in enumerate(blocks):
        matrix[l * l:(l + 1) ** 2, l * l:(l + 1) ** 2] = block
    return matrix


def rotate(coeffs, R):
    """Coefficients of g(w) = f(R^T w) for coefficients ``coeffs`` of f.

    ``coeffs`` is (K,), (K, C) or (..., K, C) with K = (lmax+1)^2: the SH axis is 0 for a
    vector and -2 otherwise (channels last). Returns a float64 array of the same shape.
    Blocks are applied band by band, never as a dense K x K product.
    """
    coeffs = finite_array("coeffs", coeffs)
    if coeffs.ndim == 0:
        raise ValueError("coeffs must have at least one axis of (lmax+1)^2 coefficients")
    stacked = coeffs[:, None] if coeffs.ndim == 1 else coeffs
    count = stacked.shape[-2]
    lmax = int(round(np.sqrt(count))) - 1
    if (lmax + 1) ** 2 != count:
        raise ValueError(f"coeffs must have (lmax+1)^2 coefficients on its SH axis, got {count}")
    out = np.empty_like(stacked)
    for l, block in enumerate(rotation_blocks(lmax, R)):
        band = slice(l * l, (l + 1) ** 2)
        out[..., band, :] = block @ stacked[..., band, :]
    return out[:, 0] if coeffs.ndim == 1 else out


def _perpendicular(a):
    """A unit vector orthogonal to unit ``a``: a crossed with the axis it is least aligned with."""
    axis = np.zeros(3)
    axis[np.argmin(np.abs(a))] = 1.0
    normal = np.cross(a, axis)
    return normal / np.linalg.norm(normal)


def _rotation_towards(a, b):
    """Minimal rotation taking unit a to unit b for a . b >= 0 (Rodrigues, no cancellation)."""
    axis = np.cross(a, b)
    cosine = float(np.dot(a, b))
    cross_matrix = np.array([[0.0, -axis[2], axis[1]],
                             [axis[2], 0.0, -axis[0]],
                             [-axis[1], axis[0], 0.0]])
    return cosine * np.eye(3) + cross_matrix + np.outer(axis, axis) / (1.0 + cosine)


def rotation_between(a, b):
    """Minimal rotation (3, 3) float64 taking direction ``a`` to direction ``b`` (both (3,)).

    Rotates about a x b by the angle between them. For a . b >= 0 this is Rodrigues' formula
    in the form cos I + [a x b] + (a x b)(a x b)^T / (1 + cos), exact at a = b. Nearer to
    antiparallel it is a half turn about the axis followed by the small rotation taking -a
    to b, so there is no 1 / (1 + cos) blow-up; at a = -b exactly any axis is minimal and a
    stable perpendicular of a is used. Zero-length or non-finite input raises ValueError.
    """
    a = unit_vectors("a", a)
    b = unit_vectors("b", b)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"a and b must be single 3-vectors, got shapes {a.shape} and {b.shape}")
    if np.dot(a, b) >= 0.0:
        return _rotation_towards(a, b)
    axis = np.cross(a, b)
    axis -= np.dot(axis, a) * a  # keeps the half turn's axis exactly perpendicular to a
    length = np.linalg.norm(axis)
    # Below ~1e-14 the direction of a x b is rounding noise: use a reproducible perpendicular.
    axis = axis / length if length > 1e-14 else _perpendicular(a)
    half_turn = 2.0 * np.outer(axis, axis) - np.eye(3)
    return _rotation_towards(-a, b) @ half_turn
