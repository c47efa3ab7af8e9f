"""``bake``: bake a probe volume of a .blend file headless and write it as an EXR file.

The .blend is opened and never saved, unless ``--save``: then the baked data is stored in the volume
object and the file is saved, after its previous bytes were copied to ``SCENE.blend1`` (Blender's
own name for a backup). The volume is a probe volume object of the file (``--volume``, or the only one
there is) or a box given by ``--bounds``. Every BakeSettings knob has a flag; a flag left out keeps
the volume's own value. Progress goes to stderr; Ctrl-C and SIGTERM cancel the bake, restore the
scene and leave no output file. Every finished render batch is kept in the checkpoint folder
``VOL.exr.partial/`` until the volume is written, so a bake killed in any way continues with
``--resume`` (docs/reliability.md). ``blender -b -c sh_probes bake ...`` runs the same code, and there
SCENE.blend may be left out to bake the file Blender has open.
"""

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys

import numpy as np

from .. import capture, distributed
from .. import register as register_addon
from .. import unregister as unregister_addon
from ..checkpoint import BATCH_FILE_PREFIX, checkpoint_folder
from ..errors import BakeCancelled, SHProbesError
from ..settings import BakeSettings
from ..volume import write_atomic

# bpy and blender/ are imported inside run and its helpers: --help and --dask run without bpy.

HELP = "Bake SH probes of a .blend file with Cycles and write the volume as an EXR file."

GRADIENT_CHOICES = {"none": "NONE", "analytic": "ANALYTIC", "finite-difference": "FINITE_DIFFERENCE"}
WINDOW_CHOICES = {"none": "NONE", "hanning": "HANNING", "lanczos": "LANCZOS", "min-ringing": "MIN_RINGING"}
LAMP_MODE_CHOICES = {"auto": "AUTO", "baked": "BAKED", "on-the-fly": "ON_THE_FLY"}
QUALITY_CHOICES = {"fixed": "FIXED", "auto": "AUTO"}
EMISSIVE_MESH_CHOICES = {"lamps": True, "capture": False}
CAPTURE_CHOICES = {"auto": None, "tiled": "TILED", "panorama": "PANORAMA"}
VOLUME_NAME = "sh_probes CLI volume"
BACKUP_SUFFIX = "1"  # SCENE.blend -> SCENE.blend1, as Blender names the previous version of a file

# Flag destination -> (BakeSettings field, choices mapping or None). --resolution, --visibility-refinement,
# --part and --indirect-only need their own handling.
SETTING_FLAGS = {
    "order": ("lmax", None),
    "samples": ("samples", None),
    "capture_resolution": ("capture_resolution", None),
    "gradients": ("gradient_mode", GRADIENT_CHOICES),
    "fd_step": ("fd_step", None),
    "lamp_mode": ("lamp_mode", LAMP_MODE_CHOICES),
    "shadow_rays": ("shadow_rays", None),
    "emissive_meshes": ("emissive_lamps", EMISSIVE_MESH_CHOICES),
    "window": ("window", WINDOW_CHOICES),
    "window_width": ("window_width", None),
    "validity_threshold": ("validity_threshold", None),
    "dilation_radius": ("dilation_radius", None),
    "seed": ("seed", None),
    "memory_budget": ("memory_budget_mb", None),
    "probes_per_render": ("probes_per_render", None),
    "quality": ("quality", QUALITY_CHOICES),
    "tolerance": ("tolerance", None),
}


