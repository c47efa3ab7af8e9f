"""Analytic light sources projected onto the SH basis (closed forms, exact at the limits).

Units: ``directional`` is a Dirac of unit irradiance at normal incidence; ``disc_zonal``, ``disc``
and ``sphere_light`` have unit radiance inside the light's solid angle. Scale by the lamp's
radiance (or irradiance) afterwards. See docs/conventions.md, "Lights".
"""

import numpy as np

from .basis import degree_order, evaluate, rotate_zonal
from .checks import band_limit, finite_array, unit_vectors
from .derivatives import evaluate_gradient

__all__ = ["directional", "disc_zonal", "disc", "disc_with_gradient", "sphere_light"]


def _legendre_with_derivative(x, lmax):
    """P_l(x) and P_l'(x) for l = 0..lmax, each (..., lmax+1), by forward recurrences (stable on [-1, 1])."""
    values = np.empty(x.shape + (lmax + 1,), dtype=np.float64)
    slopes = np.empty_like(values)
    values[..., 0], slopes[..., 0] = 1.0, 0.0
    if lmax >= 1:
        values[..., 1], slopes[..., 1] = x, 1.0
    for l in range(1, lmax):
        values[..., l + 1] = ((2 * l + 1) * x * values[..., l] - l * values[..., l - 1]) / (l + 1)
        slopes[..., l + 1] = (l + 1) * values[..., l] + x * slopes[..., l]
    return values, slopes


def _cap_zonal(tau, lmax):
    """Zonal coefficients of a unit cap of half angle ``tau`` (...) and their derivative d/dtau.

    z_l = 2 pi K_l0 int_{cos tau}^1 P_l(t) dt, the integral written without cancellation:
    2 sin^2(tau/2) for l = 0 and sin^2(tau) P_l'(cos tau) / (l (l+1)) for l >= 1.
    dz_l/dtau = 2 pi K_l0 sin(tau) P_l(cos tau). Returns (zonal, d_zonal_d_tau), each (..., lmax+1).
    """
    sin_tau = np.sin(tau)
    values, slopes = _legendre_with_derivative(np.cos(tau), lmax)
    band = np.arange(lmax + 1)
    scale = 2.0 * np.pi * np.sqrt((2.0 * band + 1.0) / (4.0 * np.pi))
    integral = np.empty_like(values)
    integral[..., 0] = 2.0 * np.sin(0.5 * tau) ** 2
    if lmax >= 1:
        integral[..., 1:] = (sin_tau**2)[..., None] * slopes[..., 1:] / (band[1:] * (band[1:] + 1.0))
    return scale * integral, scale * sin_tau[..., None] * values


def _half_angles(name, value):
    tau = finite_array(name, value)
    if np.any(tau < 0.0) or np.any(tau > np.pi):
        raise ValueError(f"{name} must lie in [0, pi] radians")
    return tau


def directional(direction, lmax):
    """SH of a Dirac delta(w - d): unit irradiance arriving from ``direction`` (..., 3).

    The coefficients are Y(d), shape (..., (lmax+1)^2). The direction is where the light comes
    from (a sun pointing down has d = +Z); it is normalised first.
    """
    return evaluate(unit_vectors("direction", direction), band_limit("lmax", lmax))


def disc_zonal(half_angle, lmax):
    """Zonal coefficients (axis +Z) of a uniform cap of unit radiance and half angle ``half_angle``.

    ``half_angle`` in radians, scalar or any shape (...), within [0, pi]. Returns (..., lmax+1):
    entry l is the (l, 0) coefficient. Exact for every band and at both limits: the l = 0 term is
    2 pi K_00 * 2 sin^2(tau/2) and l >= 1 uses sin^2(tau) P_l'(cos tau) / (l (l+1)).
    """
    zonal, _ = _cap_zonal(_half_angles("half_angle", half_angle), band_limit("lmax", lmax))
    return zonal


def disc(axis, half_angle, lmax):
    """SH of a uniform cap of unit radiance about ``axis`` (..., 3) with scalar half angle ``half_angle`` (radians).

    Returns (..., (lmax+1)^2). The cap's solid angle is 2 pi (1 - cos tau), and the l = 0 coefficient
    is that times Y_00. A zero-size sun is ``directional`` instead (a Dirac, not a vanishing cap).
    """
    if np.ndim(half_angle) != 0:
        raise ValueError("half_angle must be a scalar; use disc_zonal for many half angles")
    return rotate_zonal(disc_zonal(half_angle, lmax), unit_vectors("axis", axis))


