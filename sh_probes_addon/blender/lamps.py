"""Blender lamps -> ``lamps.Lamp``, and shadow rays from probes to lamps against the evaluated depsgraph.

What counts as a lamp (docs/lamps.md): every light instance of the depsgraph (collection and geometry-node
instances included) that renders (object and instancer not ``hide_render``, in a render-visible collection)
and reaches diffuse surfaces (the object's ``visible_diffuse``), with non-zero strength. Area portals emit
nothing and are skipped. All four kinds (sun, point, spot, area) are supported; light node trees with
linked inputs (textures, IES) and area ``spread`` below 180 degrees are approximated, and each such lamp is
named in the optional ``notes`` list.

Shadow rays are cast against the same evaluated geometry ``scene.ray_cast`` sees, but through BVHs built
once (``Occluders``): up to a million triangles merged into one world-space tree, larger geometry in trees of
its own culled per ray by world boxes, so a ray costs about one Python call instead of ``scene.ray_cast``'s
per-object loop. Occluders are the render-visible geometry objects with ``visible_shadow`` on; every surface
is opaque (transparent and alpha-blended materials shadow fully).

A viewport depsgraph leaves out what is hidden only in viewports and evaluates modifiers with their
viewport settings, so both lamps and occluders are read inside ``render_evaluation``, which makes it hold
what Cycles renders for the time of the read.
"""

import contextlib
import math
import zlib

import bpy  # noqa: F401  (first: the wheel provides mathutils once bpy is imported)
import numpy as np
from mathutils.bvhtree import BVHTree

from ..lamps import Lamp, resolve_mode
from .compat import rendered_node_tree
from .scene_state import SceneChanges, ViewLayerHide

__all__ = ["collect_lamps", "lamp_visibility", "rays_per_point", "Occluders", "render_evaluation",
           "render_collections", "instance_renders", "uses_light_linking", "GEOMETRY_TYPES"]

GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}
# Triangles merged into one world-space BVH (its Python build lists cost ~250 bytes per triangle, briefly).
_MERGE_BUDGET = 1_000_000
# Shadow rays start this far along their direction and stop this far short of the lamp (metres),
# plus a relative part for scenes far from the origin, so surfaces a probe sits on do not shadow it.
_RAY_OFFSET = 1e-5
_RAY_OFFSET_RELATIVE = 1e-6


# Visibility of objects for the render -------------------------------------------------------------------


def render_collections(scene):
    """Pointers of the collections whose objects render: reachable from the scene's collection through
    collections without ``hide_render``."""
    visible, stack = set(), [scene.collection]
    while stack:
        collection = stack.pop()
        visible.add(collection.as_pointer())
        stack.extend(child for child in collection.children if not child.hide_render)
    return visible


def _object_renders(obj, collections):
    original = obj.original
    if original.hide_render:
        return False
    return any(collection.as_pointer() in collections for collection in original.users_collection)


def instance_renders(depsgraph, instance, collections):
    """Whether an object instance of the depsgraph appears in the render. A render depsgraph has already
    dropped everything hidden; a viewport one still holds ``hide_render`` objects, so check those."""
    if depsgraph.mode == "RENDER":
        return True
    if instance.is_instance:
        parent = instance.parent
        return parent is None or _object_renders(parent, collections)
    return _object_renders(instance.object, collections)


@contextlib.contextmanager
def render_evaluation(depsgraph):
    """While open, a viewport ``depsgraph`` holds what the render does: renderable objects and collections
    hidden only in viewports (``hide_viewport``, the view layer's eye icon) are shown, and modifiers take
    their render visibility and subdivision levels. Everything is put back, and the depsgraph updated, on
    exit. A render depsgraph is used as it is."""
    if depsgraph.mode == "RENDER":
        yield
        return
    changes = SceneChanges()
    try:
        _show_render_content(depsgraph.view_layer, changes)
        if changes.changed:
            depsgraph.update()
        yield
    finally:
        if changes.changed:
            changes.restore()
            depsgraph.update()


