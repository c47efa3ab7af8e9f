"""The "SH Probes" sidebar tab, the volume's Object properties panel, and the viewport probe display.

Both panels draw the same sections through the ``draw_*`` helpers. The probe display is a
``POST_VIEW`` draw handler (added only when Blender has a GPU context, i.e. not in background
mode) that draws each stored bake's probes as points, coloured by irradiance or validity.
"""

import bpy
import numpy as np

from ..errors import SHProbesError
from . import props

CATEGORY = "SH Probes"

# The settings sections, in drawing order; every UI BakeSettings field appears exactly once.
SETTINGS_SECTIONS = (
    ("Grid", ("resolution", "lmax")),
    ("Capture", ("samples", "capture_resolution", "seed", "memory_budget_mb", "probes_per_render")),
    ("Gradients", ("gradient_mode", "fd_step")),
    ("Lamps", ("include_lamps", "lamp_mode", "shadow_rays")),
    ("Ringing", ("window", "window_width")),
    ("Validity", ("validity_threshold", "dilation_radius")),
)

PREVIEW_OPERATORS = (("sh_probes.apply_preview", "Apply Preview"), ("sh_probes.remove_preview", "Remove Preview"))

PROBE_POINT_SIZE = 8.0
VALIDITY_COLOURS = np.array(  # by ProbeVolume.probe_state: valid, relocated, dilated, invalid
    [(0.15, 0.85, 0.25, 1.0), (0.95, 0.85, 0.15, 1.0), (1.0, 0.5, 0.1, 1.0), (0.9, 0.1, 0.1, 1.0)], dtype=np.float32
)
DISPLAY_GAMMA = 1.0 / 2.2
AXIS_NORMALS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], dtype=np.float64)


def _setting_is_active(settings, name):
    """Whether a setting matters with the others as they are (inactive ones are drawn greyed out)."""
    if name == "fd_step":
        return settings.gradient_mode == 'FINITE_DIFFERENCE'
    if name in ("lamp_mode", "shadow_rays"):
        return settings.include_lamps
    if name == "window_width":
        return settings.window != 'NONE'
    return True


def operator_available(idname):
    """True when the operator ``module.name`` is registered (the preview ones come from another module)."""
    module, name = idname.split(".")
    return hasattr(bpy.types, f"{module.upper()}_OT_{name}")


def draw_settings(layout, settings):
    layout.use_property_split = True
    layout.use_property_decorate = False
    for heading, names in SETTINGS_SECTIONS:
        column = layout.column(heading=heading)
        for name in names:
            row = column.row()
            row.active = _setting_is_active(settings, name)
            row.prop(settings, name)


def draw_bake(layout, scene_settings):
    if scene_settings.bake_running:
        layout.progress(factor=scene_settings.bake_progress, text=scene_settings.bake_status or "Baking")
        layout.label(text="Esc cancels the bake", icon='INFO')
    else:
        layout.operator("sh_probes.bake", icon='RENDER_STILL')


def draw_statistics(layout, obj):
    stats = obj.sh_probes
    if not props.has_stored_volume(obj):
        layout.label(text="Not baked yet")
        return
    column = layout.column(align=True)
    column.label(text=f"Probes: {stats.probe_count}")
    column.label(text=f"Invalid probes: {stats.invalid_probes}")
    column.label(text=f"Bake time: {stats.bake_time:.1f} s")
    column.label(text=f"Mean noise: {stats.mean_noise:.2%}")


def draw_preview_and_files(layout):
    available = [(idname, text) for idname, text in PREVIEW_OPERATORS if operator_available(idname)]
    if available:
        row = layout.row(align=True)
        for idname, text in available:
            row.operator(idname, text=text)
    row = layout.row(align=True)
    row.operator("sh_probes.export_volume", text="Export EXR", icon='EXPORT')
    row.operator("sh_probes.import_volume", text="Import EXR", icon='IMPORT')
    layout.operator("sh_probes.clear_bake", icon='TRASH')


def draw_display(layout, scene_settings):
    row = layout.row(align=True)
    row.prop(scene_settings, "show_probes", text="Show Probes", icon='LIGHTPROBE_VOLUME')
    sub = row.row(align=True)
    sub.active = scene_settings.show_probes
    sub.prop(scene_settings, "display_mode", text="")


class VIEW3D_PT_sh_probes(bpy.types.Panel):
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = CATEGORY
    bl_label = "SH Probes"

    def draw(self, context):
        layout = self.layout
        scene_settings = context.scene.sh_probes
        obj = context.active_object
        row = layout.row(align=True)
        row.operator("sh_probes.add_volume", text="Add Volume", icon='ADD')
        if not props.is_volume_object(obj):
            row.operator("sh_probes.import_volume", text="Import EXR", icon='IMPORT')
            layout.label(text="Select a probe volume to bake it")
            draw_display(layout, scene_settings)
            return
        layout.label(text=obj.name, icon='LIGHTPROBE_VOLUME')
        draw_bake(layout, scene_settings)
        draw_statistics(layout.box(), obj)
        draw_preview_and_files(layout)
        draw_display(layout, scene_settings)


