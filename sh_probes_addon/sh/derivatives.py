"""Tangential (surface) gradients of the real SH basis on the unit sphere.

The regular solid harmonic S_lm(w) = |w|^l Y_lm(w/|w|) is a homogeneous polynomial whose Cartesian
derivatives are solid harmonics of band l-1 (Hobson's relations). With the complex, no-phase
functions S^c_lm = K_lm |w|^l P_l^m e^{i m phi} (m >= 0), D+ = d/dx + i d/dy, D- = d/dx - i d/dy:

    d/dz S^c_lm = a0 S^c_{l-1,m},   D+ S^c_lm = -a+ S^c_{l-1,m+1},   D- S^c_lm = a- S^c_{l-1,m-1}

with a0 = sqrt(q (l-m)(l+m)), a+ = sqrt(q (l-m)(l-m-1)), a- = sqrt(q (l+m)(l+m-1)), q = (2l+1)/(2l-1),
and D- S^c_l0 = conj(D+ S^c_l0). On |w| = 1, Euler's relation w . grad S = l Y gives the surface
gradient grad S - l Y w. Only basis values of band l-1 enter: no division by sin(theta), exact at
the poles and for any band.
"""

import numpy as np

from .basis import degree_order, evaluate, index
from .checks import band_limit, unit_vectors

__all__ = ["evaluate_gradient"]


def _complex_basis(real_basis, lmax):
    """Complex functions S^c_lm (m >= 0) of bands 0..lmax from the real basis, shape (..., lmax+1, lmax+3).

    Entry [l, m] is zero for m > l (and in the padding columns), so the neighbours m + 1 of band
    lmax + 1 can be gathered without bounds checks.
    """
    out = np.zeros(real_basis.shape[:-1] + (lmax + 1, lmax + 3), dtype=np.complex128)
    for l in range(lmax + 1):
        out[..., l, 0] = real_basis[..., index(l, 0)]
        for m in range(1, l + 1):
            out[..., l, m] = (real_basis[..., index(l, m)] + 1j * real_basis[..., index(l, -m)]) / np.sqrt(2.0)
    return out


def evaluate_gradient(directions, lmax):
    """Surface gradient of every basis function at ``directions`` (..., 3), normalised first.

    Returns (..., (lmax+1)^2, 3) float64: entry [..., k, a] is d Y_k(w/|w|) / d w_a at |w| = 1,
    which is tangent to the sphere (orthogonal to w). Multiply by 1/|w| for a point at distance |w|.
    """
    lmax = band_limit("lmax", lmax)
    w = unit_vectors("directions", directions)
    values = evaluate(w, lmax)
    gradient = np.zeros(values.shape + (3,), dtype=np.float64)
    if lmax == 0:
        return gradient
    lower = _complex_basis(values, lmax - 1)  # S^c of bands 0..lmax-1, padded

    for l in range(1, lmax + 1):
        m = np.arange(l + 1)
        q = (2.0 * l + 1.0) / (2.0 * l - 1.0)
        a0 = np.sqrt(q * (l - m) * (l + m))
        a_plus = np.sqrt(q * np.maximum((l - m) * (l - m - 1), 0))
        a_minus = np.sqrt(q * np.maximum((l + m) * (l + m - 1), 0))
        previous = lower[..., l - 1, :]  # zero beyond m = l-1
        d_z = a0 * previous[..., m]
        d_plus = -a_plus * previous[..., m + 1]
        d_minus = np.empty_like(d_plus)
        d_minus[..., 1:] = a_minus[1:] * previous[..., m[1:] - 1]
        d_minus[..., 0] = np.conj(d_plus[..., 0])
        cartesian = np.stack([(d_plus + d_minus) / 2.0, (d_plus - d_minus) / 2j, d_z], axis=-1)  # (..., l+1, 3)

        gradient[..., index(l, 0), :] = cartesian[..., 0, :].real
        scale = np.sqrt(2.0)
        for order in range(1, l + 1):
            gradient[..., index(l, order), :] = scale * cartesian[..., order, :].real
            gradient[..., index(l, -order), :] = scale * cartesian[..., order, :].imag

    band, _ = degree_order(lmax)
    gradient -= (band * values)[..., :, None] * w[..., None, :]
    return gradient

