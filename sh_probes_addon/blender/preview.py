"""Preview of a baked probe volume on objects: the preview material, its application to objects with an
exact backup of their material slots, and the Apply / Remove Preview operators.

The node group itself is built by blender/preview_graph.py from the atlas of preview_atlas.py; see
docs/preview.md.
"""

import bpy
from bpy.props import BoolProperty, FloatProperty, StringProperty

from ..errors import SHProbesError
from ..preview_atlas import PREVIEW_LMAX, omitted_bands, preview_bands
from . import props
from .compat import node_tree
from .node_builder import NodeBuilder, socket
from .operators import poll_object_mode, poll_volume
from .preview_graph import build_preview, preview_name

__all__ = ["preview_material", "apply_preview", "preview_lmax", "remove_preview", "has_preview", "classes"]

BACKUP_KEY = "sh_probes_preview"  # per object: the material slots as they were before the preview
MATERIAL_OBJECT_TYPES = {"MESH", "CURVE", "SURFACE", "META", "FONT"}


# --- Material and objects --------------------------------------------------------------------------


def preview_material(volume_object_name, tree, use_gradients=True, exposure=0.0):
    """The preview material of a volume: camera rays see the group's Diffuse output as emission, every
    other ray a white diffuse surface, so the previewed objects still bounce light and cast shadows."""
    name = preview_name(volume_object_name)
    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    node_tree(material)
    material.diffuse_color = (1.0, 1.0, 1.0, 1.0)
    nodes = NodeBuilder(material.node_tree)
    material.node_tree.nodes.clear()
    group = nodes.node("ShaderNodeGroup", node_tree=tree, hide=False)
    group.inputs["Use Gradients"].default_value = use_gradients
    group.inputs["Exposure"].default_value = exposure
    nodes.stage = 1
    emission = nodes.node("ShaderNodeEmission", hide=False)
    nodes.feed_inputs(emission, {"Color": group.outputs["Diffuse"]})
    white = nodes.node("ShaderNodeBsdfDiffuse", hide=False)
    nodes.feed_inputs(white, {"Color": (1.0, 1.0, 1.0, 1.0)})
    camera = socket(nodes.node("ShaderNodeLightPath", hide=False).outputs, "Is Camera Ray")
    nodes.stage = 2
    shader = nodes.node("ShaderNodeMixShader", hide=False)
    nodes.feed_inputs(shader, {"Fac": camera, "Shader": socket(white.outputs, "BSDF"),
                               "Shader_001": socket(emission.outputs, "Emission")})
    nodes.stage = 3
    output = nodes.node("ShaderNodeOutputMaterial", hide=False)
    nodes.feed_inputs(output, {"Surface": socket(shader.outputs, "Shader")})
    return material


def has_preview(obj):
    """True when ``obj`` shows a preview (its original material slots are stored on it)."""
    return obj is not None and BACKUP_KEY in obj.keys()


def _slot_state(slot):
    """A slot's link and its object-level material (hidden while the link is 'DATA')."""
    link = slot.link
    slot.link = "OBJECT"
    state = {"link": link}
    if slot.material is not None:
        state["object_material"] = slot.material  # an ID property holds a user: the material survives saving
    slot.link = link
    return state


def _show_preview(obj, material):
    if not has_preview(obj):
        obj[BACKUP_KEY] = {"slots": [_slot_state(slot) for slot in obj.material_slots],
                           "added_slot": not obj.material_slots}
    if not obj.material_slots:
        obj.data.materials.append(None)
    # Object-level links leave the (possibly shared) object data untouched.
    for slot in obj.material_slots:
        slot.link = "OBJECT"
        slot.material = material


def _restore(obj):
    backup = obj[BACKUP_KEY]
    for slot, state in zip(obj.material_slots, backup["slots"]):
        slot.link = "OBJECT"
        slot.material = state.get("object_material")
        slot.link = state["link"]
    if backup["added_slot"] and obj.material_slots:
        obj.material_slots[-1].material = None  # the slot's link is OBJECT: release the preview material
        # The data had no material: clear(), since pop() leaves the objects their slot count (4.5 and 5.0).
        obj.data.materials.clear()
    del obj[BACKUP_KEY]