def _show_render_content(view_layer, changes):
    def visit(layer_collection):
        if layer_collection.exclude or layer_collection.collection.hide_render:
            return
        for owner in (layer_collection, layer_collection.collection):
            if owner.hide_viewport:
                _change(changes, owner, "hide_viewport", False)
        for child in layer_collection.children:
            visit(child)

    visit(view_layer.layer_collection)
    for obj in view_layer.objects:
        if not obj.hide_render and obj.hide_get(view_layer=view_layer):
            _change(changes, ViewLayerHide(obj, view_layer), "hidden", False)
    for obj in _objects_with_instances(view_layer.objects):
        if obj.hide_render:
            continue
        if obj.hide_viewport:
            _change(changes, obj, "hide_viewport", False)
        for modifier in obj.modifiers:
            if modifier.show_viewport != modifier.show_render:
                _change(changes, modifier, "show_viewport", modifier.show_render)
            if hasattr(modifier, "render_levels") and modifier.levels != modifier.render_levels:
                _change(changes, modifier, "levels", modifier.render_levels)


def _objects_with_instances(objects):
    """``objects`` and, recursively, the objects of the collections they instance (each once)."""
    found, stack = {}, list(objects)
    while stack:
        obj = stack.pop()
        if obj.as_pointer() in found:
            continue
        found[obj.as_pointer()] = obj
        if obj.instance_type == "COLLECTION" and obj.instance_collection is not None:
            stack.extend(obj.instance_collection.all_objects)
    return list(found.values())


def _change(changes, owner, attribute, value):
    try:
        changes.set(owner, attribute, value)
    except (AttributeError, TypeError, RuntimeError):
        pass  # linked data is read-only: it keeps its viewport state


# Lamps ----------------------------------------------------------------------------------------------------


def _node_tint(light):
    """(RGB factor, exact) from a light's node tree: the Emission node's colour times strength when its
    inputs are unlinked (exact), else (1, 1, 1) and False. No tree: (1, 1, 1), True."""
    tree = rendered_node_tree(light)
    if tree is None:
        return np.ones(3), True
    output = next((node for node in tree.nodes if node.type == "OUTPUT_LIGHT" and node.is_active_output), None)
    surface = output.inputs["Surface"] if output is not None else None
    if surface is None or not surface.is_linked:
        return np.zeros(3), True  # an output with nothing plugged in emits nothing
    emission = surface.links[0].from_node
    if emission.type != "EMISSION":
        return np.ones(3), False
    colour, strength = emission.inputs["Color"], emission.inputs["Strength"]
    if colour.is_linked or strength.is_linked:
        return np.ones(3), False
    return np.asarray(colour.default_value[:3], dtype=np.float64) * float(strength.default_value), True


def _lamp_from_light(name, light, matrix, lamp_mode):
    colour = np.asarray(light.color[:3], dtype=np.float64)
    if getattr(light, "use_temperature", False):
        colour = colour * np.asarray(light.temperature_color[:3], dtype=np.float64)
    tint, exact = _node_tint(light)
    common = dict(
        name=name,
        color=tuple(colour * tint),
        power=float(light.energy),
        matrix_world=np.array(matrix, dtype=np.float64),
        exposure=float(getattr(light, "exposure", 0.0)),
        normalize=bool(getattr(light, "normalize", True)),
        cast_shadow=bool(light.use_shadow),
        mode=resolve_mode(light.type, lamp_mode),
    )
    if light.type == "SUN":
        lamp = Lamp("SUN", angle=float(light.angle), **common)
    elif light.type in ("POINT", "SPOT"):
        extra = {}
        if light.type == "SPOT":
            extra = dict(spot_size=float(light.spot_size), spot_blend=float(light.spot_blend))
        lamp = Lamp(light.type, radius=float(light.shadow_soft_size),
                    soft_falloff=bool(getattr(light, "use_soft_falloff", True)), **extra, **common)
    else:
        lamp = Lamp("AREA", shape=light.shape, size=float(light.size), size_y=float(light.size_y),
                    spread=float(light.spread), **common)
    return lamp, exact


