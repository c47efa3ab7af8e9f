"""Auto against the cheapest hand-picked setting that meets the tolerance at surfaces (docs/quality.md,
"Auto against hand-picked settings at surfaces"; issue 16, item 4).

Per scene, the held-back points and plane truth of ``surface_accuracy.py`` (same seed, same cache).
A small sweep of FIXED settings, the product of probe grids (the scene's default grid scaled per axis,
rounded up), on-the-fly visibility refinements, SH orders and samples, the scene's other settings kept;
each baked once and scored by median, p90 and max of the surface error and its CPU seconds. Then
``--quality auto`` at each tolerance T. Per T: Auto's row, and the hand-picked setting of least CPU time
whose measured median is <= T (whether its p90 is <= 3T said beside it), and the ratio of CPU times.

Writes ``--out``/surface_tradeoff.csv (every bake) and, with matplotlib (requirements-bench.txt),
``--out``/surface_tradeoff.png: per scene the median error at surfaces against CPU seconds, the sweep's
Pareto front, the scene's default circled, Auto at each T with T drawn as a line.

Run: nice .venv/bin/python benchmarks/surface_tradeoff.py --scenes outdoor --truth-cache out/surface_truth
"""

import argparse
import csv
import dataclasses
import itertools
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from benchmarks.surface_accuracy import (  # noqa: E402
    add_truth_arguments, measured_row, percent, scene_with_truth, summary, timed_bake)
from benchmarks.tradeoff import log_axes, pareto_front, save_figure  # noqa: E402

CSV_FIELDS = ("scene", "bake", "settings", "median", "p90", "max", "cpu_s", "is_default")


def sweep(settings, grid_scales, refinements, orders, samples):
    """The hand-picked FIXED settings, cheapest expected first (probe count, then samples, order, refinement)."""
    grids = [tuple(math.ceil(n * scale - 1e-9) for n in settings.resolution) for scale in grid_scales]
    return [dataclasses.replace(settings, quality="FIXED", resolution=grid, samples=count, lmax=order,
                                visibility_refinement=(refinement,) * 3)
            for grid, count, order, refinement in itertools.product(grids, samples, orders, refinements)]


def describe(grid, order, samples, capture_resolution, refinement):
    """A bake's settings in one cell: grid, order, samples at capture resolution, visibility refinement."""
    return (f"{'x'.join(map(str, grid))}, order {order}, {samples} spp @ {capture_resolution} px, "
            f"vis {'x'.join(map(str, refinement))}")


def auto_choice(result):
    """What Auto kept: its grid, order, the most samples a probe got and at which capture resolution, the
    on-the-fly lamps' refinement and how many lamps stayed on the fly."""
    volume, samples = result.volume, (result.report["auto"].get("samples") or {})
    text = describe(volume.resolution, volume.lmax, f"<= {samples.get('used_max', volume.settings['samples'])}",
                    samples.get("at_resolution", volume.settings["capture_resolution"]),
                    volume.visibility_refinement)
    return f"{text} ({len(volume.lamps)} on the fly)"


def plot(points, tolerances, path):
    """The trade-off figure from ``points`` (dicts of CSV_FIELDS, errors as fractions); False without matplotlib."""
    try:
        import matplotlib
    except ImportError:
        print("matplotlib is missing, so no plot: `.venv/bin/pip install -r requirements-bench.txt`", file=sys.stderr)
        return False
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(point["scene"] for point in points))
    figure, axes = plt.subplots(1, len(names), figsize=(5.2 * len(names), 4.6), squeeze=False)
    for axis, name in zip(axes[0], names):
        fixed = [point for point in points if point["scene"] == name and point["bake"] == "FIXED"]
        autos = [point for point in points if point["scene"] == name and point["bake"] != "FIXED"]
        times, medians = [p["cpu_s"] for p in fixed], [p["median"] for p in fixed]
        axis.scatter(times, medians, s=16, color="tab:blue", label="hand-picked (FIXED)")
        front = sorted((p for p, on in zip(fixed, pareto_front(times, medians)) if on), key=lambda p: p["cpu_s"])
        axis.step([p["cpu_s"] for p in front], [p["median"] for p in front], where="post", color="black",
                  linewidth=1.0, label="Pareto front")
        for point in fixed:
            if point["is_default"]:
                axis.scatter([point["cpu_s"]], [point["median"]], s=150, facecolors="none", edgecolors="black",
                             linewidths=1.4, label="default")
        for colour, tolerance in zip(plt.cm.autumn(np.linspace(0.0, 0.8, len(tolerances))), tolerances):
            mine = [p for p in autos if p["bake"] == f"auto {tolerance:g}"]
            axis.scatter([p["cpu_s"] for p in mine], [p["median"] for p in mine], marker="*", s=130,
                         color=colour, edgecolors="black", zorder=5, label=f"Auto, T = {tolerance:g}")
            axis.axhline(tolerance, color=colour, linewidth=0.8, linestyle="--")
        log_axes(axis, name, "median relative irradiance error at surfaces")
    save_figure(plt, figure, axes, path)
    return True


