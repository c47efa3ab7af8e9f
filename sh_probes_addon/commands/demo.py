"""``demo``: bake the built-in demo room and compare the preview with a Cycles reference (``make demo``).

Builds the room of ``blender/demo_scene.py``, bakes its volume with gradients, saves the EXR, and renders
the same view four ways into one PNG (2 x 2): top left the Cycles reference (the previewed objects white
diffuse in the real lighting), top right the preview with gradients, bottom left the preview without,
bottom right the relative error of the preview with gradients (black 0, through red, to white at
ERROR_SCALE and above; the rest of the picture in grey). Then prints the error numbers on stdout.

The previewed objects are emitters for camera rays only (see ``preview.preview_material``), and white
diffuse for every other ray, exactly like the reference's: so the rest of the room renders identically in
all three pictures, and the preview renders show the previewed objects alone (every other object a
holdout, the film transparent), composited over the reference's room by their alpha. Errors are
measured over the pixels whose neighbourhood lies wholly on a previewed object (pixel centres found
with ``scene.ray_cast``). The reference is the mean of two renders of
independent seeds, each denoised (OpenImageDenoise); their difference estimates the reference's own
error, printed as the noise floor.

The preview with gradients is also rendered in EEVEE and in Cycles (which evaluates the node group
exactly) at one sample per pixel centre, and compared per pixel over the pixels with no silhouette or
crease within two pixels: ``OUT/demo_eevee.png`` shows the EEVEE frame, the Cycles frame and their
difference (white at EEVEE_SCALE), and the median, p90, p99 and max of the difference are printed. The
Cycles frame is also compared with ``ProbeVolume.irradiance`` at the points the pixel centres see, over the
flat-shaded pixels: the node group's largest error.
"""

import math
import os
import sys
import time

import numpy as np
import OpenEXR

from ..errors import SHProbesError

# bpy and blender/ are imported inside run: --help runs without bpy.

HELP = "Bake the built-in demo room, preview it, render reference vs preview to OUT/demo_preview.png."

ERROR_SCALE = 0.25  # relative error shown white in the heat map
EEVEE_SCALE = 0.05  # EEVEE's difference from Cycles shown white in demo_eevee.png
FULL = {"resolution": (6, 5, 4), "samples": 32, "capture_resolution": 12, "width": 256, "height": 192,
        "reference_samples": 64}
QUICK = {"resolution": (2, 2, 2), "samples": 4, "capture_resolution": 6, "width": 48, "height": 36,
         "reference_samples": 4}
PREVIEW_SAMPLES = 8  # the preview is emission for camera rays: samples only anti-alias the edges


def add_arguments(parser):
    parser.add_argument("--out", default="out", metavar="DIR",
                        help="directory for demo_volume.exr and demo_preview.png")
    parser.add_argument("--quick", action="store_true",
                        help="a 2x2x2 grid, few samples and a tiny picture: seconds, for tests")
    parser.add_argument("--resolution", nargs=3, type=int, metavar=("NX", "NY", "NZ"),
                        help="probes along X, Y, Z" + _defaults("resolution"))
    parser.add_argument("--samples", type=int, metavar="N",
                        help="bake samples per capture direction" + _defaults("samples"))
    parser.add_argument("--reference-samples", type=int, metavar="N",
                        help="Cycles samples of the reference picture" + _defaults("reference_samples"))
    parser.add_argument("--size", nargs=2, type=int, metavar=("W", "H"),
                        help="pixels of each of the four pictures" + _defaults("width", "height"))


def _defaults(*keys):
    """' (default: 256 192; --quick: 48 36)': the FULL and QUICK values of ``keys``."""
    def text(options):
        return " ".join(str(part) for key in keys for part in np.ravel(options[key]))

    return f" (default: {text(FULL)}; --quick: {text(QUICK)})"


