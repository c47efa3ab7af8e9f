"""Volume operators: add a volume, export and import its bake as EXR, export it for three.js, clear the bake.

Every operator polls with a reason (shown as the disabled button's tooltip), is undo-safe, and
turns an ``SHProbesError`` into ``self.report({'ERROR'}, ...)``.
"""

import os

import bpy
import numpy as np
from bpy.props import BoolProperty, FloatProperty, IntVectorProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from ..errors import SHProbesError
from ..export_three import export_three
from ..settings import BakeSettings
from ..volume import ProbeVolume, local_from_grid
from . import props

VOLUME_NAME = "SH Probe Volume"
MARGIN_FRACTION = 0.05  # of the selection's largest extent, on every side
MIN_MARGIN = 0.05  # metres, so a flat or single-point selection still gets a box with volume


def poll_object_mode(cls, context):
    if context.mode != 'OBJECT':
        cls.poll_message_set("Switch to Object Mode")
        return False
    return True


def poll_can_add_object(cls, context):
    """True when a new object can go into the active collection."""
    if not poll_object_mode(cls, context):
        return False
    if context.collection is None or context.collection.library is not None:
        cls.poll_message_set("The active collection is linked from a library and cannot take new objects")
        return False
    return True


def poll_volume(cls, context, obj, need_bake=False):
    """True in Object Mode when ``obj`` is a probe volume (with a stored bake if ``need_bake``)."""
    if not poll_object_mode(cls, context):
        return False
    if not props.is_volume_object(obj):
        cls.poll_message_set("Make an SH probe volume active (add one with Add Volume)")
        return False
    if need_bake and not props.has_stored_volume(obj):
        cls.poll_message_set(f"The volume {obj.name!r} has no bake yet")
        return False
    return True


def poll_active_volume(cls, context, need_bake=False):
    """``poll_volume`` of the active object."""
    return poll_volume(cls, context, context.active_object, need_bake)


def selection_world_bounds(context):
    """(min, max) world corners of the selected objects' evaluated bounds, or None without a selection.

    Objects without geometry (lamps, empties, cameras) count as their origin; probe volumes are skipped.
    """
    depsgraph = context.evaluated_depsgraph_get()
    corners = []
    for obj in context.selected_objects:
        if props.is_volume_object(obj):
            continue
        evaluated = obj.evaluated_get(depsgraph)
        matrix = np.array(evaluated.matrix_world, dtype=np.float64)
        local = np.array([tuple(corner) for corner in evaluated.bound_box], dtype=np.float64)
        corners.append(local @ matrix[:3, :3].T + matrix[:3, 3])
    if not corners:
        return None
    points = np.concatenate(corners)
    return points.min(axis=0), points.max(axis=0)


def fitted_box(lower, upper):
    """Centre and half extents of a box around [lower, upper] with the margin on every side."""
    extent = upper - lower
    margin = max(MARGIN_FRACTION * float(extent.max()), MIN_MARGIN)
    return (lower + upper) / 2.0, extent / 2.0 + margin


def new_volume_object(context, name, matrix_world, settings=None):
    """Link a fresh volume Empty into the active collection and make it the only selected, active object."""
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = 'CUBE'
    obj.empty_display_size = 1.0
    obj.matrix_world = matrix_world
    obj.sh_probes.is_volume = True
    if settings is not None:
        props.apply_settings_to_object(obj, settings)
    context.collection.objects.link(obj)
    for selected in context.selected_objects:
        selected.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


class SH_PROBES_OT_add_volume(bpy.types.Operator):
    """Add an SH probe volume around the selected objects, or at the 3D cursor when nothing is selected"""

    bl_idname = "sh_probes.add_volume"
    bl_label = "Add SH Probe Volume"
    bl_options = {'REGISTER', 'UNDO'}

    fit_selection: BoolProperty(
        name="Fit Selection", default=True,
        description="Fit the box to the selected objects' bounds; off, or with nothing selected, use the 3D cursor",
    )
    size: FloatProperty(
        name="Size", default=1.0, min=1e-3, unit='LENGTH',
        description="Half the box's side when placed at the 3D cursor",
    )
    resolution: IntVectorProperty(
        name="Resolution", size=3, min=1, soft_max=64, default=BakeSettings().resolution,
        description="Probes along X, Y and Z",
    )

    @classmethod
    def poll(cls, context):
        return poll_can_add_object(cls, context)

    def execute(self, context):
        bounds = selection_world_bounds(context) if self.fit_selection else None
        if bounds is None:
            centre = np.array(context.scene.cursor.location, dtype=np.float64)
            half = np.full(3, self.size)
        else:
            centre, half = fitted_box(*bounds)
        matrix = Matrix.LocRotScale(tuple(centre), None, tuple(half))
        obj = new_volume_object(context, VOLUME_NAME, matrix)
        obj.sh_probes.resolution = self.resolution
        return {'FINISHED'}


