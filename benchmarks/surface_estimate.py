"""How reliable Auto's surface-error estimate is (docs/quality.md, "The error at surfaces"), on one benchmark
scene and tolerance, and why it differs from the error at held-back points.

Bakes ``--quality auto`` once, keeping its check probes and the volume it kept, then captures a pool of
``--pool`` more check probes from the same bake (Auto's own ``bake_checks``, seed 1000: one per stratum
of a finer partition of the box, which nests Auto's), and measures the held-back points of
``surface_accuracy.py`` (same points, truth and formula). Prints:

- the check probes' cost: the wall and CPU seconds of Auto's ``render_checks`` and ``bake_checks`` calls
  against the bake's;
- (a) sampling: how often the estimate from ``n`` check points drawn from the pool lands within 1.5x of
  the held-back median (and of the pool's own median), for uniform random points and for one point per
  stratum of ``surface_error.check_strata`` (Auto's sampling), and with fewer normals per point; for the
  stratified sets also the p90 against the held-back and the pool's p90 (what Auto's grid rule reads);
  the spread (5-95%) of the median of 16 of the held-back errors and of the 120-point median itself;
- (b) the points: heights above the ground of check and held-back points, the error by height band on
  both sides, and the estimate at the check points that also keep the held-back points' rule (the
  margin from every mesh's bounding box, the box's 2% inset);
- (c) the check's truth: with ``--plane-truth``, Cycles plane truth at the pool's points (one random normal
  each): the volume against it with the held-back formula beside the estimate at the same points;
- (d) the statistic: pooled median over (point, normal) against medians of per-point medians and RMS.

Run: nice .venv/bin/python benchmarks/surface_estimate.py [--scene outdoor] [--tolerance 0.03] [--pool 256]
     [--extra 0] [--truth-cache out/surface_truth] [--plane-truth]
"""

import argparse
import dataclasses
import os
import sys
import time
import types

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from benchmarks.surface_accuracy import held_back  # noqa: E402
from sh_probes_addon import auto_plan, surface_error  # noqa: E402
from sh_probes_addon.blender import bake as bake_module  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402

BOOTSTRAP = 4000
RANDOM_COUNTS = (16, 32, 64)  # uniform random check points drawn from the pool
STRATIFIED_COUNTS = (16, 32)  # one per stratum
NORMAL_COUNTS = (1, 4, 16, 64)  # normals per point kept, for the stratified 16
HEIGHT_BANDS = (0.0, 0.4, 0.8, 1.6, 3.0)  # metres above the ground (z = 0 in every benchmark scene)


def auto_bake_with_checks(bench, tolerance, pool, extra):
    """Bake ``bench`` with Auto at ``tolerance``; returns the bake's result, its (wall, CPU) seconds and
    those of its ``render_checks`` and ``bake_checks`` calls, the CheckView Auto judged the kept volume by,
    a CheckView of a pool of ``pool`` further check probes captured by the same bake (seed 1000) and
    ``extra`` CheckViews of further sets of surface_error.check_count (seeds 1001 + k)."""
    recorded = {"checks": [0.0, 0.0]}
    render_checks, capture_checks = bake_module.Bake.render_checks, bake_module.Bake.bake_checks
    check_surfaces = auto_plan.AutoPlan.check_surfaces

    def timed(method):  # the check probes' renders (in a render batch's step) and their projection
        def recording(bake, *args, **kwargs):
            recorded["bake"] = bake
            if recorded.get("inside"):  # bake_checks rendering them itself: timed once, by the outer call
                return method(bake, *args, **kwargs)
            recorded["inside"], wall, cpu = True, time.perf_counter(), time.process_time()
            try:
                return method(bake, *args, **kwargs)
            finally:
                recorded["inside"] = False
                recorded["checks"][0] += time.perf_counter() - wall
                recorded["checks"][1] += time.process_time() - cpu
        return recording

    def recording_surfaces(plan, volume, view, baked=None):
        recorded.update(plan=plan, volume=volume, view=view)
        return check_surfaces(plan, volume, view, baked)

    bake_module.Bake.render_checks, bake_module.Bake.bake_checks = timed(render_checks), timed(capture_checks)
    auto_plan.AutoPlan.check_surfaces = recording_surfaces
    try:
        settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
        wall, cpu = time.perf_counter(), time.process_time()
        result = bake_module.bake_volume(bpy.context.scene, bench.volume, settings)
        seconds = (time.perf_counter() - wall, time.process_time() - cpu)
    finally:
        bake_module.Bake.render_checks, bake_module.Bake.bake_checks = render_checks, capture_checks
        auto_plan.AutoPlan.check_surfaces = check_surfaces
    bake, view = recorded["bake"], recorded["view"]
    kept_settings, views = bake.settings, []
    for number, count in enumerate([pool] + [None] * extra):
        bake.settings = dataclasses.replace(kept_settings, seed=1000 + number)
        checks = capture_checks(bake, probes=count)
        # Auto's own view of them, for the working volume's on-the-fly lamps (their rows in ``checks``).
        views.append(recorded["plan"].check_view(types.SimpleNamespace(lamps=view.lamps), checks))
    bake.settings = kept_settings
    return result, seconds, tuple(recorded["checks"]), view, views[0], views[1:]


