"""Auto against the cheapest hand-picked setting that meets the tolerance at surfaces (docs/quality.md,
"Auto against hand-picked settings at surfaces"; issue 16, item 4).

Per scene, the held-back points and plane truth of ``surface_accuracy.py`` (same seed, same cache).
A small sweep of FIXED settings, the product of probe grids (the scene's default grid scaled per axis,
rounded up), on-the-fly visibility refinements, SH orders and samples, the scene's other settings kept;
each baked once and scored by median, p90 and max of the surface error and its CPU seconds. Then
``--quality auto`` at each tolerance T. Per T: Auto's row, and the hand-picked setting of least CPU time
whose measured median is <= T (whether its p90 is <= 3T said beside it), and the ratio of CPU times.

Run: nice .venv/bin/python benchmarks/surface_tradeoff.py --scenes outdoor --truth-cache out/surface_truth
"""

import argparse
import dataclasses
import itertools
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

from benchmarks import scenes  # noqa: E402
from benchmarks.surface_accuracy import add_truth_arguments, measured_row, percent, scene_with_truth, timed_bake  # noqa: E402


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
    add_truth_arguments(parser)
    args = parser.parse_args(argv)

    bake_rows, summary_rows = [], []
    for name in args.scenes:
        bench, held, _ = scene_with_truth(name, args)
        autos = {}
        for tolerance in args.tolerances:
            settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
            result, cpu, errors = timed_bake(bench, settings, held)
            autos[tolerance] = (auto_choice(result), errors, cpu)
            measured_row(bake_rows, (name, f"auto {tolerance:g}", autos[tolerance][0], *map(percent, errors),
                                     f"{cpu:.1f}"))
        picked = []
        for settings in sweep(bench.settings, args.grid_scales, args.refinements, args.orders, args.samples):
            _, cpu, errors = timed_bake(bench, settings, held)
            picked.append((describe(settings.resolution, settings.lmax, settings.samples, settings.capture_resolution,
                                   settings.visibility_refinement), errors, cpu))
            measured_row(bake_rows, (name, "FIXED", picked[-1][0], *map(percent, errors), f"{cpu:.1f}"))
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


if __name__ == "__main__":
    main()