def collect_lamps(depsgraph, lamp_mode="AUTO", notes=None):
    """Every lamp of the evaluated ``depsgraph`` that lights diffuse surfaces in the render, as ``Lamp``
    objects with world matrices (instances included), in depsgraph order.

    ``lamp_mode`` 'AUTO' (``lamps.default_mode`` per kind), 'BAKED' or 'ON_THE_FLY' sets each lamp's mode.
    Lamps with zero strength, portals and lights with ``visible_diffuse`` off are skipped. ``notes``, if a
    list, receives one sentence per lamp skipped or approximated.
    """
    notes = notes if notes is not None else []
    collections = render_collections(depsgraph.scene)
    lamps, instance_counts = [], {}
    with render_evaluation(depsgraph):
        for instance in depsgraph.object_instances:
            obj = instance.object
            if obj.type != "LIGHT" or not instance_renders(depsgraph, instance, collections):
                continue
            light = obj.data
            name = obj.name
            if instance.is_instance:
                parent = instance.parent.name if instance.parent is not None else ""
                number = instance_counts.get((parent, name), 0)
                instance_counts[(parent, name)] = number + 1
                name = f"{parent}/{name}.{number}"
            if light.type not in ("SUN", "POINT", "SPOT", "AREA"):
                notes.append(f"lamp {name!r}: light type {light.type} is not supported, skipped")
                continue
            if light.type == "AREA" and light.cycles.is_portal:
                continue
            if not obj.visible_diffuse:
                notes.append(f"lamp {name!r} does not light diffuse surfaces (Ray Visibility), skipped")
                continue
            if uses_light_linking(obj):  # a probe is no object: neither in nor out of a receiver set
                notes.append(f"lamp {name!r} links its light or shadows to collections (Light Linking): the "
                             "probes receive it as every object would, shadowed by all geometry")
            lamp, exact = _lamp_from_light(name, light, instance.matrix_world, lamp_mode)
            if not exact:
                notes.append(f"lamp {name!r}: its node tree has linked inputs; its colour and strength are used alone")
            if lamp.kind == "AREA" and lamp.spread < math.pi - 1e-6:
                notes.append(f"lamp {name!r}: spread {math.degrees(lamp.spread):.0f} degrees is treated as 180")
            if not np.any(lamp.strength * lamp.emitter_scale()):
                continue
            lamps.append(lamp)
    return lamps


# Occluders ------------------------------------------------------------------------------------------------


