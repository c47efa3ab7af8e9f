"""Sphere light: a bright emissive sphere next to a block over a dim ground, the gradient case.

The sphere is an emitting mesh, so probe rays capture it as radiance and its 1/d^2 falloff between
probes is what the SH gradients must carry; a point lamp would be evaluated exactly on the fly instead.
"""

import bpy

from sh_probes_addon.blender.compat import node_tree
from sh_probes_addon.blender.scene_building import diffuse_material, emission_material, slab, sphere
from sh_probes_addon.settings import BakeSettings

from . import BenchScene, add_volume

SPHERE_CENTRE = (0.0, 0.0, 0.9)
SPHERE_RADIUS = 0.2
SPHERE_RADIANCE = 30.0


def build(scene):
    collection = bpy.data.collections.new("Sphere Light")
    scene.collection.children.link(collection)
    world = bpy.data.worlds.new("Sphere Light Dim Sky")
    background = next(node for node in node_tree(world).nodes if node.type == 'BACKGROUND')
    background.inputs["Color"].default_value = (0.05, 0.06, 0.08, 1.0)
    scene.world = world

    slab(collection, "Ground", (-5.0, -5.0, -0.1), (5.0, 5.0, 0.0),
         diffuse_material("Sphere Light Ground", (0.5, 0.5, 0.5)))
    slab(collection, "Block", (0.5, -0.35, 0.0), (1.1, 0.35, 0.7),
         diffuse_material("Sphere Light Block", (0.8, 0.8, 0.8)))
    sphere(collection, "Sphere Light", SPHERE_CENTRE, SPHERE_RADIUS,
            emission_material("Sphere Light Emission", (1.0, 0.85, 0.7), SPHERE_RADIANCE))

    test_object = sphere(collection, "Test sphere", (-0.6, 0.45, 0.5), 0.25,
                         diffuse_material("Test White", (1.0, 1.0, 1.0)))
    volume = add_volume(collection, (0.3, 0.0, 0.8), (1.2, 1.0, 0.75), "Sphere Light Probes")
    settings = BakeSettings(resolution=(4, 4, 3), lmax=2, samples=32, capture_resolution=12)
    return BenchScene("sphere_light", volume, settings, test_object)
