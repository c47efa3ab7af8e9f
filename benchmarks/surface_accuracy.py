"""Auto's tolerance at surfaces: its own estimate of the surface error against the error measured at
held-back points, and its bake time against the default bake (docs/quality.md, "The error at surfaces").

Per benchmark scene (benchmarks/scenes/): ``POINTS`` held-back points uniform in the volume's box, at
least ``surface_error.surface_margin`` from every mesh's bounding box (a stricter test than the bake's,
which measures the distance to the geometry itself), each with one uniform random normal, and their Cycles
plane truth (``truth.plane_truth``). Per point the relative irradiance error |E - E_true| / |E_true| (RGB)
with the truth's own noise taken out in quadrature, sqrt(max(0, e^2 - n^2)). Then, for the scene's default
settings (FIXED) and for ``--quality auto`` at each tolerance: median, p90 and max of that error, the
5-95% range of the median and of the p90 over bootstrap resamples of the points (what the points' own
sampling leaves uncertain; ``--points`` draws more), Auto's reported estimate (median, p90, max), the
ratio of the two medians, the bake's CPU and wall seconds and their ratios to a default bake run just
before each (the median of the pairs; CPU time counts numpy's BLAS threads waiting too, wall time the
machine's other jobs), the kept grid and the on-the-fly lamps' visibility refinement Auto chose, and the
seconds of Auto's own decisions (the report's ``timings['auto']``) and of the shadow rays (``timings['lamps']``),
the visibility grid's levels at shadow edges (the report's ``visibility.edges``: RMS of the visibility's
part at Auto's points, nodes cast); with ``--exact-visibility`` each bake's tail
(the share of points over MAX_AIM, the p99, the max) as interpolated and with the on-the-fly lamps'
visibility cast at the points; for a bake with relocated probes, its errors blended plainly beside those
as baked, by side (``side_line``). The truth renders at 8192 spp here
(``--truth-samples``; surface_tradeoff.py, which shares the points, keeps 1024).

Run: nice .venv/bin/python benchmarks/surface_accuracy.py [--scenes room outdoor courtyard] [--tolerances 0.03]
     [--repeats 5] (the median times of that many bakes per row, each after a default bake) [--points 480]
     [--addon-defaults] (the default row is the add-on's defaults, 64 spp at capture 16, on issue 11's grids,
     bake_accuracy.DEFAULT_GRIDS, instead of the scene's own settings; Auto starts from those too)
     [--full-cast] (each Auto bake again with its visibility grid cast at every node, not coarse to fine)
"""

import argparse
import dataclasses
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from benchmarks.bake_accuracy import DEFAULT_GRIDS  # noqa: E402
from sh_probes_addon import auto_visibility, surface_error, visibility_grid  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402
from sh_probes_addon.settings import BakeSettings  # noqa: E402
from sh_probes_addon.volume import local_from_grid  # noqa: E402

POINTS = 120
MAX_AIM = 0.12  # issue 16's target for the max at T = 0.01: the tail lines count the points above it


def held_back(bench, rng, truth_samples, cache=None, count=POINTS):
    """``count`` held-back points (count, 3), normals, their truth (count, 3), its relative noise (count,) and
    the margin; the truth is read from ``cache`` (an .npz path) when it holds these points, and written there."""
    volume = bench.volume
    world_from_grid = np.asarray(volume.matrix_world, dtype=np.float64) @ local_from_grid(
        bench.settings.resolution, volume.empty_display_size)
    margin = surface_error.surface_margin(world_from_grid, bench.settings.resolution)
    points = scenes.free_points(bpy.context.scene, volume, count, rng, margin=margin)
    normals = surface_error.random_normals(count, rng)
    if cache and os.path.exists(cache) and np.array_equal(np.load(cache)["points"], points):
        truth, error = np.load(cache)["truth"], np.load(cache)["error"]
    else:
        truth, error = plane_truth(bpy.context.scene, points, normals, samples=truth_samples, pixels=4,
                                   with_error=True)
        if cache:
            np.savez(cache, points=points, truth=truth, error=error)
    return points, normals, truth, np.linalg.norm(error, axis=1) / np.linalg.norm(truth, axis=1), margin


def add_truth_arguments(parser):
    """The held-back points' options, shared with surface_tradeoff.py (same seed and cache, same points)."""
    parser.add_argument("--truth-samples", type=int, default=1024)
    parser.add_argument("--truth-cache", help="a folder to keep each scene's truth in between runs")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--points", type=int, default=POINTS,
                        help=f"held-back points per scene (default {POINTS}; another count draws another set)")


