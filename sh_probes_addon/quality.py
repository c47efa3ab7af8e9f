"""Auto mode's decisions and the numerical guards of a bake, bpy-free (docs/quality.md has the formulas).

Every decision uses one error measure, the relative RMS irradiance error over all normals,

    err(delta) = sqrt(sum_l A_l^2 |delta_l|^2) / (pi c_00),

Parseval's theorem for the cosine-convolved difference ``delta`` divided by the mean irradiance
pi c_00 / sqrt(4 pi) of the probe (both over sqrt(4 pi)), on Rec. 709 luminance. A Dirac sun has
err 0.144 at order 2 and 0.032 at order 8; a constant sky has 0 at every order.

The tolerance is split in quadrature into three shares: truncation, noise and the capture's
resolution, so truncation^2 + resolution^2 + noise^2 <= tolerance^2. Before anything is rendered the
shares are fixed (``error_budget``); after the first pass, truncation keeps only what the highest
order needs and noise and resolution share the rest (``shared_budget``); a probe's truncation target
is what the noise target and its measured resolution error leave (``truncation_targets``).
"""

import math
from typing import NamedTuple

import numpy as np

from . import sh, surface_error, validity
from .capture import COPIES, LUMINANCE, noise_estimate, project
from .errors import BakeError
from .settings import BakeSettings
from .sh.checks import finite_array
from .volume import ProbeVolume

__all__ = [
    "AUTO_REFERENCE_ORDER",
    "AUTO_MAX_ORDER",
    "NOISE_SHARE",
    "RESOLUTION_SHARE",
    "TRUNCATION_MARGIN",
    "TRUNCATION_FLOOR",
    "MAX_RESOLUTION_FACTOR",
    "MAX_CAPTURE_RESOLUTION",
    "MIN_SAMPLES_PER_COPY",
    "GRADIENT_GAIN",
    "MAX_SAMPLE_FACTOR",
    "NOISE_AIM",
    "REJECT_NON_FINITE_FRACTION",
    "GRID_FACTOR_MAX",
    "GRID_ROUNDS_MAX",
    "GRID_PROBES_FACTOR",
    "LAMP_BAKE_SLACK",
    "error_budget",
    "shared_budget",
    "relative_irradiance_error",
    "truncation_errors",
    "truncation_targets",
    "binned",
    "resolution_errors",
    "resolution_bound",
    "resolution_cap",
    "resolution_for",
    "samples_at_resolution",
    "choose_order",
    "irradiance_noise_gain",
    "samples_for_noise",
    "sample_to_target",
    "neighbour_errors",
    "axis_disagreement",
    "refined_grid",
    "gradient_decision",
    "zonal_fit",
    "window_cost",
    "repair_non_finite",
    "truncated",
    "CheckView",
    "AutoPlan",
]

AUTO_REFERENCE_ORDER = 16  # Auto bakes this many bands, measures the truncation error, then truncates
AUTO_MAX_ORDER = 8  # the UI's and the preview's highest order
NOISE_SHARE = 0.5  # noise may use this fraction of the tolerance
RESOLUTION_SHARE = 0.5  # the capture's discretisation may use this fraction (docs/quality.md, "Error budget")
TRUNCATION_MARGIN = 1.5  # after the first pass truncation keeps this times what AUTO_MAX_ORDER leaves ...
TRUNCATION_FLOOR = 0.25  # ... and at least this fraction of the tolerance
MAX_RESOLUTION_FACTOR = 4  # Auto captures at most this many times the requested resolution ...
MAX_CAPTURE_RESOLUTION = 48  # ... and at most this (unless the request is finer)
MIN_SAMPLES_PER_COPY = 4  # fewer and Cycles samples every pixel at the same spot: copies alike, edges biased
GRADIENT_GAIN = 0.5  # gradients stay when their Taylor prediction at least halves the neighbour error
MAX_SAMPLE_FACTOR = 16  # adaptive sampling renders at most this many times the requested samples
NOISE_AIM = 0.9  # adaptive sampling aims this far under the target: the two-copy estimate is itself noisy
REJECT_NON_FINITE_FRACTION = 0.01  # a probe with more non-finite pixels than this is rejected, not repaired
GRID_FACTOR_MAX = 2.0  # one grid refinement shrinks the spacing along an axis at most this much ...
GRID_ROUNDS_MAX = 2  # ... at most this many times per bake ...
GRID_PROBES_FACTOR = 8  # ... and to at most this many times the requested probes
LAMP_BAKE_SLACK = 0.25  # Auto bakes a lamp unless on the fly lowers the surface error by more than this x T


def _luminance(coefficients):
    """(..., K) luminance coefficients of (..., K, 3) RGB ones."""
    return finite_array("coefficients", coefficients) @ LUMINANCE


def _band_energies(luminance):
    """|c_l|^2 per band, (..., L+1), of luminance coefficients (..., K)."""
    lmax = math.isqrt(luminance.shape[-1]) - 1
    l, _ = sh.degree_order(lmax)
    return np.stack([np.sum(luminance[..., l == band] ** 2, axis=-1) for band in range(lmax + 1)], axis=-1)


def error_budget(tolerance):
    """(truncation, noise, resolution) targets of a tolerance: noise NOISE_SHARE of it, resolution
    RESOLUTION_SHARE, truncation the rest in quadrature."""
    tolerance = float(tolerance)
    if not tolerance > 0.0:
        raise ValueError(f"tolerance must be > 0, got {tolerance}")
    noise, resolution = NOISE_SHARE * tolerance, RESOLUTION_SHARE * tolerance
    return math.sqrt(tolerance**2 - noise**2 - resolution**2), noise, resolution


def shared_budget(tolerance, truncation_needed):
    """(truncation, noise, resolution) targets once a first pass has measured ``truncation_needed``,
    the worst probe's truncation error at AUTO_MAX_ORDER: truncation keeps TRUNCATION_MARGIN times
    that, at least TRUNCATION_FLOOR of the tolerance and at most its ``error_budget`` share; noise and
    resolution split what is left equally. More samples and pixels cost render time, a higher order
    only storage, so the order takes no more of the tolerance than it needs."""
    fixed, _, _ = error_budget(tolerance)
    tolerance = float(tolerance)
    truncation = min(fixed, max(TRUNCATION_FLOOR * tolerance, TRUNCATION_MARGIN * float(truncation_needed)))
    rest = math.sqrt((tolerance**2 - truncation**2) / 2.0)
    return truncation, rest, rest


