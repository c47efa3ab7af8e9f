"""Auto quality for one bake, bpy-free: ``AutoPlan`` makes the decisions (capture, samples, order,
gradients, zonal model, lamp storage, visibility refinement, window, surface error) from ``quality``'s
estimates and leaves them as data in its report; ``auto_sentences.auto_sentences`` alone writes the
report's sentences from that data. docs/quality.md explains every decision.
"""

import math
from typing import NamedTuple

import numpy as np

from . import sh, surface_error, validity, visibility_grid
from .auto_sentences import auto_sentences
from .auto_visibility import EDGE_NORMALS, EDGE_POINTS, VisibilityNodes
from .capture import COPIES, noise_estimate, project
from .errors import BakeError
from .lamps import add_shadowed_lamps
from .quality import (
    AUTO_MAX_ORDER,
    AUTO_REFERENCE_ORDER,
    CONVERGENCE_ORDER_MIN,
    FIRST_PASS_SAMPLES_PER_COPY,
    LAMP_BAKE_SLACK,
    MAX_SAMPLE_FACTOR,
    SURFACE_P90_AIM,
    VISIBILITY_SHARE,
    again_limit,
    at_probe_target,
    budget_statistic,
    choose_order,
    error_budget,
    gradient_decision,
    irradiance_noise_gain,
    neighbour_errors,
    resolution_errors,
    resolution_for,
    resolution_step_up,
    resolved_budget,
    sample_to_target,
    samples_at_resolution,
    shared_budget,
    surface_noise_gain,
    truncated,
    truncation_errors,
    window_cost,
    zonal_fit,
)
from .settings import BakeSettings

__all__ = ["CheckView", "AutoPlan"]