def scene_with_truth(name, args):
    """Build scene ``name``; returns its BenchScene, (points, normals, truth, truth_noise) and the margin."""
    bench = scenes.build(name, common.fresh_scene())
    count = getattr(args, "points", POINTS)
    cache = args.truth_cache and os.path.join(
        args.truth_cache, f"{name}_{args.seed}_{args.truth_samples}{'' if count == POINTS else f'_{count}'}.npz")
    points, normals, truth, truth_noise, margin = held_back(bench, np.random.default_rng(args.seed),
                                                            args.truth_samples, cache, count)
    return bench, (points, normals, truth, truth_noise), margin


def point_errors(volume, points, normals, truth, truth_noise):
    """The relative irradiance error at each held-back point, the truth's noise taken out in quadrature."""
    errors = surface_error.surface_errors(volume.irradiance(points, normals), truth)
    return surface_error.removed_in_quadrature(errors, truth_noise)


def tail_line(label, volume, held, interpolated):
    """``--exact-visibility``'s line for one bake: the share of points above MAX_AIM, the p99 and the max, as
    interpolated (``interpolated``, the bake's ``point_errors``) and with every on-the-fly lamp's visibility
    cast at the points instead
    (``accuracy_decomposition.exact_visibility_errors``), and how many of the ten worst points that brings
    under MAX_AIM (shadow edges sharper than the visibility grid)."""
    from benchmarks.accuracy_decomposition import exact_visibility_errors

    points, normals, truth, truth_noise = held
    cast = surface_error.removed_in_quadrature(
        exact_visibility_errors(bpy.context.scene, volume, points, normals, truth)[0], truth_noise)
    worst = np.argsort(-interpolated)[:10]
    return (f"{label}: {tail_text(interpolated)}; visibility cast at the points: {tail_text(cast)}; "
            f"{int(np.sum(cast[worst] <= MAX_AIM))} of the 10 worst points fall under {100 * MAX_AIM:g} %")


def full_cast_line(label, bench, settings, held, result, errors):
    """``--full-cast``'s line for one Auto bake (``result``, its ``point_errors`` ``errors``): the same bake
    with the visibility grid cast at every node (``auto_visibility.COARSE_TO_FINE`` out of reach), its errors
    at ``held``, how many nodes read otherwise, and both bakes' shadow-ray seconds and rays."""
    saved = auto_visibility.COARSE_TO_FINE
    auto_visibility.COARSE_TO_FINE = 2 * visibility_grid.MAX_REFINEMENT
    try:
        full = bake_volume(bpy.context.scene, bench.volume, settings)
    finally:
        auto_visibility.COARSE_TO_FINE = saved
    ours, theirs = result.volume.lamp_visibility, full.volume.lamp_visibility
    differing = int(np.count_nonzero(np.abs(ours - theirs) > 0.01)) if ours.shape == theirs.shape else "-"

    def cost(run):
        rays = run.report["visibility"]["shadow_rays"]
        return f"{run.report['timings']['lamps']:.2f} s, {rays['nodes']:,} node and {rays['node_survey']:,} survey rays"
    def text(values):
        return " / ".join(map(percent, summary(values)))
    return (f"{label}: cast at every node: {text(point_errors(full.volume, *held))} (coarse to fine: {text(errors)}); "
            f"{differing} of {ours.size:,} nodes off by over 0.01; shadow rays {cost(full)} -> {cost(result)}")


def side_line(label, volume, held, interpolated):
    """For a bake with relocated probes: how many, and its errors (median, p90, tail) as baked, where each
    lights only the side it was moved to (``ProbeVolume.corner_weights``), and blended plainly."""
    plain = point_errors(volume.blended_plainly(), *held)
    moved = int(np.count_nonzero(np.any(volume.relocation != 0.0, axis=-1)))

    def text(errors):
        median, p90, _ = summary(errors)
        return f"{percent(median)} / {percent(p90)}, {tail_text(errors)}"
    return (f"{label}: {moved} of {volume.probe_state.size} probes relocated; by side (as baked) {text(interpolated)}"
            f"; blended plainly {text(plain)}")


def tail_text(errors):
    """The share of per-point ``errors`` above MAX_AIM, their p99 and their max, in words."""
    return (f"{100 * np.mean(errors > MAX_AIM):.1f} % over {100 * MAX_AIM:g} %, p99 "
            f"{percent(np.percentile(errors, 99))}, max {percent(errors.max())}")


