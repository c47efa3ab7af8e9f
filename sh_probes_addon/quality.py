"""Auto mode's error estimates and limits and the numerical guards of a bake, bpy-free (docs/quality.md
has the formulas). ``auto_plan.AutoPlan`` makes Auto's decisions from them and writes its report.

Every decision uses one error measure, the relative RMS irradiance error over all normals,

    err(delta) = sqrt(sum_l A_l^2 |delta_l|^2) / (pi c_00),

Parseval's theorem for the cosine-convolved difference ``delta`` divided by the mean irradiance
pi c_00 / sqrt(4 pi) of the probe (both over sqrt(4 pi)), on Rec. 709 luminance. A Dirac sun has
err 0.144 at order 2 and 0.032 at order 8; a constant sky has 0 at every order.

The tolerance T bounds the median of the error at surfaces between probes (its p90 is aimed at
SURFACE_P90_AIM x T). A probe's own error (truncation, noise, the capture's resolution) reaches a
surface through interpolation, so what counts is the distribution of the per-probe errors, not their
worst: ``budget_statistic`` is max(median, p90 / SURFACE_P90_AIM), at most a target exactly when the
median is and the p90 is within SURFACE_P90_AIM times it. The at-probe errors get AT_PROBE_SHARE x T
(in quadrature, interpolation gets the rest), split in quadrature into three shares, so truncation^2 +
resolution^2 + noise^2 <= (AT_PROBE_SHARE T)^2 in that statistic. Before anything is rendered the
shares are fixed (``error_budget``); after the first pass, truncation keeps only what the highest order
needs and noise and resolution share the rest (``shared_budget``); the order is the lowest whose
truncation error meets the truncation share (``choose_order``): truncation is a bias neighbouring probes
share, so interpolation keeps it whole.
"""

import math

import numpy as np

from . import sh, visibility_grid
from .capture import LUMINANCE, noise_estimate, project
from .sh.checks import finite_array
from .surface_error import removed_in_quadrature

__all__ = [
    "AUTO_REFERENCE_ORDER",
    "AUTO_MAX_ORDER",
    "NOISE_SHARE",
    "RESOLUTION_SHARE",
    "TRUNCATION_MARGIN",
    "RESOLUTION_MARGIN",
    "NOISE_GAIN_MIN",
    "TRUNCATION_FLOOR",
    "MAX_RESOLUTION_FACTOR",
    "MAX_CAPTURE_RESOLUTION",
    "RESOLUTION_STEP",
    "CONVERGENCE_ORDER_MIN",
    "CONVERGENCE_ORDER_MAX",
    "MIN_SAMPLES_PER_COPY",
    "FIRST_PASS_SAMPLES_PER_COPY",
    "GRADIENT_GAIN",
    "MAX_SAMPLE_FACTOR",
    "NOISE_AIM",
    "REJECT_NON_FINITE_FRACTION",
    "LAMP_BAKE_SLACK",
    "SURFACE_P90_AIM",
    "VISIBILITY_SHARE",
    "VISIBILITY_NODES_MAX",
    "AT_PROBE_SHARE",
    "INTERPOLATED_NOISE",
    "budget_statistic",
    "at_probe_target",
    "error_budget",
    "shared_budget",
    "resolved_budget",
    "relative_irradiance_error",
    "truncation_errors",
    "binned",
    "level_changes",
    "convergence_order",
    "resolution_errors",
    "resolution_cap",
    "resolution_step_up",
    "resolution_for",
    "again_limit",
    "samples_at_resolution",
    "choose_order",
    "irradiance_noise_gain",
    "surface_noise_gain",
    "samples_for_noise",
    "sample_to_target",
    "neighbour_errors",
    "gradient_decision",
    "zonal_fit",
    "window_cost",
    "repair_non_finite",
    "truncated",
    "refinement_candidates",
]

