"""Flat emissive meshes of the scene as analytic area lamps (docs/lamps.md, "Emissive meshes").

``collect_emissive_meshes`` finds the mesh objects that render, reach diffuse surfaces, are not
instanced, and whose evaluated geometry is a flat rectangle or regular disc (``emissive_meshes.emitter_shape``)
with one material that is a pure Emission shader of constant colour and strength; each becomes one or two
AREA lamps (``emissive_meshes.emitter_lamps``). The capture hides those objects from its camera rays as
holdouts (``capture_render``), so their direct light is the lamps' alone while their light on other
surfaces stays in the capture.
"""

import numpy as np

from .. import capture
from ..emissive_meshes import emitter_lamps, emitter_shape
from . import compat
from .lamps import instance_renders, render_collections, render_evaluation, uses_light_linking

__all__ = ["EmissiveMesh", "collect_emissive_meshes", "for_grid", "emission_radiance", "MAX_VERTICES"]

MAX_VERTICES = 1025  # larger meshes are not looked at (a disc of 1024 rim vertices and its centre at most)


class EmissiveMesh:
    """One converted mesh: the original ``object`` (hidden from capture camera rays) and its ``lamps``."""

    def __init__(self, obj, lamps):
        self.object = obj
        self.lamps = lamps


def emission_radiance(material):
    """(3,) radiance of ``material`` when Cycles renders it as a pure Emission shader with unlinked colour and
    strength (nothing on the output's Volume or Displacement); None otherwise."""
    tree = compat.rendered_node_tree(material) if material is not None else None
    if tree is None:
        return None
    output = tree.get_output_node('CYCLES')
    if output is None or any(output.inputs[name].is_linked for name in ("Volume", "Displacement")):
        return None
    surface = output.inputs["Surface"]
    if not surface.is_linked:
        return None
    emission = surface.links[0].from_node
    if emission.type != 'EMISSION' or emission.mute:
        return None
    colour, strength = emission.inputs["Color"], emission.inputs["Strength"]
    if colour.is_linked or strength.is_linked:
        return None
    radiance = np.asarray(colour.default_value[:3], dtype=np.float64) * float(strength.default_value)
    return radiance if np.all(radiance >= 0.0) and np.any(radiance > 0.0) else None


def _world_geometry(obj, matrix):
    """World vertices (M, 3), the faces' total world area and their summed area-weighted normal (3,) of the
    evaluated mesh object ``obj``."""
    mesh = obj.data
    local = np.empty(3 * len(mesh.vertices))
    mesh.vertices.foreach_get("co", local)
    homogeneous = np.concatenate([local.reshape(-1, 3), np.ones((len(mesh.vertices), 1))], axis=1)
    world = homogeneous @ np.asarray(matrix, dtype=np.float64)[:3].T
    area, normal = 0.0, np.zeros(3)
    for polygon in mesh.polygons:
        corners = world[list(polygon.vertices)]
        doubled = np.cross(corners, np.roll(corners, -1, axis=0)).sum(axis=0)  # Newell: twice the vector area
        area += 0.5 * float(np.linalg.norm(doubled))
        normal += 0.5 * doubled
    return world, area, normal


def _single_material(obj):
    mesh = obj.data
    slots = obj.material_slots
    if not slots or not len(mesh.polygons):
        return None
    indices = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("material_index", indices)
    materials = {slots[min(int(index), len(slots) - 1)].material for index in np.unique(indices)}
    return materials.pop() if len(materials) == 1 else None


def collect_emissive_meshes(depsgraph, probe_positions, lamp_mode="AUTO"):
    """Every flat emissive mesh of the evaluated ``depsgraph`` that can stand as area lamps, as EmissiveMesh
    objects (the lamps face ``probe_positions`` (n, 3)), in depsgraph order."""
    collections = render_collections(depsgraph.scene)
    found, instanced = [], set()
    with render_evaluation(depsgraph):
        for instance in depsgraph.object_instances:
            obj = instance.object
            if instance.is_instance:
                instanced.add(obj.original.as_pointer())
                continue
            if obj.type != 'MESH' or obj.original.library is not None or not instance_renders(
                    depsgraph, instance, collections):
                continue  # linked objects cannot be hidden from the capture
            if not obj.visible_diffuse or len(obj.data.vertices) > MAX_VERTICES:
                continue
            if uses_light_linking(obj):  # as a lamp it would light every probe: the capture keeps the links
                continue
            radiance = emission_radiance(_single_material(obj))
            if radiance is None:
                continue
            vertices, area, normal = _world_geometry(obj, instance.matrix_world)
            shape = emitter_shape(vertices, area, normal)
            if shape is None:
                continue
            lamps = emitter_lamps(shape, radiance, obj.name, probe_positions, lamp_mode)
            if lamps:
                found.append(EmissiveMesh(obj.original, lamps))
    return [mesh for mesh in found if mesh.object.as_pointer() not in instanced]


def for_grid(depsgraph, world_from_grid, settings):
    """``collect_emissive_meshes`` for a bake of ``settings`` (its grid, resolution and lamp mode) whose probes
    ``world_from_grid`` places: their lamps face the grid's probes."""
    resolution = settings.resolution
    every_probe = capture.grid_indices(resolution, np.arange(int(np.prod(resolution))))
    return collect_emissive_meshes(depsgraph, capture.grid_positions(world_from_grid, every_probe), settings.lamp_mode)