def add_arguments(parser):
    parser.add_argument("blend", metavar="SCENE.blend", nargs="?",
                        help="scene file to bake, opened read-only (default under 'blender -c': the open file)")
    parser.add_argument("--out", required=True, metavar="VOL.exr", help="probe volume file to write (atomically)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--volume", metavar="NAME", help="probe volume object to bake (default: the only one)")
    where.add_argument("--bounds", nargs=6, type=float, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                       help="bake an axis-aligned box from corner (X0, Y0, Z0) to (X1, Y1, Z1), in metres")
    parser.add_argument("--scene", metavar="NAME", help="scene of the file to bake (default: the file's active scene)")

    grid = parser.add_argument_group("probes and capture")
    grid.add_argument("--resolution", nargs=3, type=int, metavar=("NX", "NY", "NZ"), help="probes along X, Y, Z")
    grid.add_argument("--order", type=int, metavar="L", help="SH order: (L + 1)^2 coefficients per probe")
    grid.add_argument("--samples", type=int, metavar="N", help="Cycles samples per capture direction")
    grid.add_argument("--capture-resolution", type=int, metavar="R", help="capture tile side in pixels")
    grid.add_argument("--capture", choices=sorted(CAPTURE_CHOICES), default="auto",
                      help="capture path: one tiled OSL render per batch of probes, or one panorama per probe "
                           "(auto: tiled on CPU and OptiX, panorama on other GPU back ends)")
    grid.add_argument("--seed", type=int, metavar="S", help="Cycles seed of the bake")

    light = parser.add_argument_group("gradients, lamps and filtering")
    light.add_argument("--gradients", choices=sorted(GRADIENT_CHOICES), help="spatial gradient mode")
    light.add_argument("--fd-step", type=float, metavar="F",
                       help="finite-difference step, as a fraction of the smallest cell size")
    light.add_argument("--indirect-only", action="store_true",
                       help="leave the lamps' direct light out (for engines that add it themselves)")
    light.add_argument("--lamp-mode", choices=sorted(LAMP_MODE_CHOICES),
                       help="store lamps baked into the SH, on the fly, or auto "
                            "(on the fly; beyond 8 the weakest baked)")
    light.add_argument("--shadow-rays", type=int, metavar="N", help="shadow rays per probe and soft lamp")
    light.add_argument("--visibility-refinement", type=int, nargs="+", metavar="K",
                       help="on-the-fly lamps' shadow-visibility nodes per probe cell: one K for every axis, or "
                            "KX KY KZ; each such lamp casts its shadow rays from KX KY KZ nodes per probe "
                            "and the volume stores as many visibilities (no extra renders; docs/lamps.md); "
                            "--quality auto chooses it itself")
    light.add_argument("--emissive-meshes", choices=sorted(EMISSIVE_MESH_CHOICES),
                       help="flat emissive rectangles and discs: area lamps evaluated like lamps (default), or "
                            "captured in the SH like any other surface")
    light.add_argument("--window", choices=sorted(WINDOW_CHOICES), help="de-ringing window on the baked SH")
    light.add_argument("--window-width", type=float, metavar="W", help="window width in bands (0: order + 1)")
    light.add_argument("--validity-threshold", type=float, metavar="T",
                       help="back-face hit fraction over which a probe is invalid")
    light.add_argument("--dilation-radius", type=int, metavar="N", help="probes an invalid probe is filled from")
    light.add_argument("--quality", choices=sorted(QUALITY_CHOICES),
                       help="auto: the cheapest order, gradients, samples and model meeting --tolerance "
                            "(docs/quality.md); fixed: exactly the settings given")
    light.add_argument("--tolerance", type=float, metavar="E",
                       help="Auto's target for the median relative irradiance error at surfaces")

    run_group = parser.add_argument_group("resources and output")
    run_group.add_argument("--memory-budget", type=int, metavar="MB",
                           help="memory for one render batch's images; bounds the probes per render, and "
                                "given here, a bake whose one render batch is estimated over it is refused "
                                "before rendering (default: the volume's, 1024 for --bounds)")
    run_group.add_argument("--probes-per-render", type=int, metavar="N",
                           help="probes per render batch (0: as many as the memory budget allows)")
    run_group.add_argument("--part", metavar="I/N",
                           help="bake only part I of N (merge the parts with 'merge'; default: the whole volume)")
    run_group.add_argument("--chunk", dest="part", metavar="I/N", help=argparse.SUPPRESS)  # --part's old name
    run_group.add_argument("--report", metavar="REPORT.json",
                           help="write the bake report (timings, probe counts, noise, settings, capture path)")
    run_group.add_argument("--resume", action="store_true",
                           help="continue an interrupted bake from its checkpoint VOL.exr.partial/, refused "
                                "when the scene, volume or settings differ")
    run_group.add_argument("--force", action="store_true",
                           help="bake even when the estimated cost is very high, and discard a checkpoint that "
                                "is not resumed or does not match")
    run_group.add_argument("--save", action="store_true",
                           help="store the bake in the volume object and save the .blend (backup: SCENE.blend1)")
    distributed.add_arguments(parser)
    _name_setting_defaults(parser)


def _name_setting_defaults(parser):
    """A settings flag left out keeps the volume's value, so its help names the value of a new volume."""
    defaults = BakeSettings().to_dict()
    fields = dict(SETTING_FLAGS, resolution=("resolution", None), visibility_refinement=("visibility_refinement", None))
    for action in parser._actions:
        if action.dest not in fields:
            continue
        field, choices = fields[action.dest]
        value = defaults[field]
        if choices:
            value = next(flag for flag, setting in choices.items() if setting == value)
        elif isinstance(value, (list, tuple)):
            value = " ".join(str(part) for part in value)
        action.help += f" (default: the volume's; a new one's: {value})"


