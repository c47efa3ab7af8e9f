"""Add-on properties: one PointerProperty per ID type.

``Object.sh_probes`` holds a volume's bake settings (every ``BakeSettings`` field the UI offers), its
last bake's statistics and the baked data itself; ``Scene.sh_probes`` holds the probe display and
the bake-running flag. The baked ``ProbeVolume`` lives in the object as base64 text of
``ProbeVolume.to_bytes()``: it is saved in the .blend, captured by undo, duplicated and appended
with the object, and needs no extra datablock. (Byte ID properties are no alternative: they
truncate binary data at NUL bytes.)
"""

import base64
import binascii
import dataclasses

import bpy
import numpy as np
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    IntVectorProperty,
    PointerProperty,
    StringProperty,
)

from ..errors import ProbeFileError
from ..settings import BakeSettings
from ..validity import INVALID
from ..volume import ProbeVolume

_DEFAULTS = BakeSettings()

# ``part`` splits one bake across several CLI processes; the UI always bakes the whole volume.
UI_EXCLUDED_SETTINGS = ("part",)
UI_MAX_LMAX = 8


def tag_view3d_redraw(_self=None, context=None):
    """Redraw the 3D viewports, whose probe display depends on the scene settings."""
    window_manager = getattr(context or bpy.context, "window_manager", None)
    for window in getattr(window_manager, "windows", ()):
        for area in window.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()


