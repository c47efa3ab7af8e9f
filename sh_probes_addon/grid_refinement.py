"""Auto's probe grid, bpy-free (docs/quality.md, "Probe grid"): when the surface error at the check
probes misses what the tolerance promises (its median T, its p90 SURFACE_P90_AIM x T) and interpolation
is what misses, the grid Auto bakes next, finer along the axes where the lighting changes most.
"""

import math

import numpy as np

from .quality import NOISE_AIM, SURFACE_P90_AIM, relative_irradiance_error
from .sh.checks import finite_array

__all__ = [
    "GRID_FACTOR_MAX",
    "GRID_ROUNDS_MAX",
    "GRID_PROBES_FACTOR",
    "axis_disagreement",
    "surface_misses",
    "refined_grid",
]

GRID_FACTOR_MAX = 2.0  # one grid refinement shrinks the spacing along an axis at most this much ...
GRID_ROUNDS_MAX = 2  # ... at most this many times per bake ...
GRID_PROBES_FACTOR = 8  # ... and to at most this many times the requested probes


def axis_disagreement(coefficients, gradients=None, world_from_grid=None, valid=None):
    """How much the lighting changes across one cell along each grid axis, (3,): with ``gradients``
    (nx, ny, nz, 3, K, 3) and ``world_from_grid``, the median over valid probes of err(h_a g_a), the change
    the gradient predicts over the cell's edge h_a (every axis, one probe along it included); without,
    the median over neighbour pairs of err(c_j - c_i), and 1 along an axis of one probe (unknown, so
    refinable). ``relative_irradiance_error`` throughout; coefficients (nx, ny, nz, K, 3)."""
    coefficients = finite_array("coefficients", coefficients)
    valid = np.ones(coefficients.shape[:3], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    result = np.ones(3)
    if gradients is not None:
        linear = finite_array("world_from_grid", world_from_grid)[:3, :3]
        gradients = finite_array("gradients", gradients)[valid]
        reference = coefficients[valid]
        for axis in range(3):
            step = np.einsum("a,nakc->nkc", linear[:, axis], gradients)
            result[axis] = float(np.median(relative_irradiance_error(step, reference))) if len(step) else 0.0
        return result
    for axis in range(3):
        if coefficients.shape[axis] < 2:
            continue
        here, there = [slice(None)] * 3, [slice(None)] * 3
        here[axis], there[axis] = slice(0, -1), slice(1, None)
        pair = valid[tuple(here)] & valid[tuple(there)]
        start, end = coefficients[tuple(here)][pair], coefficients[tuple(there)][pair]
        result[axis] = float(np.median(relative_irradiance_error(end - start, 0.5 * (start + end)))) if len(start) \
            else 0.0
    return result


def surface_misses(surface, tolerance):
    """The statistics of the surface error (``surface``, the report's section) that miss what T promises,
    its median ``tolerance`` and its p90 SURFACE_P90_AIM x that: {'median' and/or 'p90': (aim, whether a
    finer grid can help)}. It can when the part a probe at the check points would leave by itself is under
    the aim by NOISE_AIM (the estimate is itself noisy); otherwise order, noise or capture miss it."""
    aims = {"median": float(tolerance), "p90": SURFACE_P90_AIM * float(tolerance)}
    return {statistic: (aim, surface[f"at_probe_{statistic}"] < NOISE_AIM * aim)
            for statistic, aim in aims.items() if surface[statistic] > aim}


def refined_grid(resolution, surface, tolerance, disagreement, max_probes):
    """The grid Auto bakes next when the surface error (``surface``, the report's section) misses what T
    promises, its median ``tolerance`` or its p90 SURFACE_P90_AIM x that, or None when neither misses, when
    the error that misses is not interpolation's (a probe at the check points would miss, by NOISE_AIM,
    by itself) or when the grid cannot grow. Interpolation's part of a statistic is taken to fall as the
    spacing (first order: a shadow edge's blurred band narrows with the cell) down to what the at-probe
    part leaves of its aim A, sqrt(A^2 - at_probe^2); F is the larger of the missing statistics' ratios
    (interpolation / that). The spacing shrinks by F along the axis whose neighbours disagree most
    (``axis_disagreement``) and by F times its share of that disagreement along the others (at least 1, at
    most GRID_FACTOR_MAX per round); then the grid is scaled down, if needed, to ``max_probes``. Returns
    (resolution tuple, capped bool, the statistics that asked: a tuple of 'median' and/or 'p90') or None."""
    factors = {statistic: surface[f"interpolation_{statistic}"]
               / math.sqrt(aim**2 - surface[f"at_probe_{statistic}"] ** 2)
               for statistic, (aim, grid_helps) in surface_misses(surface, tolerance).items() if grid_helps}
    if not factors:
        return None
    resolution = np.asarray(resolution, dtype=np.int64)
    disagreement = np.asarray(disagreement, dtype=np.float64)
    factor = min(GRID_FACTOR_MAX, max(1.0, *factors.values()))
    share = disagreement / disagreement.max() if disagreement.max() > 0.0 else np.ones(3)
    scales = np.clip(factor * share, 1.0, GRID_FACTOR_MAX)
    chosen = np.ceil(resolution * scales - 1e-9).astype(np.int64)
    capped = False
    if np.prod(chosen) > max_probes:
        capped = True
        shrink = (max_probes / np.prod(resolution * scales)) ** (1.0 / 3.0)
        chosen = np.maximum(resolution, np.floor(resolution * scales * shrink).astype(np.int64))
    if np.array_equal(chosen, resolution):
        return None
    return tuple(int(n) for n in chosen), capped, tuple(factors)
