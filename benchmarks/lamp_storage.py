"""Lamp storage by measurement: each lamp kind BAKED into the SH against ON_THE_FLY, and what an on-the-fly
lamp costs the preview.

1. Accuracy. The benchmark room (benchmarks/scenes/room: the demo room, window, sky, emissive ceiling panel)
   with its own lamps removed and ONE lamp of the kind under test: the room's sun through the window, a
   point lamp, a spot, and area lamps of each shape (square, rectangle, disk, ellipse) under the ceiling;
   plus the outdoor scene's sun (benchmarks/scenes/outdoor). For each, ``plane_truth`` at ``POINTS`` free
   points with random normals, then two bakes at the scene's benchmark settings (order 2, analytic
   gradients) that differ only in the lamp's storage. They share the seed, so their captures are the same
   bits and the difference is the lamp's alone. Relative error per point: |E - E_truth| / |E_truth| (RGB),
   the denominator floored at FLOOR_SHARE of the median |E_truth| (as benchmarks/tradeoff.py does), so
   the points a single lamp leaves in the dark do not divide by nearly zero.
2. Preview cost. The room's camera (``--width`` pixels wide, ``--samples`` spp, no bounces) looking at a
   plane that fills its view 0.5 m ahead and shows the preview node group (``preview.apply_preview``),
   with k on-the-fly point lamps (copies of one baked lamp) for k in ``--lamps``: median render CPU
   seconds of ``--repeats`` renders after a warm-up, and the slope per lamp, so the figure is the node
   group's own cost per shading sample. ``--eevee`` adds EEVEE (slow headless: software GL).

Run: nice .venv/bin/python benchmarks/lamp_storage.py [--quick] [--skip-preview] [--eevee] [--cases square ...]
"""

import argparse
import dataclasses
import math
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from sh_probes_addon.blender import preview  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402

POINTS = 40
MARGIN = 0.15  # metres from any mesh's bounding box and from the lamp
FLOOR_SHARE = 0.05
LAMP_AT = (-0.4, 0.2, 2.0)  # under the room's ceiling, pointing down
# (label, light type, shape, size, size_y, power W): the lamps placed under the ceiling.
LOCAL_LAMPS = (
    ("point", 'POINT', None, 0.1, None, 60.0),
    ("spot 60 deg", 'SPOT', None, 0.1, None, 80.0),
    ("area square 0.5 m", 'AREA', 'SQUARE', 0.5, None, 80.0),
    ("area rectangle 0.8 x 0.2 m", 'AREA', 'RECTANGLE', 0.8, 0.2, 80.0),
    ("area disk 0.5 m", 'AREA', 'DISK', 0.5, None, 80.0),
    ("area ellipse 0.8 x 0.3 m", 'AREA', 'ELLIPSE', 0.8, 0.3, 80.0),
)


def room_with(lamp):
    """The benchmark room with only ``lamp`` lit: 'sun' keeps the room's sun, else a LOCAL_LAMPS entry."""
    scene = common.fresh_scene()
    built = scenes.build("room", scene)
    for obj in [obj for obj in scene.objects if obj.type == 'LIGHT']:
        if lamp == "sun" and obj.data.type == 'SUN':
            continue
        bpy.data.objects.remove(obj)
    if lamp != "sun":
        _label, kind, shape, size, size_y, power = lamp
        light = bpy.data.lights.new("Bench Lamp", kind)
        light.energy = power
        if kind == 'AREA':
            light.shape = shape
            light.size = size
            if size_y is not None:
                light.size_y = size_y
        else:
            light.shadow_soft_size = size
        if kind == 'SPOT':
            light.spot_size, light.spot_blend = math.radians(60.0), 0.3
        obj = bpy.data.objects.new("Bench Lamp", light)
        obj.location = LAMP_AT
        obj.rotation_euler = (math.radians(20.0), 0.0, 0.0)  # a little off straight down (-Z)
        scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    return scene, built