def errors_cell(errors):
    return " / ".join(map(percent, errors))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["outdoor", "courtyard"],
                        choices=scenes.SCENES + scenes.MORE_SCENES)
    parser.add_argument("--tolerances", nargs="+", type=float, default=[0.01, 0.02, 0.03, 0.05])
    parser.add_argument("--grid-scales", nargs="+", type=float, default=[1.0, 1.5, 2.0])
    parser.add_argument("--refinements", nargs="+", type=int, default=[1, 2, 4])
    parser.add_argument("--orders", nargs="+", type=int, default=[2, 4])
    parser.add_argument("--samples", nargs="+", type=int, default=[32, 64])
    parser.add_argument("--out", default="out", help="folder for surface_tradeoff.csv and surface_tradeoff.png")
    parser.add_argument("--fixed-from", metavar="CSV",
                        help="the FIXED rows of an earlier run's surface_tradeoff.csv instead of baking them again "
                             "(after a change to Auto alone)")
    add_truth_arguments(parser)
    args = parser.parse_args(argv)

    bake_rows, summary_rows, points = [], [], []
    earlier_fixed = {}
    if args.fixed_from:
        with open(args.fixed_from, newline="") as stream:
            for row in csv.DictReader(stream):
                if row["bake"] == "FIXED":
                    earlier_fixed.setdefault(row["scene"], []).append(row)
    for name in args.scenes:
        bench, held, _ = scene_with_truth(name, args)
        autos = {}
        for tolerance in args.tolerances:
            settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
            result, timing, errors = timed_bake(bench, settings, held)
            errors, cpu = summary(errors), timing.cpu
            autos[tolerance] = (auto_choice(result), errors, cpu)
            measured_row(bake_rows, (name, f"auto {tolerance:g}", autos[tolerance][0], *map(percent, errors),
                                     f"{cpu:.1f}"))
            points.append(dict(zip(CSV_FIELDS, (name, f"auto {tolerance:g}", autos[tolerance][0], *errors, cpu,
                                                False))))
        picked = []
        default = bench.settings
        default_text = describe(default.resolution, default.lmax, default.samples, default.capture_resolution,
                                default.visibility_refinement)
        for earlier in earlier_fixed.get(name, []):
            errors = tuple(float(earlier[key]) for key in ("median", "p90", "max"))
            picked.append((earlier["settings"], errors, float(earlier["cpu_s"])))
            measured_row(bake_rows, (name, "FIXED", picked[-1][0], *map(percent, errors), f"{picked[-1][2]:.1f}"))
            points.append(dict(earlier, median=errors[0], p90=errors[1], max=errors[2], cpu_s=picked[-1][2],
                               is_default=earlier["settings"] == default_text))  # today's default, not the run's
        for settings in [] if name in earlier_fixed else sweep(bench.settings, args.grid_scales, args.refinements,
                                                                args.orders, args.samples):
            _, timing, errors = timed_bake(bench, settings, held)
            errors, cpu = summary(errors), timing.cpu
            picked.append((describe(settings.resolution, settings.lmax, settings.samples, settings.capture_resolution,
                                   settings.visibility_refinement), errors, cpu))
            measured_row(bake_rows, (name, "FIXED", picked[-1][0], *map(percent, errors), f"{cpu:.1f}"))
            points.append(dict(zip(CSV_FIELDS, (name, "FIXED", picked[-1][0], *errors, cpu,
                                                settings == dataclasses.replace(bench.settings, quality="FIXED")))))
        for tolerance in args.tolerances:
            auto_setting, auto_errors, auto_cpu = autos[tolerance]
            meeting = [row for row in picked if row[1][0] <= tolerance]
            cheapest = min(meeting, key=lambda row: row[2]) if meeting else None
            summary_rows.append((
                name, f"{tolerance:g}", auto_setting, errors_cell(auto_errors),
                "yes" if auto_errors[0] <= tolerance else "**no**", f"{auto_cpu:.1f}",
                *((cheapest[0], errors_cell(cheapest[1]), "yes" if cheapest[1][1] <= 3 * tolerance else "no",
                   f"{cheapest[2]:.1f}", f"{auto_cpu / cheapest[2]:.2f}") if cheapest else
                  (f"none of {len(picked)}", "-", "-", "-", "-"))))

    print("\nEvery bake (errors in %: median, p90, max at the held-back points; CPU seconds):\n")
    print(common.markdown_table(("scene", "bake", "settings", "median", "p90", "max", "CPU s"), bake_rows))
    print("\nPer tolerance (median / p90 / max in %):\n")
    print(common.markdown_table(
        ("scene", "T", "Auto chose", "Auto median / p90 / max", "Auto median <= T", "Auto CPU s",
         "cheapest hand-picked with median <= T", "its median / p90 / max", "its p90 <= 3T", "its CPU s",
         "Auto / hand-picked CPU"), summary_rows))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "surface_tradeoff.csv"), "w", newline="") as stream:
        writer = csv.DictWriter(stream, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(points)
    figure = os.path.join(args.out, "surface_tradeoff.png")
    print(f"\nwrote {os.path.join(args.out, 'surface_tradeoff.csv')}"
          + (f" and {figure}" if plot(points, args.tolerances, figure) else ""))


if __name__ == "__main__":
    main()