class SH_PROBES_OT_export_volume(bpy.types.Operator, ExportHelper):
    """Save the active volume's bake as a probe EXR file"""

    bl_idname = "sh_probes.export_volume"
    bl_label = "Export Probe EXR"
    bl_options = {'REGISTER'}

    filename_ext = ".exr"
    filter_glob: StringProperty(default="*.exr", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        return poll_active_volume(cls, context, need_bake=True)

    def invoke(self, context, event):
        if not self.filepath:
            directory = os.path.dirname(bpy.data.filepath) if bpy.data.filepath else ""
            self.filepath = os.path.join(directory, bpy.path.clean_name(context.active_object.name) + self.filename_ext)
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            props.stored_volume(context.active_object).save(path)
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Saved {path}")
        return {'FINISHED'}


class SH_PROBES_OT_export_three(bpy.types.Operator):
    """Write the active volume's bake as a three.js light-probe grid (probes.json and probes.bin in a folder):
    bands 0-2 in three.js's Y-up frame, on-the-fly lamps baked in, gradients dropped"""

    bl_idname = "sh_probes.export_three"
    bl_label = "Export for three.js"
    bl_options = {'REGISTER'}

    directory: StringProperty(subtype='DIR_PATH', description="Folder for probes.json and probes.bin")
    resample: BoolProperty(
        name="Resample", default=False,
        description="Resample onto an axis-aligned grid over the volume's world bounding box, using its "
                    "gradients (needed for rotated volumes; costs one interpolation per new probe)")
    resolution: IntVectorProperty(name="Resolution", size=3, min=1, max=256, default=(8, 8, 8),
                                  description="Probes along world X, Y, Z when resampling")

    @classmethod
    def poll(cls, context):
        return poll_active_volume(cls, context, need_bake=True)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        directory = bpy.path.abspath(self.directory)
        obj = context.active_object
        try:
            report = export_three(props.stored_volume(obj), directory,
                                  tuple(self.resolution) if self.resample else None, name=obj.name)
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        error = report["irradiance_error_at_probes"]
        self.report({'INFO'}, f"Wrote {os.path.join(directory, 'probes.json')}: irradiance error at the probes "
                              f"median {error['median']:.1%}, max {error['max']:.1%}")
        return {'FINISHED'}


class SH_PROBES_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Load a probe EXR file into a new volume placed where it was baked"""

    bl_idname = "sh_probes.import_volume"
    bl_label = "Import Probe EXR"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".exr"
    filter_glob: StringProperty(default="*.exr", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        return poll_can_add_object(cls, context)

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            volume = ProbeVolume.load(path)
            settings = imported_settings(volume)
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        grid_from_local = np.linalg.inv(local_from_grid(volume.resolution, 1.0))
        matrix_world = Matrix((volume.world_from_grid @ grid_from_local).tolist())
        name = os.path.splitext(os.path.basename(path))[0] or VOLUME_NAME
        obj = new_volume_object(context, name, matrix_world, settings)
        props.store_volume(obj, volume)
        self.report({'INFO'}, f"Imported {obj.name}: {obj.sh_probes.probe_count} probes")
        return {'FINISHED'}


def imported_settings(volume):
    """The file's bake settings with its actual grid and order (a file may come from an older version)."""
    return BakeSettings.from_dict({**(volume.settings or {}), "resolution": volume.resolution, "lmax": volume.lmax})


class SH_PROBES_OT_clear_bake(bpy.types.Operator):
    """Remove the active volume's baked data and statistics (undo brings them back)"""

    bl_idname = "sh_probes.clear_bake"
    bl_label = "Clear Bake"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return poll_active_volume(cls, context, need_bake=True)

    def execute(self, context):
        props.clear_volume(context.active_object)
        return {'FINISHED'}


classes = (SH_PROBES_OT_add_volume, SH_PROBES_OT_export_volume, SH_PROBES_OT_export_three, SH_PROBES_OT_import_volume,
           SH_PROBES_OT_clear_bake)
