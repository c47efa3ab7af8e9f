"""Why Auto's surface-error estimate differs from the error at held-back points (docs/quality.md, "The
error at surfaces"): the causes one at a time, on one benchmark scene and tolerance.

Bakes ``--quality auto`` once, keeping its check probes and the volume it kept, then captures ``--extra``
more sets of CHECK_PROBES check probes from the same bake (other seeds, Auto's own ``bake_checks``), and
measures the held-back points of ``surface_accuracy.py`` (same points, truth and formula). Prints:

- (a) sampling: the spread (5-95%) of the median of 16 points drawn from the 120 held-back errors
  (bootstrap), of the 120-point median itself, and of Auto's estimate over the extra check sets;
- (b) the points: heights above the ground of check and held-back points, the error by height band on
  both sides, and the estimate at the check points that also keep the held-back points' rule (the
  margin from every mesh's bounding box, the box's 2% inset);
- (c) the check's truth: with ``--plane-truth``, Cycles plane truth at the check points (one random normal
  each): the volume against it with the held-back formula beside the estimate at the same points;
- (d) the statistic: pooled median over (point, normal) against medians of per-point medians and RMS,
  and of one normal per point.

Run: nice .venv/bin/python benchmarks/surface_estimate.py [--scene outdoor] [--tolerance 0.03] [--extra 6]
     [--truth-cache out/surface_truth] [--plane-truth]
"""

import argparse
import dataclasses
import os
import sys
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
CHECK_COUNTS = (16, 32, 64)  # check probes per bake, for the spread of the estimate
HEIGHT_BANDS = (0.0, 0.4, 0.8, 1.6, 3.0)  # metres above the ground (z = 0 in every benchmark scene)


def auto_bake_with_checks(bench, tolerance, extra):
    """Bake ``bench`` with Auto at ``tolerance``; returns the kept volume, the CheckView Auto judged it by
    and ``extra`` CheckViews of further check probes captured by the same bake (seeds 1000 + k)."""
    recorded = {}
    capture_checks, check_surfaces = bake_module.Bake.bake_checks, auto_plan.AutoPlan.check_surfaces

    def recording_checks(bake):
        recorded["bake"] = bake
        return capture_checks(bake)

    def recording_surfaces(plan, volume, view, baked=None):
        recorded.update(plan=plan, volume=volume, view=view)
        return check_surfaces(plan, volume, view, baked)

    bake_module.Bake.bake_checks, auto_plan.AutoPlan.check_surfaces = recording_checks, recording_surfaces
    try:
        settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
        result = bake_module.bake_volume(bpy.context.scene, bench.volume, settings)
    finally:
        bake_module.Bake.bake_checks, auto_plan.AutoPlan.check_surfaces = capture_checks, check_surfaces
    bake, view = recorded["bake"], recorded["view"]
    kept_settings, views = bake.settings, []
    for number in range(extra):
        bake.settings = dataclasses.replace(kept_settings, seed=1000 + number)
        checks = capture_checks(bake)
        # Auto's own view of them, for the working volume's on-the-fly lamps (their rows in ``checks``).
        views.append(recorded["plan"].check_view(types.SimpleNamespace(lamps=view.lamps), checks))
    bake.settings = kept_settings
    return result, view, views


def corrected(view, volume):
    """Per check point and normal (n, M): the estimate's errors with the check's own noise taken out."""
    errors = view.errors(volume)
    return np.sqrt(np.maximum(0.0, errors**2 - view.noise[:, None] ** 2))


def spread(values):
    return f"{100 * np.percentile(values, 5):.2f}-{100 * np.percentile(values, 95):.2f}"


