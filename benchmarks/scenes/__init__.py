"""The benchmark scenes, built in code: ``outdoor`` (sun and sky), ``room`` (window, sun, point lamp,
emissive panel) and ``sphere_light`` (an object next to a bright emissive sphere: the gradient case), and
``courtyard`` (sun and sky over walls and pillars; MORE_SCENES, not in the trade-off sweep's default set).

Each module's ``build(scene)`` fills an empty scene and returns a ``BenchScene``. ``free_points`` draws
held-out query points inside the volume's box that keep clear of every mesh (by world bounding box), so
ground truth never samples inside or on a surface.
"""

from typing import NamedTuple

import bpy
import mathutils
import numpy as np

from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.surface_error import random_normals  # noqa: F401  (re-exported for the benchmarks)

__all__ = ["BenchScene", "SCENES", "MORE_SCENES", "build", "clear_of_meshes", "free_points", "random_normals",
           "add_volume"]

SCENES = ("outdoor", "room", "sphere_light")
MORE_SCENES = ("courtyard",)  # built by name (bake_accuracy.py), not in the trade-off sweep's default set


class BenchScene(NamedTuple):
    """A built benchmark scene: the probe ``volume`` Empty, the default ``settings`` the sweep varies
    around, and ``test_object``: a white diffuse sphere in the volume, for rendered comparisons."""

    name: str
    volume: bpy.types.Object
    settings: BakeSettings
    test_object: bpy.types.Object


def build(name, scene):
    """Build the scene called ``name`` (one of SCENES) into ``scene``; returns its BenchScene."""
    if name not in SCENES + MORE_SCENES:
        raise ValueError(f"unknown benchmark scene {name!r}; choose from {', '.join(SCENES + MORE_SCENES)}")
    module = __import__(f"{__name__}.{name}", fromlist=["build"])
    result = module.build(scene)
    bpy.context.view_layer.update()
    return result


def add_volume(collection, centre, half_extents, name):
    """A probe volume Empty (display cube, size 1) whose box spans centre +- half_extents."""
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = 'CUBE'
    obj.empty_display_size = 1.0
    obj.location = centre
    obj.scale = half_extents
    collection.objects.link(obj)
    return obj


def mesh_boxes(scene):
    """World-space axis-aligned bounds (lower (M, 3), upper (M, 3)) of every mesh object in ``scene``."""
    lower, upper = [], []
    for obj in scene.objects:
        if obj.type != 'MESH':
            continue
        corners = np.array([tuple(obj.matrix_world @ mathutils.Vector(corner)) for corner in obj.bound_box])
        lower.append(corners.min(axis=0))
        upper.append(corners.max(axis=0))
    return np.array(lower).reshape(-1, 3), np.array(upper).reshape(-1, 3)


def clear_of_meshes(scene, points, margin=0.05):
    """(N,) bool: which world ``points`` (N, 3) lie at least ``margin`` metres outside every mesh's bounding box."""
    lower, upper = mesh_boxes(scene)
    points = np.asarray(points, dtype=np.float64)
    inside = np.all((points[:, None, :] > lower - margin) & (points[:, None, :] < upper + margin), axis=2)
    return ~np.any(inside, axis=1)


def free_points(scene, volume, count, rng, margin=0.05, inset=0.02):
    """``count`` uniform random world points (count, 3) inside ``volume``'s box shrunk by ``inset`` (a
    fraction of each half extent), each at least ``margin`` metres outside every mesh's bounding box."""
    matrix = np.asarray(volume.matrix_world, dtype=np.float64)
    size = volume.empty_display_size * (1.0 - inset)
    found = []
    for _ in range(1000):
        local = rng.uniform(-size, size, size=(4 * count, 3))
        points = local @ matrix[:3, :3].T + matrix[:3, 3]
        found.extend(points[clear_of_meshes(scene, points, margin)])
        if len(found) >= count:
            return np.array(found[:count])
    raise ValueError(f"could not place {count} free points in {volume.name!r}: the volume is nearly all solid")
