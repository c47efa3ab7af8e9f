"""Our bake against EEVEE's own volume-probe bake on the same scene, grid and bounds.

Run:   .venv/bin/python benchmarks/eevee_compare.py [--quick] [--scene room]

Both volumes are baked in one fresh scene (benchmarks/scenes/): ours with ``bake_volume`` and the
scene's default settings, EEVEE's with ``bpy.ops.object.lightprobe_cache_bake`` on a VOLUME light probe
with the same transform and resolution (render engine EEVEE while it bakes; headless through
software GL). Then three tiny frames of the scene's white diffuse test sphere (albedo 1) are rendered
from one camera:

- truth: Cycles, the sphere's own diffuse shader;
- ours: Cycles showing our preview material (``preview.apply_preview``), whose camera rays see E / pi
  as emission;
- EEVEE: EEVEE's render of the diffuse sphere lit by its lamps and its baked volume.

Pixels are scored where the camera ray meets the sphere within MASK_SHARE of its angular radius
(edges and the facets of the mesh's outline are left out): the per-pixel relative error of RGB against
truth (as in tradeoff.relative_errors), its median and p90, the overall brightness bias, and both again
over the truth's brighter and darker halves of pixels (directly lit against shadowed and bounce light).
"""

import argparse
import math
import os
import shutil
import tempfile
import time

import numpy as np
import OpenEXR

import common  # noqa: I001  (puts the repository on sys.path)
import bpy
import mathutils

from benchmarks import scenes
from sh_probes_addon.blender import preview
from sh_probes_addon.blender.bake import bake_volume
from sh_probes_addon.blender.compat import eevee_engine
from sh_probes_addon.blender.scene_building import diffuse_material
from tradeoff import error_summary, relative_errors, silenced_stdout

MASK_SHARE = 0.85  # pixels whose ray passes within this share of the sphere's angular radius are scored
FRAME_FILL = 0.8  # the sphere's angular radius over the half field of view


def white_material(obj):
    """Give ``obj`` a single white diffuse material (albedo 1), the comparison's test surface."""
    obj.data.materials.clear()
    obj.data.materials.append(diffuse_material("Comparison White", (1.0, 1.0, 1.0)))


def test_sphere(obj):
    """(centre, radius) of the test sphere object: its bounding box's centre and half extent."""
    corners = np.array([tuple(obj.matrix_world @ mathutils.Vector(corner)) for corner in obj.bound_box])
    return corners.mean(axis=0), float((corners.max(axis=0) - corners.min(axis=0)).max() / 2.0)


