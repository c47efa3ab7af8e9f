"""The "SH Probes" sidebar tab and the volume's Object properties panel.

Both panels draw the same sections through the ``draw_*`` helpers. The probe display they toggle
is drawn by ``probe_display``.
"""

import bpy

from . import props
from .bake_operator import resumable_checkpoint

CATEGORY = "SH Probes"

# The settings sections, in drawing order; every UI BakeSettings field appears exactly once.
SETTINGS_SECTIONS = (
    ("Grid", ("resolution", "lmax")),
    ("Capture", ("samples", "capture_resolution", "seed", "memory_budget_mb", "probes_per_render")),
    ("Gradients", ("gradient_mode", "fd_step")),
    ("Lamps", ("include_lamps", "lamp_mode", "shadow_rays", "visibility_refinement", "emissive_lamps")),
    ("Ringing", ("window", "window_width")),
    ("Validity", ("validity_threshold", "dilation_radius")),
    ("Quality", ("quality", "tolerance")),
)

PREVIEW_OPERATORS = (("sh_probes.apply_preview", "Apply Preview"), ("sh_probes.remove_preview", "Remove Preview"))

def setting_is_active(settings, name):
    """Whether a setting matters with the others as they are (inactive ones are drawn greyed out)."""
    if name == "fd_step":
        return settings.gradient_mode == 'FINITE_DIFFERENCE'
    if name == "visibility_refinement":  # Auto chooses it
        return settings.include_lamps and settings.quality != 'AUTO'
    if name in ("lamp_mode", "shadow_rays", "emissive_lamps"):
        return settings.include_lamps
    if name == "window_width":
        return settings.window != 'NONE'
    if name == "tolerance":
        return settings.quality == 'AUTO'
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
            row.active = setting_is_active(settings, name)
            row.prop(settings, name)


def draw_bake(layout, scene_settings, obj):
    if scene_settings.bake_running:
        layout.progress(factor=scene_settings.bake_progress, text=scene_settings.bake_status or "Baking")
        layout.label(text="Esc cancels the bake", icon='INFO')
        return
    row = layout.row(align=True)
    row.operator("sh_probes.bake", icon='RENDER_STILL')
    if resumable_checkpoint(obj):  # an interrupted bake of this volume left its finished render batches
        row.operator("sh_probes.bake", text="Resume Bake", icon='PLAY').resume = True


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
    layout.operator("sh_probes.export_three", text="Export for three.js", icon='EXPORT')
    layout.operator("sh_probes.clear_bake", icon='TRASH')


def draw_world(layout):
    """Projecting the world needs no volume: it adds a one-probe volume of its own."""
    layout.operator("sh_probes.project_world", text="Project World", icon='WORLD')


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
            draw_world(layout)
            draw_display(layout, scene_settings)
            return
        layout.label(text=obj.name, icon='LIGHTPROBE_VOLUME')
        draw_bake(layout, scene_settings, obj)
        draw_statistics(layout.box(), obj)
        draw_preview_and_files(layout)
        draw_world(layout)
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
        draw_bake(layout, context.scene.sh_probes, obj)
        draw_statistics(layout.box(), obj)
        draw_settings(layout.column(), obj.sh_probes)


classes = (VIEW3D_PT_sh_probes, VIEW3D_PT_sh_probes_settings, OBJECT_PT_sh_probes)
