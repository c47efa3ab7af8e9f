"""What the visibility grid (BakeSettings.visibility_refinement, docs/lamps.md "Visibility grid") costs a bake
of the demo room (sh_probes_addon.blender.demo_scene, its default grid and settings), in one run.

For refinement k = 1, 2, 4 (k along every axis, k^3 nodes per probe and on-the-fly lamp) the same bake is
repeated, the refinements interleaved so that a shared machine's load drifts over all of them alike. The
table gives each refinement's median and max bake time over the repeats, its ratio to refinement 1, the
shadow rays cast (from the probes and from the grid's nodes: the report's ``visibility``), the nodes'
seconds (the report's ``timings['visibility']``) and their share of the bake, the nodes' cost per ray, and
the bakes' CPU time (all threads: the steadier figure on a shared machine) with its ratio, and the node rays
timed alone (``node_casts``: CPU seconds, over the refinement-1 bake's CPU seconds, and per ray). What it buys: at
the accuracy benchmarks' 40 free points with random normals (bake_accuracy.query_points), the on-the-fly
lamps' direct light with the volume's interpolated visibility against the same light with visibility cast
at the point itself (EXACT_VISIBILITY_RAYS rays), relative to the latter (floored at 5 % of its median):
the visibility grid's own error, nothing of the capture's. And on the top of the room's shelf (a 5 x 5 grid
of points 1 mm above it, normals up, lit by the point lamp) the lamps' light with interpolated visibility
over the light with visibility cast at the point. The visibility is read as ``ProbeVolume.irradiance`` reads
it (a finer grid than the probes' on the surface's open side, ``visibility_grid.open_side_coordinates``).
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
import numpy as np  # noqa: E402

from benchmarks.bake_accuracy import query_points  # noqa: E402
from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import Bake, bake_volume  # noqa: E402
from sh_probes_addon.blender.lamps import lamp_visibility  # noqa: E402

EXACT_VISIBILITY_RAYS = 256


def node_casts(scene, volume, settings, refinement, repeats):
    """Timing of the on-the-fly lamps' shadow rays at every node of ``refinement``'s grid alone (a started
    Bake's ``node_visibility`` over all probes, no render): Python ray casts on one thread, so its CPU
    time is the cast's own, steadier than the bake's wall time on a shared machine."""
    bake = Bake(scene, volume, dataclasses.replace(settings, visibility_refinement=refinement))
    bake.start()
    every = np.arange(int(np.prod(settings.resolution)))
    timing = common.Timing()
    for _ in range(repeats):
        timing.run(bake.node_visibility, every, bake.settings.visibility_refinement)
    return timing


def shelf_top(scene, count=5, inset=0.05):
    """Points (count^2, 3) 1 mm above the top of the room's shelf, ``inset`` in from its edges, normals up."""
    shelf = scene.objects["Shelf"]
    matrix = np.array(shelf.matrix_world, dtype=np.float64)
    corners = np.array([corner[:] for corner in shelf.bound_box]) @ matrix[:3, :3].T + matrix[:3, 3]
    low, high = corners.min(axis=0), corners.max(axis=0)
    x, y = np.meshgrid(np.linspace(low[0] + inset, high[0] - inset, count),
                       np.linspace(low[1] + inset, high[1] - inset, count), indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), np.full(x.size, high[2] + 1e-3)], axis=-1)
    return points, np.broadcast_to([0.0, 0.0, 1.0], points.shape)


def lamp_light(scene, volume, points, normals):
    """The on-the-fly lamps' light (N, 3) at ``points``: with the volume's interpolated visibility, and with
    EXACT_VISIBILITY_RAYS shadow rays cast at the points."""
    exact = lamp_visibility(scene, bpy.context.evaluated_depsgraph_get(), volume.lamps, points,
                            EXACT_VISIBILITY_RAYS, seed=1)
    lit = np.stack([lamp.direct_irradiance(points, normals) for lamp in volume.lamps])  # (L, N, 3)
    seen = volume.visibility_at(points, normals)  # as ProbeVolume.irradiance reads it (the open side, k > 1)
    return np.einsum("ln,lnc->nc", seen, lit), np.einsum("ln,lnc->nc", exact, lit)


