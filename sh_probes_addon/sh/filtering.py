"""Filtering in the SH domain: cosine-lobe convolution (irradiance), de-ringing windows, minima.

Coefficient arrays: (K,) or (..., K, C), so the coefficient axis is axis 0 of a 1-D array and
axis -2 otherwise, K = (lmax+1)^2 (docs/conventions.md, "Filtering").
"""

import math

import numpy as np

from .basis import degree_order, evaluate
from .checks import band_limit, finite_array, unit_vectors

__all__ = [
    "cosine_lobe",
    "cosine_convolve",
    "irradiance",
    "WINDOW_KINDS",
    "window_factors",
    "window",
    "window_probes",
    "min_ringing_strength",
    "minimum",
    "irradiance_minimum",
]

WINDOW_KINDS = ("none", "hanning", "lanczos", "min_ringing")


def _lmax_of(coeffs):
    """Band limit of a (K,) or (..., K, C) coefficient array; K must be a square."""
    if coeffs.ndim == 0:
        raise ValueError("coeffs must be (K,) or (..., K, C), got a scalar")
    count = coeffs.shape[0 if coeffs.ndim == 1 else -2]
    lmax = math.isqrt(count) - 1
    if count == 0 or (lmax + 1) ** 2 != count:
        raise ValueError(f"coeffs must have (lmax+1)^2 entries on its coefficient axis, got {count}")
    return lmax


def _scale_bands(coeffs, per_band):
    """coeffs (K,) or (..., K, C) times per_band[l] on the coefficient axis."""
    per_coeff = per_band[degree_order(_lmax_of(coeffs))[0]]
    return coeffs * (per_coeff if coeffs.ndim == 1 else per_coeff[:, None])


def cosine_lobe(lmax):
    """A_l (lmax+1,) of the clamped cosine max(0, cos theta), so that E_lm = A_l L_lm.

    A_0 = pi, A_1 = 2 pi / 3, A_l = 0 for odd l > 1 and, for even l,
    A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * binom(l, l/2) / 2^l,
    with binom(l, l/2) / 2^l built by the ratio (l - 1) / l, so no factorial overflows.
    """
    lmax = band_limit("lmax", lmax)
    lobe = np.zeros(lmax + 1)
    lobe[0] = np.pi
    if lmax >= 1:
        lobe[1] = 2.0 * np.pi / 3.0
    even = np.arange(2, lmax + 1, 2, dtype=np.float64)
    central_binomial = np.cumprod((even - 1.0) / even)  # binom(l, l/2) / 2^l
    sign = np.where(even % 4 == 0, -1.0, 1.0)
    lobe[2::2] = 2.0 * np.pi * sign / ((even + 2.0) * (even - 1.0)) * central_binomial
    return lobe


def cosine_convolve(coeffs):
    """Irradiance coefficients A_l c_lm of radiance coefficients (K,) or (..., K, C)."""
    coeffs = finite_array("coeffs", coeffs)
    return _scale_bands(coeffs, cosine_lobe(_lmax_of(coeffs)))


def irradiance(coeffs, normals):
    """Irradiance E(n) = sum_lm A_l c_lm Y_lm(n) of radiance coefficients at normals (..., 3).

    coeffs (K,): one function, returns normals.shape[:-1].
    coeffs (K, C): one C-channel function, returns normals.shape[:-1] + (C,).
    coeffs (B..., K, C): one function per point; B broadcasts against normals.shape[:-1]
    (e.g. (N, K, C) with normals (N, 3) gives (N, C)).
    Normals are normalised first. Units: radiance times steradians (pi L for a constant L).
    """
    convolved = cosine_convolve(coeffs)
    basis = evaluate(unit_vectors("normals", normals), _lmax_of(convolved))
    if convolved.ndim <= 2:
        return basis @ convolved
    # einsum sums each point in a fixed order, so results do not depend on how callers batch points.
    return np.einsum("...k,...kc->...c", basis, convolved)