def parse_part(text):
    """'I/N' as (I, N), with 0 <= I < N."""
    try:
        index, count = (int(number) for number in text.split("/"))
    except ValueError:
        raise SHProbesError(f"--part must look like I/N (e.g. 0/4), got {text!r}") from None
    if count < 1 or not 0 <= index < count:
        raise SHProbesError(f"--part I/N needs 0 <= I < N, got {text!r}")
    return index, count


def _check_writable(path, what):
    if os.path.isdir(path):
        raise SHProbesError(f"{what} {path} is a directory")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise SHProbesError(f"{what} {path}: the directory {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise SHProbesError(f"{what} {path}: the directory {directory} is not writable")


def run(args):
    if args.save and (args.dask or args.part):
        raise SHProbesError("--save stores a whole bake in the .blend: it does not combine with --part or --dask")
    if args.dask:
        if args.blend is None:
            raise SHProbesError("--dask needs SCENE.blend")
        return distributed.run_from_args(args)

    # What can be checked without bpy is checked before its slow import.
    part = parse_part(args.part) if args.part else None
    if args.blend is not None and not os.path.isfile(args.blend):
        raise SHProbesError(f"{args.blend}: no such file")
    _check_writable(args.out, "output")
    if args.report:
        _check_writable(args.report, "report")

    import bpy

    from ..blender.bake import bake_volume

    blend = _blend_path(bpy, args.blend)
    if args.save:
        _check_writable(blend, "--save: the scene file")

    registered = hasattr(bpy.types.Object, "sh_probes")
    if os.path.abspath(blend) != os.path.abspath(bpy.data.filepath) or bpy.data.is_dirty:
        try:
            bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend), load_ui=False)
        except RuntimeError as error:
            raise SHProbesError(f"{blend}: cannot open: {_first_line(error)}") from None
    if not registered:
        register_addon()  # the file's volume settings live in the add-on's properties
    cancel = SigtermCancel(bpy)
    previous_handler = signal.signal(signal.SIGTERM, cancel.handle)
    volume_object = None
    try:
        scene = _scene(bpy, args.scene)
        volume_object = _volume_object(bpy, scene, args, blend)
        settings = settings_from_args(volume_object, args, part)
        too_costly = capture.cost_warning(settings)
        if too_costly and not args.force:
            raise SHProbesError(f"{too_costly}; lower the resolution or samples, or add --force")
        folder = checkpoint_folder(args.out)
        if os.path.lexists(folder) and not (args.resume or args.force):
            raise SHProbesError(f"{folder} holds the checkpoint of an interrupted bake: add --resume to continue "
                                "it or --force to discard it")
        probes = int(np.prod(settings.resolution))
        print(f"sh_probes: baking {probes} probes of {volume_object.name!r} in scene {scene.name!r}", file=sys.stderr)
        started = []  # the first progress line comes once the checkpoint is open

        def progress(fraction, message):
            started.append(True)
            cancel.progress(fraction, message)

        try:
            result = bake_volume(scene, volume_object, settings, progress=progress,
                                 capture_path=CAPTURE_CHOICES[args.capture], checkpoint_folder=folder,
                                 resume=args.resume, discard_mismatch=args.force,
                                 enforce_memory_budget=args.memory_budget is not None)
            _write_outputs(bpy, args, blend, scene, volume_object, settings, result, cancel)
        except SHProbesError:
            if started and any(name.startswith(BATCH_FILE_PREFIX) for name in _listdir(folder)):
                print(f"sh_probes: the finished render batches are kept in {folder}: add --resume to continue",
                      file=sys.stderr)
            raise
        result.remove_checkpoint()
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
        if args.bounds is not None and volume_object is not None and not volume_object.users_collection:
            bpy.data.objects.remove(volume_object)  # the temporary box, unless --save kept it
        if not registered:
            unregister_addon()
    report = result.report
    print(f"sh_probes: wrote {args.out}: {report['probes']['baked']} probes in {report['timings']['total']:.1f} s, "
          f"mean noise {report['noise']['mean']:.3g}, {report['invalid_probes']} invalid", file=sys.stderr)
    surface = (report.get("auto") or {}).get("surface")
    if surface:
        print(f"sh_probes: Auto's estimate of the error at surfaces: median {surface['median']:.3g}, p90 "
              f"{surface['p90']:.3g}, max {surface['max']:.3g} (tolerance {report['auto']['tolerance']:g})",
              file=sys.stderr)
    return 0