def lamp_light_errors(scene, volume, points, normals):
    """Relative error (N,) of the on-the-fly lamps' light at ``points`` with ``volume``'s interpolated
    visibility against visibility cast at the points, and the fraction of points darkened by more than 5 %."""
    estimate, truth = lamp_light(scene, volume, points, normals)
    scale = np.maximum(np.linalg.norm(truth, axis=1), 0.05 * np.median(np.linalg.norm(truth, axis=1)))
    signed = (np.linalg.norm(estimate, axis=1) - np.linalg.norm(truth, axis=1)) / scale
    return np.linalg.norm(estimate - truth, axis=1) / scale, float(np.mean(signed < -0.05))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refinements", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args(argv)

    scene = common.fresh_scene()
    room = demo_scene.build_room(scene)
    settings = room.settings
    bake_volume(scene, room.volume, dataclasses.replace(settings, samples=2, capture_resolution=4))  # warm-up

    points, normals = query_points(scene, room.volume, np.random.default_rng(7))
    shelf_points, shelf_normals = shelf_top(scene)
    reports, errors, shelf = {k: [] for k in args.refinements}, {}, {}
    timings = {k: common.Timing() for k in args.refinements}  # the bakes' CPU time, the steadier figure
    for _ in range(args.repeats):
        for k in args.refinements:
            refined = dataclasses.replace(settings, visibility_refinement=k)
            result = timings[k].run(bake_volume, scene, room.volume, refined)
            reports[k].append(result.report)
            errors[k] = lamp_light_errors(scene, result.volume, points, normals)
            interpolated, exact = lamp_light(scene, result.volume, shelf_points, shelf_normals)
            shelf[k] = np.linalg.norm(interpolated, axis=1) / np.linalg.norm(exact, axis=1)

    casts = {k: node_casts(scene, room.volume, settings, k, args.repeats) for k in args.refinements if k > 1}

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
        cast = casts.get(k)
        per_ray = f"{1e6 * cast.cpu / node_rays:.2f} us" if cast else "-"
        alone = (f"{cast.cpu:.3f} / {max(cast.cpus):.3f}", f"{100 * cast.cpu / timings[args.refinements[0]].cpu:.1f} %"
                 ) if cast else ("-", "-")
        rows.append((f"{k} ({k ** 3} nodes per probe)", runs[0]["visibility"]["nodes"],
                     f"{statistics.median(totals):.2f} / {max(totals):.2f}", f"{statistics.median(totals) / base:.3f}",
                     f"{probe_rays:,}", f"{node_rays:,}", f"{statistics.median(nodes):.3f} / {max(nodes):.3f}",
                     f"{timings[k].cpu:.2f}", f"{timings[k].cpu / timings[args.refinements[0]].cpu:.3f}",
                     f"{100 * share:.1f} %", *alone, per_ray,
                     f"{statistics.median(report['timings']['lamps'] for report in runs):.3f}"))
    print(common.markdown_table(
        ("refinement", "nodes per lamp", "bake s (median / max)", "bake / refinement 1", "probe shadow rays",
         "node shadow rays", "node visibility s (median / max)", "bake CPU s", "CPU / refinement 1",
         "node share of bake (wall)", "node rays alone, CPU s (median / max)",
         "node rays alone / refinement-1 bake (CPU)", "per node ray (CPU)",
         "lamps s (probe rays, baked SH)"), rows))
    print(f"\nThe on-the-fly lamps' direct light at {len(points)} free points, interpolated visibility against "
          f"{EXACT_VISIBILITY_RAYS} rays cast at the point (the last repeat's volume):\n")
    print(common.markdown_table(
        ("refinement", "relative error median / p90 / max", "points darkened by more than 5 %"),
        [(k, " / ".join(f"{100 * value:.2f} %" for value in np.percentile(error, [50, 90, 100])),
          f"{100 * darkened:.0f} %") for k, (error, darkened) in errors.items()]))
    print(f"\nOn top of the shelf ({len(shelf_points)} points): the lamps' light with interpolated visibility over "
          "the light with visibility cast at the point:\n")
    print(common.markdown_table(("refinement", "median", "min", "max"), [
        (k, *(f"{statistic(ratio):.3f}" for statistic in (np.median, np.min, np.max))) for k, ratio in shelf.items()]))


if __name__ == "__main__":
    main()