AUTO_REFERENCE_ORDER = 16  # Auto bakes this many bands, measures the truncation error, then truncates
AUTO_MAX_ORDER = 8  # the UI's and the preview's highest order
AT_PROBE_SHARE = 0.7  # the probes' own errors may use this fraction of T at surfaces, interpolation the rest
INTERPOLATED_NOISE = (2.0 / 3.0) ** 1.5  # RMS of a probe's independent noise left between probes (trilinear)
NOISE_SHARE = 0.5  # noise may use this fraction of the at-probe target
RESOLUTION_SHARE = 0.5  # the capture's discretisation may use this fraction (docs/quality.md, "Error budget")
TRUNCATION_MARGIN = 1.5  # after the first pass truncation keeps this times what AUTO_MAX_ORDER leaves ...
RESOLUTION_MARGIN = 1.5  # ... resolution this times what the first pass's capture left, noise the rest ...
NOISE_GAIN_MIN = 1.1  # ... when that raises the noise target by this factor at least
TRUNCATION_FLOOR = 0.25  # ... and at least this fraction of the tolerance
MAX_RESOLUTION_FACTOR = 4  # Auto captures at most this many times the requested resolution ...
MAX_CAPTURE_RESOLUTION = 48  # ... and at most this (unless the request is finer)
RESOLUTION_STEP = 4  # Auto's capture resolutions are multiples of this: the order check bins pixels twice
CONVERGENCE_ORDER_MIN = 1.0  # the resolution error falls at least as 1 / R (an emitter smaller than a pixel) ...
CONVERGENCE_ORDER_MAX = 2.0  # ... and at most as 1 / R^2 (edges and smooth light: benchmarks/capture_resolution.py)
MIN_SAMPLES_PER_COPY = 4  # a finer capture's floor per pixel (8 hid Cycles' centred first sample: docs/quality.md)
FIRST_PASS_SAMPLES_PER_COPY = 4  # Auto's first pass renders at most this many; adaptive sampling adds the rest
# (8 while Cycles' blue-noise pattern made a resumed bake's check probes render otherwise: docs/quality.md, "Samples")
GRADIENT_GAIN = 0.5  # gradients stay when their Taylor prediction at least halves the neighbour error
MAX_SAMPLE_FACTOR = 16  # adaptive sampling renders at most this many times the requested samples
VISIBILITY_SHARE = 1.0  # on-the-fly lamps' interpolated visibility may add an RMS surface error of this x T
VISIBILITY_NODES_MAX = 2**17  # visibility-grid nodes per on-the-fly lamp Auto casts shadow rays at, at most
NOISE_AIM = 0.9  # adaptive sampling aims this far under the target: the two-copy estimate is itself noisy
REJECT_NON_FINITE_FRACTION = 0.01  # a probe with more non-finite pixels than this is rejected, not repaired
LAMP_BAKE_SLACK = 0.5  # Auto bakes lamps while they change the check probes' irradiance by an RMS of this x T at most
SURFACE_P90_AIM = 3.0  # the p90 of the surface error is aimed at this x T (issue 16)


def _luminance(coefficients):
    """(..., K) luminance coefficients of (..., K, 3) RGB ones."""
    return finite_array("coefficients", coefficients) @ LUMINANCE


def _band_energies(luminance):
    """|c_l|^2 per band, (..., L+1), of luminance coefficients (..., K)."""
    lmax = math.isqrt(luminance.shape[-1]) - 1
    l, _ = sh.degree_order(lmax)
    return np.stack([np.sum(luminance[..., l == band] ** 2, axis=-1) for band in range(lmax + 1)], axis=-1)


def budget_statistic(errors):
    """What per-probe errors (n,) add up to at surfaces, in one number to hold against a target:
    max(median, p90 / SURFACE_P90_AIM). It is at most a target exactly when the median is and the p90
    is within SURFACE_P90_AIM times it, the two things T promises at surfaces; 0 for no probes."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if not errors.size:
        return 0.0
    return float(max(np.median(errors), np.percentile(errors, 90) / SURFACE_P90_AIM))


def at_probe_target(tolerance):
    """The share of a tolerance the probes' own errors may use (``budget_statistic``): AT_PROBE_SHARE x T."""
    tolerance = float(tolerance)
    if not tolerance > 0.0:
        raise ValueError(f"tolerance must be > 0, got {tolerance}")
    return AT_PROBE_SHARE * tolerance


