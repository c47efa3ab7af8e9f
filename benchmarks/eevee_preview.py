"""The preview node group in EEVEE against the same group in Cycles, per pixel (issue 13's steps).

Run:   .venv/bin/python benchmarks/eevee_preview.py [--scenes factory room outdoor sphere_light]

Cycles evaluates the node group exactly (it matches ``ProbeVolume.irradiance`` to 1e-5, tests/test_preview.py),
so the difference measures what EEVEE does to it. Scenes:

- ``factory``: Blender's factory startup scene (Cube, Light, Camera) plus a 10 m plane at z = -1; a volume
  fitted to cube and plane by ``sh_probes.add_volume`` (4 x 4 x 4), a bake with the default settings (its
  point lamp on the fly), the preview applied to both, 480 x 270 frames;
- the benchmark scenes (benchmarks/scenes/): their volume and settings, the preview on every mesh, seen
  from inside the volume's box (a corner, looking at the far corner), 320 x 180 frames.

Both engines render into 32-bit EXR: Cycles 16 samples without denoising, EEVEE 16 TAA samples (the
issue's steps); then both at 1 sample per pixel, Cycles' at the pixel centre (a 0.01 px filter) as EEVEE's
first, so both evaluate the node group at the same points: at 16 samples the two engines' different
sample positions and pixel filters differ where the picture changes fast (terminators, edges). Scored
pixels: ``CameraPixels.continuous`` (blender/camera_pixels.py), one smooth patch of a previewed object at
the pixel centres within two pixels, so silhouettes and creases are left out. Per pixel:
||EEVEE - Cycles|| over ||Cycles|| (RGB norms), the divisor at least FLOOR_SHARE of the median (as in
tradeoff.relative_errors: where SH ringing is clamped to black, relative differences mean nothing);
printed median, p90, p99 and max.
``--frames DIR`` keeps both frames (EXR) and the scored mask (.npy) per scene. ``--variant`` separates the
error sources: ``no-lamps`` drops the on-the-fly lamps, ``lamps-only`` zeroes the probes' coefficients and
gradients (only the lamps times their interpolated visibility remain), ``half-atlas`` uploads the atlas
as half floats (``use_half_precision``), ``hq-normals`` turns on Render > Performance > High Quality
Normals (EEVEE packs vertex normals into 10 bits without it, which shows near terminators).
"""

import argparse
import os
import shutil
import tempfile
import time

import numpy as np

import common  # noqa: I001  (puts the repository on sys.path)
import bpy
import mathutils

import sh_probes_addon
from benchmarks import scenes
from eevee_compare import render
from sh_probes_addon.blender import preview, preview_graph, props
from sh_probes_addon.blender.bake import bake_volume
from sh_probes_addon.blender.camera_pixels import camera_pixels
from sh_probes_addon.blender.compat import eevee_engine
from tradeoff import relative_errors, silenced_stdout

SAMPLE_COUNTS = (16, 1)  # samples per pixel in both engines: the steps, then one centred sample
VARIANTS = ("none", "no-lamps", "lamps-only", "half-atlas", "hq-normals")


def factory_scene():
    """Issue 13's scene: the factory startup file, a 10 m plane at z = -1, a fitted 4x4x4 volume, baked
    with the default settings. Returns (scene, volume object, previewed objects, ProbeVolume)."""
    bpy.ops.wm.read_factory_settings()
    sh_probes_addon.register()
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_plane_add(size=10.0, location=(0.0, 0.0, -1.0))
    objects = [scene.objects["Cube"], bpy.context.object]
    for obj in scene.objects:
        obj.select_set(obj in objects)
    bpy.ops.sh_probes.add_volume(resolution=(4, 4, 4))
    volume_object = bpy.context.object
    with silenced_stdout():
        volume = bake_volume(scene, volume_object, props.bake_settings_from_object(volume_object)).volume
    return scene, volume_object, objects, volume


