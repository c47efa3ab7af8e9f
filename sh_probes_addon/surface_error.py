"""The error at surfaces, bpy-free: what Auto's tolerance means and how a bake estimates it
(docs/quality.md, "The error at surfaces").

The surface error of a volume is the relative irradiance error |E - E_true| / |E_true| (RGB vector) at
points uniform in the volume's box, at least ``surface_margin`` from geometry, on a surface facing a
uniform random normal; interpolation between probes included. Its median is what the tolerance bounds;
p90 and max are reported beside it.

Auto estimates it from the bake itself: ``check_count`` check probes (16 to 32, from the grid), one at a
random point of each stratum of a partition of the box and of each slab along each axis (multi-jittered:
``check_strata``, ``check_positions``, ``choose_checks``), are captured like any probe, and the volume's
irradiance there (``ProbeVolume.irradiance``) is compared with the check probe's own (``check_irradiance``) over
``CHECK_NORMALS`` random normals each (``surface_errors``). The check probe's own noise is taken out
through its capture's two independent halves (``split_half_errors``, ``surface_estimate``).
``visibility_errors`` is the part the on-the-fly lamps' interpolated visibility adds, from which Auto
chooses the visibility grid's refinement.
"""

from typing import NamedTuple

import numpy as np

from . import sh
from .sh.checks import finite_array

__all__ = [
    "CheckProbes",
    "CHECK_PROBES",
    "CHECK_PROBES_MAX",
    "CHECK_GRID_SHARE",
    "CHECK_CANDIDATES",
    "CHECK_NORMALS",
    "CHECK_NOISE_SHARE",
    "SURFACE_MARGIN_FRACTION",
    "surface_margin",
    "check_count",
    "check_strata",
    "check_stratum",
    "check_positions",
    "choose_checks",
    "random_normals",
    "check_irradiance",
    "surface_errors",
    "split_half_errors",
    "surface_estimate",
    "removed_in_quadrature",
    "visibility_errors",
]

CHECK_PROBES = 16  # check probes per grid at least (surface_estimate.py: within 1.5x of its pool 90-93%)
CHECK_PROBES_MAX = 32  # and at most (98-100%)
CHECK_GRID_SHARE = 8  # grid probes per check probe between the two: each costs a capture
CHECK_CANDIDATES = 3  # candidates drawn per stratum: the ones too close to geometry are dropped
CHECK_NORMALS = 64  # random normals per check probe (they cost no render)
CHECK_NOISE_SHARE = 0.5  # check probes are sampled to this x the probes' noise target (docs/quality.md)
SURFACE_MARGIN_FRACTION = 0.05  # points keep this fraction of the box's shortest side from geometry


class CheckProbes(NamedTuple):
    """What a bake captured at its check probes: world ``points`` (n, 3), SH ``coefficients`` (n, K, 3)
    with the baked lamps in, each on-the-fly lamp's ``visibility`` (lamps, n) there, the relative L00
    ``noise`` (n,) of the capture and the SH of its two independent copies, ``halves`` (2, n, K, 3), whose
    mean ``coefficients`` is (baked lamps in each); None where the capture has no noise (projected from
    the world): then both halves are ``coefficients``."""

    points: np.ndarray
    coefficients: np.ndarray
    visibility: np.ndarray
    noise: np.ndarray
    halves: np.ndarray = None


def surface_margin(world_from_grid, resolution):
    """The minimum distance (metres) of a surface point from geometry: SURFACE_MARGIN_FRACTION of the
    shortest side of the volume's box (``resolution`` probes, each a cell of ``world_from_grid``)."""
    linear = finite_array("world_from_grid", world_from_grid)[:3, :3]
    sides = np.linalg.norm(linear, axis=0) * np.asarray(resolution, dtype=np.float64)
    return SURFACE_MARGIN_FRACTION * float(sides.min())


