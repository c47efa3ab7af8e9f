"""Where the default bake's error comes from, point by point (issue 11): the model at a point against
the interpolation between probes, and which light makes the worst points.

For a scene (the demo room, the outdoor scene or the courtyard of bake_accuracy.py, same 40 points and
normals, or ``--count`` others, same plane truth, cached in ``--cache``), bake at the default BakeSettings
(optionally another ``--lmax``, ``--grid`` or ``--extra`` overrides), and print per point: the truth, the
relative error of the grid, the share of the truth that the emissive meshes' direct light and each on-the-fly lamp make
(unshadowed closed forms), and, for the ``--at-point`` worst points, the error of a one-probe volume
baked exactly there at 256 spp (no interpolation at all). ``--visibility-refinement`` (repeatable) bakes the
grid once per refinement of the on-the-fly lamps' visibility grid and prints each one's error and bake time
(and its ratio to the first's) next to the visibility cast exactly at the points. ``--panel-off`` turns the
room's emissive ceiling panel off, ``--lamps-off`` the scene's lamps (the truth is rendered again for such a scene).

Run: nice .venv/bin/python benchmarks/accuracy_decomposition.py --scene room [--at-point 8]
     [--visibility-refinement 1 --visibility-refinement 2 --visibility-refinement 4]
"""

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from benchmarks.bake_accuracy import (  # noqa: E402
    DEFAULT_GRIDS, POINTS, cached_truth, query_points, relative_errors, truth_cache_path)
from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_addon.settings import BakeSettings  # noqa: E402

AT_POINT_SAMPLES = 256
EXACT_VISIBILITY_RAYS = 256
AT_POINT_SIZE = 0.01  # the one-probe volume's half size (its probe sits at its centre)


def build(name, scene, panel_off, lamps_off):
    if name == "room":
        volume = demo_scene.build_room(scene, resolution=DEFAULT_GRIDS["room"]).volume
    else:
        volume = scenes.build(name, scene).volume
    if panel_off:
        panel = bpy.data.objects["Ceiling panel"]
        emission = next(node for node in panel.active_material.node_tree.nodes if node.type == 'EMISSION')
        emission.inputs["Strength"].default_value = 0.0
    if lamps_off:  # the room lit by its sky and its panel alone
        for obj in scene.objects:
            if obj.type == 'LIGHT':
                obj.hide_render = True
    return volume


def room_panel():
    """The demo room's ceiling panel as the area lamp of the same radiance (front side)."""
    from sh_probes_addon.lamps import Lamp

    (x, y, z), (width, height), strength = (-0.6, -0.1, 2.39), (0.9, 0.45), 6.0
    matrix = ((1, 0, 0, x), (0, 1, 0, y), (0, 0, 1, z), (0, 0, 0, 1))
    return Lamp(kind="AREA", shape="RECTANGLE", size=width, size_y=height, color=(1.0, 0.9, 0.75),
                power=np.pi * width * height * strength, matrix_world=matrix, name="panel")


def exact_visibility_errors(scene, volume, points, normals, truth):
    """Relative errors when each on-the-fly lamp is evaluated with its visibility cast at the query point
    (EXACT_VISIBILITY_RAYS rays) instead of interpolated between probes; and the same with the area lamps
    evaluated by their exact clipped polygon."""
    from sh_probes_addon.blender.lamps import lamp_visibility

    estimate = volume.irradiance(points, normals, include_lamps=False)
    visibility = lamp_visibility(scene, bpy.context.evaluated_depsgraph_get(), volume.lamps, points,
                                 EXACT_VISIBILITY_RAYS, seed=1)
    exact_area = estimate
    for lamp, seen in zip(volume.lamps, visibility):
        estimate = estimate + seen[:, None] * lamp.direct_irradiance(points, normals)
        model = lamp.exact_irradiance if lamp.kind == "AREA" else lamp.direct_irradiance
        exact_area = exact_area + seen[:, None] * model(points, normals)
    return relative_errors(estimate, truth), relative_errors(exact_area, truth)


