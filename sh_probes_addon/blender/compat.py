"""What differs between the Blender versions the add-on supports (4.5 LTS, 5.0, 5.2 LTS and 5.3)."""

import bpy


def node_tree(datablock):
    """The node tree of a world, material or light, created where needed: Blender 5.0 always gives a new
    world or material a tree and 5.2 a new light, 4.5 only once ``use_nodes`` is set (which the newer
    versions deprecate, so it is not touched there)."""
    if datablock.node_tree is None:
        datablock.use_nodes = True
    return datablock.node_tree


def eevee_engine():
    """EEVEE's render engine identifier: BLENDER_EEVEE_NEXT in 4.5, BLENDER_EEVEE from 5.0."""
    items = bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items.keys()
    return "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in items else "BLENDER_EEVEE"


def rendered_node_tree(datablock):
    """The node tree a world, material or light renders with, or None. ``use_nodes`` is deprecated and
    stays True from 5.0 for worlds and materials and from 5.1 for lights (seen on 5.2 and 5.3): there the
    tree always renders; before, only with ``use_nodes`` on (4.5 renders a world's or material's plain
    colour otherwise)."""
    always_from = (5, 1, 0) if isinstance(datablock, bpy.types.Light) else (5, 0, 0)
    if bpy.app.version >= always_from:
        return datablock.node_tree
    return datablock.node_tree if datablock.use_nodes else None


def world_slot(scene, view_layer):
    """(owner, attribute) of the world a render of ``view_layer`` lights with: the layer's world override
    when it has one, else the scene's world."""
    if getattr(view_layer, "world_override", None) is not None:
        return view_layer, "world_override"
    return scene, "world"


def rendered_world(scene, view_layer):
    """The world in ``world_slot`` (or None)."""
    return getattr(*world_slot(scene, view_layer))
