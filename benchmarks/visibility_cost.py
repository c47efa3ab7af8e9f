"""What the visibility grid (BakeSettings.visibility_refinement, docs/lamps.md "Visibility grid") costs a bake
of the demo room (sh_probes_addon.blender.demo_scene, its default grid and settings), in one run.

For refinement k = 1, 2, 4 (k along every axis, k^3 nodes per probe and on-the-fly lamp) the same bake is
repeated, the refinements interleaved so that a shared machine's load drifts over all of them alike. The
table gives each refinement's median and max bake time over the repeats, its ratio to refinement 1, the
shadow rays cast (from the probes and from the grid's nodes: the report's ``visibility``), the nodes'
seconds (the report's ``timings['visibility']``) and their share of the bake, and the nodes' cost per ray.
One warm-up bake loads Cycles' kernels first.

Run: nice .venv/bin/python benchmarks/visibility_cost.py [--repeats N] [--refinements 1 2 4]
"""

import argparse
import dataclasses
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402

from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refinements", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args(argv)

    scene = common.fresh_scene()
    room = demo_scene.build_room(scene)
    settings = room.settings
    bake_volume(scene, room.volume, dataclasses.replace(settings, samples=2, capture_resolution=4))  # warm-up

    reports = {k: [] for k in args.refinements}
    for _ in range(args.repeats):
        for k in args.refinements:
            refined = dataclasses.replace(settings, visibility_refinement=k)
            reports[k].append(bake_volume(scene, room.volume, refined).report)

    first = reports[args.refinements[0]][0]
    lamps = ", ".join(f"{lamp['name']} {lamp['kind']} {lamp['mode']}" for lamp in first["lamps"])
    resolution = "x".join(map(str, settings.resolution))
    print(f"Demo room, {first['probes']['total']} probes ({resolution}), {settings.samples} samples, capture "
          f"resolution {settings.capture_resolution}, {settings.shadow_rays} shadow rays per soft lamp; lamps: "
          f"{lamps}; Blender {bpy.app.version_string}, {os.cpu_count()} CPU threads; median and max of "
          f"{args.repeats} repeat(s), wall seconds.\n")
    base = statistics.median(report["timings"]["total"] for report in reports[args.refinements[0]])
    rows = []
    for k, runs in reports.items():
        totals = [report["timings"]["total"] for report in runs]
        nodes = [report["timings"]["visibility"] for report in runs]
        probe_rays = runs[0]["visibility"]["shadow_rays"]["probes"]
        node_rays = runs[0]["visibility"]["shadow_rays"]["nodes"]
        share = statistics.median(node / total for node, total in zip(nodes, totals))
        per_ray = f"{1e6 * statistics.median(nodes) / node_rays:.2f} us" if node_rays else "-"
        rows.append((f"{k} ({k ** 3} nodes per probe)", runs[0]["visibility"]["nodes"],
                     f"{statistics.median(totals):.2f} / {max(totals):.2f}", f"{statistics.median(totals) / base:.3f}",
                     f"{probe_rays:,}", f"{node_rays:,}", f"{statistics.median(nodes):.3f} / {max(nodes):.3f}",
                     f"{100 * share:.1f} %", per_ray,
                     f"{statistics.median(report['timings']['lamps'] for report in runs):.3f}"))
    print(common.markdown_table(
        ("refinement", "nodes per lamp", "bake s (median / max)", "bake / refinement 1", "probe shadow rays",
         "node shadow rays", "node visibility s (median / max)", "node share of bake", "per node ray",
         "lamps s (probe rays, baked SH)"), rows))


if __name__ == "__main__":
    main()
