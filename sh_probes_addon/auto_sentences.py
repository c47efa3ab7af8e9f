"""The sentences of an Auto report, bpy-free: ``auto_sentences`` words what ``auto_plan.AutoPlan``
decided, from the report's data sections alone (docs/quality.md)."""

from . import sh, visibility_grid
from .grid_refinement import GRID_PROBES_FACTOR, GRID_ROUNDS_MAX, surface_misses
from .quality import (
    AT_PROBE_SHARE,
    AUTO_MAX_ORDER,
    LAMP_BAKE_SLACK,
    MAX_CAPTURE_RESOLUTION,
    MAX_RESOLUTION_FACTOR,
    MAX_SAMPLE_FACTOR,
    RESOLUTION_MARGIN,
    SURFACE_P90_AIM,
    TRUNCATION_FLOOR,
    TRUNCATION_MARGIN,
    VISIBILITY_NODES_MAX,
    VISIBILITY_SHARE,
    resolution_cap,
)

__all__ = ["auto_sentences", "budget_sentence"]


def auto_sentences(report, settings, distant_only=False):
    """The report's ``modelled`` and ``skipped`` sentences, written from its data sections alone: what
    ``AutoPlan`` decided (lamps, resolution, samples, budget, order, gradients, zonal, visibility, window, surface,
    grid), for the user's ``settings``; ``distant_only`` when the volume saw only distant light and
    nothing was rendered. Returns (modelled, skipped), in the order the decisions are taken."""
    modelled, skipped = [], []
    tolerance = settings.tolerance
    for entry in report.get("lamps", []):
        modelled.append(
            f"lamp {entry['name']!r} ({entry['kind']}) {entry['mode'].lower().replace('_', ' ')}: baked with the "
            f"lamps before it, it changes the irradiance at the check probes by an RMS of "
            f"{entry['surface_change_rms']:.3g} against every lamp on the fly (baked within {LAMP_BAKE_SLACK:g} x "
            f"the tolerance, {entry['slack']:.3g}); surface-error median / p90 at order {AUTO_MAX_ORDER} "
            f"{entry['surface_median_baked']:.3g} / {entry['surface_p90_baked']:.3g} baked, "
            f"{entry['surface_median_on_the_fly']:.3g} / {entry['surface_p90_on_the_fly']:.3g} on the fly")
    if "lamps_on_the_fly" in report:
        fallback = report["lamps_on_the_fly"]
        modelled.append(f"every lamp kept on the fly: with the lamps Auto would bake, the kept volume's surface-error "
                        f"median came to {fallback['baked_surface_median']:.3g}, above the tolerance {tolerance:g}, "
                        f"against {fallback['surface_median']:.3g} on the fly")
    if distant_only:
        modelled.append("distant light only (world and unshadowed lamps), projected analytically")
        skipped.append("rendering: the volume sees no geometry, so nothing occludes or bounces light")
    if "resolution" in report:
        _resolution_sentences(report["resolution"], modelled, skipped)
    if "samples" in report:
        samples = report["samples"]
        modelled.append(f"adaptive sampling: up to {samples['used_max']} samples per direction at capture "
                        f"{samples['at_resolution']} to bring the probes' relative L00 noise to "
                        f"{samples['noise_target_l00']:.3g} (median, p90 within {SURFACE_P90_AIM:g}x): "
                        f"{samples['noise_level']:.3g} (max {samples['noise_max']:.3g})")
        if samples["noise_level"] > samples["noise_target_l00"]:
            skipped.append(
                f"part of the noise target: {MAX_SAMPLE_FACTOR}x the requested rays left relative L00 noise "
                f"{samples['noise_level']:.3g} (median, or p90 / {SURFACE_P90_AIM:g}); raise Samples to reach "
                f"{samples['noise_target_l00']:.3g}")
    if "budget" in report:
        modelled.append(budget_sentence(report))
    section = report["order"]
    order = section["chosen"]
    level = (f"median {section['truncation_median']:.3g}, p90 {section['truncation_p90']:.3g} against "
             f"{section['target']:.3g} (p90 {SURFACE_P90_AIM * section['target']:.3g})")
    if section["needed"] > order:
        skipped.append(f"orders above {order}, the highest supported: at order {order} the truncation error "
                       f"leaves {level}")
    modelled.append(f"SH order {order}: truncation error {level}, <= {section['truncation_error_max']:.3g} at every "
                    f"probe; with noise and capture in quadrature the probes' own error is median "
                    f"{section['at_probe_median']:.3g}, p90 {section['at_probe_p90']:.3g} against their share "
                    f"{section['at_probe_target']:.3g} (one order for the volume: the file stores a single order)")
    if settings.gradient_mode == "FINITE_DIFFERENCE":
        skipped.append("finite-difference renders: Auto differentiates the capture analytically "
                       "(6 fewer renders per batch)")
    gradients_kept = "gradients" in report and report["gradients"]["kept"]
    if "gradients" in report:
        (modelled if gradients_kept else skipped).append(f"gradients {report['gradients']['reason']}")
    if report["zonal"]["zonal"]:
        shared = report["zonal"]["shared_axis"] is not None
        modelled.append(
            f"zonal lighting ({'one axis' if shared else 'one axis per probe'}): {order + 1} values per channel "
            f"instead of {sh.coeff_count(order)}; the file keeps full coefficients, set to their zonal part")
        if gradients_kept:
            modelled.append("zonal coefficients keep full gradients (the axis moves with position)")
    if "visibility" in report:
        _visibility_sentences(report["visibility"], tolerance, modelled, skipped)
    if "window" in report:
        window = report["window"]
        modelled.append(f"{window['kind']} window: irradiance minimum {window['min_after']:.3g}, "
                        f"peak lowered by {100.0 * window['peak_loss']:.2f}%")
    surface = report.get("surface")
    if "surface" in report:
        _surface_sentences(surface, tolerance, modelled, skipped)
    if "grid" in report:
        _grid_sentences(report["grid"], surface, tolerance, modelled, skipped)
    return modelled, skipped