def at_point(scene, point, normal, settings):
    """A one-probe volume baked at ``point``: its irradiance for ``normal``, and the same with its area lamps
    evaluated by their exact clipped polygon (``Lamp.exact_irradiance``) instead of the on-the-fly cap."""
    obj = scenes.add_volume(scene.collection, tuple(point), (AT_POINT_SIZE,) * 3, "At point")
    bpy.context.view_layer.update()
    try:
        one = dataclasses.replace(settings, resolution=(1, 1, 1), samples=AT_POINT_SAMPLES)
        volume = bake_volume(scene, obj, one).volume
        exact_area = volume.irradiance(point[None], normal[None], include_lamps=False)[0]
        for lamp, seen in zip(volume.lamps, volume.visibility_at(point[None], normal[None])[:, 0]):
            model = lamp.exact_irradiance if lamp.kind == "AREA" else lamp.direct_irradiance
            exact_area = exact_area + seen * model(point[None], normal[None])[0]
        return volume.irradiance(point[None], normal[None])[0], exact_area
    finally:
        bpy.data.objects.remove(obj)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="room", choices=("room", "outdoor", "courtyard"))
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--count", type=int, default=POINTS,
                        help=f"random points (default {POINTS}: bake_accuracy.py's; another count draws another set)")
    parser.add_argument("--truth-samples", type=int, default=4096)
    parser.add_argument("--cache", default="out/truth_cache")
    parser.add_argument("--panel-off", action="store_true")
    parser.add_argument("--lamps-off", action="store_true", help="the scene's lamps off (the room: sky and panel)")
    parser.add_argument("--lmax", type=int, default=None)
    parser.add_argument("--grid", type=int, nargs=3, default=None)
    parser.add_argument("--at-point", type=int, default=0, help="one-probe bakes at this many worst points")
    parser.add_argument("--no-grid", action="store_true", help="skip the grid bake (then --points or the first points)")
    parser.add_argument("--points", type=int, nargs="*", default=None, help="one-probe bakes at these points")
    parser.add_argument("--extra", nargs="*", default=[], help="BakeSettings overrides key=value")
    parser.add_argument("--visibility-refinement", type=int, nargs="+", action="append", metavar="K",
                        help="the on-the-fly lamps' visibility refinement, K or KX KY KZ; repeat it to bake once per "
                             "refinement (times and ratios against the first); at-point bakes use the first")
    args = parser.parse_args(argv)

    scene = common.fresh_scene()
    volume_object = build(args.scene, scene, args.panel_off, args.lamps_off)
    points, normals = query_points(scene, volume_object, np.random.default_rng(args.seed), args.count)
    tag = (f"{args.scene}{'_panel_off' if args.panel_off else ''}{'_lamps_off' if args.lamps_off else ''}"
           f"{'' if args.count == POINTS else f'_{args.count}_points'}")
    truth, truth_error = cached_truth(scene, points, normals, args.truth_samples,
                                      truth_cache_path(args.cache, tag, args.seed, args.truth_samples))
    noise = np.linalg.norm(truth_error, axis=1) / np.linalg.norm(truth, axis=1)

    settings = BakeSettings(resolution=tuple(args.grid or DEFAULT_GRIDS[args.scene]))
    if args.lmax is not None:
        settings = dataclasses.replace(settings, lmax=args.lmax)
    for item in args.extra:
        key, value = item.split("=")
        current = getattr(settings, key)
        settings = dataclasses.replace(settings, **{key: type(current)(value) if not isinstance(current, bool)
                                                    else value == "True"})
    refinements = [k[0] if len(k) == 1 else tuple(k) for k in args.visibility_refinement or []] or [
        settings.visibility_refinement]
    settings = dataclasses.replace(settings, visibility_refinement=refinements[0])
    print(f"{args.scene}{' (panel off)' if args.panel_off else ''}: {settings}", flush=True)
    errors = np.zeros(len(points))
    if not args.no_grid:
        bakes = []  # (refinement, volume, errors, timing), the first refinement first
        for refinement in refinements:
            timing = common.Timing()
            refined = dataclasses.replace(settings, visibility_refinement=refinement)
            result = timing.run(bake_volume, scene, volume_object, refined)
            bakes.append((refined.visibility_refinement, result.volume,
                          relative_errors(result.volume.irradiance(points, normals), truth), timing,
                          result.report["timings"].get("lamps", 0.0)))
        baked, errors, first = bakes[0][1], bakes[0][2], bakes[0][3]
        estimate = baked.irradiance(points, normals)
        shares = {lamp.name: np.linalg.norm(lamp.direct_irradiance(points, normals), axis=1)
                  / np.linalg.norm(truth, axis=1) for lamp in baked.lamps}
        if args.scene == "room" and not args.panel_off:
            shares["panel"] = np.linalg.norm(room_panel().exact_irradiance(points, normals), axis=1) / np.linalg.norm(
                truth, axis=1)
        print(f"truth noise median {100 * np.median(noise):.2f} %", flush=True)
        for refinement, _, refined, timing, lamp_seconds in bakes:
            print(f"grid bake, visibility refinement {'x'.join(map(str, refinement))}: {timing.wall:.1f} s wall "
                  f"({timing.wall / first.wall:.2f}x the first), {timing.cpu:.1f} s CPU "
                  f"({timing.cpu / first.cpu:.2f}x), lamps and shadow rays {lamp_seconds:.1f} s wall; "
                  f"median {100 * np.median(refined):.2f} %, "
                  f"p90 {100 * np.percentile(refined, 90):.2f} %, max {100 * refined.max():.2f} %", flush=True)
        exact_errors = exact_visibility_errors(scene, baked, points, normals, truth)
        for label, exact in zip(("", " and area lamps exact"), exact_errors):
            print(f"with the on-the-fly lamps' visibility exact at the points (shadow rays there, not interpolated)"
                  f"{label}: median {100 * np.median(exact):.2f} %, p90 {100 * np.percentile(exact, 90):.2f} %, "
                  f"max {100 * exact.max():.2f} %", flush=True)
        signed = (estimate.sum(axis=1) - truth.sum(axis=1)) / truth.sum(axis=1)
        order = np.argsort(-errors)
        names = list(shares)
        print("point | x y z | normal | truth lum | error | signed | truth noise | exact visibility | "
              + "".join(f"error at {'x'.join(map(str, bake[0]))} | " for bake in bakes[1:])
              + " | ".join(f"{name} share" for name in names))
        for number in order:
            print(f"{number} | {np.round(points[number], 2).tolist()} | {np.round(normals[number], 2).tolist()} | "
                  f"{truth[number].mean():.4f} | {100 * errors[number]:.2f} % | {100 * signed[number]:+.2f} % | "
                  f"{100 * noise[number]:.2f} % | {100 * exact_errors[0][number]:.2f} % | "
                  + "".join(f"{100 * bake[2][number]:.2f} % | " for bake in bakes[1:])
                  + " | ".join(f"{100 * shares[name][number]:.1f} %" for name in names), flush=True)
    if args.at_point or args.points:
        order = np.argsort(-errors)[:args.at_point] if not args.no_grid else np.arange(args.at_point)
        if args.points:
            order = args.points
        at = []
        for number in order:
            estimate, exact_area = at_point(scene, points[number], normals[number], settings)
            error = float(relative_errors(estimate[None], truth[number][None])[0])
            at.append((error, float(relative_errors(exact_area[None], truth[number][None])[0])))
            print(f"at point {number}: one-probe error {100 * error:.2f} % (grid {100 * errors[number]:.2f} %), "
                  f"signed {100 * (estimate.sum() - truth[number].sum()) / truth[number].sum():+.2f} %; "
                  f"area lamps exact {100 * at[-1][1]:.2f} %", flush=True)
        at = np.array(at)
        print(f"one-probe at {len(at)} points, {AT_POINT_SAMPLES} spp, order {settings.lmax}: median "
              f"{100 * np.median(at[:, 0]):.2f} %, max {100 * np.max(at[:, 0]):.2f} %; with area lamps exact: median "
              f"{100 * np.median(at[:, 1]):.2f} %, max {100 * np.max(at[:, 1]):.2f} %")


if __name__ == "__main__":
    main()