def window_factors(lmax, kind, width=None, strength=None):
    """Per-band window h_l (lmax+1,) with h_0 = 1. ``kind`` (case-insensitive):

    none: 1;  hanning: 0.5 (1 + cos(pi l / width)), 0 for l >= width;
    lanczos: sinc(pi l / width) = sin(x) / x, 0 for l >= width;
    min_ringing: 1 / (1 + strength l^2 (l+1)^2) (Sloan); strength is required here
    (``window`` and ``min_ringing_strength`` solve it for a given function).
    width defaults to lmax + 1, so every band keeps a non-zero weight.
    """
    lmax = band_limit("lmax", lmax)
    kind = str(kind).lower()
    if kind not in WINDOW_KINDS:
        raise ValueError(f"kind must be one of {', '.join(WINDOW_KINDS)}, got {kind!r}")
    l = np.arange(lmax + 1, dtype=np.float64)
    width = float(lmax + 1 if width is None else width)
    if kind in ("hanning", "lanczos") and not width > 0.0:
        raise ValueError(f"width must be positive, got {width}")
    if kind == "none":
        return np.ones(lmax + 1)
    if kind == "hanning":
        return np.where(l < width, 0.5 * (1.0 + np.cos(np.pi * l / width)), 0.0)
    if kind == "lanczos":
        return np.where(l < width, np.sinc(l / width), 0.0)
    if strength is None or not strength >= 0.0:
        raise ValueError(f"strength must be a non-negative number for min_ringing, got {strength!r}")
    return 1.0 / (1.0 + strength * (l * (l + 1.0)) ** 2)


def min_ringing_strength(coeffs, nonnegative="radiance", samples=None, tolerance=1e-3):
    """Smallest min-ringing strength lambda (to relative ``tolerance``) for which the windowed
    function is >= 0 over the whole sphere, in every channel (one lambda shared by all channels).

    nonnegative: "radiance" (the windowed function itself) or "irradiance" (its cosine
    convolution; a weaker condition, so less blur). Bisection on log(lambda) over the sphere
    minimum of ``minimum``; 0 when the function is already non-negative. Raises ValueError when
    no lambda works (a channel with c_00 <= 0).
    """
    coeffs = finite_array("coeffs", coeffs)
    if nonnegative not in ("radiance", "irradiance"):
        raise ValueError(f"nonnegative must be 'radiance' or 'irradiance', got {nonnegative!r}")
    target = cosine_convolve(coeffs) if nonnegative == "irradiance" else coeffs
    lmax = _lmax_of(coeffs)

    def lowest(strength):
        return np.min(minimum(_scale_bands(target, window_factors(lmax, "min_ringing", strength=strength)), samples)[0])

    if lowest(0.0) >= 0.0:
        return 0.0
    if np.min(target[0]) <= 0.0:
        raise ValueError("coeffs has a channel with a mean <= 0 (c_00 <= 0): no window makes it non-negative")
    high = 1.0 / max(1, lmax * (lmax + 1)) ** 2
    while lowest(high) < 0.0:
        high *= 4.0
    low = high / 4.0
    while high > low * (1.0 + tolerance):
        middle = math.sqrt(low * high)
        low, high = (middle, high) if lowest(middle) < 0.0 else (low, middle)
    return high


def window(coeffs, kind, width=None, strength=None, nonnegative="radiance"):
    """Windowed coefficients h_l c_lm for coeffs (K,) or (..., K, C); see ``window_factors``.

    For min_ringing without ``strength``, lambda comes from ``min_ringing_strength(coeffs,
    nonnegative)``, which needs coeffs (K,) or (K, C).
    """
    coeffs = finite_array("coeffs", coeffs)
    if str(kind).lower() == "min_ringing" and strength is None:
        strength = min_ringing_strength(coeffs, nonnegative)
    return _scale_bands(coeffs, window_factors(_lmax_of(coeffs), kind, width, strength))