class SHProbesObjectSettings(bpy.types.PropertyGroup):
    """A probe volume's settings, statistics and baked data (meaningful on Empties with is_volume)."""

    is_volume: BoolProperty(
        name="SH Probe Volume",
        description="This Empty is an SH probe volume: its box holds the probe grid and follows its transform",
        default=False,
    )

    # --- bake settings: one property per BakeSettings field (see bake_settings_from_object)
    resolution: IntVectorProperty(
        name="Resolution",
        description=(
            "Probes along X, Y and Z, at cell centres (1 puts one probe in the middle). Bake time and "
            "memory grow with nx*ny*nz; a finer grid follows changes in lighting more closely"
        ),
        size=3, min=1, soft_max=64, default=_DEFAULTS.resolution,
    )
    lmax: IntProperty(
        name="SH Order",
        description=(
            "Highest SH band L, (L+1)^2 coefficients per probe. Order 1 gives soft directional light, "
            "order 2 most diffuse detail; memory grows as (L+1)^2 and higher orders ring more"
        ),
        min=0, max=UI_MAX_LMAX, default=_DEFAULTS.lmax,
    )
    samples: IntProperty(
        name="Samples",
        description="Cycles samples per capture pixel. Render time grows linearly with samples; "
                    "noise falls as 1/sqrt(samples)",
        min=1, soft_max=4096, default=_DEFAULTS.samples,
    )
    capture_resolution: IntProperty(
        name="Capture Resolution",
        description=(
            "Side in pixels of each probe's capture tile. Render time and memory grow with its square; "
            "too few pixels blur the higher SH bands"
        ),
        min=2, soft_max=128, default=_DEFAULTS.capture_resolution,
    )
    gradient_mode: EnumProperty(
        name="Gradients",
        description=(
            "Spatial gradient of every coefficient, for lighting that bends inside a cell. Costs 4x the "
            "stored data; analytic is almost free to bake, finite differences cost about 7x the render time"
        ),
        items=(
            ('NONE', "None", "No gradients: cheapest and smallest; lighting blends linearly between probes"),
            ('ANALYTIC', "Analytic", (
                "From the capture's hit distances (Annen et al. 2004): little extra cost, assumes diffuse "
                "surfaces and ignores visibility changes"
            )),
            ('FINITE_DIFFERENCE', "Finite Difference", (
                "Re-renders the grid shifted by +h and -h along each axis: about 7x the render time, no "
                "assumptions"
            )),
        ),
        default=_DEFAULTS.gradient_mode,
    )
    fd_step: FloatProperty(
        name="Step",
        description=(
            "Finite-difference step as a fraction of the smallest cell. Smaller steps follow sharper "
            "changes but amplify noise; no effect on time"
        ),
        min=1e-4, max=1.0, default=_DEFAULTS.fd_step, precision=3,
    )
    include_lamps: BoolProperty(
        name="Direct Lamps",
        description=(
            "Add the lamps' direct light analytically, with shadow rays (their time grows with Shadow "
            "Rays). Turn off (indirect only) for engines that add direct light themselves"
        ),
        default=_DEFAULTS.include_lamps,
    )
    lamp_mode: EnumProperty(
        name="Lamp Storage",
        description=(
            "Where direct lamp light lives: baked into the SH (free to evaluate, falloff blurred across a "
            "cell) or evaluated per shading point (exact falloff, one lamp evaluation per point)"
        ),
        items=(
            ('AUTO', "Auto", "Every lamp evaluated on the fly; beyond 8 lamps the weakest are baked into the SH"),
            ('BAKED', "Baked",
             "Every lamp baked into the SH: cheapest to evaluate, but 1/d^2 falloff blurs across a cell"),
            ('ON_THE_FLY', "On the Fly", (
                "Every lamp evaluated at the shading point, times interpolated visibility: exact falloff, "
                "costs a lamp evaluation per point"
            )),
        ),
        default=_DEFAULTS.lamp_mode,
    )
    shadow_rays: IntProperty(
        name="Shadow Rays",
        description=(
            "Shadow rays per probe and soft lamp. Time grows linearly; soft shadow edges become "
            "smoother and visibility less noisy"
        ),
        min=1, soft_max=256, default=_DEFAULTS.shadow_rays,
    )
    visibility_refinement: IntVectorProperty(
        name="Visibility Refinement",
        description=(
            "Shadow-visibility nodes of the on-the-fly lamps per probe cell and axis: sharper shadow edges "
            "between probes for shadow rays only (each such lamp casts kx ky kz times its rays, and the volume "
            "stores as many visibilities), no extra renders. Auto quality chooses it itself"
        ),
        size=3, min=1, max=8, default=_DEFAULTS.visibility_refinement,
    )
    emissive_lamps: BoolProperty(
        name="Emissive Meshes as Lamps",
        description=(
            "Flat emissive rectangles and discs (a pure Emission material) become area lamps, stored like "
            "the lamps (each on the fly costs the preview a lamp evaluation); their light on other surfaces "
            "stays in the capture. Off: captured in the SH, blurred to its order"
        ),
        default=_DEFAULTS.emissive_lamps,
    )
    window: EnumProperty(
        name="Window",
        description="De-ringing window on the SH: no runtime cost, trades ringing for blur",
        items=(
            ('NONE', "None", "No windowing: sharpest lighting, negative lobes behind bright lights"),
            ('HANNING', "Hanning", "Hanning window: strong ringing reduction, blurs the most"),
            ('LANCZOS', "Lanczos", "Lanczos window: keeps more detail than Hanning, reduces ringing less"),
            ('MIN_RINGING', "Min Ringing", "Sloan's minimum-ringing window: the least blur for a given reduction"),
        ),
        default=_DEFAULTS.window,
    )
    window_width: FloatProperty(
        name="Width",
        description="Window width in bands; 0 uses L+1. Smaller widths ring less and blur more; no effect on time",
        min=0.0, soft_max=16.0, default=_DEFAULTS.window_width,
    )
    validity_threshold: FloatProperty(
        name="Validity Threshold",
        description=(
            "Back-face hit fraction over which a probe counts as inside geometry. Lower values reject "
            "more probes; rejected probes are relocated or filled by dilation. No effect on time"
        ),
        min=0.0, max=1.0, subtype='FACTOR', default=_DEFAULTS.validity_threshold,
    )
    dilation_radius: IntProperty(
        name="Dilation Radius",
        description=(
            "Cells searched for valid neighbours to fill invalid probes. Larger radii fill more holes "
            "but carry light further across walls; negligible cost"
        ),
        min=0, soft_max=5, default=_DEFAULTS.dilation_radius,
    )
    seed: IntProperty(
        name="Seed",
        description="Random seed of the capture. Change it to tell noise from detail; no effect on time",
        min=0, default=_DEFAULTS.seed,
    )
    memory_budget_mb: IntProperty(
        name="Memory Budget (MB)",
        description=(
            "Memory for one capture render. Bounds the probes per render: a larger budget renders fewer, "
            "bigger batches (less overhead), a smaller one lowers peak memory"
        ),
        min=16, soft_max=16384, default=_DEFAULTS.memory_budget_mb,
    )
    probes_per_render: IntProperty(
        name="Probes per Render",
        description=(
            "Probes captured by one render; 0 fits as many as the memory budget allows. A fixed count "
            "keeps the batch layout, and so the noise, reproducible"
        ),
        min=0, default=_DEFAULTS.probes_per_render,
    )
    quality: EnumProperty(
        name="Quality",
        description="Fixed bakes the settings above; Auto picks the cheapest model that meets the tolerance",
        items=(
            ('FIXED', "Fixed", "Bake exactly the settings above"),
            ('AUTO', "Auto", (
                "Lowest SH order, gradients only where they pay off, samples to a noise target, a finer capture "
                "where the first pass is too coarse, zonal or render-free models where the scene allows "
                "(docs/quality.md)"
            )),
        ),
        default=_DEFAULTS.quality,
    )
    tolerance: FloatProperty(
        name="Tolerance",
        description=(
            "Auto's target: median relative irradiance error on surfaces inside the volume, between probes "
            "(0.02 is 2%). A tighter tolerance costs more bake time and data"
        ),
        min=0.001, max=0.5, precision=3, default=_DEFAULTS.tolerance,
    )

    # --- statistics of the stored bake
    bake_time: FloatProperty(name="Bake Time", description="Wall time of the last bake, in seconds",
                             unit='TIME_ABSOLUTE')
    probe_count: IntProperty(name="Probes", description="Probes in the stored bake")
    invalid_probes: IntProperty(name="Invalid Probes",
                                description="Probes inside geometry that no neighbour could fill")
    mean_noise: FloatProperty(
        name="Mean Noise", description="Mean relative standard error of the probes' L00 estimate", precision=4,
    )

    baked_data: StringProperty(
        name="Baked Data", description="base64 of the baked ProbeVolume", options={'HIDDEN'},
    )