class Occluders:
    """The render's shadow-casting geometry of an evaluated depsgraph, ready for shadow rays.

    Geometry with at most ``merge_budget`` triangles in all is merged, in world space, into one BVH, so a
    ray costs one Python call however many objects there are; what does not fit keeps one BVH per distinct
    evaluated geometry (``BVHTree.FromObject``, built in C), placed by each instance's matrix and culled
    per ray by its world box. Build once and reuse for every batch of probes.
    """

    def __init__(self, scene, depsgraph, merge_budget=_MERGE_BUDGET):
        collections = render_collections(scene)
        shapes, trees, pieces, merged = {}, {}, [], 0
        self.instances = []  # (tree, local_from_world (4, 4), box_min (3,), box_max (3,))
        with render_evaluation(depsgraph):
            for instance in depsgraph.object_instances:
                obj = instance.object
                if obj.type not in GEOMETRY_TYPES or not obj.visible_shadow:
                    continue
                if not instance_renders(depsgraph, instance, collections):
                    continue
                key = (obj.name, obj.data.as_pointer() if obj.data is not None else 0)
                if key not in shapes:
                    shapes[key] = _local_triangles(obj, small=merge_budget - merged)
                vertices, triangles, count = shapes[key]
                if count == 0:
                    continue
                matrix = np.array(instance.matrix_world, dtype=np.float64)
                if triangles is not None and merged + count <= merge_budget:
                    pieces.append((vertices @ matrix[:3, :3].T + matrix[:3, 3], triangles))
                    merged += count
                    continue
                if key not in trees:
                    trees[key] = BVHTree.FromObject(obj, depsgraph)
                corners = np.array([corner[:] for corner in obj.bound_box], dtype=np.float64) @ matrix[:3, :3].T
                corners += matrix[:3, 3]
                self.instances.append((trees[key], np.linalg.inv(matrix), corners.min(axis=0), corners.max(axis=0)))
        if pieces:
            offsets = np.cumsum([0] + [len(vertices) for vertices, _ in pieces[:-1]])
            vertices = np.concatenate([vertices for vertices, _ in pieces])
            triangles = np.concatenate([triangles + offset for (_, triangles), offset in zip(pieces, offsets)])
            tree = BVHTree.FromPolygons(list(_rows(vertices)), list(_rows(triangles)), all_triangles=True)
            self.instances.insert(0, (tree, np.eye(4), vertices.min(axis=0), vertices.max(axis=0)))
        if self.instances:
            self.bounds_min = np.min([item[2] for item in self.instances], axis=0)
            self.bounds_max = np.max([item[3] for item in self.instances], axis=0)
        else:
            self.bounds_min = self.bounds_max = np.zeros(3)

    def reach(self, points):
        """A ray length (N,) from each point that leaves the geometry's bounding box in any direction."""
        centre = 0.5 * (self.bounds_min + self.bounds_max)
        radius = 0.5 * np.linalg.norm(self.bounds_max - self.bounds_min)
        return np.linalg.norm(points - centre, axis=-1) + radius + 1.0

    def occluded(self, origins, directions, lengths):
        """(hit, leaving), each (R,) bool: whether each segment origin + t direction, 0 < t < length (unit
        directions), hits geometry, and whether it may leave a solid there: its first hit is a back face. Only
        one BVH knows which hit is first, so with several every hit counts as leaving."""
        hit = np.zeros(len(origins), dtype=bool)
        leaving = np.zeros(len(origins), dtype=bool)
        first_known = len(self.instances) == 1
        for tree, candidates, start, step, local_length in self._segments(origins, directions, lengths, hit):
            for index, o, d, t in zip(candidates.tolist(), _rows(start), _rows(step), local_length.tolist()):
                if t > 0.0:
                    location, normal, _, _ = tree.ray_cast(o, d, t)
                    if location is not None:
                        hit[index] = True
                        leaving[index] = not first_known or normal.dot(d) > 0.0
        return hit, leaving

    def first_hits(self, origins, directions, lengths):
        """Each segment's nearest hit, as in ``occluded``: (distances (R,) in metres, inf for a miss;
        backfacing (R,) bool, the hit surface facing away from the ray's origin)."""
        distances = np.full(len(origins), np.inf)
        backfacing = np.zeros(len(origins), dtype=bool)
        for tree, candidates, start, step, local_length in self._segments(origins, directions, lengths):
            world_length = lengths[candidates]
            for index, o, d, t, world in zip(candidates.tolist(), _rows(start), _rows(step),
                                             local_length.tolist(), world_length.tolist()):
                if t <= 0.0:
                    continue
                location, normal, _, distance = tree.ray_cast(o, d, t)
                # The local-frame ratio converts to metres; n . d keeps its sign through the instance's matrix.
                if location is not None and distance / t * world < distances[index]:
                    distances[index] = distance / t * world
                    backfacing[index] = normal.dot(d) > 0.0
        return distances, backfacing

    def _segments(self, origins, directions, lengths, done=None):
        """Per instance whose world box a segment crosses: (tree, segment numbers, local start points,
        local segment vectors, their local lengths); segments already ``done`` (bool (R,)) are skipped."""
        # Zero components become tiny ones, so the slab products stay finite (0 * inf would be NaN).
        inverse = 1.0 / np.where(np.abs(directions) < 1e-30, np.copysign(1e-30, directions), directions)
        for tree, local_from_world, box_min, box_max in self.instances:
            pending = np.arange(len(origins)) if done is None else np.flatnonzero(~done)
            if not len(pending):
                break
            # Slab test of the segments against the instance's world box.
            low = (box_min - origins[pending]) * inverse[pending]
            high = (box_max - origins[pending]) * inverse[pending]
            near = np.max(np.minimum(low, high), axis=1)
            far = np.min(np.maximum(low, high), axis=1)
            candidates = pending[(near <= far) & (far >= 0.0) & (near <= lengths[pending])]
            if not len(candidates):
                continue
            start = origins[candidates] @ local_from_world[:3, :3].T + local_from_world[:3, 3]
            tips = origins[candidates] + lengths[candidates, None] * directions[candidates]
            end = tips @ local_from_world[:3, :3].T + local_from_world[:3, 3]
            step = end - start
            yield tree, candidates, start, step, np.linalg.norm(step, axis=-1)


def uses_light_linking(obj):
    """Whether emitter ``obj`` links its light (receivers) or its shadows (blockers) to a collection."""
    linking = obj.light_linking
    return linking.receiver_collection is not None or linking.blocker_collection is not None