def window_probes(coefficients, gradient, kind, width=None, nonnegative="radiance"):
    """The de-ringing window ``kind`` (``WINDOW_KINDS``, case-insensitive) on every probe of
    ``coefficients`` (n, K, C) and, with the same factors, on its ``gradient`` (n, 3, K, C) unless None.

    Returns (windowed coefficients, windowed gradient, factors (n, K)); for 'none' the inputs
    themselves and factors of 1. ``width`` is the hanning/lanczos width (None: lmax + 1). For
    'min_ringing' each probe gets its own strength, the smallest that keeps its ``nonnegative``
    quantity ('radiance' or 'irradiance', ``min_ringing_strength``) non-negative: a Fixed bake asks
    for radiance, Auto for irradiance (docs/quality.md, "Window")."""
    kind = str(kind).lower()
    lmax = _lmax_of(coefficients[0]) if len(coefficients) else 0
    l, _ = degree_order(lmax)
    if kind == "none":
        return coefficients, gradient, np.ones((len(coefficients), len(l)))
    if kind == "min_ringing":
        factors = np.array([window_factors(lmax, kind, strength=min_ringing_strength(probe, nonnegative))[l]
                            for probe in coefficients]).reshape(len(coefficients), len(l))
    else:
        factors = np.broadcast_to(window_factors(lmax, kind, width)[l], (len(coefficients), len(l)))
    if gradient is not None:
        gradient = gradient * factors[:, None, :, None]
    return coefficients * factors[:, :, None], gradient, factors


def _fibonacci_sphere(count):
    z = 1.0 - (2.0 * np.arange(count) + 1.0) / count
    phi = np.arange(count) * (np.pi * (3.0 - math.sqrt(5.0)))
    radius = np.sqrt(1.0 - z * z)
    return np.stack([radius * np.cos(phi), radius * np.sin(phi), z], axis=-1)


def minimum(coeffs, samples=None):
    """Minimum of the SH function over the sphere and where it is: (value, direction).

    coeffs (K,) gives (float, (3,)); (K, C) gives per-channel ((C,), (C, 3)).
    Searches ``samples`` Fibonacci-sphere points (default max(2048, 64 K)), then refines the
    best one per channel by a compass search in the tangent plane (step halved on failure,
    doubled on success, from the sample spacing down to 1e-9 rad): the value is accurate to
    rounding, the direction to about 1e-7 (a quadratic minimum fixes its place only to the
    square root of the value's rounding).
    A basin narrower than the sample spacing can be missed; raise ``samples`` for sharp functions.
    """
    coeffs = finite_array("coeffs", coeffs)
    if coeffs.ndim > 2:
        raise ValueError(f"coeffs must be (K,) or (K, C), got shape {coeffs.shape}")
    lmax = _lmax_of(coeffs)
    table = coeffs.reshape(coeffs.shape[0], -1)  # (K, C)
    count = int(samples or max(2048, 64 * table.shape[0]))
    points = _fibonacci_sphere(count)
    values = evaluate(points, lmax) @ table
    best = np.argmin(values, axis=0)
    direction, value = points[best], values[best, np.arange(table.shape[1])]

    angles = np.arange(8) * (np.pi / 4.0)
    compass = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (8, 2)
    spacing = math.sqrt(4.0 * np.pi / count)
    step = np.full(table.shape[1], spacing)
    resolution = 1e-14 * np.max(np.abs(values), axis=0)  # gains below rounding would wander along flat valleys
    while np.any(step > 1e-9):
        helper = np.where(np.abs(direction[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        tangent_u = np.cross(direction, helper)
        tangent_u /= np.linalg.norm(tangent_u, axis=-1, keepdims=True)
        tangent_v = np.cross(direction, tangent_u)
        offsets = compass[None, :, :1] * tangent_u[:, None] + compass[None, :, 1:] * tangent_v[:, None]
        trial = direction[:, None] + step[:, None, None] * offsets  # (C, 8, 3)
        trial /= np.linalg.norm(trial, axis=-1, keepdims=True)
        trial_values = np.einsum("cjk,kc->cj", evaluate(trial, lmax), table)
        pick = np.argmin(trial_values, axis=1)
        picked = trial_values[np.arange(len(pick)), pick]
        improved = picked < value - resolution
        direction = np.where(improved[:, None], trial[np.arange(len(pick)), pick], direction)
        value = np.where(improved, picked, value)
        step = np.where(improved, np.minimum(2.0 * step, spacing), 0.5 * step)
    if coeffs.ndim == 1:
        return float(value[0]), direction[0]
    return value, direction


def irradiance_minimum(coeffs, samples=None):
    """Minimum over all normals of ``irradiance(coeffs, n)``: (value, normal), as ``minimum``.
    Negative values are the negative lobes a shader would show as dark (or clamped) spots."""
    return minimum(cosine_convolve(coeffs), samples)