def summary(errors):
    """(median, p90, max) of per-point ``errors``."""
    return float(np.median(errors)), float(np.percentile(errors, 90)), float(np.max(errors))


def error_cells(errors):
    """Table cells of per-point ``errors``: median, p90 and max in %, then the median's and the p90's 5-95%
    ranges (``common.sampling_spread``)."""
    return (*map(percent, summary(errors)), *common.sampling_spread(errors))


def timed_bake(bench, settings, held, repeats=1, beside=None):
    """Bake ``bench`` at ``settings`` ``repeats`` times; returns the last bake's result, its
    ``common.Timing`` (median wall and CPU seconds of the bakes) and its ``point_errors`` at ``held`` =
    (points, normals, truth, truth_noise). With ``beside`` (a ``common.Timing``) each
    bake follows a bake at the scene's default settings, timed into ``beside``: pairs for ``times``."""
    timing = common.Timing()
    for _ in range(repeats):
        if beside is not None:
            beside.run(bake_volume, bpy.context.scene, bench.volume, bench.settings)
        result = timing.run(bake_volume, bpy.context.scene, bench.volume, settings)
    return result, timing, point_errors(result.volume, *held)


def times(timing, beside):
    """Table cells: CPU seconds, their ratio to the default's, wall seconds, their ratio. ``beside`` holds a
    default bake run just before each of ``timing``'s (``timed_bake``'s ``beside``); a ratio is the median of
    the pairs' ratios, so that the machine's load moving between rows cancels."""
    cpu = statistics.median(t / d for t, d in zip(timing.cpus, beside.cpus, strict=True))
    wall = statistics.median(t / d for t, d in zip(timing.walls, beside.walls, strict=True))
    return f"{timing.cpu:.1f}", f"{cpu:.2f}", f"{timing.wall:.1f}", f"{wall:.2f}"


def parse_variant(text):
    """'resolution=8,8,6:lamp_mode=ON_THE_FLY' -> {'resolution': (8, 8, 6), 'lamp_mode': 'ON_THE_FLY'}; numbers
    read as int, else float ('quality=AUTO:tolerance=0.03:lamp_mode=ON_THE_FLY' is Auto with every lamp on the fly)."""
    values = {}
    for item in text.split(":"):
        key, value = item.split("=")
        if "," in value:
            values[key] = tuple(int(part) for part in value.split(","))
        else:
            for kind in (int, float, str):
                try:
                    values[key] = kind(value)
                    break
                except ValueError:
                    continue
    return values


def measured_row(rows, row):
    """Keep ``row`` and print it at once (a long run shows its results as they come)."""
    rows.append(row)
    print("ROW | " + " | ".join(str(cell) for cell in row), flush=True)