def _resolution_sentences(section, modelled, skipped):
    requested, working, chosen = section["requested"], section["working"], section["chosen_max"]
    target = section["target"]
    if working != requested:
        modelled.append(f"capture resolution {working} instead of {requested}: the resolution "
                        "check bins pixels 2 x 2 twice, which needs a multiple of 4")
    first = (f"the first pass at capture {working} left a discretisation error of median "
             f"{section['error_median_first']:.3g}, p90 {section['error_p90_first']:.3g} (the render batch with "
             f"the most), max {section['error_max_first']:.3g} (this pass against its pixels binned 2 x 2 and "
             f"4 x 4: error ~ R^-p, p {section['order_min']:.2f} at least)")
    if not section["probes_again"]:
        modelled.append(f"capture resolution {working}: {first}, within the resolution target {target:.3g} "
                        f"(median; p90 within {SURFACE_P90_AIM:g}x)")
    else:
        modelled.append(
            f"capture resolution {chosen} for {section['probes_again']} probes: {first}, above the resolution "
            f"target {target:.3g} (median; p90 within {SURFACE_P90_AIM:g}x), so the probes above "
            f"{section['limit']:.3g} went again, and error ~ R^-p asks for {chosen}; measured again there: "
            f"{section['error_max_again']:.3g} at most; the samples were spread over the finer pixels "
            "(noise follows rays, not pixels)")
    if any(record["capped"] for record in section["chunks"]) and section["error_level"] > target:
        skipped.append(
            f"capture resolutions above {resolution_cap(requested)} (the cap: {MAX_RESOLUTION_FACTOR}x the request or "
            f"{MAX_CAPTURE_RESOLUTION}): the discretisation error stays at {section['error_level']:.3g} (median, or "
            f"p90 / {SURFACE_P90_AIM:g}; max {section['error_max']:.3g}) against the resolution target "
            f"{target:.3g}, and the order takes less of the tolerance")


def _visibility_sentences(section, tolerance, modelled, skipped):
    first, chosen = section["trials"][0], next(trial for trial in section["trials"]
                                                if trial["refinement"] == section["chosen"])
    lamps = ", ".join(map(repr, section["lamps"]))
    if chosen is first:
        sentence = (f"shadow visibility of the on-the-fly lamps ({lamps}) on the probe grid (refinement 1): "
                    f"interpolated, it adds an RMS surface error of {first['rms']:.3g} (max {first['max']:.3g}) at "
                    "the check probes against their own shadow rays")
    else:
        sentence = (f"shadow-visibility grid of the on-the-fly lamps ({lamps}) refined "
                    f"{'x'.join(map(str, section['chosen']))} per probe cell: interpolated visibility adds an RMS "
                    f"surface error of {chosen['rms']:.3g} (max {chosen['max']:.3g}) at the check probes against their "
                    f"own shadow rays, {first['rms']:.3g} (max {first['max']:.3g}) on the probe grid; "
                    f"{chosen['nodes_per_lamp']} nodes per lamp, shadow rays only")
    if section["met"]:
        modelled.append(f"{sentence}, within {VISIBILITY_SHARE:g} x the tolerance ({section['target_rms']:.3g})")
    else:
        modelled.append(sentence)
        cap = (f"{VISIBILITY_NODES_MAX} nodes per lamp" if section["budget_capped"]
               else f"{visibility_grid.MAX_REFINEMENT} per probe cell and axis")
        skipped.append(f"the visibility target {section['target_rms']:.3g} (RMS, {VISIBILITY_SHARE:g} x the "
                       f"tolerance {tolerance:g}): the finest refinement tried, capped at {cap}, leaves "
                       f"{chosen['rms']:.3g}")
    _edge_sentences(section.get("edges"), modelled, skipped)