def _write_outputs(bpy, args, blend, scene, volume_object, settings, result, cancel):
    """The volume, the report and (--save) the .blend; a cancel or failure on the way removes the
    output files this run wrote, so a cancelled bake leaves nothing behind."""
    written = []
    try:
        result.volume.save(args.out)
        written.append(args.out)
        if args.report:
            write_atomic(args.report, (json.dumps(result.report, indent=2, sort_keys=True) + "\n").encode("utf-8"))
            written.append(args.report)
        if args.save:
            _save_blend(bpy, blend, scene, volume_object, settings, result)
        cancel.raise_if_requested()
    except BaseException as error:
        for path in written:
            with contextlib.suppress(OSError):
                os.remove(path)
        if isinstance(error, KeyboardInterrupt):
            raise BakeCancelled("cancelled while writing; no output was kept") from None
        raise


def _save_blend(bpy, blend, scene, volume_object, settings, result):
    """Store the bake in the volume object (a --bounds box becomes a volume of the scene) and save the
    file over itself, after copying its previous bytes to SCENE.blend1."""
    from ..blender import props

    if volume_object.name not in scene.objects:
        volume_object.sh_probes.is_volume = True
        props.apply_settings_to_object(volume_object, settings)
        scene.collection.objects.link(volume_object)
    props.store_volume(volume_object, result.volume)
    try:
        shutil.copy2(blend, blend + BACKUP_SUFFIX)
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(blend), check_existing=False)
    except (OSError, RuntimeError) as error:
        raise SHProbesError(f"--save: cannot save {blend}: {_first_line(error)}") from None


def _listdir(folder):
    try:
        return os.listdir(folder)
    except OSError:
        return []


def _first_line(error):
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


class SigtermCancel:
    """SIGTERM as KeyboardInterrupt, which the bake turns into a restored scene and BakeCancelled.

    Raised at once in our own code. Raised inside Python that Blender itself called (Cycles' render
    callback, seen on 5.3), Blender would print it and go on, so there the handler only notes it and
    the next progress report, or the end of writing, raises it."""

    def __init__(self, bpy):
        self.requested = False
        self.blender_scripts = os.path.realpath(bpy.utils.system_resource('SCRIPTS')) + os.sep
        self.package = os.path.realpath(os.path.dirname(os.path.dirname(__file__))) + os.sep

    def handle(self, _signum, frame):
        self.requested = True
        while frame is not None:
            path = os.path.realpath(frame.f_code.co_filename)
            if path.startswith(self.package):
                raise KeyboardInterrupt
            if path.startswith(self.blender_scripts):
                return
            frame = frame.f_back
        raise KeyboardInterrupt

    def raise_if_requested(self):
        if self.requested:
            raise KeyboardInterrupt

    def progress(self, fraction, message):
        self.raise_if_requested()
        _print_progress(fraction, message)


def _print_progress(fraction, message):
    print(f"sh_probes: {100.0 * fraction:5.1f}% {message}", file=sys.stderr, flush=True)


def _blend_path(bpy, blend):
    """The scene file to bake: SCENE.blend, or the file Blender has open when it was left out."""
    if blend is not None:
        return blend
    if not bpy.data.filepath:
        raise SHProbesError("no SCENE.blend given and no saved file is open")
    return bpy.data.filepath


def _scene(bpy, name):
    if name is None:
        return bpy.context.scene
    scene = bpy.data.scenes.get(name)
    if scene is None:
        raise SHProbesError(f"no scene named {name!r} (scenes: {', '.join(s.name for s in bpy.data.scenes)})")
    return scene


def _volume_object(bpy, scene, args, blend):
    """The object to bake: --volume, a --bounds box (a temporary Empty, never saved), or the only volume."""
    from ..blender.props import scene_volumes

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
            raise SHProbesError(f"no probe volume (Empty) named {args.volume!r} in {blend}")
        return obj
    volumes = scene_volumes(scene)
    if len(volumes) != 1:
        found = ", ".join(repr(obj.name) for obj in volumes) or "none"
        raise SHProbesError(f"{blend} has {len(volumes)} probe volumes ({found}): name one with --volume "
                            "or give --bounds and --resolution")
    return volumes[0]


def settings_from_args(volume_object, args, part):
    """The volume's own settings (defaults for a --bounds box) with the command line's overrides."""
    from ..blender.props import bake_settings_from_object

    settings = BakeSettings() if args.bounds is not None else bake_settings_from_object(volume_object)
    values = settings.to_dict()
    for flag, (field, choices) in SETTING_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            values[field] = choices[value] if choices else value
    if args.resolution is not None:
        values["resolution"] = args.resolution
    if args.visibility_refinement is not None:
        given = args.visibility_refinement
        values["visibility_refinement"] = given[0] if len(given) == 1 else tuple(given)
    if part is not None:
        values["part"] = part
    if args.indirect_only:
        values["include_lamps"] = False
    return BakeSettings.from_dict(values)