class VIEW3D_PT_sh_probes_settings(bpy.types.Panel):
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = CATEGORY
    bl_label = "Bake Settings"
    bl_parent_id = "VIEW3D_PT_sh_probes"

    @classmethod
    def poll(cls, context):
        return props.is_volume_object(context.active_object)

    def draw(self, context):
        draw_settings(self.layout, context.active_object.sh_probes)


class OBJECT_PT_sh_probes(bpy.types.Panel):
    """On every Empty: the header checkbox turns it into a probe volume."""

    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "object"
    bl_label = "SH Probe Volume"
    bl_options = {'DEFAULT_CLOSED'}

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == 'EMPTY'

    def draw_header(self, context):
        self.layout.prop(context.object.sh_probes, "is_volume", text="")

    def draw(self, context):
        obj = context.object
        layout = self.layout
        if not obj.sh_probes.is_volume:
            layout.label(text="Tick the box to bake probes in this Empty's box")
            return
        draw_bake(layout, context.scene.sh_probes)
        draw_statistics(layout.box(), obj)
        draw_settings(layout.column(), obj.sh_probes)


# --- viewport probe display

def display_colours(volume, display_mode):
    """(N, 4) float32 RGBA per probe, in ``probe_positions()`` order (C order over nx, ny, nz).

    IRRADIANCE: irradiance averaged over the six axis normals (exact for bands 0-2, which average to
    the mean over all normals), scaled so the 95th percentile is white, display-gamma encoded.
    VALIDITY: VALIDITY_COLOURS by probe state.
    """
    if display_mode == 'VALIDITY':
        return VALIDITY_COLOURS[np.asarray(volume.probe_state).reshape(-1)]
    positions = volume.probe_positions().reshape(-1, 3)
    count = len(positions)
    irradiance = volume.irradiance(
        np.repeat(positions, len(AXIS_NORMALS), axis=0), np.tile(AXIS_NORMALS, (count, 1))
    ).reshape(count, len(AXIS_NORMALS), 3).mean(axis=1)
    reference = np.percentile(irradiance.max(axis=1), 95)
    scaled = np.clip(irradiance / reference, 0.0, 1.0) if reference > 0 else np.zeros_like(irradiance)
    colours = np.ones((count, 4), dtype=np.float32)
    colours[:, :3] = scaled ** DISPLAY_GAMMA
    return colours


class ProbeDisplay:
    """Caches one GPU batch per volume, rebuilt when its baked data or the display mode changes."""

    def __init__(self):
        self._cache = {}  # object name -> (baked_data, display_mode, batch or None)
        self._handle = None

    def add_handler(self):
        if bpy.app.background:  # no GPU context to draw with
            return
        self._handle = bpy.types.SpaceView3D.draw_handler_add(self.draw, (), 'WINDOW', 'POST_VIEW')

    def remove_handler(self):
        if self._handle is not None:
            bpy.types.SpaceView3D.draw_handler_remove(self._handle, 'WINDOW')
            self._handle = None
        self._cache.clear()

    def draw(self):
        import gpu

        context = bpy.context
        scene_settings = context.scene.sh_probes
        if not scene_settings.show_probes:
            return
        shader = gpu.shader.from_builtin('POINT_FLAT_COLOR')
        shader.uniform_float("size", PROBE_POINT_SIZE)
        gpu.state.depth_test_set('LESS_EQUAL')
        for obj in context.visible_objects:
            batch = self._batch(shader, obj, scene_settings.display_mode) if props.is_volume_object(obj) else None
            if batch is not None:
                batch.draw(shader)
        gpu.state.depth_test_set('NONE')

    def _batch(self, shader, obj, display_mode):
        from gpu_extras.batch import batch_for_shader

        data = obj.sh_probes.baked_data
        cached = self._cache.get(obj.name)
        if cached is not None and cached[0] == data and cached[1] == display_mode:
            return cached[2]
        batch = None
        try:
            volume = props.stored_volume(obj)
        except SHProbesError:
            volume = None  # a damaged bake shows no probes; exporting or baking reports the error
        if volume is not None:
            positions = volume.probe_positions().reshape(-1, 3).astype(np.float32)
            batch = batch_for_shader(shader, 'POINTS', {"pos": positions, "color": display_colours(volume, display_mode)})
        self._cache[obj.name] = (data, display_mode, batch)
        return batch


probe_display = ProbeDisplay()

classes = (VIEW3D_PT_sh_probes, VIEW3D_PT_sh_probes_settings, OBJECT_PT_sh_probes)


def register_extras():
    probe_display.add_handler()


def unregister_extras():
    probe_display.remove_handler()