def check_count(resolution):
    """Check probes for a grid of ``resolution`` probes: one per CHECK_GRID_SHARE of them, within
    CHECK_PROBES..CHECK_PROBES_MAX (more where they cost a smaller share of the bake), rounded down to a
    multiple of 8 so that ``check_strata`` has small factors to split (17 would make 17 x 1 x 1 slabs)."""
    probes = int(np.prod(resolution))
    return int(np.clip(probes // CHECK_GRID_SHARE // 8 * 8, CHECK_PROBES, CHECK_PROBES_MAX))


def check_strata(world_from_grid, resolution, count):
    """Strata per axis (3,) of a partition of the volume's box into ``count`` equal boxes as near cubes as
    the factors of ``count`` allow: each prime factor, largest first, splits the axis whose strata are
    longest (world lengths)."""
    linear = finite_array("world_from_grid", world_from_grid)[:3, :3]
    sides = np.linalg.norm(linear, axis=0) * np.asarray(resolution, dtype=np.float64)
    strata, left, factor = np.ones(3, dtype=int), int(count), 2
    factors = []
    while left > 1:
        while left % factor == 0:
            factors.append(factor)
            left //= factor
        factor += 1
    for prime in sorted(factors, reverse=True):
        strata[np.argmax(sides / strata)] *= prime
    return strata


def check_stratum(world_from_grid, resolution, count, points):
    """The stratum (n,) of ``check_strata``'s partition into ``count`` that each world point (n, 3) of the
    box lies in, numbered C-order over the strata per axis."""
    strata = check_strata(world_from_grid, resolution, count)
    matrix = finite_array("world_from_grid", world_from_grid)
    grid = (np.asarray(points, dtype=np.float64) - matrix[:3, 3]) @ np.linalg.inv(matrix[:3, :3]).T
    unit = (grid + 0.5) / np.asarray(resolution, dtype=np.float64)  # the box is [0, 1] along each axis
    index = np.clip(np.floor(unit * strata).astype(int), 0, strata - 1)
    return np.ravel_multi_index(tuple(index.T), tuple(strata))


def check_positions(world_from_grid, resolution, count, rng, candidates=1):
    """World points (candidates, count, 3) in the volume's box, each set of ``count`` multi-jittered: one
    uniform random point in each stratum of ``check_strata`` (stratum s is ``check_stratum`` s) and, along
    each axis, one in each 1/count slab of the box (the slabs of a stratum's column shuffled among its
    points), so that any one candidate per stratum spreads over the box, and over its height, as evenly
    as ``count`` allows. The box is grid coordinates in [-0.5, n - 0.5] along each axis of n probes (probe
    i sits at i)."""
    count, candidates = int(count), int(candidates)
    strata = check_strata(world_from_grid, resolution, count)
    corner = np.stack(np.unravel_index(np.arange(count), tuple(strata)), axis=-1)  # (count, 3)
    unit = np.empty((candidates, count, 3))
    for axis in range(3):
        # Ranked by stratum along the axis, at random within it: stratum j's points take its count / strata
        # slabs j count / strata, ..., in random order.
        slab = np.argsort(np.argsort(corner[:, axis] + rng.uniform(size=(candidates, count)), axis=1), axis=1)
        unit[..., axis] = (slab + rng.uniform(size=(candidates, count))) / count
    grid = unit * np.asarray(resolution, dtype=np.float64) - 0.5
    matrix = finite_array("world_from_grid", world_from_grid)
    return grid @ matrix[:3, :3].T + matrix[:3, 3]


def choose_checks(clear, count):
    """Which candidates (flat numbers into check_positions' (candidates, strata) order) become check probes,
    given which are ``clear`` of geometry (candidates, strata): each stratum's first clear candidate, then,
    for the strata with none (inside solids), further clear candidates in order until ``count``."""
    clear = np.asarray(clear, dtype=bool)
    first = clear & (np.cumsum(clear, axis=0) == 1)
    chosen = np.flatnonzero(first)
    rest = np.flatnonzero(clear & ~first)[:max(0, int(count) - len(chosen))]
    return np.sort(np.concatenate([chosen, rest]))


def random_normals(count, rng):
    """``count`` uniform random unit vectors (count, 3)."""
    normals = rng.normal(size=(int(count), 3))
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def check_irradiance(coefficients, lamps, visibility, points, normals):
    """Irradiance (n, M, 3) that check probes see on surfaces facing ``normals`` (n, M, 3): their own SH
    ``coefficients`` (n, K, 3) (baked lamps included) plus every on-the-fly lamp of ``lamps`` at the
    check point ``points`` (n, 3) itself, times its visibility there: (len(lamps), n), or (len(lamps), n, M)
    where it depends on the normal too (a finer visibility grid read on the surface's open side)."""
    coefficients = finite_array("coefficients", coefficients)
    normals = finite_array("normals", normals)
    count, per_point = normals.shape[:2]
    result = sh.irradiance(coefficients[:, None], normals)  # each point's SH at its M normals, in one evaluation
    repeated = np.repeat(np.asarray(points, dtype=np.float64), per_point, axis=0)
    for lamp, seen in zip(lamps, np.atleast_3d(np.asarray(visibility, dtype=np.float64))):  # (n, 1 or M) each
        lit = np.asarray(lamp.direct_irradiance(repeated, normals.reshape(-1, 3)), dtype=np.float64)
        result += seen[:, :, None] * lit.reshape(count, per_point, 3)
    return result


def surface_errors(predicted, truth):
    """Relative errors |predicted - truth| / |truth| over the RGB vector, (...,) of (..., 3) arrays;
    0 where the truth is black and the prediction too, 1 where only the truth is."""
    predicted, truth = finite_array("predicted", predicted), finite_array("truth", truth)
    difference = np.linalg.norm(predicted - truth, axis=-1)
    scale = np.linalg.norm(truth, axis=-1)
    return _relative(difference, scale)


def removed_in_quadrature(errors, *parts):
    """Relative ``errors`` with independent ``parts`` (each broadcasting to them) taken out in quadrature:
    sqrt(max(0, e^2 - sum of part^2)), the error left once a truth's or a check's own noise is removed."""
    left = np.square(np.asarray(errors, dtype=np.float64))
    for part in parts:
        left = left - np.square(np.asarray(part, dtype=np.float64))
    return np.sqrt(np.maximum(0.0, left))


def split_half_errors(predicted, halves):
    """Relative errors (...) of ``predicted`` (..., 3) against a truth seen only through two independent
    noisy estimates ``halves`` (2, ..., 3) of it, the two copies of a check probe's capture:
    sqrt(max(0, (P - A) . (P - B))) / |(A + B) / 2|, with ``surface_errors``' conventions where that truth
    is black. The halves' noise is independent and of mean 0, so (P - A) . (P - B) is an unbiased estimate
    of |P - truth|^2 whose own noise is symmetric about it: its median follows the error's median however
    large the noise. Against the mean of the halves, |P - (A + B) / 2|^2 is too large by the noise's
    variance, and taking a probe's noise variance out of each sample in quadrature is not enough: where
    the error is as large as the noise, sqrt(max(0, e^2 - noise^2)) falls to 0 at about half the samples."""
    predicted, halves = finite_array("predicted", predicted), finite_array("halves", halves)
    if halves.shape != (2,) + predicted.shape:
        raise ValueError(f"halves must be (2,) + predicted's shape {predicted.shape}, got {halves.shape}")
    product = np.sum((predicted - halves[0]) * (predicted - halves[1]), axis=-1)
    difference = np.sqrt(np.maximum(product, 0.0))
    scale = np.linalg.norm(0.5 * (halves[0] + halves[1]), axis=-1)
    return _relative(difference, scale)


def _relative(difference, scale):
    """``difference`` / ``scale`` (both (...,), norms of RGB vectors); where the truth is black (``scale`` 0),
    the difference capped at 1: 0 for a black prediction too."""
    return np.where(scale > 0.0, difference / np.where(scale > 0.0, scale, 1.0), np.minimum(difference, 1.0))


def surface_estimate(predicted, halves, own_noise):
    """Median, p90 and max of the pooled (point, normal) relative errors of the irradiance ``predicted``
    (n, M, 3) at the check probes, their own noise taken out through their two halves' irradiance
    ``halves`` (2, n, M, 3) (``split_half_errors``). Returns a dict: also the raw median, against the
    halves' mean, and the RMS of the check probes' relative irradiance noise ``own_noise`` (n,)."""
    corrected = split_half_errors(predicted, halves).ravel()
    errors = surface_errors(predicted, 0.5 * (halves[0] + halves[1]))
    noise = np.asarray(own_noise, dtype=np.float64)
    if corrected.size == 0:
        return {"points": 0, "median": 0.0, "p90": 0.0, "max": 0.0, "median_raw": 0.0, "check_noise_rms": 0.0}
    return {
        "points": int(errors.shape[0]),
        "median": float(np.median(corrected)),
        "p90": float(np.percentile(corrected, 90)),
        "max": float(corrected.max()),
        "median_raw": float(np.median(errors)),
        "check_noise_rms": float(np.sqrt(np.mean(noise**2))),
    }


def visibility_errors(lamps, seen, exact, points, normals, truth):
    """Relative irradiance errors (n, M) that on-the-fly ``lamps`` add at check ``points`` (n, 3) on
    surfaces facing ``normals`` (n, M, 3) when their visibility there is ``seen`` (len(lamps), n) or, read
    per normal, (len(lamps), n, M), an interpolation, instead of ``exact`` (len(lamps), n), against the
    irradiance ``truth`` (n, M, 3): |sum_l (seen_l - exact_l) E_l(x, n)| / |truth|."""
    truth = finite_array("truth", truth)
    exact = np.asarray(exact, dtype=np.float64).reshape(len(lamps), len(truth), 1)
    difference = check_irradiance(np.zeros((len(truth), 1, 3)), lamps,
                                  np.atleast_3d(np.asarray(seen, dtype=np.float64)) - exact, points, normals)
    return surface_errors(truth + difference, truth)