def _edge_sentences(edges, modelled, skipped):
    if edges is None:
        return
    first, kept = edges["levels"][0], next(level for level in reversed(edges["levels"])
                                           if level["refinement"] == edges["chosen"])
    at = (f"at {edges['points']} points of the box against their own shadow rays (RMS {first['rms']:.3g}, "
          f"max {first['max']:.3g}, at refinement {'x'.join(map(str, first['refinement']))}")
    if kept is first:
        if edges["stopped"] == "met":
            modelled.append(f"shadow edges: {at}), within the target {edges['target_rms']:.3g}")
            return
        skipped.append(f"a finer shadow-visibility grid at shadow edges: {at}), none was cast ({edges['stopped']})")
        return
    cast = sum(level["nodes_cast"] for level in edges["levels"])
    modelled.append(f"shadow edges: the visibility grid refined {'x'.join(map(str, kept['refinement']))} per probe "
                    f"cell, {cast} nodes cast in the node cells an edge crosses, the rest interpolated; {at}) the "
                    f"RMS is {kept['rms']:.3g} (max {kept['max']:.3g}), target {edges['target_rms']:.3g}")


def _surface_sentences(estimate, tolerance, modelled, skipped):
    if estimate is None:
        skipped.append("the surface-error estimate: no check probe could be placed at least the margin from geometry")
        return
    sentence = (f"surface error (relative irradiance at {estimate['points']} check probes at random points >= "
                f"{estimate['margin']:.3g} m from geometry, {estimate['normals_per_point']} random normals each, "
                f"interpolation included): median {estimate['median']:.3g}, p90 {estimate['p90']:.3g}, max "
                f"{estimate['max']:.3g}; a probe at each point would leave {estimate['at_probe_median']:.3g}, "
                f"interpolation adds {estimate['interpolation_median']:.3g} (medians; p90s "
                f"{estimate['at_probe_p90']:.3g} and {estimate['interpolation_p90']:.3g})")
    if estimate["met"]:
        modelled.append(f"{sentence}; within the tolerance {tolerance:g}")
    else:
        skipped.append(f"the tolerance {tolerance:g} at surfaces: {sentence}")


def _grid_sentences(grid, surface, tolerance, modelled, skipped):
    for statistic, (aim, grid_helps) in ({} if surface is None else surface_misses(surface, tolerance)).items():
        missed = f"the surface error's {statistic} aim {aim:.3g} ({statistic} {surface[statistic]:.3g})"
        skipped.append(
            f"{missed}: a probe at each check point would leave {surface[f'at_probe_{statistic}']:.3g} by itself "
            "(order, noise, capture), which no finer grid removes" if not grid_helps
            else f"{missed}: finer grids: at most {GRID_ROUNDS_MAX} refinements and {GRID_PROBES_FACTOR}x the "
            "requested probes")
    rounds = grid["rounds"]
    if len(rounds) == 1:
        return
    history = "; ".join(
        f"{'x'.join(map(str, entry['resolution']))}: {entry['surface_median']:.3g} / {entry['surface_p90']:.3g}"
        + (f" ({' and '.join(entry['refined_for'])} asked for a finer grid)" if entry.get("refined_for") else "")
        for entry in rounds)
    modelled.append(
        f"probe grid {'x'.join(map(str, grid['chosen']))} instead of {'x'.join(map(str, grid['requested']))}: the "
        f"surface error missed its aim (median {tolerance:g}, p90 {SURFACE_P90_AIM * tolerance:.3g}), so the "
        f"spacing shrank along the axes whose neighbours disagree most (surface-error median / p90 per grid: "
        f"{history})")


def budget_sentence(report):
    """The sentence of Auto's error budget, from the report's ``budget`` section and its targets."""
    budget = report["budget"]
    split = (f"noise and resolution {report['noise_target']:.3g} each" if "resolution_measured_first_pass" not in budget
             else f"resolution {report['resolution_target']:.3g} (the first pass's capture left "
                  f"{budget['resolution_measured_first_pass']:.3g}; resolution keeps {RESOLUTION_MARGIN:g}x that, at "
                  f"most an equal share), noise the rest, {report['noise_target']:.3g}")
    return (f"error budget at the probes: {AT_PROBE_SHARE:g}x the tolerance in the median over probes (the p90 "
            f"within {SURFACE_P90_AIM:g}x that; interpolation keeps the rest), truncation "
            f"{report['truncation_target']:.3g} (order {AUTO_MAX_ORDER} leaves "
            f"{budget['truncation_needed_first_pass']:.3g} on the first pass; truncation keeps "
            f"{TRUNCATION_MARGIN:g}x that, at least {TRUNCATION_FLOOR:g}x the probes' share), {split}")