def disc_with_gradient(axis, half_angle, lmax, axis_jacobian, half_angle_gradient):
    """SH of unit-radiance caps whose axis and half angle depend on a point, with the chain rule applied.

    axis (..., 3) unit directions towards the cap's centre (normalised here); half_angle (...) in
    [0, pi]; axis_jacobian (..., 3, 3) with [..., i, b] = d axis_b / d x_i; half_angle_gradient
    (..., 3) = d tau / d x. Returns (coefficients (..., K), gradient (..., 3, K)) with
    gradient[..., i, k] = d coeff_k / d x_i: the zonal term dz_l/dtau Y(a) grad tau plus the
    rotation term z_l grad_s Y(a) . d axis / d x (grad_s the surface gradient, evaluate_gradient).
    """
    lmax = band_limit("lmax", lmax)
    axis = unit_vectors("axis", axis)
    tau = _half_angles("half_angle", half_angle)
    axis_jacobian = finite_array("axis_jacobian", axis_jacobian)
    half_angle_gradient = finite_array("half_angle_gradient", half_angle_gradient)
    zonal, zonal_slope = _cap_zonal(tau, lmax)
    band, _ = degree_order(lmax)
    to_full = np.sqrt(4.0 * np.pi / (2.0 * band + 1.0))  # rotate_zonal's Sloan factor, per cap here
    per_coeff = to_full * zonal[..., band]
    basis = evaluate(axis, lmax)
    coefficients = per_coeff * basis
    gradient = half_angle_gradient[..., :, None] * (to_full * zonal_slope[..., band] * basis)[..., None, :]
    rotation = np.einsum("...kb,...ib->...ik", evaluate_gradient(axis, lmax), axis_jacobian)
    return coefficients, gradient + rotation * per_coeff[..., None, :]


def sphere_light(center, radius, point, lmax):
    """SH of a sphere of unit radiance seen from ``point`` (..., 3), and its gradient with respect to point.

    ``center`` (3,) and ``radius`` (> 0) in metres. From a point at distance d > r the sphere is a
    cap about the direction to the centre with sin(tau) = r/d; on or inside the sphere (d <= r) it
    fills every direction (tau = pi) and the gradient is zero. The exact function jumps there: just
    outside it is a hemisphere, which the cap formulas reach without loss of precision.
    Returns (coefficients (..., K), gradient (..., 3, K)) with gradient[..., a, k] = d coeff_k / d point_a
    (per metre). Accurate from d = r(1 + 1e-14) to d = 1e6 r and beyond: tau = atan2(r, sqrt((d-r)(d+r))).
    """
    lmax = band_limit("lmax", lmax)
    center = finite_array("center", center)
    if center.shape != (3,):
        raise ValueError(f"center must have shape (3,), got {center.shape}")
    radius = float(finite_array("radius", radius))
    if radius <= 0.0:
        raise ValueError(f"radius must be > 0, got {radius}")
    point = finite_array("point", point)
    if point.shape[-1:] != (3,):
        raise ValueError(f"point must have a last axis of length 3, got shape {point.shape}")

    to_center = center - point
    distance = np.linalg.norm(to_center, axis=-1)
    outside = distance > radius
    safe_distance = np.where(outside, distance, 1.0)
    axis = np.where(outside[..., None], to_center / safe_distance[..., None], [0.0, 0.0, 1.0])
    d_cos = np.sqrt(np.where(outside, (distance - radius) * (distance + radius), 1.0))  # d cos(tau), no cancellation
    tau = np.where(outside, np.arctan2(radius, d_cos), np.pi)
    # d tau / d point = r a / (d sqrt(d^2 - r^2)); d axis / d point = -(I - a a^T) / d.
    tau_gradient = (radius / (safe_distance * d_cos))[..., None] * axis
    axis_jacobian = -(np.eye(3) - axis[..., :, None] * axis[..., None, :]) / safe_distance[..., None, None]
    coefficients, gradient = disc_with_gradient(axis, tau, lmax, axis_jacobian, tau_gradient)
    return coefficients, np.where(outside[..., None, None], gradient, 0.0)