def run(args):
    import bpy

    from ..blender import demo_scene, preview, scene_building
    from ..blender.bake import bake_volume
    from ..blender.camera_pixels import camera_pixels
    from ..blender.compat import eevee_engine

    options = dict(QUICK if args.quick else FULL)
    for key, value in (("resolution", args.resolution), ("samples", args.samples),
                       ("reference_samples", args.reference_samples)):
        if value is not None:
            options[key] = tuple(value) if key == "resolution" else value
    if args.size is not None:
        options["width"], options["height"] = args.size
    if min(options["width"], options["height"]) < 8 or options["reference_samples"] < 2:
        raise SHProbesError("the pictures need at least 8 x 8 pixels and the reference at least 2 samples")
    os.makedirs(args.out, exist_ok=True)
    started = time.perf_counter()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    room = demo_scene.build_room(scene, options["resolution"], options["samples"], options["capture_resolution"])
    _progress(started, f"built the demo room; baking {int(np.prod(options['resolution']))} probes")
    result = bake_volume(scene, room.volume, room.settings, progress=lambda fraction, message: _progress(
        started, f"bake {100 * fraction:3.0f}% {message}"))
    volume = result.volume
    volume_path = os.path.join(args.out, "demo_volume.exr")
    volume.save(volume_path)
    _progress(started, f"wrote {volume_path}")

    _render_settings(scene, options["width"], options["height"])
    pixels = camera_pixels(bpy.context.evaluated_depsgraph_get(), scene, room.preview_objects)
    _progress(started, f"ray-cast {pixels.hit.size} pixel centres")
    # White diffuse: what the preview material shows to every non-camera ray.
    reference_material = scene_building.diffuse_material("Demo reference white", (1.0, 1.0, 1.0))
    for obj in room.preview_objects:
        obj.material_slots[0].material = reference_material
    half = options["reference_samples"] // 2
    scene.cycles.use_denoising = True
    references = [_render(bpy, scene, args.out, f"reference {seed}", half, seed, started)[..., :3] for seed in (1, 2)]
    reference = 0.5 * (references[0] + references[1])
    scene.cycles.use_denoising = False

    # The preview renders show only the previewed objects, over a transparent film: every other object is a
    # holdout. Their alpha is the objects' coverage, so they composite over the reference's room.
    others = [obj for obj in scene.objects if obj.type == 'MESH' and obj not in room.preview_objects]
    for obj in others:
        obj.is_holdout = True
    scene.render.film_transparent = True
    previews = {}
    for use_gradients in (True, False):
        preview.apply_preview(room.preview_objects, volume, room.volume.name, use_gradients=use_gradients)
        rendered = _render(bpy, scene, args.out, f"preview gradients={use_gradients}", PREVIEW_SAMPLES, 1, started)
        previews[use_gradients] = rendered[..., :3] + (1.0 - rendered[..., 3:]) * reference
        if use_gradients:
            eevee_frames = _eevee_comparison(bpy, scene, args.out, started, eevee_engine())
    # Where ringing is clamped to black a relative difference means nothing: divide by at least 5% of the median.
    brightness = eevee_frames['CYCLES'][..., :3].max(axis=-1)[pixels.hit]
    floor = 0.05 * float(np.median(brightness)) if brightness.size else 1e-6
    eevee_difference = _relative_error(eevee_frames['EEVEE'][..., :3], eevee_frames['CYCLES'][..., :3], floor)
    composited = {engine: frame[..., :3] + (1.0 - frame[..., 3:]) * reference for engine, frame in eevee_frames.items()}

    full = pixels.full
    errors = {use: _relative_error(previews[use], reference) for use in (True, False)}
    # Halves of independent error s: their difference has s sqrt 2, their mean s / sqrt 2, half the difference.
    noise = _relative_error(references[0], references[1]) / 2.0
    node_error = _node_group_error(volume, pixels, eevee_frames['CYCLES'][..., :3])

    picture_path = os.path.join(args.out, "demo_preview.png")
    exposure = 0.8 / max(float(np.percentile(reference, 99)), 1e-6)  # the same for all four pictures
    shown = [_display(image, exposure) for image in (reference, previews[True], previews[False])]
    shown.append(_heat_map(shown[0], full, errors[True]))
    _save_png(bpy, picture_path, np.concatenate([np.concatenate(shown[:2], axis=1),
                                                 np.concatenate(shown[2:], axis=1)], axis=0))
    _progress(started, f"wrote {picture_path}")
    eevee_path = os.path.join(args.out, "demo_eevee.png")
    _save_png(bpy, eevee_path, np.concatenate(
        [_display(composited['EEVEE'], exposure), _display(composited['CYCLES'], exposure),
         _heat_map(shown[0], pixels.continuous, eevee_difference, EEVEE_SCALE)], axis=1))
    _progress(started, f"wrote {eevee_path}")

    print(f"demo: {volume.resolution[0]}x{volume.resolution[1]}x{volume.resolution[2]} probes, order {volume.lmax}, "
          f"bake {result.report['timings']['total']:.1f} s, {result.report['invalid_probes']} invalid; "
          f"{int(full.sum())} previewed pixels")
    for label, values in (("preview with gradients", errors[True]), ("preview without gradients", errors[False]),
                          ("reference noise floor", noise)):
        print(f"demo: {label:<26} vs reference: relative error median {np.median(values[full]):.4f}, "
              f"p90 {np.percentile(values[full], 90):.4f}; per object median " + ", ".join(
                  f"{name} {np.median(values[mask]):.3f}" for name, mask in pixels.objects.items() if mask.any()))
    scored = eevee_difference[pixels.continuous]
    if scored.size:
        print(f"demo: EEVEE vs Cycles, the same preview: relative difference median {np.median(scored):.5f}, "
              f"p90 {np.percentile(scored, 90):.5f}, p99 {np.percentile(scored, 99):.5f}, max {scored.max():.5f} "
              f"over {scored.size} pixels away from edges")
    else:
        print("demo: EEVEE vs Cycles, the same preview: no pixel away from edges in this small a picture")
    if node_error is not None:
        print(f"demo: node group at the pixel centres vs ProbeVolume.irradiance on flat faces: max relative error "
              f"{node_error:.2e}")
    print(f"demo: total {time.perf_counter() - started:.1f} s")
    return 0