def place_camera(scene, centre, radius, towards, size):
    """A square camera 4 radii from the sphere, on the side facing ``towards``, framing it; returns the
    camera object and the (size, size) mask of pixels whose rays pass within MASK_SHARE of its edge."""
    direction = np.asarray(towards, dtype=np.float64) - centre
    direction[2] += 0.3 * np.linalg.norm(direction)  # a little from above
    direction /= np.linalg.norm(direction)
    distance = 4.0 * radius
    location = centre + distance * direction
    data = bpy.data.cameras.new("Comparison Camera")
    data.sensor_fit = 'HORIZONTAL'
    half_view = math.asin(radius / distance) / FRAME_FILL
    data.lens = data.sensor_width / (2.0 * math.tan(half_view))
    camera = bpy.data.objects.new("Comparison Camera", data)
    camera.location = tuple(location)
    camera.rotation_euler = mathutils.Vector(tuple(-direction)).to_track_quat('-Z', 'Y').to_euler()
    scene.collection.objects.link(camera)
    scene.camera = camera
    bpy.context.view_layer.update()
    # Pixel rays (rows top to bottom, as OpenEXR returns them) against the sphere's angular radius.
    across = (2.0 * (np.arange(size) + 0.5) / size - 1.0) * math.tan(half_view)
    x, y = np.meshgrid(across, -across)
    rays = np.stack([x, y, -np.ones_like(x)], axis=-1) @ np.asarray(camera.matrix_world)[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    angle = np.arccos(np.clip(rays @ -direction, -1.0, 1.0))
    return camera, angle < MASK_SHARE * math.asin(radius / distance)


def render(scene, engine, size, samples, directory, name):
    """Render the scene camera's view at size x size (or size = (width, height)) with ``engine``; linear
    RGB (height, width, 3) float64, rows top to bottom."""
    render_settings = scene.render
    render_settings.engine = engine
    render_settings.resolution_x, render_settings.resolution_y = (size, size) if isinstance(size, int) else size
    render_settings.resolution_percentage = 100
    render_settings.film_transparent = False
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    image = render_settings.image_settings
    image.file_format = 'OPEN_EXR'
    image.color_mode = 'RGBA'
    image.color_depth = '32'
    if engine == 'CYCLES':
        scene.cycles.samples = samples
        scene.cycles.use_denoising = False
        scene.cycles.use_adaptive_sampling = False
    else:
        scene.eevee.taa_render_samples = samples
    render_settings.filepath = os.path.join(directory, name)
    with silenced_stdout():
        bpy.ops.render.render(write_still=True, scene=scene.name)
    path = os.path.join(directory, name + ".exr")
    return np.asarray(OpenEXR.File(path).channels()["RGBA"].pixels, dtype=np.float64)[..., :3]


def scores(image, truth, mask):
    """Error figures of ``image`` against ``truth`` over ``mask``: all pixels, then the truth's brighter
    and darker halves. Each: (median, p90, bias) with bias = sum(image) / sum(truth) - 1."""
    estimate, reference = image[mask], truth[mask]
    errors = relative_errors(estimate, reference)
    brightness = np.linalg.norm(reference, axis=1)
    bright = brightness >= np.median(brightness)
    result = {}
    for part, chosen in (("all", slice(None)), ("bright half", bright), ("dark half", ~bright)):
        median, p90, _worst = error_summary(errors[chosen])
        result[part] = (median, p90, float(estimate[chosen].sum() / reference[chosen].sum() - 1.0))
    return result


def save_frames(path, frames, mask):
    """The frames side by side at one exposure (the truth's 99th percentile maps to white), and the mask."""
    try:
        import matplotlib
    except ImportError:
        print("matplotlib is missing, so no frames image: install it with "
              "`.venv/bin/pip install -r requirements-bench.txt`")
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    white = np.percentile(frames["Cycles truth"][mask], 99)
    figure, axes = plt.subplots(1, len(frames) + 1, figsize=(2.6 * (len(frames) + 1), 2.9))
    for axis, (title, image) in zip(axes, frames.items()):
        axis.imshow(np.clip(image / white, 0.0, 1.0) ** (1.0 / 2.2), interpolation="nearest")
        axis.set_title(title, fontsize=9)
    axes[-1].imshow(mask, cmap="gray", interpolation="nearest")
    axes[-1].set_title("scored pixels", fontsize=9)
    for axis in axes:
        axis.set_axis_off()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="EEVEE bake samples 128 instead of its default 2048")
    parser.add_argument("--scene", default="room", help="benchmark scene (default: room)")
    parser.add_argument("--size", type=int, default=40, help="frame side in pixels (default 40)")
    parser.add_argument("--out", default="out", help="folder for eevee_frames.png (default: out)")
    args = parser.parse_args(argv)

    scene = common.fresh_scene()
    built = scenes.build(args.scene, scene)
    white_material(built.test_object)
    settings = built.settings
    volume_object = built.volume

    ours = common.Timing()
    with silenced_stdout():
        volume = ours.run(bake_volume, scene, volume_object, settings).volume

    eevee = eevee_engine()
    scene.render.engine = eevee
    probe_data = bpy.data.lightprobes.new("Comparison EEVEE Volume", 'VOLUME')
    probe_data.resolution_x, probe_data.resolution_y, probe_data.resolution_z = settings.resolution
    if args.quick:
        probe_data.bake_samples = 128
    probe = bpy.data.objects.new("Comparison EEVEE Volume", probe_data)
    probe.matrix_world = volume_object.matrix_world.copy()
    probe.scale = tuple(s * volume_object.empty_display_size for s in volume_object.scale)
    scene.collection.objects.link(probe)
    bpy.context.view_layer.update()
    theirs = common.Timing()
    with silenced_stdout():
        finished = theirs.run(bpy.ops.object.lightprobe_cache_bake, subset='ALL')
    if 'FINISHED' not in finished:
        raise SystemExit(f"EEVEE's volume bake did not finish: {finished}")

    centre, radius = test_sphere(built.test_object)
    _camera, mask = place_camera(scene, centre, radius, np.asarray(volume_object.location), args.size)
    directory = tempfile.mkdtemp(prefix="sh_probes_eevee_")
    try:
        started = time.perf_counter()
        truth = render(scene, 'CYCLES', args.size, 1024 if args.quick else 4096, directory, "truth")
        truth_seconds = time.perf_counter() - started
        started = time.perf_counter()
        eevee_image = render(scene, eevee, args.size, 16, directory, "eevee")
        eevee_seconds = time.perf_counter() - started
        preview.apply_preview([built.test_object], volume, volume_object.name)
        started = time.perf_counter()
        ours_image = render(scene, 'CYCLES', args.size, 16, directory, "ours")
        ours_seconds = time.perf_counter() - started
    finally:
        shutil.rmtree(directory, ignore_errors=True)

    if not np.any(truth[mask] > 0.0):
        raise SystemExit("the Cycles truth frame is black where the test sphere should be")
    print(f"\nEEVEE comparison on '{args.scene}': grid {'x'.join(map(str, settings.resolution))}, "
          f"{args.size}x{args.size} frames, {int(mask.sum())} scored pixels of the white test sphere")
    print(common.markdown_table(["", "bake (wall / CPU s)", "frame render s"], [
        [f"ours (order {settings.lmax}, {settings.samples} spp, capture {settings.capture_resolution}, "
         f"{settings.gradient_mode})", f"{ours.wall:.1f} / {ours.cpu:.1f}", f"{ours_seconds:.1f} (Cycles, preview)"],
        [f"EEVEE ({probe_data.bake_samples} bake samples)", f"{theirs.wall:.1f} / {theirs.cpu:.1f}",
         f"{eevee_seconds:.1f} (EEVEE, 16 TAA samples)"],
        ["Cycles truth", "-", f"{truth_seconds:.1f}"],
    ]))
    print()
    rows = []
    for label, image in (("ours", ours_image), ("EEVEE", eevee_image)):
        for part, (median, p90, bias) in scores(image, truth, mask).items():
            rows.append([label, part, f"{median:.4f}", f"{p90:.4f}", f"{bias:+.4f}"])
    print(common.markdown_table(["lighting shown", "pixels", "median rel. error", "p90", "brightness bias"], rows))
    os.makedirs(args.out, exist_ok=True)
    save_frames(os.path.join(args.out, "eevee_frames.png"),
                {"Cycles truth": truth, "ours (preview)": ours_image, "EEVEE": eevee_image}, mask)


if __name__ == "__main__":
    main()