def error_budget(tolerance):
    """(truncation, noise, resolution) targets of a tolerance's ``at_probe_target``: noise NOISE_SHARE of
    it, resolution RESOLUTION_SHARE, truncation the rest in quadrature."""
    at_probe = at_probe_target(tolerance)
    noise, resolution = NOISE_SHARE * at_probe, RESOLUTION_SHARE * at_probe
    return math.sqrt(at_probe**2 - noise**2 - resolution**2), noise, resolution


def shared_budget(tolerance, truncation_needed):
    """(truncation, noise, resolution) targets once a first pass has measured ``truncation_needed``,
    the ``budget_statistic`` of the probes' truncation errors at AUTO_MAX_ORDER: truncation keeps
    TRUNCATION_MARGIN times that, at least TRUNCATION_FLOOR of the at-probe target and at most its
    ``error_budget`` share; noise and resolution split what is left equally. More samples and pixels
    cost render time, a higher order only storage, so the order takes no more than it needs."""
    fixed, _, _ = error_budget(tolerance)
    at_probe = at_probe_target(tolerance)
    truncation = min(fixed, max(TRUNCATION_FLOOR * at_probe, TRUNCATION_MARGIN * float(truncation_needed)))
    rest = math.sqrt((at_probe**2 - truncation**2) / 2.0)
    return truncation, rest, rest


def resolved_budget(tolerance, truncation, noise, resolution, resolution_level):
    """(truncation, noise, resolution) targets once the first render batch's capture is measured, from
    ``shared_budget``'s and the ``budget_statistic`` of that batch's resolution errors, ``resolution_level``:
    resolution keeps RESOLUTION_MARGIN times it (at most its target) and noise takes the rest of the
    at-probe target in quadrature, since samples are what the renders then cost; unless that raises the
    noise target by less than NOISE_GAIN_MIN, which saves few samples and would change every one drawn."""
    at_probe = at_probe_target(tolerance)
    kept = min(float(resolution), RESOLUTION_MARGIN * float(resolution_level))
    freed = math.sqrt(max(at_probe**2 - truncation**2 - kept**2, 0.0))
    return (truncation, freed, kept) if freed >= NOISE_GAIN_MIN * noise else (truncation, noise, resolution)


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
    """The lowest order whose truncation error meets ``target`` in ``budget_statistic`` over the probes.

    coefficients (n, K, 3) at the reference order; ``mask`` (n,) bool selects the probes that count (valid
    ones). Returns (order, needed, per-probe orders (n,), truncation errors (n, L+1)): ``needed`` is the
    lowest order meeting the target (the reference order when none does), ``order`` that capped at
    ``max_order``; a probe's order is the lowest at which it alone meets the target, for the report.
    """
    errors = truncation_errors(coefficients)
    meets = errors <= target
    per_probe = np.where(np.any(meets, axis=-1), np.argmax(meets, axis=-1), errors.shape[-1] - 1)
    counted = errors if mask is None else errors[np.asarray(mask, dtype=bool)]
    levels = np.array([budget_statistic(counted[:, order]) for order in range(errors.shape[-1])])
    needed = int(np.argmax(levels <= target)) if np.any(levels <= target) else errors.shape[-1] - 1
    return min(int(max_order), needed), needed, per_probe, errors


