"""``bake``: bake a probe volume of a .blend file headless and write it as an EXR file.

The .blend is opened and never saved. The volume is a probe volume object of the file (``--volume``,
or the only one there is) or a box given by ``--bounds``. Progress goes to stderr; Ctrl-C and SIGTERM
cancel the bake, restore the scene and write nothing.
"""

import json
import os
import signal
import sys

from ..errors import SHProbesError

HELP = "Bake SH probes of a .blend file with Cycles and write the volume as an EXR file."

GRADIENT_CHOICES = {"none": "NONE", "analytic": "ANALYTIC", "finite-difference": "FINITE_DIFFERENCE"}
CAPTURE_CHOICES = {"auto": None, "tiled": "TILED", "panorama": "PANORAMA"}
VOLUME_NAME = "sh_probes CLI volume"


def add_arguments(parser):
    parser.add_argument("blend", metavar="SCENE.blend", help="scene file to bake (opened read-only, never saved)")
    parser.add_argument("--out", required=True, metavar="VOL.exr", help="probe volume file to write (atomically)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--volume", metavar="NAME", help="probe volume object to bake (default: the only one)")
    where.add_argument("--bounds", nargs=6, type=float, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                       help="bake an axis-aligned box from corner (X0, Y0, Z0) to (X1, Y1, Z1), in metres")
    parser.add_argument("--scene", metavar="NAME", help="scene of the file to bake (default: the file's active scene)")
    parser.add_argument("--resolution", nargs=3, type=int, metavar=("NX", "NY", "NZ"), help="probes along X, Y, Z")
    parser.add_argument("--order", type=int, metavar="L", help="SH order: (L + 1)^2 coefficients per probe")
    parser.add_argument("--samples", type=int, metavar="N", help="Cycles samples per capture direction")
    parser.add_argument("--capture-resolution", type=int, metavar="R", help="capture tile side in pixels")
    parser.add_argument("--gradients", choices=sorted(GRADIENT_CHOICES), help="spatial gradient mode")
    parser.add_argument("--indirect-only", action="store_true",
                        help="leave the lamps' direct light out (for engines that add it themselves)")
    parser.add_argument("--seed", type=int, metavar="S", help="Cycles seed of the bake")
    parser.add_argument("--chunk", metavar="I/N", help="bake only chunk I of N (merge the parts with 'merge')")
    parser.add_argument("--capture", choices=sorted(CAPTURE_CHOICES), default="auto",
                        help="capture path: one tiled OSL render per chunk, or one panorama per probe")
    parser.add_argument("--report", metavar="REPORT.json", help="write the bake report (timings, counts, noise)")
    parser.add_argument("--force", action="store_true", help="bake even when the estimated cost is very high")