def truncation_targets(tolerance, noise, resolution_error):
    """Per probe, the truncation target that the noise target and the measured resolution error (n,)
    leave of the tolerance: sqrt(t^2 - noise^2 - resolution_error^2), 0 when nothing is left."""
    left = float(tolerance) ** 2 - noise**2 - np.square(np.asarray(resolution_error, dtype=np.float64))
    return np.sqrt(np.maximum(left, 0.0))


def relative_irradiance_error(delta, reference):
    """err(delta) (...,) of RGB coefficient differences (..., K, 3) against the mean irradiance of
    ``reference`` (..., K', 3) (only its c_00 is used); inf where the reference is black."""
    energies = _band_energies(_luminance(delta))
    lobe = sh.cosine_lobe(energies.shape[-1] - 1)
    numerator = np.sqrt(energies @ lobe**2)
    mean = math.pi * np.abs(_luminance(reference)[..., 0])
    return np.divide(numerator, mean, out=np.where(numerator > 0.0, np.inf, 0.0), where=mean > 0.0)


def truncation_errors(coefficients):
    """err of truncating (..., K, 3) coefficients of order L at every order 0..L: (..., L+1).

    Bands up to L are measured; the bands above L are extrapolated: a non-negative function has
    |c_l|^2 <= (2l+1) c_00^2 (equality for a Dirac), and the tail takes the largest fraction rho of
    that bound seen in the measured bands above L/2, times the Dirac's tail sum.
    """
    luminance = _luminance(coefficients)
    energies = _band_energies(luminance)
    lmax = energies.shape[-1] - 1
    lobe = sh.cosine_lobe(4 * lmax + 64)  # far enough for the Dirac tail to converge to 1e-3 of itself
    band = np.arange(len(lobe))
    c00 = np.abs(luminance[..., 0])
    measured = energies * lobe[: lmax + 1] ** 2  # (..., L+1)
    # Energy above order L (exclusive), measured part: sum over l in (L, lmax].
    above = np.cumsum(measured[..., ::-1], axis=-1)[..., ::-1]
    above = np.concatenate([above[..., 1:], np.zeros(above.shape[:-1] + (1,))], axis=-1)
    upper = band[lmax // 2 + 1 : lmax + 1] if lmax >= 1 else band[:1]
    bound = (2.0 * upper + 1.0) * (c00[..., None] ** 2)
    rho = np.max(np.divide(energies[..., upper], bound, out=np.zeros_like(bound), where=bound > 0.0), axis=-1)
    dirac_tail = np.sum((lobe[lmax + 1 :] ** 2) * (2.0 * band[lmax + 1 :] + 1.0))
    tail = np.minimum(rho, 1.0) * dirac_tail * c00**2
    total = above + tail[..., None]
    mean = math.pi * c00
    return np.divide(np.sqrt(total), mean[..., None], out=np.where(total > 0.0, np.inf, 0.0),
                     where=mean[..., None] > 0.0)


def choose_order(coefficients, target, max_order=AUTO_MAX_ORDER, mask=None):
    """The lowest order whose truncation error stays under ``target`` for every probe.

    coefficients (n, K, 3) at the reference order; ``mask`` (n,) bool selects the probes that count
    (valid ones). Returns (order, per_probe_orders (n,), errors (n, L+1)); order is capped at
    ``max_order`` (per_probe_orders are not, so the report can say what the cap cost).
    """
    errors = truncation_errors(coefficients)
    meets = errors <= target
    per_probe = np.where(np.any(meets, axis=-1), np.argmax(meets, axis=-1), errors.shape[-1] - 1)
    counted = per_probe if mask is None else per_probe[np.asarray(mask, dtype=bool)]
    order = int(min(max_order, counted.max() if counted.size else 0))
    return order, per_probe, errors


def binned(images, height, width):
    """Captures (n, H*W, C), rows top to bottom, with every pixel replaced by the mean of its 2 x 2
    block: the same pixels at half the resolution, kept on the fine grid.

    Both layouts nest: a coarse tile pixel is the union of four fine ones (the equal-area map cuts
    [-1, 1]^2 into R x R equal squares), and so is a coarse panorama pixel. Cycles' value of a pixel
    is the mean over its raster area, so the block mean is what the half-resolution render would
    hold, and its coarse basis integral is the sum of the four fine ones: projecting this through
    the fine basis is the exact half-resolution projection.
    """
    images = np.asarray(images, dtype=np.float64)
    if height % 2 or width % 2:
        raise ValueError(f"binning needs an even capture, got {height} x {width}")
    blocks = images.reshape(images.shape[0], height // 2, 2, width // 2, 2, images.shape[-1])
    means = blocks.mean(axis=(2, 4), keepdims=True)
    return np.broadcast_to(means, blocks.shape).reshape(images.shape)


def resolution_errors(copy_a, copy_b, height, width, basis):
    """Discretisation error (n,) of each probe's capture at its resolution, in err's measure, and the
    noise (n,) of that estimate.

    copy_a, copy_b (n, H*W, 3): two independent copies of the capture; ``basis`` (H*W, K) its
    projection. With first-order convergence, e(R) = C / R, the half-resolution projection errs
    by 2 e(R), so c_R - c_(R/2) = -e(R): err of that difference estimates the error at R. Faster
    convergence makes it an overestimate (3x for second order). The difference's own noise is
    removed in quadrature: (a - b) / 2 has the noise of the copies' mean; that noise is returned,
    because on a noisy capture it is as large as what is left.
    """
    mean, half_difference = 0.5 * (copy_a + copy_b), 0.5 * (copy_a - copy_b)
    coarse_change = project(mean - binned(mean, height, width), basis)
    noise_change = project(half_difference - binned(half_difference, height, width), basis)
    reference = project(mean, basis[:, :1])
    signal = relative_irradiance_error(coarse_change, reference)
    noise = relative_irradiance_error(noise_change, reference)
    return np.sqrt(np.maximum(signal**2 - noise**2, 0.0)), noise


def resolution_bound(copy_a, copy_b, height, width, basis):
    """What Auto takes as a probe's resolution error (n,): the ``resolution_errors`` estimate plus its
    noise, so that a noisy first pass errs towards more pixels, which cost no rays."""
    estimate, noise = resolution_errors(copy_a, copy_b, height, width, basis)
    return estimate + noise


def resolution_cap(requested):
    """The finest capture resolution Auto may choose for a ``requested`` one: MAX_RESOLUTION_FACTOR
    times it or MAX_CAPTURE_RESOLUTION, whichever is less, never below the request."""
    return max(int(requested), min(MAX_RESOLUTION_FACTOR * int(requested), MAX_CAPTURE_RESOLUTION))


def resolution_for(error, resolution, target, requested=None):
    """(capture resolution, capped) meeting ``target`` from a discretisation ``error`` at ``resolution``.

    First order: the error at R' is error * R / R', so R' = R * error / target, rounded up to even
    (binning, and the tile map's kink along pixel diagonals, need even R), within ``resolution_cap``
    of ``requested`` (default ``resolution``) rounded down to even; ``capped`` says the cap stopped
    short of the target.
    """
    cap = resolution_cap(resolution if requested is None else requested)
    cap -= cap % 2
    if error <= target:
        return int(resolution), False
    wanted = math.ceil(resolution * error / target * (1.0 - 1e-12))  # an exact multiple is not rounded up
    wanted += wanted % 2
    return max(int(resolution), min(wanted, cap)), wanted > cap


def samples_at_resolution(noise, samples, resolution, new_resolution, target, max_rays):
    """Samples per copy at ``new_resolution`` for a probe whose relative noise is ``noise`` with
    ``samples`` per copy at ``resolution``.

    The noise of a probe's SH falls with its rays, R^2 x samples, whatever the pixel count: the
    rays ``samples_for_noise`` asks for at R are spread over R'^2 pixels, at least
    MIN_SAMPLES_PER_COPY each and at most ``max_rays`` per copy in all.
    """
    rays = resolution**2 * samples_for_noise(noise, samples, target, math.inf)
    ceiling = max(MIN_SAMPLES_PER_COPY, int(max_rays // new_resolution**2))
    return int(min(ceiling, max(MIN_SAMPLES_PER_COPY, math.ceil(rays / new_resolution**2))))


def irradiance_noise_gain(lmax):
    """G with err(noise) = G * (relative noise of c_00) for white pixel noise (every coefficient of
    the same variance): G^2 = sum_l (2l+1) (A_l / A_0)^2; 1.63 for lmax >= 4."""
    lobe = sh.cosine_lobe(lmax)
    band = np.arange(lmax + 1)
    return float(math.sqrt(np.sum((2.0 * band + 1.0) * (lobe / lobe[0]) ** 2)))


def samples_for_noise(noise, samples, target, max_samples):
    """Samples (per copy or per direction alike) that bring a relative noise ``noise`` at ``samples``
    under ``target``: noise falls as 1/sqrt(samples), so samples (noise / (NOISE_AIM target))^2,
    rounded up, within [samples, max_samples]; ``samples`` when the noise is within the target already."""
    if noise <= target:
        return int(samples)
    return int(min(max_samples, math.ceil(samples * (noise / (NOISE_AIM * target)) ** 2)))


def sample_to_target(render, first, samples, solid_angles, target, max_samples):
    """Adaptive sampling of one render batch to a noise target.

    ``render(samples, number)`` renders the batch again with independent samples (pass ``number``)
    and returns (mean, copy_a, copy_b), each (n, P, 3); ``first`` is that triple at ``samples``.
    The worst probe's noise (``capture.noise_estimate``) sets the extra samples; passes combine
    weighted by their sample counts, copy by copy, so the copies stay independent.
    Returns ((mean, copy_a, copy_b), total samples, noise (n,)).
    """
    _, copy_a, copy_b = first
    total = int(samples)
    noise = noise_estimate(copy_a, copy_b, solid_angles)
    number = 0
    while True:
        worst = float(np.max(noise)) if noise.size else 0.0
        wanted = samples_for_noise(worst, total, target, max_samples)
        if wanted <= total:
            break
        number += 1
        _, extra_a, extra_b = render(wanted - total, number)
        weight = (wanted - total) / wanted
        copy_a = copy_a + weight * (extra_a - copy_a)
        copy_b = copy_b + weight * (extra_b - copy_b)
        total = wanted
        noise = noise_estimate(copy_a, copy_b, solid_angles)
    return (0.5 * (copy_a + copy_b), copy_a, copy_b), total, noise


def neighbour_errors(coefficients, gradients, world_from_grid, valid=None):
    """Each probe predicts its +x, +y, +z neighbour: err of the constant prediction c_i and of the
    Taylor prediction c_i + g_i . (x_j - x_i) against the captured c_j.

    coefficients (nx, ny, nz, K, 3), gradients (nx, ny, nz, 3, K, 3), world_from_grid (4, 4),
    valid (nx, ny, nz) bool (pairs with an invalid end are skipped). Returns (constant (m,), taylor (m,)).
    """
    coefficients = finite_array("coefficients", coefficients)
    gradients = finite_array("gradients", gradients)
    linear = finite_array("world_from_grid", world_from_grid)[:3, :3]
    valid = np.ones(coefficients.shape[:3], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    constant, taylor = [], []
    for axis in range(3):
        if coefficients.shape[axis] < 2:
            continue
        here = [slice(None)] * 3
        there = [slice(None)] * 3
        here[axis], there[axis] = slice(0, -1), slice(1, None)
        here, there = tuple(here), tuple(there)
        pair = valid[here] & valid[there]
        start, end = coefficients[here][pair], coefficients[there][pair]
        step = np.einsum("a,napkc->nkc", linear[:, axis], gradients[here][pair][:, :, None])
        reference = 0.5 * (start + end)
        constant.append(relative_irradiance_error(end - start, reference))
        taylor.append(relative_irradiance_error(end - start - step, reference))
    if not constant:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(constant), np.concatenate(taylor)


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


def refined_grid(resolution, surface, tolerance, disagreement, max_probes):
    """The grid Auto bakes next when the surface error's median (``surface``, the report's section)
    exceeds ``tolerance``, or None when it does not, when the error is not interpolation's (a probe at
    the check points would miss the tolerance by itself) or when the grid cannot grow. Interpolation's
    part is taken to fall as the spacing (first order: a shadow edge's blurred band narrows with the
    cell) down to what the at-probe part leaves, sqrt(T^2 - at_probe^2): the spacing shrinks by F, their
    ratio, along the axis whose neighbours disagree most (``axis_disagreement``) and by F times its
    share of that disagreement along the others (at least 1, at most GRID_FACTOR_MAX per round); then
    the grid is scaled down, if needed, to ``max_probes``. Returns (resolution tuple, capped bool) or None."""
    if surface["median"] <= tolerance or surface["at_probe_median"] >= NOISE_AIM * tolerance:
        return None
    resolution = np.asarray(resolution, dtype=np.int64)
    disagreement = np.asarray(disagreement, dtype=np.float64)
    left = math.sqrt(tolerance**2 - surface["at_probe_median"] ** 2)
    factor = min(GRID_FACTOR_MAX, max(1.0, surface["interpolation_median"] / left))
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
    return tuple(int(n) for n in chosen), capped


def gradient_decision(constant, taylor, target):
    """(keep, reason) from ``neighbour_errors``: gradients stay when the lighting changes across a
    cell by more than ``target`` (p90 of the constant error) and their Taylor prediction cuts the
    median neighbour error by at least 1 / GRADIENT_GAIN."""
    if constant.size == 0:
        return True, "kept: a single probe along every axis has no neighbour to check them against"
    changes = float(np.percentile(constant, 90))
    constant_median, taylor_median = float(np.median(constant)), float(np.median(taylor))
    if changes <= target:
        return False, (f"dropped: the lighting changes by at most {changes:.3g} (p90) between neighbours, "
                       f"within the target {target:.3g}, so interpolation needs no gradients")
    if taylor_median > GRADIENT_GAIN * constant_median:
        return False, (f"dropped: predicting neighbours with gradients leaves {taylor_median:.3g} (median) against "
                       f"{constant_median:.3g} without, less than a {1.0 / GRADIENT_GAIN:g}x gain")
    return True, (f"kept: they cut the median neighbour prediction error from {constant_median:.3g} to "
                  f"{taylor_median:.3g}")


def zonal_fit(coefficients):
    """The zonal model of each probe: (axis (n, 3), zonal part (n, K, 3), err of the residual (n,)).

    The axis is the luminance's band-1 direction (+Z when band 1 vanishes: a constant is zonal about
    any axis); band by band the zonal part is c_l projected on Y_l(axis), i.e. (c_l . Y_l(a)) Y_l(a) /
    |Y_l(a)|^2 with |Y_l(a)|^2 = (2l+1) / (4 pi). Stored zonally a probe needs L+1 values per channel
    and an axis instead of (L+1)^2.
    """
    coefficients = finite_array("coefficients", coefficients)
    lmax = math.isqrt(coefficients.shape[-2]) - 1
    luminance = coefficients @ LUMINANCE
    if lmax >= 1:
        axis = np.stack([luminance[:, 3], luminance[:, 1], luminance[:, 2]], axis=-1)  # band 1 is (y, z, x)
    else:
        axis = np.zeros((len(coefficients), 3))
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(length > 0.0, axis / np.where(length > 0.0, length, 1.0), [0.0, 0.0, 1.0])
    basis = sh.evaluate(axis, lmax)  # (n, K)
    l, _ = sh.degree_order(lmax)
    zonal = np.zeros_like(coefficients)
    for band in range(lmax + 1):
        rows = l == band
        projection = np.einsum("nk,nkc->nc", basis[:, rows], coefficients[:, rows])
        zonal[:, rows] = basis[:, rows, None] * projection[:, None, :] * (4.0 * math.pi / (2 * band + 1))
    return axis, zonal, relative_irradiance_error(coefficients - zonal, coefficients)


def _irradiance_extremes(coefficients):
    """(minimum, maximum) of the irradiance over all normals, luminance, of (K, 3) coefficients."""
    luminance = _luminance(coefficients)
    low, _ = sh.irradiance_minimum(luminance)
    high, _ = sh.irradiance_minimum(-luminance)
    return low, -high


def window_cost(before, after):
    """What a de-ringing window cost one probe (K, 3): the irradiance minimum and maximum over all
    normals before and after, the fraction of the peak it lost, and the contrast max / min left
    (inf when the windowed minimum is not positive)."""
    low_before, high_before = _irradiance_extremes(before)
    low_after, high_after = _irradiance_extremes(after)
    return {
        "min_before": low_before,
        "min_after": low_after,
        "max_before": high_before,
        "max_after": high_after,
        "peak_loss": 1.0 - high_after / high_before if high_before > 0.0 else 0.0,
        "contrast_after": high_after / low_after if low_after > 0.0 else math.inf,
    }


def repair_non_finite(copies):
    """Repair NaN / Inf pixels of a capture's copies (COPIES, n, P, 3) float64, or reject them.

    A pixel that is finite in another copy takes that copy's value (an independent estimate of the
    same pixel); one non-finite in every copy takes the mean of the probe's finite pixels. Returns
    (repaired copies, count of non-finite values, flat probe numbers (in the batch) rejected because
    more than REJECT_NON_FINITE_FRACTION of their pixels were non-finite in every copy).
    """
    copies = np.asarray(copies, dtype=np.float64)
    finite = np.isfinite(copies)
    count = int(np.count_nonzero(~finite))
    if count == 0:
        return copies, 0, []
    zeroed = np.where(finite, copies, 0.0)
    finite_copies = finite.sum(axis=0)
    across = np.divide(zeroed.sum(axis=0), finite_copies, out=np.zeros(copies.shape[1:]), where=finite_copies > 0)
    lost = finite_copies == 0  # (n, P, 3)
    pixels_per_probe = np.maximum(np.sum(~lost, axis=1), 1)
    probe_mean = np.sum(np.where(lost, 0.0, across), axis=1) / pixels_per_probe  # (n, 3)
    fill = np.where(lost, probe_mean[:, None, :], across)
    repaired = np.where(finite, copies, fill[None])
    rejected = np.flatnonzero(np.mean(np.any(lost, axis=-1), axis=-1) > REJECT_NON_FINITE_FRACTION)
    return repaired, count, [int(i) for i in rejected]


def truncated(volume, order):
    """``volume`` (a ProbeVolume) with its SH and gradients cut to at most band ``order``."""
    if volume.lmax <= order:
        return volume
    count = sh.coeff_count(order)
    return volume.replace(lmax=order, coefficients=volume.coefficients[..., :count, :],
                          gradients=None if volume.gradients is None else volume.gradients[..., :count, :])


class CheckView(NamedTuple):
    """The check probes (``surface_error.CheckProbes``) as Auto compares volumes with them: the working
    volume's on-the-fly ``lamps`` (their visibility rows in ``checks``), random ``normals`` (n, M, 3), the
    ``truth`` there (n, M, 3) and each check probe's relative irradiance ``noise`` (n,)."""

    checks: object
    lamps: list
    normals: np.ndarray
    truth: np.ndarray
    noise: np.ndarray

    def errors(self, volume):
        """Relative irradiance errors (n, M) of ``volume`` at the check points and normals."""
        points = np.repeat(self.checks.points, self.normals.shape[1], axis=0)
        predicted = volume.irradiance(points, self.normals.reshape(-1, 3)).reshape(self.normals.shape)
        return surface_error.surface_errors(predicted, self.truth)


class AutoPlan:
    """Auto mode for one bake: what it changes before the renders and decides after them.

    ``settings`` are the user's (quality 'AUTO', tolerance); ``working_settings`` those the bake
    runs with (the reference order, analytic gradients, no window: the window comes after the order
    is chosen). ``decide(volume)`` returns the volume Auto keeps, and ``report`` says what was
    modelled and what was skipped, with the numbers behind each decision.
    """

    def __init__(self, settings):
        if settings.part[1] > 1:
            raise BakeError("Auto quality decides from the whole volume: bake it in one part, not split into parts")
        self.settings = settings
        self._set_budget(*error_budget(settings.tolerance))
        values = settings.to_dict()
        values.update(lmax=AUTO_REFERENCE_ORDER, window="NONE",
                      gradient_mode="NONE" if settings.gradient_mode == "NONE" else "ANALYTIC",
                      capture_resolution=settings.capture_resolution + settings.capture_resolution % 2,
                      lamp_mode="ON_THE_FLY" if settings.lamp_mode == "AUTO" else settings.lamp_mode)
        self.working_settings = BakeSettings.from_dict(values)
        self.distant = None  # set by the bake: the world's SH when the volume sees only distant light
        self.samples_used = []  # (capture resolution, samples per copy), one entry per render
        self.resolution_error = np.zeros(int(np.prod(settings.resolution)))  # per probe, at its final capture
        self.captures = []  # per render batch: what choose_capture decided, with its numbers
        self.report = {"tolerance": settings.tolerance, "modelled": [], "skipped": []}

    def _set_budget(self, truncation, noise, resolution):
        self.truncation_target, self.noise_target, self.resolution_target = truncation, noise, resolution
        self.noise_target_l00 = noise / irradiance_noise_gain(AUTO_REFERENCE_ORDER)

    def max_rays(self):
        """Rays per copy and probe adaptive sampling may spend: MAX_SAMPLE_FACTOR x the requested
        samples per copy at the working resolution, whatever resolution they end up at."""
        working = self.working_settings
        return MAX_SAMPLE_FACTOR * -(-working.samples // COPIES) * working.capture_resolution**2

    def sample_to_target(self, render, first, samples, solid_angles, resolution):
        """``sample_to_target`` for this bake's noise target, from ``samples`` (per copy) at capture
        ``resolution`` up to ``max_rays``; records the samples each render used."""
        ceiling = max(samples, self.max_rays() // resolution**2)
        captured, total, _ = sample_to_target(render, first, samples, solid_angles, self.noise_target_l00, ceiling)
        self.samples_used.append((int(resolution), total))
        return captured

    def choose_capture(self, flat, first, height, width, basis, solid_angles, valid, samples):
        """After a render batch's first pass (``samples`` per copy, layout H x W, ``basis``): the
        probes to capture again, the resolution and the samples per copy to capture them with.

        ``first`` is (mean, copy_a, copy_b); ``valid`` (n,) the probes that count. When any valid
        probe's ``resolution_bound`` exceeds the resolution target, every valid probe goes again, at
        the resolution the worst needs (``resolution_for``), with the rays their worst noise needs
        (``samples_at_resolution``). Returns (again (n,) bool, resolution, samples per copy).
        """
        mean, copy_a, copy_b = first
        resolution = int(height)  # a tile is R x R, a panorama R x 2R
        if not self.captures and np.any(valid):  # the first render batch shares out the budget
            truncation = truncation_errors(project(mean, basis))[:, AUTO_MAX_ORDER]
            needed = float(truncation[np.asarray(valid, dtype=bool)].max())
            self._set_budget(*shared_budget(self.settings.tolerance, needed))
            self.report["budget"] = {"truncation_needed_first_pass": needed}
        errors = resolution_bound(copy_a, copy_b, height, width, basis)
        self.resolution_error[flat] = errors
        # Every valid probe goes once any needs to: near a sub-pixel emitter the estimate of a coarse
        # capture is itself seed-dependent, and read 2-3x under the error on sphere_light's probes just
        # below the target; the finer capture is measured again (record_capture) and that decides.
        valid = np.asarray(valid, dtype=bool)
        again = valid & bool(np.any(valid & (errors > self.resolution_target)))
        worst = float(errors[valid].max()) if np.any(valid) else 0.0
        record = {"probes": int(len(flat)), "again": int(np.count_nonzero(again)), "error_max": worst,
                  "resolution": resolution, "capped": False, "samples_per_copy": int(samples)}
        self.captures.append(record)
        if not np.any(again):
            return again, resolution, int(samples)
        chosen, capped = resolution_for(worst, resolution, self.resolution_target, self.settings.capture_resolution)
        if chosen == resolution:  # the cap is the resolution already: more pixels are not allowed
            record["capped"] = True
            return np.zeros_like(again), resolution, int(samples)
        noise = float(noise_estimate(copy_a[again], copy_b[again], solid_angles).max())
        spread = samples_at_resolution(noise, samples, resolution, chosen, self.noise_target_l00,
                                       self.max_rays())
        record.update(resolution=chosen, capped=capped, samples_per_copy=spread, noise_max=noise)
        return again, chosen, spread

    def record_capture(self, flat, copy_a, copy_b, height, width, basis):
        """The resolution errors of probes captured again (``flat``), measured at their new capture."""
        errors = resolution_bound(copy_a, copy_b, height, width, basis)
        self.resolution_error[flat] = errors
        record = self.captures[-1]
        record["error_max_after"] = max(record.get("error_max_after", 0.0), float(errors.max()))

    def progress_state(self, captures_from=0, samples_from=0):
        """What a render batch left in this plan for the later ones and ``decide``, JSON-ready, for a
        checkpoint: the error budget, and the ``captures`` and ``samples_used`` entries from the given
        positions on (those the batch added; ``resolution_error`` is kept per probe by the caller)."""
        return {"budget": [float(self.truncation_target), float(self.noise_target), float(self.resolution_target)],
                "budget_report": self.report.get("budget"), "captures": self.captures[captures_from:],
                "samples_used": [[int(resolution), int(total)] for resolution, total in self.samples_used[samples_from:]]}

    def progress_counts(self):
        """The positions ``progress_state`` takes to give only what the next batch adds."""
        return len(self.captures), len(self.samples_used)

    def restore_progress_state(self, state):
        """Take up a ``progress_state`` of the next resumed render batch, in batch order."""
        self._set_budget(*state["budget"])
        if state["budget_report"] is not None:
            self.report["budget"] = state["budget_report"]
        self.captures.extend(state["captures"])
        self.samples_used.extend(tuple(entry) for entry in state["samples_used"])

    def distant_light(self, positions, lamps, with_gradient):
        """Coefficients (n, K, 3) and gradients (n, 3, K, 3) or None at ``positions`` (n, 3) for a volume
        that sees only distant light: the world's SH plus every baked lamp, unshadowed (nothing occludes)."""
        lmax = self.working_settings.lmax
        coefficients = np.broadcast_to(self.distant, (len(positions),) + self.distant.shape).copy()
        gradient = np.zeros((len(positions), 3) + self.distant.shape) if with_gradient else None
        for lamp in lamps:
            if lamp.mode != "BAKED":
                continue
            value, slope = lamp.sh_and_gradient(positions, lmax)
            coefficients += value
            if with_gradient:
                gradient += slope
        return coefficients, gradient

    def decide(self, volume, checks=None):
        """The volume Auto keeps: the order, gradients and zonal model chosen from ``volume`` (baked
        at the working settings), the user's window applied last. Fills ``report``; with ``checks``
        (``surface_error.CheckProbes``) its ``surface`` section too (``check_surfaces``)."""
        report, settings = self.report, self.settings
        view = self.check_view(volume, checks)
        baked = None
        if view is not None and volume.lamps and settings.lamp_mode == "AUTO":
            volume, baked = self.choose_lamp_storage(volume, view)
        shape = volume.resolution
        flat = volume.coefficients.reshape(-1, volume.coefficients.shape[-2], 3).astype(np.float64)
        valid = volume.probe_state.reshape(-1) != validity.INVALID
        if self.distant is not None:
            report["modelled"].append("distant light only (world and unshadowed lamps), projected analytically")
            report["skipped"].append("rendering: the volume sees no geometry, so nothing occludes or bounces light")
        else:
            self._report_resolution(valid)
            finest = max(self.samples_used) if self.samples_used else (settings.capture_resolution, settings.samples)
            samples = COPIES * finest[1]
            noise = volume.noise.reshape(-1)[valid]
            report["samples"] = {"requested": settings.samples, "used_max": samples, "at_resolution": finest[0],
                                 "noise_target_l00": self.noise_target_l00,
                                 "noise_max": float(noise.max()) if noise.size else 0.0}
            report["modelled"].append(f"adaptive sampling: up to {samples} samples per direction at capture "
                                      f"{finest[0]} to reach relative L00 noise {self.noise_target_l00:.3g}")
            if report["samples"]["noise_max"] > self.noise_target_l00:
                report["skipped"].append(
                    f"part of the noise target: {MAX_SAMPLE_FACTOR}x the requested rays left relative L00 noise "
                    f"{report['samples']['noise_max']:.3g}; raise Samples to reach {self.noise_target_l00:.3g}")
        report.update(truncation_target=self.truncation_target, noise_target=self.noise_target,
                      resolution_target=self.resolution_target)
        if "budget" in report:
            report["modelled"].append(
                f"error budget: truncation {self.truncation_target:.3g} (order {AUTO_MAX_ORDER} leaves "
                f"{report['budget']['truncation_needed_first_pass']:.3g} on the first pass; truncation keeps "
                f"{TRUNCATION_MARGIN:g}x that, at least {TRUNCATION_FLOOR:g}x the tolerance), noise and resolution "
                f"{self.noise_target:.3g} each")
        targets = truncation_targets(settings.tolerance, self.noise_target, self.resolution_error)
        order, per_probe, errors = choose_order(flat, targets[:, None], mask=valid)
        counts = np.bincount(per_probe[valid], minlength=errors.shape[-1])
        report["order"] = {
            "chosen": order,
            "truncation_target_min": float(targets[valid].min()) if np.any(valid) else self.truncation_target,
            "per_probe_histogram": {str(l): int(n) for l, n in enumerate(counts) if n},
            "truncation_error_max": float(errors[valid, order].max()) if np.any(valid) else 0.0,
            "truncation_error_by_order_max": [float(e) for e in (errors[valid].max(axis=0) if np.any(valid)
                                                                 else np.zeros(errors.shape[-1]))],
        }
        if per_probe[valid].size and per_probe[valid].max() > order:
            report["skipped"].append(f"orders above {order}: the tolerance needs order {int(per_probe[valid].max())} "
                                     f"on some probes, above the highest supported order {AUTO_MAX_ORDER}")
        report["modelled"].append(f"SH order {order}: truncation error <= {report['order']['truncation_error_max']:.3g}"
                                  " (one order for the volume: the file stores a single order)")
        count = sh.coeff_count(order)
        coefficients = flat[:, :count]

        gradients = None
        if settings.gradient_mode == "FINITE_DIFFERENCE":
            report["skipped"].append("finite-difference renders: Auto differentiates the capture analytically "
                                     "(6 fewer renders per batch)")
        if volume.gradients is not None:
            grid_gradients = volume.gradients[..., :count, :].astype(np.float64)
            constant, taylor = neighbour_errors(coefficients.reshape(shape + (count, 3)), grid_gradients,
                                                volume.world_from_grid, valid.reshape(shape))
            keep, reason = gradient_decision(constant, taylor, error_budget(settings.tolerance)[0])
            report["gradients"] = {"kept": keep, "reason": reason,
                                   "neighbour_error_constant_median": float(np.median(constant)) if constant.size else 0.0,
                                   "neighbour_error_taylor_median": float(np.median(taylor)) if taylor.size else 0.0}
            (report["modelled"] if keep else report["skipped"]).append(f"gradients {reason}")
            if keep:
                gradients = grid_gradients.reshape(-1, 3, count, 3)

        axis, zonal, residual = zonal_fit(coefficients)
        # The zonal model may use what truncation left of the model budget (the two add in quadrature).
        combined = np.hypot(residual, errors[:, order])
        zonal_ok = bool(np.all(combined[valid] <= targets[valid])) if np.any(valid) else False
        report["zonal"] = {"zonal": zonal_ok, "residual_max": float(residual[valid].max()) if np.any(valid) else 0.0}
        if zonal_ok:
            shared = bool(np.all(np.abs(axis[valid] @ axis[valid][0]) >= 1.0 - 1e-6))
            report["zonal"]["shared_axis"] = axis[valid][0].tolist() if shared else None
            report["modelled"].append(
                f"zonal lighting ({'one axis' if shared else 'one axis per probe'}): {order + 1} values per channel "
                f"instead of {count}; the file keeps full coefficients, set to their zonal part")
            coefficients = zonal
            if gradients is not None:
                report["modelled"].append("zonal coefficients keep full gradients (the axis moves with position)")

        coefficients, gradients = self._window(coefficients, gradients, order)
        kept_settings = dict(settings.to_dict(), lmax=order,
                             gradient_mode=self.working_settings.gradient_mode if gradients is not None else "NONE")
        kept = ProbeVolume(
            shape, volume.world_from_grid, order, coefficients.reshape(shape + (count, 3)),
            gradients=None if gradients is None else gradients.reshape(shape + (3, count, 3)),
            backface_fraction=volume.backface_fraction, probe_state=volume.probe_state, noise=volume.noise,
            lamps=volume.lamps, lamp_visibility=volume.lamp_visibility, settings=kept_settings,
        )
        self.check_surfaces(kept, view, baked)
        return kept.replace(metadata=dict(volume.metadata, auto=report))

    def report_grid(self, rounds, requested):
        """The report's ``grid`` section and sentence: the ``requested`` resolution and every grid baked
        (``rounds``: resolution and surface-error median each), the last one kept."""
        chosen = tuple(rounds[-1]["resolution"])
        self.report["grid"] = {"requested": list(requested), "chosen": list(chosen), "rounds": rounds}
        surface = self.report.get("surface")
        if surface is not None and not surface["met"]:
            self.report["skipped"].append(
                f"a finer grid: a probe at each check point would leave {surface['at_probe_median']:.3g} by itself "
                "(order, noise, capture), which no grid removes" if surface["at_probe_median"] >=
                NOISE_AIM * self.settings.tolerance else
                f"finer grids: at most {GRID_ROUNDS_MAX} refinements and {GRID_PROBES_FACTOR}x the requested probes")
        if len(rounds) == 1:
            return
        history = ", ".join(f"{'x'.join(map(str, entry['resolution']))}: {entry['surface_median']:.3g}"
                            for entry in rounds)
        self.report["modelled"].append(
            f"probe grid {'x'.join(map(str, chosen))} instead of {'x'.join(map(str, requested))}: the surface error "
            f"missed the tolerance, so the spacing shrank along the axes whose neighbours disagree most "
            f"(surface-error median per grid: {history})")

    def check_view(self, volume, checks):
        """What the check probes ``checks`` see (``CheckView``) for ``volume``, baked at the working settings
        with its on-the-fly lamps: CHECK_NORMALS random normals per check probe and the irradiance there
        (the check's SH plus every on-the-fly lamp at the point itself); None without check probes."""
        if checks is None or len(checks.points) == 0:
            return None
        rng = np.random.default_rng(self.settings.seed)
        count = len(checks.points)
        normals = surface_error.random_normals(count * surface_error.CHECK_NORMALS, rng).reshape(count, -1, 3)
        truth = surface_error.check_irradiance(checks.coefficients, volume.lamps, checks.visibility, checks.points,
                                               normals)
        noise = irradiance_noise_gain(AUTO_REFERENCE_ORDER) * np.asarray(checks.noise, dtype=np.float64)
        return CheckView(checks, list(volume.lamps), normals, truth, noise)

    def choose_lamp_storage(self, volume, view):
        """Each on-the-fly lamp of ``volume`` (working settings, every lamp on the fly) baked into the SH
        instead unless keeping it on the fly lowers the surface-error median at the check probes (``view``)
        by more than LAMP_BAKE_SLACK of the tolerance (a baked lamp costs the preview nothing). Both are
        compared at AUTO_MAX_ORDER, the most a baked lamp can keep; lamp by lamp, in order. Returns
        (volume, baked (lamps,) bool); fills the report's ``lamps``."""
        lamps = list(volume.lamps)
        positions = volume.probe_positions().reshape(-1, 3)
        shape, count = volume.resolution, sh.coeff_count(volume.lmax)
        remaining = list(range(len(lamps)))  # the lamps of ``volume`` still on the fly, as numbers in ``lamps``
        entries = []
        current = float(np.median(view.errors(truncated(volume, AUTO_MAX_ORDER))))
        for number, lamp in enumerate(lamps):
            row = remaining.index(number)
            seen = volume.lamp_visibility[row].reshape(-1).astype(np.float64)
            coefficients = volume.coefficients.reshape(-1, count, 3).astype(np.float64)
            gradients = None
            if volume.gradients is None:
                coefficients = coefficients + seen[:, None, None] * lamp.sh(positions, volume.lmax)
            else:
                value, slope = lamp.sh_and_gradient(positions, volume.lmax)
                coefficients = coefficients + seen[:, None, None] * value
                gradients = (volume.gradients.reshape(-1, 3, count, 3) + seen[:, None, None, None] * slope
                             ).reshape(shape + (3, count, 3))
            rest = [other for other in range(len(remaining)) if other != row]
            trial = volume.replace(coefficients=coefficients.reshape(shape + (count, 3)), gradients=gradients,
                                   lamps=[volume.lamps[other] for other in rest],
                                   lamp_visibility=volume.lamp_visibility[rest] if rest else None)
            error = float(np.median(view.errors(truncated(trial, AUTO_MAX_ORDER))))
            choice = error <= current + LAMP_BAKE_SLACK * self.settings.tolerance
            entries.append({"name": lamp.name, "kind": lamp.kind, "mode": "BAKED" if choice else "ON_THE_FLY",
                            "surface_median_baked": error, "surface_median_on_the_fly": current})
            if choice:
                remaining.remove(number)
                volume, current = trial, error
        self.report["lamps"] = entries
        for entry in entries:
            self.report["modelled"].append(
                f"lamp {entry['name']!r} ({entry['kind']}) {entry['mode'].lower().replace('_', ' ')}: surface-error "
                f"median at order {AUTO_MAX_ORDER} {entry['surface_median_baked']:.3g} baked, "
                f"{entry['surface_median_on_the_fly']:.3g} on the fly (baked unless on the fly is better by more "
                f"than {LAMP_BAKE_SLACK:g} x the tolerance)")
        baked = np.ones(len(lamps), dtype=bool)
        baked[remaining] = False
        return volume, baked

    def check_surfaces(self, volume, view, baked=None):
        """The report's ``surface`` section: ``volume``'s surface error estimated at the check probes of
        ``view`` (``CheckView``, or None when the bake captured none), the check probes' own noise taken
        out (docs/quality.md); ``baked`` marks the view's lamps baked into ``volume``'s SH."""
        tolerance = self.settings.tolerance
        if view is None:
            self.report["surface"] = None
            self.report["skipped"].append("the surface-error estimate: no check probe could be placed at least "
                                          "the margin from geometry")
            return
        checks = view.checks
        count = len(checks.points)
        errors = view.errors(volume)
        estimate = surface_error.surface_estimate(errors, view.noise)
        # The part a probe at the check point itself would have (the volume's order): what no grid removes.
        baked = np.zeros(len(view.lamps), dtype=bool) if baked is None else baked
        own = checks.coefficients.copy()
        for lamp, seen in zip(np.array(view.lamps, dtype=object)[baked], checks.visibility[baked]):
            own = own + seen[:, None, None] * lamp.sh(checks.points, int(round(math.sqrt(own.shape[1]))) - 1)
        at_probe = surface_error.surface_errors(surface_error.check_irradiance(
            own[:, :sh.coeff_count(volume.lmax)], volume.lamps, checks.visibility[~baked], checks.points,
            view.normals), view.truth)
        estimate["at_probe_median"] = float(np.median(at_probe))
        estimate["interpolation_median"] = float(np.median(np.sqrt(np.maximum(0.0, errors**2 - at_probe**2
                                                                               - view.noise[:, None] ** 2))))
        margin = surface_error.surface_margin(volume.world_from_grid, volume.resolution)
        estimate.update(margin=margin, normals_per_point=surface_error.CHECK_NORMALS,
                        met=estimate["median"] <= tolerance)
        self.report["surface"] = estimate
        sentence = (f"surface error (relative irradiance at {count} check probes at random points >= {margin:.3g} m "
                    f"from geometry, {surface_error.CHECK_NORMALS} random normals each, interpolation included): "
                    f"median {estimate['median']:.3g}, p90 {estimate['p90']:.3g}, max {estimate['max']:.3g}; a probe "
                    f"at each point would leave {estimate['at_probe_median']:.3g}, interpolation adds "
                    f"{estimate['interpolation_median']:.3g} (medians)")
        if estimate["met"]:
            self.report["modelled"].append(f"{sentence}; within the tolerance {tolerance:g}")
        else:
            self.report["skipped"].append(f"the tolerance {tolerance:g} at surfaces: {sentence}")

    def _report_resolution(self, valid):
        """The report's ``resolution`` section and its sentences, from ``captures``."""
        requested, working = self.settings.capture_resolution, self.working_settings.capture_resolution
        errors = self.resolution_error[valid]
        again = [record for record in self.captures if record["again"]]
        chosen = max((record["resolution"] for record in again), default=working)
        section = {"requested": requested, "working": working, "chosen_max": chosen,
                   "target": self.resolution_target, "probes_again": sum(record["again"] for record in again),
                   "error_max_first": max((record["error_max"] for record in self.captures), default=0.0),
                   "error_max": float(errors.max()) if errors.size else 0.0, "chunks": self.captures}
        self.report["resolution"] = section
        if working != requested:
            self.report["modelled"].append(f"capture resolution {working} instead of {requested}: the resolution "
                                           "check bins pixels 2 x 2, which needs an even resolution")
        first = (f"the first pass at capture {working} left a discretisation error up to "
                 f"{section['error_max_first']:.3g} (this pass against its pixels binned 2 x 2, first order)")
        if not again:
            self.report["modelled"].append(f"capture resolution {working}: {first}, within the resolution target "
                                           f"{self.resolution_target:.3g}")
        else:
            self.report["modelled"].append(
                f"capture resolution {chosen} for {section['probes_again']} probes: {first}, above the resolution "
                f"target {self.resolution_target:.3g}, and error ~ 1 / R asks for {chosen}; measured again there: "
                f"{section['error_max']:.3g}; the samples were spread over the finer pixels (noise follows rays, not pixels)")
        if any(record["capped"] for record in self.captures) and section["error_max"] > self.resolution_target:
            cap = resolution_cap(requested)
            self.report["skipped"].append(
                f"capture resolutions above {cap} (the cap: {MAX_RESOLUTION_FACTOR}x the request or "
                f"{MAX_CAPTURE_RESOLUTION}): the discretisation error stays up to {section['error_max']:.3g} against "
                f"the resolution target {self.resolution_target:.3g}, and the order takes less of the tolerance")

    def _window(self, coefficients, gradients, order):
        """The user's window on the chosen order; records what it cost the probe that lost the most peak."""
        settings = self.settings
        if settings.window == "NONE":
            return coefficients, gradients
        # Min-ringing keeps the irradiance non-negative here (docs/quality.md, "Window").
        windowed, gradients, factors = sh.window_probes(coefficients, gradients, settings.window,
                                                        settings.window_width or None, nonnegative="irradiance")
        worst = int(np.argmin(factors[:, -1])) if len(factors) else 0
        cost = window_cost(coefficients[worst], windowed[worst])
        self.report["window"] = {"kind": settings.window, **{k: float(v) for k, v in cost.items()}}
        self.report["modelled"].append(f"{settings.window} window: irradiance minimum {cost['min_after']:.3g}, "
                                       f"peak lowered by {100.0 * cost['peak_loss']:.2f}%")
        return windowed, gradients
