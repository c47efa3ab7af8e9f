"""Outdoor: a sun and a sky over a ground slab, with a wall and a block casting shadows and bouncing light.

The sun (3 W/m^2, 2 degrees wide) is a BAKED lamp, so it enters the probes' SH as a near-Dirac: the
scene that shows SH order's ringing and what windowing buys.
"""

import math

import bpy
import mathutils

from sh_probes_addon.blender.demo_scene import demo_sky, demo_sun
from sh_probes_addon.blender.scene_building import diffuse_material, slab, sphere
from sh_probes_addon.settings import BakeSettings

from . import BenchScene, add_volume

SUN_DIRECTION = (-0.45, 0.35, 0.82)  # towards the sun: light arrives from here


def build(scene):
    collection = bpy.data.collections.new("Outdoor")
    scene.collection.children.link(collection)
    demo_sky(scene)
    ground = diffuse_material("Outdoor Ground", (0.45, 0.42, 0.38))
    stone = diffuse_material("Outdoor Stone", (0.75, 0.7, 0.6))
    red = diffuse_material("Outdoor Red", (0.7, 0.2, 0.15))
    slab(collection, "Ground", (-10.0, -10.0, -0.1), (10.0, 10.0, 0.0), ground)
    slab(collection, "Wall", (-2.4, -2.5, 0.0), (-2.1, 2.5, 2.6), stone)
    slab(collection, "Block", (0.6, 0.4, 0.0), (1.6, 1.4, 1.0), red)

    sun = demo_sun(collection)  # the demo's sun, turned to this scene's sky and widened
    sun.data.angle = math.radians(2.0)
    sun.rotation_euler = mathutils.Vector((0.0, 0.0, 1.0)).rotation_difference(
        mathutils.Vector(SUN_DIRECTION)).to_euler()

    test_object = sphere(collection, "Test sphere", (-0.6, -0.8, 0.9), 0.35,
                         diffuse_material("Test White", (1.0, 1.0, 1.0)))
    volume = add_volume(collection, (0.0, 0.0, 1.25), (2.5, 2.5, 1.2), "Outdoor Probes")
    settings = BakeSettings(resolution=(4, 4, 3), lmax=2, samples=32, capture_resolution=12)
    return BenchScene("outdoor", volume, settings, test_object)