def _rows(array):
    """The rows of a 2-D ``array`` as tuples of Python numbers, for mathutils: ``tolist`` of the flat array
    regrouped, about 3x faster than the nested ``tolist`` (which cost more than the shadow rays it fed)."""
    array = np.asarray(array)
    values = iter(array.ravel().tolist())
    return zip(*[values] * array.shape[1])


def _local_triangles(obj, small):
    """(vertices (V, 3), triangles (T, 3), T) of an evaluated object's render geometry in its local frame,
    or (None, None, T) when T exceeds ``small`` (such geometry gets its own BVH instead)."""
    mesh = obj.to_mesh()
    try:
        count = len(mesh.loop_triangles) if mesh is not None else 0
        if mesh is None or count == 0 or count > small:
            return None, None, count
        vertices = np.empty(3 * len(mesh.vertices), dtype=np.float64)
        mesh.vertices.foreach_get("co", vertices)
        triangles = np.empty(3 * count, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", triangles)
        return vertices.reshape(-1, 3), triangles.reshape(-1, 3).astype(np.int64), count
    finally:
        obj.to_mesh_clear()


# Shadow rays ----------------------------------------------------------------------------------------------


def _mix(values):
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    values = values + np.uint64(0x9E3779B97F4A7C15)
    values = (values ^ (values >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    values = (values ^ (values >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return values ^ (values >> np.uint64(31))


def _shifts(seed, lamp_name, probe_ids):
    """(P, 2) uniform [0, 1) toroidal shifts, a pure function of (seed, lamp name, probe id)."""
    key = np.uint64((int(seed) & 0xFFFFFFFF) << 32 | zlib.crc32(lamp_name.encode("utf-8")))
    with np.errstate(over="ignore"):
        first = _mix(_mix(np.full(len(probe_ids), key, dtype=np.uint64)) ^ probe_ids.astype(np.uint64))
        second = _mix(first)
    return np.stack([first >> np.uint64(11), second >> np.uint64(11)], axis=-1).astype(np.float64) / 2.0**53


def _pattern(count):
    """(count, 2) Hammersley points: stratified in u, bit-reversed in v."""
    index = np.arange(count, dtype=np.uint64)
    reversed_bits = np.zeros(count, dtype=np.uint64)
    for bit in range(32):
        reversed_bits |= ((index >> np.uint64(bit)) & np.uint64(1)) << np.uint64(31 - bit)
    return np.stack([(np.arange(count) + 0.5) / count, reversed_bits.astype(np.float64) / 2.0**32], axis=-1)


def _frame(axis):
    """Two unit vectors (N, 3) completing unit ``axis`` (N, 3) to an orthonormal frame."""
    helper = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    first = np.cross(axis, helper)
    first /= np.linalg.norm(first, axis=-1, keepdims=True)
    return first, np.cross(axis, first)


def _lamp_rays(lamp, points, samples, reach):
    """Shadow rays (directions (P, S, 3), lengths (P, S)) from ``points`` (P, 3) across ``lamp``'s source;
    ``samples`` (P, S, 2) in [0, 1)^2 pick the spots, ``reach`` (P,) is the length of rays to a sun."""
    u, v = samples[..., 0], samples[..., 1]
    phi = 2.0 * np.pi * v
    if lamp.kind == "SUN":
        incident = -lamp.emission_direction
        one_minus_cos = u * 2.0 * math.sin(0.25 * lamp.angle) ** 2  # uniform over the cap's solid angle
        sin_theta = np.sqrt(np.maximum(one_minus_cos * (2.0 - one_minus_cos), 0.0))
        first, second = _frame(incident[None])
        directions = ((1.0 - one_minus_cos)[..., None] * incident + (sin_theta * np.cos(phi))[..., None] * first[0]
                      + (sin_theta * np.sin(phi))[..., None] * second[0])
        return directions, np.broadcast_to(reach[:, None], u.shape)
    if lamp.kind == "AREA":
        width, height = lamp.emitter_size
        if lamp.shape in ("DISK", "ELLIPSE"):
            radius = 0.5 * np.sqrt(u)
            local = np.stack([width * radius * np.cos(phi), height * radius * np.sin(phi)], axis=-1)
        else:
            local = np.stack([(u - 0.5) * width, (v - 0.5) * height], axis=-1)
        matrix = lamp.matrix
        targets = local[..., :1] * matrix[:3, 0] + local[..., 1:] * matrix[:3, 1] + matrix[:3, 3]
    else:
        centre = lamp.position
        offset = centre - points
        axis = offset / np.maximum(np.linalg.norm(offset, axis=-1, keepdims=True), 1e-300)
        first, second = _frame(axis)
        radius = lamp.radius * np.sqrt(u)  # uniform over the disc of radius r facing the point
        targets = (centre + (radius * np.cos(phi))[..., None] * first[:, None]
                   + (radius * np.sin(phi))[..., None] * second[:, None])
    offset = targets - points[:, None, :]
    lengths = np.linalg.norm(offset, axis=-1)
    return offset / np.maximum(lengths, 1e-300)[..., None], lengths


def _is_hard(lamp):
    """A source every shadow ray of a point would reach by the same path."""
    return (lamp.kind == "SUN" and lamp.angle == 0.0) or (lamp.kind in ("POINT", "SPOT") and lamp.radius == 0.0)


def rays_per_point(lamps, rays):
    """Shadow rays ``lamp_visibility`` casts from each point to ``lamps`` when asked for ``rays``: none to a
    lamp that casts no shadow, one to a hard source, ``rays`` across a soft one."""
    return sum(_lamp_rays_per_point(lamp, rays) for lamp in lamps)


def _lamp_rays_per_point(lamp, rays):
    return 0 if not lamp.cast_shadow else 1 if _is_hard(lamp) else int(rays)


def lamp_visibility(scene, depsgraph, lamps, points, rays, seed, probe_ids=None, occluders=None, leaving=False):
    """Fraction of unoccluded shadow rays from each point to each lamp: (n_lamps, P) float32; with
    ``leaving``, also whether some ray of the point may leave a solid (``Occluders.occluded``): (n_lamps, P) bool.

    ``points`` (P, 3) world positions; ``rays`` shadow rays per point across a soft source (a Hammersley
    set over the sun's cone, the disc of radius r facing the point, or the area lamp's surface), 1 for a
    hard source. The pattern of probe ``probe_ids[i]`` (default: its row) is a pure function of (seed, lamp
    name, probe id), so batches and machines agree. Lamps with ``cast_shadow`` off give 1. ``occluders``
    (an ``Occluders``) can be passed to reuse its BVHs across calls.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    probe_ids = np.arange(len(points)) if probe_ids is None else np.asarray(probe_ids, dtype=np.int64)
    if probe_ids.shape != (len(points),):
        raise ValueError(f"probe_ids must have one entry per point ({len(points)}), got shape {probe_ids.shape}")
    rays = int(rays)
    if rays < 1:
        raise ValueError(f"rays must be >= 1, got {rays}")
    visibility = np.ones((len(lamps), len(points)), dtype=np.float32)
    leaves_solid = np.zeros(visibility.shape, dtype=bool)
    result = (visibility, leaves_solid) if leaving else visibility  # filled in place below
    if not lamps or not len(points):
        return result
    occluders = occluders if occluders is not None else Occluders(scene, depsgraph)
    if not occluders.instances:
        return result
    reach = occluders.reach(points)
    for number, lamp in enumerate(lamps):
        count = _lamp_rays_per_point(lamp, rays)
        if count == 0:
            continue
        if _is_hard(lamp):
            samples = np.zeros((len(points), 1, 2))  # the centre (radius 0) or the sun's direction
        else:
            samples = (_pattern(count)[None] + _shifts(seed, lamp.name, probe_ids)[:, None]) % 1.0
        directions, lengths = _lamp_rays(lamp, points, samples, reach)
        offset = _RAY_OFFSET + _RAY_OFFSET_RELATIVE * np.max(np.abs(points), axis=-1)
        origins = points[:, None, :] + offset[:, None, None] * directions
        span = np.maximum(lengths - 2.0 * offset[:, None], 0.0)
        blocked, leaves = occluders.occluded(origins.reshape(-1, 3), directions.reshape(-1, 3), span.reshape(-1))
        visibility[number] = 1.0 - blocked.reshape(len(points), count).mean(axis=1)
        leaves_solid[number] = leaves.reshape(len(points), count).any(axis=1)
    return result