def percent(value):
    return f"{100 * value:.2f}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["room", "outdoor"], choices=scenes.SCENES + scenes.MORE_SCENES)
    parser.add_argument("--tolerances", nargs="*", type=float, default=[0.03])
    add_truth_arguments(parser)
    # At 1024 spp the room's truth noise (1.09% median) was above the error T = 0.01 leaves; 8192 costs 78 s there.
    parser.set_defaults(truth_samples=8192)
    parser.add_argument("--repeats", type=int, default=1,
                        help="bake each row this many times and give the median times (the bakes are the same)")
    parser.add_argument("--exact-visibility", action="store_true",
                        help="also print each bake's tail (share over 12 %%, p99, max) with the on-the-fly lamps' "
                             "visibility cast at the points")
    parser.add_argument("--addon-defaults", action="store_true",
                        help="bake the add-on's default settings on bake_accuracy.py's grid of each scene (issue "
                             "11's), not the scene's own, as the default row and Auto's start")
    parser.add_argument("--full-cast", action="store_true",
                        help="bake each Auto row again with its visibility grid cast at every node, not coarse to "
                             "fine, and print what that changes")
    parser.add_argument("--variants", nargs="*", default=[],
                        help="hand-picked FIXED settings to measure too, e.g. resolution=8,8,6:lamp_mode=ON_THE_FLY")
    args = parser.parse_args(argv)

    headers = ("scene", "bake", "median", "p90", "max", "median 5-95%", "p90 5-95%", "Auto est. median",
               "est. p90", "est. max", "est. / measured median", "CPU s", "x default", "wall s", "x default (wall)",
               "grid", "visibility")
    rows = []
    for name in args.scenes:
        bench, held, margin = scene_with_truth(name, args)
        if args.addon_defaults:
            bench = bench._replace(settings=BakeSettings(resolution=DEFAULT_GRIDS[name]))
        result, default, errors = timed_bake(bench, bench.settings, held, args.repeats)
        measured_row(rows, (name, "default", *error_cells(errors),
                     "-", "-", "-", "-", *times(default, default), "-", "-"))
        if args.exact_visibility:
            print(tail_line(f"{name} default", result.volume, held, errors), flush=True)
        if result.volume.relocated:
            print(side_line(f"{name} default", result.volume, held, errors), flush=True)
        for variant in args.variants:
            settings = dataclasses.replace(bench.settings, **parse_variant(variant))
            beside = common.Timing()
            result, timing, errors = timed_bake(bench, settings, held, args.repeats, beside)
            volume = result.volume
            measured_row(rows, (name, variant, *error_cells(errors),
                         "-", "-", "-", "-", *times(timing, beside),
                         "x".join(map(str, volume.resolution)), "x".join(map(str, volume.visibility_refinement))))
        for tolerance in args.tolerances:
            settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
            beside = common.Timing()
            result, timing, errors = timed_bake(bench, settings, held, args.repeats, beside)
            median = summary(errors)[0]
            report = result.report["auto"]
            estimate = report["surface"] or {"median": float("nan"), "p90": float("nan"), "max": float("nan")}
            measured_row(rows, (name, f"auto {tolerance:g}", *error_cells(errors),
                         percent(estimate["median"]), percent(estimate["p90"]), percent(estimate["max"]),
                         f"{estimate['median'] / median:.2f}" if median > 0 else "-", *times(timing, beside),
                         "x".join(map(str, result.volume.resolution)),
                         f"{'x'.join(map(str, result.volume.visibility_refinement))} "
                         f"({len(result.volume.lamps)} on the fly)"))
            if args.exact_visibility:
                print(tail_line(f"{name} auto {tolerance:g}", result.volume, held, errors), flush=True)
            if args.full_cast:
                print(full_cast_line(f"{name} auto {tolerance:g}", bench, settings, held, result, errors), flush=True)
            if result.volume.relocated:
                print(side_line(f"{name} auto {tolerance:g}", result.volume, held, errors), flush=True)
            seconds = result.report["timings"]
            rays = result.report["visibility"]["shadow_rays"]
            print(f"{name} auto {tolerance:g}: Auto's own decisions {seconds['auto']:.3f} s of the last bake's "
                  f"{seconds['total']:.2f} s wall, its shadow rays {seconds['lamps']:.2f} s ("
                  + ", ".join(f"{key} {count:,}" for key, count in rays.items()) + ")", flush=True)
            edges = (report.get("visibility") or {}).get("edges")
            if edges:  # the visibility grid sharpened at shadow edges, level by level
                levels = ", ".join(f"{'x'.join(map(str, level['refinement']))}: RMS {percent(level['rms'])} %, "
                                   f"{level['nodes_cast']} nodes cast" for level in edges["levels"])
                print(f"{name} auto {tolerance:g}: shadow edges at {edges['points']} points: {levels}; kept "
                      f"{'x'.join(map(str, edges['chosen']))} ({edges['stopped']})", flush=True)
            if report["surface"]:  # what the estimate's noise removal worked against
                print(f"{name} auto {tolerance:g}: estimate's raw median {percent(estimate['median_raw'])} %, check "
                      f"probes' noise RMS {percent(estimate['check_noise_rms'])} %", flush=True)
            for lamp in report.get("lamps", []):  # the lamp storage and what decided it
                print(f"{name} auto {tolerance:g}: lamp {lamp['name']!r} {lamp['mode']}, RMS change baked "
                      f"{percent(lamp['surface_change_rms'])} % (slack {percent(lamp['slack'])} %)", flush=True)
        print(f"{name}: {len(held[0])} points >= {margin:.3f} m from mesh boxes; truth {args.truth_samples} spp x "
              f"16 px, its relative noise median {percent(np.median(held[3]))} %", flush=True)

    print(f"\nBlender {bpy.app.version_string}; errors in %, truth noise taken out per point; CPU and wall seconds"
          f"{f', the medians of {args.repeats} bakes' if args.repeats > 1 else ''}.\n")
    print(common.markdown_table(headers, rows))


if __name__ == "__main__":
    main()