def benchmark_scene(name):
    """A benchmark scene with a camera in one corner of its volume's box looking at the opposite one."""
    scene = common.fresh_scene()
    built = scenes.build(name, scene)
    with silenced_stdout():
        volume = bake_volume(scene, built.volume, built.settings).volume
    matrix = np.asarray(built.volume.matrix_world)
    corner = matrix[:3, :3] @ np.array([-0.9, -0.9, 0.6]) + matrix[:3, 3]
    target = matrix[:3, :3] @ np.array([0.9, 0.9, -0.6]) + matrix[:3, 3]
    camera = bpy.data.objects.new("Preview Camera", bpy.data.cameras.new("Preview Camera"))
    camera.data.lens = 18.0
    camera.location = tuple(corner)
    camera.rotation_euler = mathutils.Vector(tuple(target - corner)).to_track_quat('-Z', 'Y').to_euler()
    scene.collection.objects.link(camera)
    scene.camera = camera
    objects = [obj for obj in scene.objects if obj.type == 'MESH']
    return scene, built.volume, objects, volume


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["factory", "room", "outdoor", "sphere_light"])
    parser.add_argument("--frames", metavar="DIR", help="keep the frames and the scored mask here")
    parser.add_argument("--variant", choices=VARIANTS, default="none", help="what to change (see above)")
    args = parser.parse_args(argv)

    rows = []
    for name in args.scenes:
        scene, volume_object, objects, volume = factory_scene() if name == "factory" else benchmark_scene(name)
        size = (480, 270) if name == "factory" else (320, 180)
        scene.render.resolution_x, scene.render.resolution_y = size
        mask = camera_pixels(bpy.context.evaluated_depsgraph_get(), scene, objects).continuous
        if args.variant == "no-lamps":
            volume = volume.replace(lamps=[], lamp_visibility=None)
        elif args.variant == "lamps-only":
            if not any(lamp.mode == "ON_THE_FLY" for lamp in volume.lamps):
                print(f"{name}: no on-the-fly lamp, skipped", flush=True)
                continue
            volume = volume.replace(coefficients=0.0 * volume.coefficients,
                                    gradients=None if volume.gradients is None else 0.0 * volume.gradients)
        preview.apply_preview(objects, volume, volume_object.name)
        if args.variant == "half-atlas":
            bpy.data.images[preview_graph.ATLAS_PREFIX + volume_object.name].use_half_precision = True
        scene.render.use_high_quality_normals = args.variant == "hq-normals"
        for samples in SAMPLE_COUNTS:
            # One sample: Cycles' at the pixel centre (a 0.01 px filter), as EEVEE's first: the same shading
            # points, so only the node group's evaluation differs, not the two engines' anti-aliasing.
            scene.cycles.filter_width = 1.5 if samples > 1 else 0.01
            directory = tempfile.mkdtemp(prefix="sh_probes_eevee_preview_")
            try:
                seconds, frames = {}, {}
                for engine in ('CYCLES', eevee_engine()):
                    started = time.perf_counter()
                    frames[engine] = render(scene, engine, size, samples, directory, engine.lower())
                    seconds[engine] = time.perf_counter() - started
                if args.frames:
                    os.makedirs(args.frames, exist_ok=True)
                    np.save(os.path.join(args.frames, f"{name}_mask.npy"), mask)
                    for engine in frames:
                        shutil.copy(os.path.join(directory, engine.lower() + ".exr"),
                                    os.path.join(args.frames, f"{name}_{samples}_{engine.lower()}.exr"))
            finally:
                shutil.rmtree(directory, ignore_errors=True)
            cycles, eevee = frames['CYCLES'], frames[eevee_engine()]
            if not np.any(cycles[mask] > 0.0):
                raise SystemExit(f"the Cycles frame of {name!r} is black where the previewed objects are")
            difference = relative_errors(eevee[mask], cycles[mask])
            lamps = sum(lamp.mode == "ON_THE_FLY" for lamp in volume.lamps)
            rows.append([name, "x".join(map(str, volume.resolution)), str(lamps), str(samples), str(int(mask.sum())),
                         *(f"{100 * value:.3f}%" for value in (np.median(difference), np.percentile(difference, 90),
                                                              np.percentile(difference, 99), difference.max())),
                         f"{seconds['CYCLES']:.1f} / {seconds[eevee_engine()]:.1f}"])
        print(f"{name}: done", flush=True)
    print(f"\nEEVEE vs Cycles, the same preview node group, variant {args.variant}, "
          f"Blender {bpy.app.version_string}")
    print(common.markdown_table(["scene", "grid", "on-the-fly lamps", "samples", "scored pixels", "median", "p90",
                                 "p99", "max", "render s (Cycles / EEVEE)"], rows))


if __name__ == "__main__":
    main()