def corrected(view, volume):
    """Per check point and normal (n, M): the estimate's errors with the check's own noise taken out."""
    return surface_error.split_half_errors(view.irradiance(volume), view.halves)


def spread(values):
    return f"{100 * np.percentile(values, 5):.2f}-{100 * np.percentile(values, 95):.2f}"


def percent(value):
    return f"{100 * value:.2f}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="outdoor", choices=scenes.SCENES + scenes.MORE_SCENES)
    parser.add_argument("--tolerance", type=float, default=0.03)
    parser.add_argument("--pool", type=int, default=256, help="check probes of the pool the sets are drawn from")
    parser.add_argument("--extra", type=int, default=0, help="further sets of Auto's check probes from the same bake")
    parser.add_argument("--truth-samples", type=int, default=1024)
    parser.add_argument("--truth-cache", help="a folder holding surface_accuracy.py's truth")
    parser.add_argument("--plane-truth", action="store_true", help="(c): plane truth at the check points too")
    parser.add_argument("--plane-samples", type=int, default=512)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)

    bench = scenes.build(args.scene, common.fresh_scene())
    cache = args.truth_cache and os.path.join(args.truth_cache, f"{args.scene}_{args.seed}_{args.truth_samples}.npz")
    points, normals, truth, truth_noise, margin = held_back(bench, np.random.default_rng(args.seed),
                                                            args.truth_samples, cache)
    result, seconds, check_seconds, view, pool_view, extras = auto_bake_with_checks(
        bench, args.tolerance, args.pool, args.extra)
    volume, report = result.volume, result.report["auto"]["surface"]
    raw = surface_error.surface_errors(volume.irradiance(points, normals), truth)
    held = surface_error.removed_in_quadrature(raw, truth_noise)
    measured = np.median(held)
    auto_errors = corrected(view, volume)
    pooled = corrected(pool_view, volume)
    check_points = pool_view.checks.points
    rng = np.random.default_rng(11)

    print(f"{args.scene}, auto {args.tolerance:g}: grid {'x'.join(map(str, volume.resolution))}, "
          f"{len(volume.lamps)} on the fly, margin {margin:.3f} m; errors in %")
    rounds = result.report["auto"]["grid"]["rounds"]
    print("  grids baked (estimated median / p90, the statistics that asked for the next): " + ", ".join(
        f"{'x'.join(map(str, entry['resolution']))} {percent(entry['surface_median'])} / "
        f"{percent(entry['surface_p90'])}"
        + (f" ({' and '.join(entry['refined_for'])})" if "refined_for" in entry else "")
        for entry in rounds))
    print(f"  measured median at {len(held)} held-back points       {percent(measured)} "
          f"(raw {percent(np.median(raw))}, truth noise median {percent(np.median(truth_noise))})")
    print(f"  Auto's estimate (report), {report['points']} check probes x {report['normals_per_point']} normals "
          f"{percent(report['median'])} (raw {percent(report['median_raw'])}); recomputed "
          f"{percent(np.median(auto_errors))}")
    print(f"  ratio estimate / measured                         {report['median'] / measured:.2f}")
    print(f"  p90: estimate {percent(report['p90'])}, measured {percent(np.percentile(held, 90))}, ratio "
          f"{report['p90'] / np.percentile(held, 90):.2f}")
    print(f"  check probes' cost: {check_seconds[0]:.1f} s wall, {check_seconds[1]:.1f} s CPU of the bake's "
          f"{seconds[0]:.1f} s wall, {seconds[1]:.1f} s CPU: {check_seconds[0] / seconds[0]:.0%} wall, "
          f"{check_seconds[1] / seconds[1]:.0%} CPU")

    print(f"(a) sampling: estimates from n of the {len(pooled)} pool points (pool median {percent(np.median(pooled))})")
    medians16 = [np.median(rng.choice(held, 16, replace=False)) for _ in range(BOOTSTRAP)]
    medians120 = [np.median(rng.choice(held, len(held))) for _ in range(BOOTSTRAP)]
    print(f"  median of 16 of the held-back errors, 5-95%       {spread(medians16)}")
    print(f"  median of the 120 (bootstrap), 5-95%              {spread(medians120)}")
    if extras:
        print(f"  estimate per further set of {report['points']} (Auto's sampling)      "
              + " ".join(percent(np.median(corrected(v, volume))) for v in extras))

    def summary(label, drawn, statistic="median"):
        drawn = np.asarray(drawn)
        reference, pool_reference = ((measured, np.median(pooled)) if statistic == "median"
                                     else (np.percentile(held, 90), np.percentile(pooled, 90)))
        with np.errstate(divide="ignore"):  # a median of 0 (noise taken out) is never within 1.5x
            within = np.mean(np.abs(np.log(drawn / reference)) <= np.log(1.5))
            within_pool = np.mean(np.abs(np.log(drawn / pool_reference)) <= np.log(1.5))
        print(f"  {label:<44} {spread(drawn)}; within 1.5x of the measured {statistic} {within:.0%}, "
              f"of the pool's {within_pool:.0%}")

    for count in RANDOM_COUNTS:
        summary(f"{count} uniform random points, 5-95%",
                [np.median(pooled[rng.choice(len(pooled), count, replace=False)]) for _ in range(BOOTSTRAP)])
    world_from_grid, resolution = volume.world_from_grid, volume.resolution
    for count in STRATIFIED_COUNTS:
        stratum = surface_error.check_stratum(world_from_grid, resolution, count, check_points)
        members = [np.flatnonzero(stratum == number) for number in range(count)]
        filled = [group for group in members if len(group)]

        def stratified_set():
            chosen = [rng.choice(group) for group in filled]
            rest = np.setdiff1d(np.arange(len(pooled)), chosen)  # strata inside solids: filled as Auto does
            return np.concatenate([chosen, rng.choice(rest, count - len(chosen), replace=False)]).astype(int)

        sets = [stratified_set() for _ in range(BOOTSTRAP)]
        strata = "x".join(map(str, surface_error.check_strata(world_from_grid, resolution, count)))
        summary(f"{count} stratified ({strata}, {len(filled)} with pool points), 5-95%",
                [np.median(pooled[chosen]) for chosen in sets])
        summary(f"  the same, p90 (pool p90 {percent(np.percentile(pooled, 90))})",
                [np.percentile(pooled[chosen], 90) for chosen in sets], "p90")
        if count == STRATIFIED_COUNTS[0]:
            for normals_kept in NORMAL_COUNTS:
                summary(f"  the same, {normals_kept} normals per point",
                        [np.median(pooled[chosen, :normals_kept]) for chosen in sets])
    # The samplers themselves (surface_error.check_positions), each point read at its nearest pool point.
    def nearest(positions):
        return np.argmin(np.linalg.norm(positions[:, None] - check_points[None], axis=-1), axis=1)

    for count in STRATIFIED_COUNTS:
        uniform = [surface_error.check_positions(world_from_grid, resolution, 1, rng, count)[:, 0]
                   for _ in range(BOOTSTRAP)]
        jittered = [surface_error.check_positions(world_from_grid, resolution, count, rng)[0] for _ in range(BOOTSTRAP)]
        summary(f"{count} uniform random positions, nearest pool point",
                [np.median(pooled[nearest(positions)]) for positions in uniform])
        summary(f"{count} multi-jittered (Auto's), nearest pool point",
                [np.median(pooled[nearest(positions)]) for positions in jittered])
    matrix = np.asarray(bench.volume.matrix_world, dtype=np.float64)
    local = (check_points - matrix[:3, 3]) @ np.linalg.inv(matrix[:3, :3]).T  # the box is [-1, 1]^3
    print("(b) the points: count, check error (pooled normals), held-back error, medians by height band")
    for low, high in zip(HEIGHT_BANDS[:-1], HEIGHT_BANDS[1:]):
        in_check = (check_points[:, 2] >= low) & (check_points[:, 2] < high)
        in_held = (points[:, 2] >= low) & (points[:, 2] < high)
        check_text = percent(np.median(pooled[in_check])) if in_check.any() else "-"
        held_text = percent(np.median(held[in_held])) if in_held.any() else "-"
        print(f"  z {low:.1f}-{high:.1f} m: check {in_check.mean():5.0%} {check_text:>6}   "
              f"held-back {in_held.mean():5.0%} {held_text:>6}")
    fair = scenes.clear_of_meshes(bpy.context.scene, check_points, margin) & np.all(np.abs(local) <= 0.98, axis=1)
    others = percent(np.median(pooled[~fair])) if (~fair).any() else "-"
    print(f"  check points keeping the held-back rule: {fair.sum()} of {len(fair)}, estimate there "
          f"{percent(np.median(pooled[fair]))}, at the others {others}")

    print("(d) the statistic over the check points")
    print(f"  pooled median over (point, normal)                {percent(np.median(pooled))}")
    print(f"  median of per-point medians                       {percent(np.median(np.median(pooled, axis=1)))}")
    print(f"  median of per-point RMS                           "
          f"{percent(np.median(np.sqrt(np.mean(pooled**2, axis=1))))}")

    if args.plane_truth:
        print("(c) the check's truth against Cycles plane truth at the check points (one normal each)")
        one, seen = pool_view.normals[:, 0], pool_view.truth[:, 0]
        plane, error = plane_truth(bpy.context.scene, check_points, one, samples=args.plane_samples, pixels=4,
                                   with_error=True)
        noise = np.linalg.norm(error, axis=1) / np.linalg.norm(plane, axis=1)
        against_plane = surface_error.removed_in_quadrature(
            surface_error.surface_errors(volume.irradiance(check_points, one), plane), noise)
        check_vs_plane = surface_error.surface_errors(seen, plane)
        print(f"  check truth against plane truth, median           {percent(np.median(check_vs_plane))} "
              f"(p90 {percent(np.percentile(check_vs_plane, 90))}; plane noise median {percent(np.median(noise))})")
        print(f"  volume against plane truth (held-back formula)    {percent(np.median(against_plane))}")
        print(f"  the estimate at the same points and normals       {percent(np.median(pooled[:, 0]))}")
        for low, high in zip(HEIGHT_BANDS[:-1], HEIGHT_BANDS[1:]):
            band = (check_points[:, 2] >= low) & (check_points[:, 2] < high)
            if band.any():
                print(f"  z {low:.1f}-{high:.1f} m: volume against plane truth "
                      f"{percent(np.median(against_plane[band]))}, the estimate {percent(np.median(pooled[band, 0]))}, "
                      f"check truth against plane truth "
                      f"{percent(np.median(check_vs_plane[band]))}")


if __name__ == "__main__":
    main()