def percent(value):
    return f"{100 * value:.2f}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="outdoor", choices=scenes.SCENES + scenes.MORE_SCENES)
    parser.add_argument("--tolerance", type=float, default=0.03)
    parser.add_argument("--extra", type=int, default=6, help="further check sets of 16 from the same bake")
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
    result, view, extras = auto_bake_with_checks(bench, args.tolerance, args.extra)
    volume, report = result.volume, result.report["auto"]["surface"]
    raw = surface_error.surface_errors(volume.irradiance(points, normals), truth)
    held = np.sqrt(np.maximum(0.0, raw**2 - truth_noise**2))
    auto_errors = corrected(view, volume)
    every = [view] + extras
    pooled = np.concatenate([corrected(v, volume) for v in every])
    check_points = np.concatenate([v.checks.points for v in every])
    rng = np.random.default_rng(11)

    print(f"{args.scene}, auto {args.tolerance:g}: grid {'x'.join(map(str, volume.resolution))}, "
          f"{len(volume.lamps)} on the fly, margin {margin:.3f} m; errors in %")
    print(f"  measured median at {len(held)} held-back points       {percent(np.median(held))} "
          f"(raw {percent(np.median(raw))}, truth noise median {percent(np.median(truth_noise))})")
    print(f"  Auto's estimate (report)                          {percent(report['median'])} "
          f"(raw {percent(report['median_raw'])}); recomputed {percent(np.median(auto_errors))}")
    print(f"  ratio estimate / measured                         {report['median'] / np.median(held):.2f}")

    print("(a) sampling")
    medians16 = [np.median(rng.choice(held, 16, replace=False)) for _ in range(BOOTSTRAP)]
    medians120 = [np.median(rng.choice(held, len(held))) for _ in range(BOOTSTRAP)]
    per_set = [np.median(corrected(v, volume)) for v in every]
    print(f"  median of 16 of the held-back errors, 5-95%       {spread(medians16)}")
    print(f"  median of the 120 (bootstrap), 5-95%              {spread(medians120)}")
    print(f"  estimate per check set ({len(every)} sets of 16)          "
          + " ".join(percent(value) for value in per_set))
    print(f"  estimate pooled over {len(check_points)} check points            {percent(np.median(pooled))}")
    for count in CHECK_COUNTS:
        drawn = [np.median(pooled[rng.choice(len(pooled), count, replace=False)]) for _ in range(BOOTSTRAP)]
        within = np.mean(np.abs(np.log(np.asarray(drawn) / np.median(held))) <= np.log(1.5))
        print(f"  estimate from {count:3d} of those points, 5-95%          {spread(drawn)}; "
              f"within 1.5x of the measured median {within:.0%}")

    # What stratifying the check points in height would buy: one point per 1/16 of the box's height.
    matrix = np.asarray(bench.volume.matrix_world, dtype=np.float64)
    local = (check_points - matrix[:3, 3]) @ np.linalg.inv(matrix[:3, :3]).T  # the box is [-1, 1]^3
    slab = np.clip(((local[:, 2] + 1.0) * 8.0).astype(int), 0, 15)
    if np.all(np.bincount(slab, minlength=16) > 0):
        drawn = [np.median(pooled[[rng.choice(np.flatnonzero(slab == k)) for k in range(16)]])
                 for _ in range(BOOTSTRAP // 4)]
        within = np.mean(np.abs(np.log(np.asarray(drawn) / np.median(held))) <= np.log(1.5))
        print(f"  16 stratified in height (one per 1/16), 5-95%      {spread(drawn)}; "
              f"within 1.5x of the measured median {within:.0%}")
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
    print(f"  median of the first normal per point              {percent(np.median(pooled[:, 0]))}")

    if args.plane_truth:
        print("(c) the check's truth against Cycles plane truth at the check points (one normal each)")
        one = np.concatenate([v.normals[:, 0] for v in every])
        seen = np.concatenate([v.truth[:, 0] for v in every])
        plane, error = plane_truth(bpy.context.scene, check_points, one, samples=args.plane_samples, pixels=4,
                                   with_error=True)
        noise = np.linalg.norm(error, axis=1) / np.linalg.norm(plane, axis=1)
        against_plane = np.sqrt(np.maximum(0.0, surface_error.surface_errors(
            volume.irradiance(check_points, one), plane) ** 2 - noise**2))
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