def apply_preview(objects, volume, volume_object_name, use_gradients=True, exposure=0.0, band_4=True):
    """Show ``volume``'s preview on ``objects`` (those that take materials); returns the preview material.

    Builds or rebuilds the node group in place. Each object's material slots are stored the first time,
    so ``remove_preview`` restores them exactly however often the preview is re-applied. ``band_4`` False
    previews bands 0-2 alone, at the cost of an order-2 preview (docs/preview.md, "Cost and structure").
    """
    tree = build_preview(volume, volume_object_name, preview_lmax(band_4))
    material = preview_material(volume_object_name, tree, use_gradients, exposure)
    for obj in objects:
        if obj.type in MATERIAL_OBJECT_TYPES:
            _show_preview(obj, material)
    return material


def remove_preview(objects):
    """Restore the material slots of the previewed ``objects``; returns how many were restored."""
    previewed = [obj for obj in objects if has_preview(obj)]
    for obj in previewed:
        _restore(obj)
    return len(previewed)


# --- Operators -------------------------------------------------------------------------------------


def preview_lmax(band_4):
    """The highest band a preview evaluates, with or without band 4."""
    return PREVIEW_LMAX if band_4 else 2


def _preview_targets(context):
    return [obj for obj in context.selected_objects if obj.type in MATERIAL_OBJECT_TYPES]


class SH_PROBES_OT_apply_preview(bpy.types.Operator):
    """Show the volume's interpolated probe lighting on the selected objects (their materials are kept)"""

    bl_idname = "sh_probes.apply_preview"
    bl_label = "Apply Preview"
    bl_options = {"REGISTER", "UNDO"}

    volume: StringProperty(
        name="Volume",
        description="Probe volume to preview; empty: the active volume, or the scene's only one",
    )
    use_gradients: BoolProperty(
        name="Use Gradients",
        description="Blend the probes' Taylor expansions (needs a bake with gradients); off: plain trilinear blend",
        default=True,
    )
    exposure: FloatProperty(name="Exposure", description="Preview brightness in stops", default=0.0,
                            soft_min=-10.0, soft_max=10.0)
    band_4: BoolProperty(
        name="Band 4",
        description="Evaluate SH band 4 of volumes of order 4 and above (with it the preview is the whole "
                    "irradiance up to order 5); off: bands 0-2 only, which renders faster",
        default=True,
    )

    @classmethod
    def poll(cls, context):
        if not poll_volume(cls, context, props.find_volume(context.scene, active=context.active_object),
                           need_bake=True):
            return False
        if not _preview_targets(context):
            cls.poll_message_set("Select the objects to preview (meshes, curves, surfaces, metaballs or text)")
            return False
        return True

    def execute(self, context):
        volume_object = props.find_volume(context.scene, self.volume, context.active_object)
        if volume_object is None:
            self.report({"ERROR"}, f"No SH probe volume named {self.volume!r} in this scene")
            return {"CANCELLED"}
        targets = _preview_targets(context)
        try:
            volume = props.stored_volume(volume_object)
            if volume is None:
                raise SHProbesError(f"the volume {volume_object.name!r} has no bake yet")
            apply_preview(targets, volume, volume_object.name, self.use_gradients, self.exposure, self.band_4)
        except SHProbesError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if omitted_bands(volume.lmax, preview_lmax(self.band_4)):
            shown = ", ".join(map(str, preview_bands(volume.lmax, preview_lmax(self.band_4))))
            self.report({"WARNING"}, f"The preview shows SH bands {shown} of this order-{volume.lmax} volume")
        self.report({"INFO"}, f"Previewing {volume_object.name} on {len(targets)} object(s)")
        return {"FINISHED"}


class SH_PROBES_OT_remove_preview(bpy.types.Operator):
    """Give the selected objects their own materials back"""

    bl_idname = "sh_probes.remove_preview"
    bl_label = "Remove Preview"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not poll_object_mode(cls, context):
            return False
        if not any(has_preview(obj) for obj in context.selected_objects):
            cls.poll_message_set("No selected object shows a probe preview")
            return False
        return True

    def execute(self, context):
        restored = remove_preview(context.selected_objects)
        self.report({"INFO"}, f"Restored the materials of {restored} object(s)")
        return {"FINISHED"}


classes = (SH_PROBES_OT_apply_preview, SH_PROBES_OT_remove_preview)