def _eevee_comparison(bpy, scene, directory, started, eevee):
    """The current preview at one sample per pixel in Cycles (at the pixel centre: a 0.01 px filter) and in
    EEVEE (its first sample is the centre): both engines evaluate the node group at the same points, so
    their difference is the node group's, not their anti-aliasing's. {'CYCLES': RGBA, 'EEVEE': RGBA}."""
    width = scene.cycles.filter_width
    scene.cycles.filter_width = 0.01
    frames = {'CYCLES': _render(bpy, scene, directory, "preview at pixel centres", 1, 1, started)}
    scene.cycles.filter_width = width
    scene.render.engine = eevee
    scene.eevee.taa_render_samples = 1
    frames['EEVEE'] = _render(bpy, scene, directory, "preview at pixel centres in EEVEE", 1, 1, started)
    scene.render.engine = 'CYCLES'
    return frames


def _progress(started, message):
    print(f"sh_probes demo {time.perf_counter() - started:6.1f} s: {message}", file=sys.stderr, flush=True)


def _render_settings(scene, width, height):
    scene.render.engine = 'CYCLES'
    scene.render.use_persistent_data = True  # the four renders share one scene sync
    scene.cycles.device = 'CPU'
    scene.cycles.denoiser = 'OPENIMAGEDENOISE'
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    image = scene.render.image_settings
    if hasattr(image, "media_type"):  # Blender 5.0 picks the media type before the format
        image.media_type = 'IMAGE'
    image.file_format = 'OPEN_EXR'
    image.color_depth = '32'


def _render(bpy, scene, directory, label, samples, seed, started):
    """Render the scene camera's view with ``samples`` at ``seed``: linear RGBA (H, W, 4), rows top to bottom."""
    scene.cycles.samples = samples
    scene.cycles.seed = seed
    path = os.path.join(directory, "demo_render.exr")
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    with OpenEXR.File(path) as image:
        rgba = np.array(image.channels()["RGBA"].pixels, dtype=np.float64)
    os.remove(path)
    _progress(started, f"rendered {label} ({samples} samples)")
    return rgba


def _relative_error(image, reference, floor=1e-6):
    """Per pixel: the largest channel's |image - reference| over the reference's brightest channel (at
    least ``floor``)."""
    return np.max(np.abs(image - reference), axis=-1) / np.maximum(np.max(reference, axis=-1), floor)


def _node_group_error(volume, pixels, centred):
    """Largest relative difference between the preview (with gradients) rendered by Cycles at the pixel
    centres, ``centred``, and ``volume.irradiance() / pi`` at the points those centres see, over the
    flat-shaded pixels: the same points, so nothing but the node group's arithmetic differs (an anti-aliased
    frame would also average each pixel's footprint). None when the view has none."""
    selected = pixels.flat & pixels.full
    inside = selected[pixels.hit]
    if not inside.any():
        return None
    truth = volume.irradiance(pixels.points[inside], pixels.normals[inside]) / math.pi
    return float(np.max(_relative_error(centred[selected], truth)))


def _display(linear, exposure):
    """Linear RGB as sRGB-encoded display values in [0, 1]."""
    value = np.clip(linear * exposure, 0.0, 1.0)
    return np.where(value <= 0.0031308, 12.92 * value, 1.055 * np.power(value, 1.0 / 2.4) - 0.055)


def _heat_map(reference_display, mask, error, scale=ERROR_SCALE):
    """Display values: the error over ``mask`` in a black-red-yellow-white ramp (white at ``scale``),
    elsewhere the reference in dim grey."""
    grey = np.repeat(0.4 * reference_display.mean(axis=-1, keepdims=True), 3, axis=-1)
    level = np.clip(error / scale, 0.0, 1.0)
    stops = np.linspace(0.0, 1.0, 4)
    ramp = np.array([[0.0, 0.0, 0.0], [0.8, 0.0, 0.0], [1.0, 0.8, 0.0], [1.0, 1.0, 1.0]])
    colours = np.stack([np.interp(level, stops, ramp[:, channel]) for channel in range(3)], axis=-1)
    return np.where(mask[..., None], colours, grey)


def _save_png(bpy, path, grid):
    """Save display values (H, W, 3), rows top to bottom, as an 8-bit PNG."""
    height, width = grid.shape[:2]
    rgba = np.concatenate([grid, np.ones((height, width, 1))], axis=-1)[::-1]  # Blender's rows run bottom to top
    image = bpy.data.images.new("demo preview", width, height, alpha=False, float_buffer=False)
    image.colorspace_settings.name = "sRGB"
    image.pixels.foreach_set(np.ascontiguousarray(rgba, dtype=np.float32).ravel())
    image.filepath_raw = path
    image.file_format = 'PNG'
    image.save()
    bpy.data.images.remove(image)
