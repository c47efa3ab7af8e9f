"""Exact restore of everything a bake touches, and a snapshot to prove it.

A bake changes the scene only through ``SceneChanges``: ``set`` records a property's value the first
time it is changed, ``adopt`` registers a datablock the bake created, and ``restore`` puts every
recorded value back (in the order they were first changed, so a dependent setting such as an image
format's colour depth is restored after the setting that resets it), removes the created datablocks
and Blender's "Render Result" when the bake brought it into being. ``restore`` never raises.

``snapshot`` is independent of that bookkeeping: a dict of every relevant RNA value (render, Cycles,
colour management, view layer, world, objects' visibility, selection, active object, frame, cameras,
layer collections) plus the names in every ``bpy.data`` collection. Equal snapshots before and after
a bake show that nothing was left behind.
"""

import bpy

RENDER_RESULT = "Render Result"

# bpy.data collections whose names the snapshot records.
DATA_COLLECTIONS = (
    "actions", "armatures", "brushes", "cameras", "collections", "curves", "fonts", "grease_pencils",
    "images", "lattices", "libraries", "lights", "lightprobes", "linestyles", "masks", "materials",
    "meshes", "metaballs", "movieclips", "node_groups", "objects", "paint_curves", "palettes",
    "particles", "pointclouds", "scenes", "screens", "sounds", "speakers", "texts", "textures",
    "volumes", "workspaces", "worlds",
)

OBJECT_FLAGS = (
    "visible_camera", "visible_diffuse", "visible_glossy", "visible_transmission", "visible_volume_scatter",
    "visible_shadow", "is_holdout", "is_shadow_catcher", "hide_render", "hide_viewport",
)


class SceneChanges:
    """Every change a bake makes, to be undone by ``restore``."""

    def __init__(self):
        self._recorded = {}  # (owner pointer, attribute) -> index into _changes
        self._changes = []  # (owner, attribute, old value)
        self._created = []  # (bpy.data collection, datablock)
        self._had_render_result = _render_result() is not None

    def remember(self, owner, *attributes):
        """Record the current values of ``attributes``, for settings that another setting changes as a
        side effect (Blender 5.0's media type resets the file format and colour depth)."""
        for attribute in attributes:
            key = (owner.as_pointer(), attribute)
            if key not in self._recorded:
                self._recorded[key] = len(self._changes)
                self._changes.append((owner, attribute, _value(getattr(owner, attribute))))

    def set(self, owner, attribute, value):
        """Set ``owner.attribute = value``, remembering the value it had before the bake first changed it."""
        self.remember(owner, attribute)
        setattr(owner, attribute, value)

    def original(self, owner, attribute):
        """The value ``owner.attribute`` had before the bake changed it (its current value if untouched)."""
        index = self._recorded.get((owner.as_pointer(), attribute))
        return getattr(owner, attribute) if index is None else self._changes[index][2]

    def adopt(self, collection, datablock):
        """Register ``datablock`` of ``bpy.data.<collection>`` for removal by ``restore``; returns it."""
        self._created.append((collection, datablock))
        return datablock

    def restore(self):
        """Undo every change and remove what the bake created; returns the problems met (never raises)."""
        problems = []
        for _attempt in range(2):  # a second pass fixes values a later restore reset as a side effect
            for owner, attribute, old in self._changes:
                try:
                    if _value(getattr(owner, attribute)) != old:
                        setattr(owner, attribute, old)
                except (AttributeError, ReferenceError, TypeError, ValueError, RuntimeError) as error:
                    if _attempt == 1:
                        problems.append(f"could not restore {attribute}: {error}")
        for collection, datablock in reversed(self._created):
            try:
                getattr(bpy.data, collection).remove(datablock)
            except (ReferenceError, RuntimeError):
                pass  # already gone (undo or the user removed it)
        render_result = _render_result()
        if render_result is not None and not self._had_render_result:
            bpy.data.images.remove(render_result)
        self._changes.clear()
        self._recorded.clear()
        self._created.clear()
        return problems


def _render_result():
    image = bpy.data.images.get(RENDER_RESULT)
    return image if image is not None and image.type == 'RENDER_RESULT' else None


def _value(value):
    """A comparable copy of an RNA value: arrays become tuples, IDs stay references."""
    if hasattr(value, "__len__") and not isinstance(value, (str, bpy.types.ID)):
        try:
            return tuple(value)
        except TypeError:
            return value
    return value


# Snapshot ----------------------------------------------------------------------------------------


def snapshot(scene, view_layer=None):
    """Everything a bake may touch, as a plain dict of comparable values (see the module docstring)."""
    view_layer = view_layer or scene.view_layers[0]
    state = {
        "scene": _struct(scene, depth=0),
        "render": _struct(scene.render),
        "cycles": _struct(scene.cycles),
        "view_settings": _struct(scene.view_settings),
        "display_settings": _struct(scene.display_settings),
        "frame": (scene.frame_current, scene.frame_subframe),
        "camera": _name(scene.camera),
        "world": _name(scene.world),
        "view_layers": {layer.name: _view_layer(layer) for layer in scene.view_layers},
        "active_object": _name(view_layer.objects.active),
        "selected": sorted(obj.name for obj in view_layer.objects if obj.select_get(view_layer=view_layer)),
        "objects": {
            obj.name: {flag: getattr(obj, flag) for flag in OBJECT_FLAGS}
            | {"matrix_world": tuple(tuple(row) for row in obj.matrix_world)}
            for obj in bpy.data.objects
        },
        "cameras": {camera.name: _struct(camera) for camera in bpy.data.cameras},
        "worlds": {
            world.name: {"cycles": _struct(world.cycles), "visibility": _struct(world.cycles_visibility)}
            for world in bpy.data.worlds
        },
        "data": {name: sorted(item.name for item in getattr(bpy.data, name)) for name in DATA_COLLECTIONS
                 if hasattr(bpy.data, name)},
    }
    if scene.world is not None:
        state["world_settings"] = _struct(scene.world)
    return state


def _view_layer(layer):
    collections = {}

    def visit(layer_collection):
        collections[layer_collection.name] = (
            layer_collection.exclude, layer_collection.holdout, layer_collection.indirect_only,
        )
        for child in layer_collection.children:
            visit(child)

    visit(layer.layer_collection)
    return {"settings": _struct(layer), "cycles": _struct(layer.cycles), "collections": collections}


def _name(datablock):
    return None if datablock is None else datablock.name


def _struct(struct, depth=1):
    """Every readable property of ``struct``: values, ID pointers by name, nested structs to ``depth``."""
    values = {}
    for prop in struct.bl_rna.properties:
        name = prop.identifier
        if name == "rna_type" or prop.type == 'COLLECTION':
            continue
        try:
            value = getattr(struct, name)
        except (AttributeError, RuntimeError):
            continue
        if prop.type == 'POINTER':
            if value is None or isinstance(value, bpy.types.ID):
                values[name] = _name(value)
            elif depth > 0:
                values[name] = _struct(value, depth - 1)
            continue
        values[name] = _value(value)
    return values