class CheckView(NamedTuple):
    """The check probes (``surface_error.CheckProbes``) as Auto compares volumes with them: the working
    volume's on-the-fly ``lamps`` (their visibility rows in ``checks``), random ``normals`` (n, M, 3), the
    ``truth`` there (n, M, 3), each check probe's relative irradiance ``noise`` (n,) and the truth as its
    capture's two halves see it, ``halves`` (2, n, M, 3), whose mean ``truth`` is."""

    checks: object
    lamps: list
    normals: np.ndarray
    truth: np.ndarray
    noise: np.ndarray
    halves: np.ndarray

    def estimate(self, predicted):
        """``surface_error.surface_estimate`` of the irradiance ``predicted`` (n, M, 3) at the check
        points and normals (``irradiance``): the check probes' own noise taken out."""
        return surface_error.surface_estimate(predicted, self.halves, self.noise)

    def irradiance(self, volume):
        """``volume``'s irradiance (n, M, 3) at the check points and normals, as ``ProbeVolume.irradiance``
        reads it: the grid is sampled once per point, not once per normal."""
        points, normals = self.checks.points, self.normals
        seen = volume.visibility_at(np.broadcast_to(points[:, None], normals.shape), normals) if volume.lamps \
            else np.zeros((0,) + normals.shape[:2])
        return surface_error.check_irradiance(volume.sample(points), volume.lamps, seen, points, normals)

    def change_rms(self, predicted, reference):
        """The RMS over the check points and normals of |E_predicted - E_reference| / |truth|, both
        irradiances (n, M, 3) as ``irradiance`` reads them: what one volume changes at surfaces against
        another, paired (the check probes' noise is in neither)."""
        change = predicted - reference
        return float(np.sqrt(np.mean(surface_error.surface_errors(self.truth + change, self.truth) ** 2)))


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
                      capture_resolution=resolution_step_up(settings.capture_resolution),
                      lamp_mode="ON_THE_FLY" if settings.lamp_mode == "AUTO" else settings.lamp_mode,
                      visibility_refinement=(1, 1, 1))  # Auto chooses the refinement from the check probes
        self.working_settings = BakeSettings.from_dict(values)
        self.distant = None  # set by the bake: the world's SH when the volume sees only distant light
        self.samples_used = []  # (capture resolution, samples per copy), one entry per render
        self.resolution_error = np.zeros(int(np.prod(settings.resolution)))  # per probe, at its final capture
        self.captures = []  # per render batch: what choose_capture decided, with its numbers
        self.report = {"tolerance": settings.tolerance, "modelled": [], "skipped": []}
        self._nodes = VisibilityNodes([])  # decide's shadow rays at visibility-grid nodes

    def _set_budget(self, truncation, noise, resolution):
        self.truncation_target, self.noise_target, self.resolution_target = truncation, noise, resolution
        self.noise_target_l00 = noise / surface_noise_gain(AUTO_REFERENCE_ORDER)

    def first_pass_samples(self, requested):
        """Samples per copy of a render batch's first pass for ``requested`` per copy: at most
        FIRST_PASS_SAMPLES_PER_COPY, since adaptive sampling brings every batch to the noise target from
        there (``sample_to_target``) and a request above what the noise needs would only cost time."""
        return int(min(requested, FIRST_PASS_SAMPLES_PER_COPY))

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

        ``first`` is (mean, copy_a, copy_b); ``valid`` (n,) the probes that count. The valid probes'
        ``resolution_errors`` must meet the resolution target in ``budget_statistic`` (median within it,
        p90 within SURFACE_P90_AIM x it). When it does not, the valid probes above the ``again_limit``
        go again, at the resolution that brings the statistic to the target (``resolution_for``: every
        error, and so the statistic, falls as R^-p, p the batch's measured order), with the rays that their noise needs
        (``samples_at_resolution``). Returns (again (n,) bool, resolution, samples per copy).
        """
        mean, copy_a, copy_b = first
        resolution = int(height)  # a tile is R x R, a panorama R x 2R
        valid = np.asarray(valid, dtype=bool)
        if not self.captures and np.any(valid):  # the first render batch shares out the budget
            truncation = truncation_errors(project(mean, basis))[:, AUTO_MAX_ORDER]
            needed = budget_statistic(truncation[valid])
            self._set_budget(*shared_budget(self.settings.tolerance, needed))
            self.report["budget"] = {"truncation_needed_first_pass": needed}
        # The estimates, their noise taken out: a probe's is noisy, the median and p90 over probes are not.
        errors, _, order = resolution_errors(copy_a, copy_b, height, width, basis, valid)
        self.resolution_error[flat] = errors
        counted = errors[valid]
        level = budget_statistic(counted)
        if not self.captures and np.any(valid) and level <= self.resolution_target:
            before = self.noise_target
            self._set_budget(*resolved_budget(self.settings.tolerance, self.truncation_target, self.noise_target,
                                              self.resolution_target, level))
            if self.noise_target != before:
                self.report["budget"]["resolution_measured_first_pass"] = level
        limit = again_limit(counted, self.resolution_target)
        again = valid & (errors > limit)
        worst = float(counted.max()) if counted.size else 0.0
        record = {"probes": int(len(flat)), "again": int(np.count_nonzero(again)), "error_max": worst,
                  "error_median": float(np.median(counted)) if counted.size else 0.0,
                  "error_p90": float(np.percentile(counted, 90)) if counted.size else 0.0, "error_level": level,
                  "limit": limit if math.isfinite(limit) else None,
                  "order": order, "resolution": resolution, "capped": False, "samples_per_copy": int(samples)}
        self.captures.append(record)
        if not np.any(again):
            return again, resolution, int(samples)
        chosen, capped = resolution_for(level, resolution, self.resolution_target, self.settings.capture_resolution,
                                        order)
        if chosen == resolution:  # the cap is the resolution already: more pixels are not allowed
            record["capped"] = True
            return np.zeros_like(again), resolution, int(samples)
        noise = budget_statistic(noise_estimate(copy_a[again], copy_b[again], solid_angles))
        spread = samples_at_resolution(noise, samples, resolution, chosen, self.noise_target_l00,
                                       self.max_rays())
        record.update(resolution=chosen, capped=capped, samples_per_copy=spread, noise_level=noise)
        return again, chosen, spread

    def record_capture(self, flat, copy_a, copy_b, height, width, basis):
        """The resolution errors of probes captured again (``flat``), measured at their new capture."""
        errors, _, order = resolution_errors(copy_a, copy_b, height, width, basis)
        self.resolution_error[flat] = errors
        record = self.captures[-1]
        record["order_after"] = order
        record["error_max_after"] = max(record.get("error_max_after", 0.0), float(errors.max()))

    def progress_state(self, captures_from=0, samples_from=0):
        """What a render batch left in this plan for the later ones and ``decide``, JSON-ready, for a
        checkpoint: the error budget, and the ``captures`` and ``samples_used`` entries from the given
        positions on (those the batch added; ``resolution_error`` is kept per probe by the caller)."""
        return {"budget": [float(self.truncation_target), float(self.noise_target), float(self.resolution_target)],
                "budget_report": self.report.get("budget"), "captures": self.captures[captures_from:],
                "samples_used": [[int(resolution), int(total)]
                                 for resolution, total in self.samples_used[samples_from:]]}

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

    def decide(self, volume, checks=None, node_visibility=None):
        """The volume Auto keeps: the order, gradients and zonal model chosen from ``volume`` (baked
        at the working settings), the user's window applied last. Fills ``report``; with ``checks``
        (``surface_error.CheckProbes``) its ``surface`` section too (``check_surfaces``), and with
        ``node_visibility`` too (``Bake.visibility_at_nodes``: (probes, nodes, refinement, rows) -> the
        visibility (rows, m) of those lamps at those nodes of those probes' blocks) the visibility
        refinement of the lamps left on the fly (``choose_visibility``)."""
        report, settings = self.report, self.settings
        metadata = volume.metadata
        view = self.check_view(volume, checks)
        self._nodes = VisibilityNodes([] if view is None else view.lamps)  # kept for every choice below
        baked = None
        if view is not None and volume.lamps and settings.lamp_mode == "AUTO":
            at_probes = volume.visibility_at(volume.probe_positions().reshape(-1, 3))  # a baked lamp's shadowing
            if node_visibility is not None:  # on the fly is compared at the visibility refinement it would keep
                volume = self.choose_visibility(volume, view, np.arange(len(view.lamps)), node_visibility)
            on_the_fly = volume
            volume, baked = self.choose_lamp_storage(volume, view, at_probes)
        kept = self._model(volume, view, baked, node_visibility)
        if baked is not None and baked.any() and not report["surface"]["met"]:
            kept = self._on_the_fly_if_lower(kept, on_the_fly, view, node_visibility)
        self._write_sentences()
        return kept.replace(metadata=dict(metadata, auto=report))

    def _on_the_fly_if_lower(self, kept, on_the_fly, view, node_visibility):
        """``kept``, the volume with some lamps baked that misses T, or ``on_the_fly`` (every lamp on the fly)
        taken through the same decisions, when its surface estimate is lower. The storage was compared at
        order 8 with gradients; the volume kept may have dropped both."""
        report = self.report
        with_baked = dict(report)  # _model replaces the sections it writes, so a shallow copy restores them
        missed = report["surface"]["median"]
        trial = self._model(on_the_fly, view, np.zeros(len(on_the_fly.lamps), dtype=bool), node_visibility)
        if report["surface"]["median"] >= missed:
            report.clear()
            report.update(with_baked)
            return kept
        for entry in report["lamps"]:
            entry["mode"] = "ON_THE_FLY"
        report["lamps_on_the_fly"] = {"baked_surface_median": missed, "surface_median": report["surface"]["median"]}
        return trial

    def _model(self, volume, view, baked, node_visibility):
        """The rest of ``decide`` for ``volume`` with lamp storage ``baked`` (or None): order, gradients,
        zonal model, window, the visibility refinement of the lamps on the fly and the surface estimate."""
        report, settings = self.report, self.settings
        if baked is not None and not volume.lamps:  # every lamp baked: no visibility grid is left to refine
            report.pop("visibility", None)
            volume = volume.replace(lamp_visibility=None, visibility_refinement=(1, 1, 1))
        shape = volume.resolution
        flat = volume.coefficients.reshape(-1, volume.coefficients.shape[-2], 3).astype(np.float64)
        valid = volume.probe_state.reshape(-1) != validity.INVALID
        if self.distant is None:
            self._record_resolution(valid)
            finest = max(self.samples_used) if self.samples_used else (settings.capture_resolution, settings.samples)
            noise = volume.noise.reshape(-1)[valid]
            report["samples"] = {"requested": settings.samples, "used_max": COPIES * finest[1],
                                 "at_resolution": finest[0], "noise_target_l00": self.noise_target_l00,
                                 "noise_level": budget_statistic(noise),
                                 "noise_max": float(noise.max()) if noise.size else 0.0}
        report.update(truncation_target=self.truncation_target, noise_target=self.noise_target,
                      resolution_target=self.resolution_target)
        # The order meets the truncation share alone: truncation is a bias that neighbouring probes share,
        # so interpolation keeps it where it averages noise down (the courtyard at T = 0.05 took order 1
        # when the order could use the share noise and capture left, and missed T: docs/quality.md).
        order, needed, per_probe, errors = choose_order(flat, self.truncation_target, mask=valid)
        counts = np.bincount(per_probe[valid], minlength=errors.shape[-1])
        # With what a probe's noise (as interpolation leaves it) and capture add at any order, in quadrature.
        at_probe = np.hypot(errors[:, order], np.hypot(
            surface_noise_gain(AUTO_REFERENCE_ORDER) * volume.noise.reshape(-1).astype(np.float64),
            self.resolution_error))
        chosen_error = at_probe[valid] if np.any(valid) else np.zeros(1)
        truncation = errors[valid, order] if np.any(valid) else np.zeros(1)
        report["order"] = {
            "chosen": order,
            "needed": needed,
            "target": self.truncation_target,
            "truncation_median": float(np.median(truncation)),
            "truncation_p90": float(np.percentile(truncation, 90)),
            "at_probe_target": at_probe_target(settings.tolerance),
            "at_probe_median": float(np.median(chosen_error)),
            "at_probe_p90": float(np.percentile(chosen_error, 90)),
            "per_probe_histogram": {str(l): int(n) for l, n in enumerate(counts) if n},
            "truncation_error_max": float(errors[valid, order].max()) if np.any(valid) else 0.0,
            "truncation_error_by_order_max": [float(e) for e in (errors[valid].max(axis=0) if np.any(valid)
                                                                 else np.zeros(errors.shape[-1]))],
        }
        count = sh.coeff_count(order)
        coefficients = flat[:, :count]

        gradients = None
        if volume.gradients is not None:
            grid_gradients = volume.gradients[..., :count, :].astype(np.float64)
            constant, taylor = neighbour_errors(coefficients.reshape(shape + (count, 3)), grid_gradients,
                                                volume.world_from_grid, valid.reshape(shape))
            if view is None:
                keep, reason = gradient_decision(constant, taylor, error_budget(settings.tolerance)[0])
                measured = {}
            else:  # measured where T is promised: the check probes decide
                keep, reason, measured = self._gradients_at_checks(truncated(volume, order), view)
            report["gradients"] = {"kept": keep, "reason": reason,
                                   "neighbour_error_constant_median":
                                       float(np.median(constant)) if constant.size else 0.0,
                                   "neighbour_error_taylor_median": float(np.median(taylor)) if taylor.size else 0.0,
                                   **measured}
            if keep:
                gradients = grid_gradients.reshape(-1, 3, count, 3)

        axis, zonal, residual = zonal_fit(coefficients)
        # The zonal residual is a model error like truncation, a bias interpolation keeps: with truncation, in
        # quadrature, it must stay within the truncation share, or add nothing where the order already misses it
        # (at T = 0.05 a zonal courtyard within the probes' whole share read 5.3% at the check points, not 1.2%).
        combined = np.hypot(residual, errors[:, order])
        zonal_ok = bool(budget_statistic(combined[valid]) <= max(
            self.truncation_target, budget_statistic(errors[valid, order]))) if np.any(valid) else False
        report["zonal"] = {"zonal": zonal_ok, "residual_max": float(residual[valid].max()) if np.any(valid) else 0.0}
        if zonal_ok:
            shared = bool(np.all(np.abs(axis[valid] @ axis[valid][0]) >= 1.0 - 1e-6))
            report["zonal"]["shared_axis"] = axis[valid][0].tolist() if shared else None
            coefficients = zonal

        coefficients, gradients = self._window(coefficients, gradients)
        kept_settings = dict(settings.to_dict(), lmax=order, visibility_refinement=list(volume.visibility_refinement),
                             gradient_mode=self.working_settings.gradient_mode if gradients is not None else "NONE")
        kept = volume.replace(  # every other field, per probe or not, carries over
            lmax=order, coefficients=coefficients.reshape(shape + (count, 3)),
            gradients=None if gradients is None else gradients.reshape(shape + (3, count, 3)),
            settings=kept_settings)
        if view is not None and kept.lamps and node_visibility is not None:
            rows = np.flatnonzero(~baked) if baked is not None else np.arange(len(view.lamps))
            kept = self.choose_visibility(kept, view, rows, node_visibility)
        self.check_surfaces(kept, view, baked)
        return kept

    def _gradients_at_checks(self, volume, view):
        """Whether to keep ``volume``'s gradients, from the surface error at the check probes of ``view``:
        (keep, reason, the estimates). They stay when they lower the estimate's max(median, p90 /
        SURFACE_P90_AIM), with them against without (both at the check points, so the comparison is
        paired). A gradient costs storage and preview reads, not renders (analytic gradients come from
        the capture), so it stays wherever it helps."""
        def statistic(trial):
            estimate = view.estimate(view.irradiance(trial))
            return estimate["median"], estimate["p90"], max(estimate["median"], estimate["p90"] / SURFACE_P90_AIM)

        with_them, without = statistic(volume), statistic(volume.replace(gradients=None))
        keep = with_them[2] < without[2]
        reason = (f"{'kept' if keep else 'dropped'}: at the check probes the surface error's median / p90 is "
                  f"{with_them[0]:.3g} / {with_them[1]:.3g} with them, {without[0]:.3g} / {without[1]:.3g} without")
        return keep, reason, {"surface_median_with": with_them[0], "surface_p90_with": with_them[1],
                              "surface_median_without": without[0], "surface_p90_without": without[1]}

    def report_grid(self, rounds, requested):
        """The report's ``grid`` section (and its sentences): the ``requested`` resolution and every grid
        baked (``rounds``: resolution, surface-error median and p90 each, and for a grid refined the
        statistics that asked for the next, ``refined_for``), the last one kept."""
        chosen = tuple(rounds[-1]["resolution"])
        self.report["grid"] = {"requested": list(requested), "chosen": list(chosen), "rounds": rounds}
        self._write_sentences()

    def _write_sentences(self):
        modelled, skipped = auto_sentences(self.report, self.settings, distant_only=self.distant is not None)
        self.report["modelled"][:], self.report["skipped"][:] = modelled, skipped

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
        halves = np.stack([truth, truth]) if checks.halves is None else np.stack([
            surface_error.check_irradiance(half, volume.lamps, checks.visibility, checks.points, normals)
            for half in checks.halves])
        noise = irradiance_noise_gain(AUTO_REFERENCE_ORDER) * np.asarray(checks.noise, dtype=np.float64)
        return CheckView(checks, list(volume.lamps), normals, truth, noise, halves)

    def choose_lamp_storage(self, volume, view, at_probes):
        """Each on-the-fly lamp of ``volume`` (working settings, every lamp on the fly) baked into the SH
        instead while the lamps baked so far, it included, change the irradiance at the check probes
        (``view``) against every lamp on the fly by an RMS (``CheckView.change_rms``) of at most
        LAMP_BAKE_SLACK x the tolerance. Paired: both volumes are read at the same points and normals, so
        the check probes' noise is in neither, and an RMS sees a shadow edge blurred over a probe cell at
        the few points it crosses, which a median or a p90 of 32 points does not. One slack for all the
        lamps, so lamp by lamp they cannot add up to more. A baked lamp costs the preview nothing; its shadow
        edges are the SH's. Compared at AUTO_MAX_ORDER, the most a baked lamp can keep; lamp by lamp, in
        order. A baked lamp is shadowed by ``at_probes`` (lamps, probes), its visibility at each probe.
        Returns (volume, baked (lamps,) bool); fills the report's ``lamps``."""
        lamps = list(volume.lamps)
        positions = volume.probe_positions().reshape(-1, 3)
        shape, count = volume.resolution, sh.coeff_count(volume.lmax)
        remaining = list(range(len(lamps)))  # the lamps of ``volume`` still on the fly, as numbers in ``lamps``
        entries = []
        slack = LAMP_BAKE_SLACK * self.settings.tolerance

        def median_and_p90(predicted):  # the check probes' own noise taken out, as in the surface estimate
            estimate = view.estimate(predicted)
            return estimate["median"], estimate["p90"]

        on_the_fly = view.irradiance(truncated(volume, AUTO_MAX_ORDER))  # read once, the reference of every lamp
        current = median_and_p90(on_the_fly)
        for number, lamp in enumerate(lamps):
            row = remaining.index(number)
            seen = np.asarray(at_probes[number], dtype=np.float64)
            coefficients, gradients = add_shadowed_lamps(
                volume.coefficients.reshape(-1, count, 3).astype(np.float64),
                None if volume.gradients is None else volume.gradients.reshape(-1, 3, count, 3),
                [lamp], seen[None], positions, volume.lmax)
            gradients = None if gradients is None else gradients.reshape(shape + (3, count, 3))
            rest = [other for other in range(len(remaining)) if other != row]
            trial = volume.replace(coefficients=coefficients.reshape(shape + (count, 3)), gradients=gradients,
                                   lamps=[volume.lamps[other] for other in rest],
                                   lamp_visibility=volume.lamp_visibility[rest] if rest else None)
            predicted = view.irradiance(truncated(trial, AUTO_MAX_ORDER))
            change = view.change_rms(predicted, on_the_fly)
            error = median_and_p90(predicted)
            choice = change <= slack
            entries.append({"name": lamp.name, "kind": lamp.kind, "mode": "BAKED" if choice else "ON_THE_FLY",
                            "surface_change_rms": change, "slack": slack,
                            "surface_median_baked": error[0], "surface_median_on_the_fly": current[0],
                            "surface_p90_baked": error[1], "surface_p90_on_the_fly": current[1]})
            if choice:
                remaining.remove(number)
                volume, current = trial, error
        self.report["lamps"] = entries
        baked = np.ones(len(lamps), dtype=bool)
        baked[remaining] = False
        return volume, baked

    def choose_visibility(self, volume, view, rows, node_visibility):
        """``volume`` at the visibility refinement ``VisibilityNodes.choose`` picks for the target
        VISIBILITY_SHARE x T; ``rows`` are ``volume.lamps`` as rows of ``view.lamps``. Fills the report's
        ``visibility``."""
        kept, self.report["visibility"] = self._nodes.choose(volume, view, rows, node_visibility,
                                                             VISIBILITY_SHARE * self.settings.tolerance)
        return kept

    def visibility_everywhere(self, volume, node_visibility):
        """``volume``, the one ``decide`` kept, with its on-the-fly lamps' visibility cast at every node of
        its refinement (``VisibilityNodes.everywhere``); ``node_visibility`` as in ``decide``."""
        return self._nodes.everywhere(volume, node_visibility)

    def sharpen_visibility(self, volume, node_visibility, point_visibility):
        """``volume``, cast everywhere, with its visibility grid refined at its shadow edges while they add
        more than VISIBILITY_SHARE x T (RMS) at EDGE_POINTS points of the box (``VisibilityNodes.sharpen``);
        ``point_visibility(points, rows, margin)`` (``Bake.visibility_at_points``) says which points lie
        ``margin`` clear of geometry and casts the lamps ``rows``' shadow rays at those. Fills the
        ``visibility`` section's ``edges`` (None where no shadow edge crosses a node cell: no ray is cast)."""
        if not volume.lamps or "visibility" not in self.report:
            return volume
        section = self.report["visibility"]
        section["edges"] = None
        cells = visibility_grid.edge_cells(volume.lamp_visibility)
        if not np.any(cells):
            return volume
        rng = np.random.default_rng([self.settings.seed, 1])  # apart from the check probes' normals
        points = surface_error.check_positions(volume.world_from_grid, volume.resolution, EDGE_POINTS, rng)[0]
        clear, exact = point_visibility(points, self._nodes.rows(volume),
                                        surface_error.surface_margin(volume.world_from_grid, volume.resolution))
        points = points[clear]
        if not len(points):
            return volume
        normals = surface_error.random_normals(len(points) * EDGE_NORMALS, rng).reshape(len(points), -1, 3)
        volume, section["edges"] = self._nodes.sharpen(volume, node_visibility, points, normals, exact,
                                                       VISIBILITY_SHARE * self.settings.tolerance, cells)
        return volume

    def check_surfaces(self, volume, view, baked=None):
        """The report's ``surface`` section: ``volume``'s surface error estimated at the check probes of
        ``view`` (``CheckView``, or None when the bake captured none), the check probes' own noise taken
        out (docs/quality.md), with the medians and p90s of its two parts over the same pooled (point, normal)
        errors: what a probe at each check point would leave (``at_probe_*``) and what interpolation adds to
        it in quadrature (``interpolation_*``); ``baked`` marks the view's lamps baked into ``volume``'s SH."""
        if view is None:
            self.report["surface"] = None
            return
        checks = view.checks
        predicted = view.irradiance(volume)
        estimate = view.estimate(predicted)
        # The part a probe at the check point itself would have (the volume's order): what no grid removes.
        baked = np.zeros(len(view.lamps), dtype=bool) if baked is None else baked
        own = checks.coefficients.copy()
        for lamp, seen in zip(np.array(view.lamps, dtype=object)[baked], checks.visibility[baked]):
            own = own + seen[:, None, None] * lamp.sh(checks.points, int(round(math.sqrt(own.shape[1]))) - 1)
        at_probe = surface_error.surface_errors(surface_error.check_irradiance(
            own[:, :sh.coeff_count(volume.lmax)], volume.lamps, checks.visibility[~baked], checks.points,
            view.normals), view.truth)
        interpolation = surface_error.removed_in_quadrature(surface_error.split_half_errors(predicted, view.halves),
                                                            at_probe)
        estimate.update(at_probe_median=float(np.median(at_probe)), at_probe_p90=float(np.percentile(at_probe, 90)),
                        interpolation_median=float(np.median(interpolation)),
                        interpolation_p90=float(np.percentile(interpolation, 90)))
        margin = surface_error.surface_margin(volume.world_from_grid, volume.resolution)
        estimate.update(margin=margin, normals_per_point=surface_error.CHECK_NORMALS,
                        met=estimate["median"] <= self.settings.tolerance)
        self.report["surface"] = estimate

    def _record_resolution(self, valid):
        """The report's ``resolution`` section, from ``captures`` (the first pass's median and p90 are the
        highest of any render batch's) and the probes' resolution errors at their final capture."""
        requested, working = self.settings.capture_resolution, self.working_settings.capture_resolution
        errors = self.resolution_error[valid]
        again = [record for record in self.captures if record["again"]]
        chosen = max((record["resolution"] for record in again), default=working)
        first = {key: max((record[key] for record in self.captures), default=0.0)
                 for key in ("error_max", "error_median", "error_p90")}
        section = {"requested": requested, "working": working, "chosen_max": chosen,
                   "target": self.resolution_target, "probes_again": sum(record["again"] for record in again),
                   "limit": min((record["limit"] for record in again), default=None),
                   "error_max_first": first["error_max"], "error_median_first": first["error_median"],
                   "error_p90_first": first["error_p90"],
                   "order_min": min((record["order"] for record in self.captures), default=CONVERGENCE_ORDER_MIN),
                   "error_max_again": max((record.get("error_max_after", 0.0) for record in again), default=0.0),
                   "error_level": budget_statistic(errors),
                   "error_max": float(errors.max()) if errors.size else 0.0, "chunks": self.captures}
        self.report["resolution"] = section

    def _window(self, coefficients, gradients):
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
        return windowed, gradients