def parse_chunk(text):
    """'I/N' as (I, N), with 0 <= I < N."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise SHProbesError(f"--chunk must look like I/N (e.g. 0/4), got {text!r}") from None
    if count < 1 or not 0 <= index < count:
        raise SHProbesError(f"--chunk I/N needs 0 <= I < N, got {text!r}")
    return index, count


def _check_writable(path, what):
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise SHProbesError(f"{what} {path}: the directory {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise SHProbesError(f"{what} {path}: the directory {directory} is not writable")


def run(args):
    import bpy

    import sh_probes_addon
    from .. import capture
    from ..settings import BakeSettings
    from ..volume import write_atomic
    from ..blender.bake import bake_volume

    if not os.path.isfile(args.blend):
        raise SHProbesError(f"{args.blend}: no such file")
    _check_writable(args.out, "output")
    if args.report:
        _check_writable(args.report, "report")
    chunk = parse_chunk(args.chunk) if args.chunk else None

    registered = hasattr(bpy.types.Object, "sh_probes")
    try:
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.blend), load_ui=False)
    except RuntimeError as error:
        raise SHProbesError(f"{args.blend}: cannot open: {error}") from None
    if not registered:
        sh_probes_addon.register()  # the file's volume settings live in the add-on's properties
    previous_handler = signal.signal(signal.SIGTERM, _interrupt)
    try:
        scene = _scene(bpy, args.scene)
        volume_object = _volume_object(bpy, scene, args)
        settings = _settings(volume_object, args, chunk, BakeSettings)
        cost = capture.bake_cost(settings.resolution, settings.capture_resolution, settings.samples,
                                 settings.gradient_mode == "FINITE_DIFFERENCE",
                                 capture.probes_per_render(settings.capture_resolution, settings.probes_per_render,
                                                           settings.memory_budget_mb))
        if not args.force and (cost["rays"] > capture.COST_LIMIT_RAYS or cost["peak_mb"] > capture.COST_LIMIT_MB):
            raise SHProbesError(
                f"this bake would trace about {cost['rays']:.2g} rays with {cost['peak_mb']:.0f} MB per render "
                f"for {cost['probes']} probes; lower the resolution or samples, or add --force")
        print(f"sh_probes: baking {cost['probes']} probes of {volume_object.name!r} in scene {scene.name!r}",
              file=sys.stderr)
        result = bake_volume(scene, volume_object, settings, progress=_print_progress,
                             capture_path=CAPTURE_CHOICES[args.capture])
        result.volume.save(args.out)
        if args.report:
            write_atomic(args.report, (json.dumps(result.report, indent=2, sort_keys=True) + "\n").encode("utf-8"))
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
        if not registered:
            sh_probes_addon.unregister()
    report = result.report
    print(f"sh_probes: wrote {args.out}: {report['probes']['baked']} probes in {report['timings']['total']:.1f} s, "
          f"mean noise {report['noise']['mean']:.3g}, {report['invalid_probes']} invalid", file=sys.stderr)
    return 0


def _interrupt(_signum, _frame):
    raise KeyboardInterrupt  # the bake restores the scene and raises BakeCancelled


def _print_progress(fraction, message):
    print(f"sh_probes: {100.0 * fraction:5.1f}% {message}", file=sys.stderr, flush=True)


def _scene(bpy, name):
    if name is None:
        return bpy.context.scene
    scene = bpy.data.scenes.get(name)
    if scene is None:
        raise SHProbesError(f"no scene named {name!r} (scenes: {', '.join(s.name for s in bpy.data.scenes)})")
    return scene


def _volume_object(bpy, scene, args):
    """The object to bake: --volume, a --bounds box (a temporary Empty, never saved), or the only volume."""
    if args.bounds is not None:
        low, high = args.bounds[:3], args.bounds[3:]
        if any(b <= a for a, b in zip(low, high)):
            raise SHProbesError(f"--bounds needs X0 < X1, Y0 < Y1 and Z0 < Z1, got {args.bounds}")
        obj = bpy.data.objects.new(VOLUME_NAME, None)
        obj.empty_display_type = 'CUBE'
        obj.empty_display_size = 1.0
        obj.location = [(a + b) / 2.0 for a, b in zip(low, high)]
        obj.scale = [(b - a) / 2.0 for a, b in zip(low, high)]
        obj.matrix_world = obj.matrix_basis  # not linked to the scene: set the world matrix directly
        return obj
    if args.volume is not None:
        obj = bpy.data.objects.get(args.volume)
        if obj is None or obj.type != 'EMPTY':
            raise SHProbesError(f"no probe volume (Empty) named {args.volume!r} in {args.blend}")
        return obj
    volumes = [obj for obj in scene.objects if obj.type == 'EMPTY' and obj.sh_probes.is_volume]
    if len(volumes) != 1:
        found = ", ".join(repr(obj.name) for obj in volumes) or "none"
        raise SHProbesError(f"{args.blend} has {len(volumes)} probe volumes ({found}): name one with --volume "
                            "or give --bounds and --resolution")
    return volumes[0]


def _settings(volume_object, args, chunk, settings_class):
    """The volume's own settings (defaults for a --bounds box) with the command line's overrides."""
    from ..blender.props import bake_settings_from_object

    settings = settings_class() if args.bounds is not None else bake_settings_from_object(volume_object)
    values = settings.to_dict()
    overrides = {
        "resolution": args.resolution,
        "lmax": args.order,
        "samples": args.samples,
        "capture_resolution": args.capture_resolution,
        "gradient_mode": GRADIENT_CHOICES.get(args.gradients),
        "seed": args.seed,
        "chunk": chunk,
    }
    values.update({key: value for key, value in overrides.items() if value is not None})
    if args.indirect_only:
        values["include_lamps"] = False
    return settings_class.from_dict(values)
