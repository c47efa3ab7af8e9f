"""Real orthonormal spherical harmonics: indexing, evaluation and zonal rotation.

Convention (docs/conventions.md): index ``l*(l+1)+m``; no Condon-Shortley phase, so band 1 is
proportional to (y, z, x); directions in Blender's world frame (Z up).
"""

import numpy as np

from .checks import band_limit, finite_array, unit_vectors

__all__ = ["coeff_count", "index", "degree_order", "evaluate", "rotate_zonal"]


def coeff_count(lmax):
    """Number of coefficients of all bands 0..lmax: (lmax+1)^2."""
    lmax = band_limit("lmax", lmax)
    return (lmax + 1) ** 2


def index(l, m):
    """Flat index of coefficient (l, m), -l <= m <= l."""
    if int(l) != l or int(m) != m or l < 0 or abs(m) > l:
        raise ValueError(f"need l >= 0 and |m| <= l, got l={l}, m={m}")
    return int(l) * (int(l) + 1) + int(m)


def degree_order(lmax):
    """Arrays (l, m) of every flat index up to lmax, handy for per-band scaling."""
    count = coeff_count(lmax)
    l = np.floor(np.sqrt(np.arange(count))).astype(np.int64)
    m = np.arange(count) - l * (l + 1)
    return l, m


def evaluate(directions, lmax):
    """Evaluate every basis function up to band ``lmax`` at ``directions`` (..., 3).

    Directions are normalised first. Uses the recurrences of fully normalised associated
    Legendre functions in z, times Re/Im of (x + iy)^m, so no division by sin(theta) and no
    factorials appear: exact at the poles and finite for large bands.
    Returns an array (..., (lmax+1)^2) in float64.
    """
    lmax = band_limit("lmax", lmax)
    d = unit_vectors("directions", directions)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    # Coefficient-major while filling: each write is contiguous, and the returned view lets
    # projections multiply a contiguous (K, N) matrix.
    out = np.empty(((lmax + 1) ** 2,) + d.shape[:-1], dtype=np.float64)

    # (x + iy)^m = cos_m + i sin_m, scaled by sin^m(theta) implicitly.
    cos_m, sin_m = np.ones_like(x), np.zeros_like(x)
    diagonal = np.full_like(x, 1.0 / np.sqrt(4.0 * np.pi))  # normalised P_m^m / sin^m
    for m in range(lmax + 1):
        if m > 0:
            cos_m, sin_m = x * cos_m - y * sin_m, x * sin_m + y * cos_m
            diagonal = diagonal * np.sqrt((2.0 * m + 1.0) / (2.0 * m))
        scale = 1.0 if m == 0 else np.sqrt(2.0)
        previous, current = np.zeros_like(x), diagonal
        for l in range(m, lmax + 1):
            if l == m + 1:
                previous, current = current, np.sqrt(2.0 * m + 3.0) * z * current
            elif l > m + 1:
                a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
                b = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
                previous, current = current, a * (z * current - b * previous)
            if m == 0:
                out[index(l, 0)] = current
            else:
                out[index(l, m)] = scale * current * cos_m
                out[index(l, -m)] = scale * current * sin_m
    return np.moveaxis(out, 0, -1)


def rotate_zonal(zonal, axis):
    """Coefficients of a function symmetric about ``axis`` given its zonal coefficients.

    ``zonal[l]`` is the m = 0 coefficient when the axis is +Z (shape (lmax+1,) or (lmax+1, C)).
    Sloan 2005: c_lm = sqrt(4 pi / (2l + 1)) z_l Y_lm(axis). ``axis`` may be (..., 3).
    Returns (..., (lmax+1)^2) or (..., (lmax+1)^2, C).
    """
    zonal = finite_array("zonal", zonal)
    if zonal.ndim not in (1, 2):
        raise ValueError(f"zonal must have shape (lmax+1,) or (lmax+1, C), got {zonal.shape}")
    lmax = zonal.shape[0] - 1
    basis = evaluate(unit_vectors("axis", axis), lmax)
    l, _ = degree_order(lmax)
    factor = np.sqrt(4.0 * np.pi / (2.0 * l + 1.0))
    per_coeff = zonal[l] * (factor if zonal.ndim == 1 else factor[:, None])
    if zonal.ndim == 1:
        return basis * per_coeff
    return basis[..., :, None] * per_coeff