class SHProbesSceneSettings(bpy.types.PropertyGroup):
    """Scene-wide state: the probe display and the running bake."""

    show_probes: BoolProperty(
        name="Show Probes",
        description="Draw every stored bake's probes in the 3D viewport",
        default=False, update=tag_view3d_redraw,
    )
    display_mode: EnumProperty(
        name="Display",
        description="What the probe colours show",
        items=(
            ('IRRADIANCE', "Irradiance", "Irradiance averaged over all normals, tone-mapped"),
            ('VALIDITY', "Validity", "Green valid, yellow relocated, orange dilated, red invalid"),
        ),
        default='IRRADIANCE', update=tag_view3d_redraw,
    )
    bake_running: BoolProperty(
        name="Bake Running", description="A bake is in progress; another one is refused", options={'HIDDEN'},
    )
    bake_progress: FloatProperty(name="Progress", subtype='FACTOR', min=0.0, max=1.0, options={'HIDDEN'})
    bake_status: StringProperty(name="Status", options={'HIDDEN'})


def is_volume_object(obj):
    """True for an Empty marked as a probe volume."""
    return obj is not None and obj.type == 'EMPTY' and obj.sh_probes.is_volume


def scene_volumes(scene):
    """The scene's probe volumes, in the scene's object order."""
    return [obj for obj in scene.objects if is_volume_object(obj)]