def query_points(scene, volume, rng):
    """POINTS free points, MARGIN clear of meshes and of every local lamp, and random unit normals."""
    lamps = [obj for obj in scene.objects if obj.type == 'LIGHT' and obj.data.type != 'SUN']
    centres = np.array([tuple(obj.matrix_world.translation) for obj in lamps]).reshape(-1, 3)
    radii = np.array([max(obj.data.shadow_soft_size, getattr(obj.data, "size", 0.0)) for obj in lamps])
    candidates = scenes.free_points(scene, volume, 4 * POINTS, rng, margin=MARGIN)
    clearance = np.linalg.norm(candidates[:, None, :] - centres[None], axis=2) - radii
    points = candidates[np.all(clearance > MARGIN, axis=1)]
    if len(points) < POINTS:
        raise RuntimeError("not enough free points")
    return points[:POINTS], scenes.random_normals(POINTS, rng)


def errors_by_mode(scene, built, settings, truth_samples, rng):
    """{mode: relative errors (POINTS,)} for the scene's lamps BAKED and ON_THE_FLY."""
    points, normals = query_points(scene, built.volume, rng)
    truth = plane_truth(scene, points, normals, samples=truth_samples, pixels=4)
    found = {}
    for mode in ("BAKED", "ON_THE_FLY"):
        # The room's emissive panel stays in the capture: only the lamp under test changes its storage.
        volume = bake_volume(scene, built.volume, dataclasses.replace(settings, lamp_mode=mode,
                                                                      emissive_lamps=False)).volume
        estimate = volume.irradiance(points, normals)
        magnitude = np.linalg.norm(truth, axis=1)
        found[mode] = np.linalg.norm(estimate - truth, axis=1) / np.maximum(magnitude,
                                                                           FLOOR_SHARE * np.median(magnitude))
    return found


def percent(errors):
    return (f"{100 * np.median(errors):.2f} / {100 * np.percentile(errors, 90):.2f} / "
            f"{100 * errors.max():.2f} %")


def accuracy(args):
    rows = []
    cases = [("sun (room, through the window)", "room", "sun")]
    cases += [(lamp[0], "room", lamp) for lamp in LOCAL_LAMPS]
    cases.append(("sun (outdoor)", "outdoor", None))
    if args.cases:
        cases = [case for case in cases if any(word in case[0] for word in args.cases)]
    for label, scene_name, lamp in cases:
        if scene_name == "room":
            scene, built = room_with(lamp)
        else:
            scene = common.fresh_scene()
            built = scenes.build("outdoor", scene)
        settings = built.settings
        if args.quick:
            settings = dataclasses.replace(settings, samples=16, capture_resolution=8)
        found = errors_by_mode(scene, built, settings, args.truth_samples, np.random.default_rng(args.seed))
        better = "ON_THE_FLY" if np.median(found["ON_THE_FLY"]) < np.median(found["BAKED"]) else "BAKED"
        rows.append((label, percent(found["BAKED"]), percent(found["ON_THE_FLY"]), better))
        print(f"  {label}: baked {percent(found['BAKED'])}, on the fly {percent(found['ON_THE_FLY'])}", flush=True)
    print(f"\nAccuracy, one lamp per scene, {POINTS} random points with random normals (seed {args.seed}), "
          f"truth {args.truth_samples} spp x 16 px; bakes at the scenes' benchmark settings"
          f"{' (quick: 16 spp, 8 px capture)' if args.quick else ''}; Blender {bpy.app.version_string}.\n")
    print(common.markdown_table(("lamp", "BAKED median / p90 / max", "ON_THE_FLY median / p90 / max", "better"),
                                rows))


def render_seconds(scene, engine, repeats):
    """Median CPU seconds (every thread of this process: the steadier figure on a shared machine) of
    ``repeats`` renders of the scene's camera with ``engine``, after a warm-up render."""
    scene.render.engine = engine
    timing = common.Timing()
    directory = tempfile.mkdtemp(prefix="sh_probes_lamp_storage_")
    scene.render.filepath = os.path.join(directory, "frame")
    bpy.ops.render.render(write_still=False)
    for _ in range(repeats):
        timing.run(bpy.ops.render.render, write_still=False)
    return timing.cpu