def binned(images, height, width, factor=2):
    """Captures (n, H*W, C), rows top to bottom, with every pixel replaced by the mean of its ``factor`` x
    ``factor`` block: the same pixels at 1 / factor the resolution, kept on the fine grid. Both layouts
    nest (the equal-area map cuts [-1, 1]^2 into R x R equal squares; so does a panorama) and Cycles'
    pixel value is the mean over its area, so this projected through the fine basis is exactly the
    coarser capture's projection."""
    images = np.asarray(images, dtype=np.float64)
    if height % factor or width % factor:
        raise ValueError(f"binning {factor} x {factor} needs a capture of multiples of {factor}, "
                         f"got {height} x {width}")
    blocks = images.reshape(images.shape[0], height // factor, factor, width // factor, factor, images.shape[-1])
    means = blocks.mean(axis=(2, 4), keepdims=True)
    return np.broadcast_to(means, blocks.shape).reshape(images.shape)


def level_changes(copy_a, copy_b, height, width, basis, levels=2):
    """How each probe's projection changes from R / 2^j to R / 2^(j+1), in err's measure: (changes (n, levels),
    their noise (n, levels)) of two independent copies (n, H*W, 3) of a capture projected by ``basis``.
    The copies' half difference (a - b) / 2, binned the same way, has the noise of their mean: it is
    removed in quadrature and returned (on a noisy capture it is as large as what is left)."""
    mean, half_difference = 0.5 * (copy_a + copy_b), 0.5 * (copy_a - copy_b)
    reference = project(mean, basis[:, :1])
    changes, noises = [], []
    fine_mean, fine_noise = mean, half_difference
    for level in range(levels):
        factor = 2 ** (level + 1)
        coarse_mean, coarse_noise = binned(mean, height, width, factor), binned(half_difference, height, width, factor)
        signal = relative_irradiance_error(project(fine_mean - coarse_mean, basis), reference)
        noise = relative_irradiance_error(project(fine_noise - coarse_noise, basis), reference)
        changes.append(removed_in_quadrature(signal, noise))
        noises.append(noise)
        fine_mean, fine_noise = coarse_mean, coarse_noise
    return np.stack(changes, axis=-1), np.stack(noises, axis=-1)


def convergence_order(changes, valid=None):
    """The order p, e(R) ~ R^-p, of a batch's resolution error from the ``level_changes`` (n, 2) of the probes
    that count (``valid`` (n,) bool): the change from R/2 to R/4 is 2^p times that from R to R/2, pooled
    over the probes by their squares (one probe's ratio is noisy), within [CONVERGENCE_ORDER_MIN,
    CONVERGENCE_ORDER_MAX], the minimum where nothing changes. A 3 px coarsest level (R = 12) reads low
    (1.36-1.62 where the real order is 2: benchmarks/capture_resolution.py), so the estimate errs high."""
    changes = np.asarray(changes, dtype=np.float64)[slice(None) if valid is None else np.asarray(valid, dtype=bool)]
    fine, coarse = np.sum(changes[:, 0] ** 2), np.sum(changes[:, 1] ** 2)
    if not fine > 0.0:
        return CONVERGENCE_ORDER_MIN
    return float(np.clip(0.5 * math.log2(max(coarse / fine, 1.0)), CONVERGENCE_ORDER_MIN, CONVERGENCE_ORDER_MAX))


def resolution_errors(copy_a, copy_b, height, width, basis, valid=None):
    """Discretisation error (n,) of each probe's capture at its resolution, in err's measure, the noise
    (n,) of that estimate and the batch's convergence order p.

    copy_a, copy_b (n, H*W, 3): two independent copies of the capture; ``basis`` (H*W, K) its projection;
    ``valid`` (n,) bool the probes whose order counts. With e(R) = C R^-p, c_R - c_(R/2) = -(2^p - 1) e(R):
    err of that difference over 2^p - 1 is the error at R (Richardson). p is the batch's
    (``convergence_order``, binned again to R / 4), CONVERGENCE_ORDER_MIN (a bound) where R is not a
    multiple of 4. The difference's own noise is removed in quadrature (``level_changes``)."""
    measurable = height % 4 == 0 and width % 4 == 0
    changes, noise = level_changes(copy_a, copy_b, height, width, basis, levels=2 if measurable else 1)
    order = convergence_order(changes, valid) if measurable else CONVERGENCE_ORDER_MIN
    scale = 2.0**order - 1.0
    return changes[:, 0] / scale, noise[:, 0] / scale, order


def resolution_cap(requested):
    """The finest capture resolution Auto may choose for a ``requested`` one: MAX_RESOLUTION_FACTOR
    times it or MAX_CAPTURE_RESOLUTION, whichever is less, never below the request."""
    return max(int(requested), min(MAX_RESOLUTION_FACTOR * int(requested), MAX_CAPTURE_RESOLUTION))


def resolution_step_up(resolution):
    """The smallest multiple of RESOLUTION_STEP at or above ``resolution``: a capture resolution Auto can
    check (its order is measured from pixels binned twice)."""
    return -(-int(resolution) // RESOLUTION_STEP) * RESOLUTION_STEP


def resolution_for(error, resolution, target, requested=None, order=CONVERGENCE_ORDER_MIN):
    """(capture resolution, capped) meeting ``target`` from a discretisation ``error`` at ``resolution``.

    The error falls as R^-order (``resolution_errors``' order): R' = R (error / target)^(1 / order), rounded
    up to a multiple of RESOLUTION_STEP (binning twice, and the tile map's kink along pixel diagonals,
    need it), within ``resolution_cap`` of ``requested`` (default ``resolution``) rounded down to that
    step; ``capped`` says the cap stopped short of the target.
    """
    cap = resolution_cap(resolution if requested is None else requested)
    cap -= cap % RESOLUTION_STEP
    if error <= target:
        return int(resolution), False
    wanted = math.ceil(resolution * (error / target) ** (1.0 / order) * (1.0 - 1e-12))  # an exact fit is not rounded up
    wanted = resolution_step_up(wanted)
    return max(int(resolution), min(wanted, cap)), wanted > cap


def again_limit(errors, target):
    """The resolution bound above which a probe is captured again, from the bounds ``errors`` (n,) of the
    probes that count: inf when their ``budget_statistic`` s meets ``target`` already; ``target`` when their
    median misses it (every probe above it goes); else SURFACE_P90_AIM x ``target``, the p90 aim: only
    the tail above it goes, which brings the p90 within the aim and leaves the median as it is. Captured
    again at R (s / target)^(1 / p) (errors ~ R^-p, one p for the batch), the probes at or under the
    median (or the p90) end within the target (or its aim), so the statistic meets the target."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if budget_statistic(errors) <= target:
        return math.inf
    return float(target) if np.median(errors) > target else SURFACE_P90_AIM * float(target)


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


def surface_noise_gain(lmax):
    """G_s with RMS irradiance noise at surfaces between probes = G_s x the probes' relative L00 noise:
    ``irradiance_noise_gain`` times INTERPOLATED_NOISE. The noise is independent from probe to probe, and
    trilinear weights w average a cell's eight to sqrt(sum w^2) of one; over points uniform in the cell
    E[sum w^2] = E[(1 - t)^2 + t^2]^3 = (2/3)^3. Truncation and resolution errors are alike in neighbouring
    probes and keep their size between them."""
    return irradiance_noise_gain(lmax) * INTERPOLATED_NOISE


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
    The ``budget_statistic`` of the probes' noise (``capture.noise_estimate``) sets the extra samples; passes combine
    weighted by their sample counts, copy by copy, so the copies stay independent.
    Returns ((mean, copy_a, copy_b), total samples, noise (n,)).
    """
    _, copy_a, copy_b = first
    total = int(samples)
    noise = noise_estimate(copy_a, copy_b, solid_angles)
    number = 0
    while True:
        wanted = samples_for_noise(budget_statistic(noise), total, target, max_samples)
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


def refinement_candidates(resolution, max_nodes=VISIBILITY_NODES_MAX):
    """The visibility refinements Auto tries for a grid of ``resolution`` probes, cheapest first: one k
    for every axis, 1, 2, 4, ... up to visibility_grid.MAX_REFINEMENT, while the visibility grid keeps
    at most ``max_nodes`` nodes (refinement 1 always). Returns ([(k, k, k)], capped): ``capped`` when the
    node budget, not MAX_REFINEMENT, stopped the list."""
    probes = int(np.prod(resolution))
    candidates, k = [(1, 1, 1)], 2
    while k <= visibility_grid.MAX_REFINEMENT:
        if probes * k**3 > max_nodes:
            return candidates, True
        candidates.append((k, k, k))
        k *= 2
    return candidates, False