def find_volume(scene, name="", active=None):
    """The probe volume to act on: the one named ``name``, else ``active`` when it is one, else the scene's
    only volume; None when there is no such volume (or several and none chosen)."""
    if name:
        obj = scene.objects.get(name)
        return obj if is_volume_object(obj) else None
    if is_volume_object(active):
        return active
    volumes = scene_volumes(scene)
    return volumes[0] if len(volumes) == 1 else None


def ui_setting_names():
    """BakeSettings fields with an Object property, in declaration order."""
    return [field.name for field in dataclasses.fields(BakeSettings) if field.name not in UI_EXCLUDED_SETTINGS]


def bake_settings_from_object(obj):
    """The volume's BakeSettings; raises BakeError when a value is out of range."""
    props = obj.sh_probes
    values = {}
    for name in ui_setting_names():
        value = getattr(props, name)
        if name in ("resolution", "visibility_refinement"):
            value = tuple(value)
        elif isinstance(value, float):
            value = float(str(np.float32(value)))  # FloatProperty is float32: 0.05, not 0.0500000007
        values[name] = value
    return BakeSettings(**values)


def apply_settings_to_object(obj, settings):
    """Copy a BakeSettings (e.g. an imported file's) onto the volume's properties, clamped to their UI range."""
    props = obj.sh_probes
    for name in ui_setting_names():
        value = getattr(settings, name)
        if name == "lmax":
            value = min(value, UI_MAX_LMAX)
        setattr(props, name, value)


def store_volume(obj, volume, bake_time=None):
    """Keep ``volume`` (a ProbeVolume) in the object and record its statistics.

    ``bake_time`` in seconds; None takes ``volume.metadata['timings']['total']`` when present.
    """
    props = obj.sh_probes
    props.baked_data = base64.b64encode(volume.to_bytes()).decode("ascii")
    if bake_time is None:
        bake_time = volume.metadata.get("timings", {}).get("total", 0.0)
    props.bake_time = float(bake_time)
    props.probe_count = int(np.prod(volume.resolution))
    props.invalid_probes = int(np.count_nonzero(volume.probe_state == INVALID))
    props.mean_noise = float(np.mean(volume.noise)) if volume.noise is not None else 0.0


def has_stored_volume(obj):
    return obj is not None and bool(obj.sh_probes.baked_data)


def stored_volume(obj):
    """The object's baked ProbeVolume, or None when it has none; raises ProbeFileError for damaged data."""
    data = obj.sh_probes.baked_data
    if not data:
        return None
    source = f"{obj.name} (baked data in the .blend)"
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as error:
        raise ProbeFileError(f"{source}: stored data is not valid base64 ({error})") from None
    return ProbeVolume.from_bytes(raw, source)


def clear_volume(obj):
    """Drop the object's baked data and statistics."""
    props = obj.sh_probes
    props.baked_data = ""
    for name in ("bake_time", "probe_count", "invalid_probes", "mean_noise"):
        props.property_unset(name)


@bpy.app.handlers.persistent
def reset_bake_flags(_filepath=None):
    """A file saved while a bake ran (or after a crash mid-bake) must not block baking forever."""
    for scene in bpy.data.scenes:
        scene.sh_probes.bake_running = False
        scene.sh_probes.bake_progress = 0.0
        scene.sh_probes.bake_status = ""


classes = (SHProbesObjectSettings, SHProbesSceneSettings)


def register_extras():
    bpy.types.Object.sh_probes = PointerProperty(type=SHProbesObjectSettings)
    bpy.types.Scene.sh_probes = PointerProperty(type=SHProbesSceneSettings)
    bpy.app.handlers.load_post.append(reset_bake_flags)


def unregister_extras():
    if reset_bake_flags in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(reset_bake_flags)
    del bpy.types.Scene.sh_probes
    del bpy.types.Object.sh_probes