def preview_cost(args):
    scene, built = room_with(LOCAL_LAMPS[0])
    settings = dataclasses.replace(built.settings, lamp_mode="ON_THE_FLY", samples=8, capture_resolution=8,
                                   emissive_lamps=False)  # the panel no lamp: the lamp count is the table's
    volume = bake_volume(scene, built.volume, settings).volume
    for obj in [obj for obj in scene.objects if obj.type == 'LIGHT']:
        bpy.data.objects.remove(obj)  # the preview's lamps alone light the previewed plane
    scene.render.resolution_x = args.width
    scene.render.resolution_y = args.width * 9 // 16
    scene.cycles.samples = args.samples
    scene.cycles.max_bounces = 0  # the preview is an emitter for camera rays: one shader call per sample
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    objects = [_screen(scene)]
    engines = ["CYCLES"] + (["BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in _engines() else "BLENDER_EEVEE"]
                            if args.eevee else [])
    rows = []
    base = volume.lamps[0]
    for count in args.lamps:
        lamps = [dataclasses.replace(base, name=f"{base.name} {n}", matrix_world=_moved(base.matrix_world, n))
                 for n in range(count)]
        visibility = np.repeat(volume.lamp_visibility[:1], count, axis=0)
        with_lamps = volume.replace(lamps=lamps, lamp_visibility=visibility)
        preview.apply_preview(objects, with_lamps, built.volume.name)
        seconds = [render_seconds(scene, engine, args.repeats) for engine in engines]
        preview.remove_preview(objects)
        rows.append([count] + seconds)
        print(f"  {count} on-the-fly lamps: " + ", ".join(f"{e} {s:.3f} s" for e, s in zip(engines, seconds)),
              flush=True)
    counts = np.array([row[0] for row in rows], dtype=float)
    shading = args.width * (args.width * 9 // 16) * args.samples
    print(f"\nPreview cost: {args.width} x {args.width * 9 // 16} px, {args.samples} spp ({shading} shading samples), "
          f"every pixel on the preview, CPU seconds, median of {args.repeats} renders; "
          f"Blender {bpy.app.version_string}.\n")
    table = []
    for column, engine in enumerate(engines, start=1):
        seconds = np.array([row[column] for row in rows])
        slope = np.polyfit(counts, seconds, 1)[0]
        table.append([engine] + [f"{s:.3f} s" for s in seconds] +
                     [f"{1e9 * slope / shading:.0f} ns per sample ({100 * slope / seconds[0]:.1f} % of 0 lamps)"])
    print(common.markdown_table(["engine"] + [f"{int(c)} lamps" for c in counts] + ["per lamp"], table))


def _screen(scene):
    """A 4 m square 0.5 m in front of the scene's camera, facing it: every pixel shows the preview."""
    camera = scene.camera
    mesh = bpy.data.meshes.new("Preview screen")
    mesh.from_pydata([(-2.0, -2.0, -0.5), (2.0, -2.0, -0.5), (2.0, 2.0, -0.5), (-2.0, 2.0, -0.5)], [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new("Preview screen", mesh)
    obj.matrix_world = camera.matrix_world.copy()  # the camera looks along its local -Z
    scene.collection.objects.link(obj)
    return obj


def _moved(matrix_world, number):
    """The lamp matrix ``matrix_world`` (rows) moved by lamp ``number``'s place on a 0.2 m grid in x and y."""
    rows = [list(row) for row in matrix_world]
    rows[0][3] += 0.2 * (number % 4)
    rows[1][3] += 0.2 * (number // 4)
    return tuple(tuple(row) for row in rows)


def _engines():
    return {item.identifier for item in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="coarser bakes and truth")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--truth-samples", type=int, default=None)
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument("--cases", nargs="+", default=None, metavar="WORD",
                        help="only the accuracy rows whose label contains one of these words (e.g. square rectangle)")
    parser.add_argument("--skip-preview", action="store_true")
    parser.add_argument("--eevee", action="store_true", help="time the preview in EEVEE too (slow headless)")
    parser.add_argument("--lamps", type=int, nargs="+", default=[0, 1, 2, 4, 8, 16])
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.truth_samples is None:
        args.truth_samples = 512 if args.quick else 2048
    if not args.skip_accuracy:
        accuracy(args)
    if not args.skip_preview:
        preview_cost(args)


if __name__ == "__main__":
    main()
