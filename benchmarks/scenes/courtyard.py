"""Courtyard: a sunlit yard closed by four walls (a gateway in one) with a colonnade of pillars, under a
sky; the sun's shadows of walls and pillars cross the probe grid (issue 11's second scene, rebuilt)."""

import math

import bpy
import mathutils

from sh_probes_addon.blender.demo_scene import demo_sky, demo_sun
from sh_probes_addon.blender.scene_building import diffuse_material, slab, sphere
from sh_probes_addon.settings import BakeSettings

from . import BenchScene, add_volume

SUN_DIRECTION = (0.5, -0.35, 0.79)  # towards the sun: about 52 degrees up
HALF_X, HALF_Y, HEIGHT, WALL = 4.0, 3.0, 3.0, 0.25
GATE = (-0.8, 0.8)  # the -Y wall's opening along x
PILLARS_X = (-2.4, -0.8, 0.8, 2.4)  # along the +Y wall, 1 m in front of it
PILLAR_HALF, PILLAR_HEIGHT = 0.15, 2.6


def build(scene):
    collection = bpy.data.collections.new("Courtyard")
    scene.collection.children.link(collection)
    demo_sky(scene)
    ground = diffuse_material("Courtyard Ground", (0.5, 0.46, 0.4))
    stone = diffuse_material("Courtyard Stone", (0.75, 0.7, 0.62))
    ochre = diffuse_material("Courtyard Ochre", (0.8, 0.55, 0.3))
    slab(collection, "Ground", (-10.0, -10.0, -0.1), (10.0, 10.0, 0.0), ground)
    x, y, t = HALF_X, HALF_Y, WALL
    slab(collection, "Wall +Y", (-x - t, y, 0.0), (x + t, y + t, HEIGHT), ochre)
    slab(collection, "Wall -X", (-x - t, -y, 0.0), (-x, y, HEIGHT), stone)
    slab(collection, "Wall +X", (x, -y, 0.0), (x + t, y, HEIGHT), stone)
    slab(collection, "Wall -Y west", (-x - t, -y - t, 0.0), (GATE[0], -y, HEIGHT), stone)
    slab(collection, "Wall -Y east", (GATE[1], -y - t, 0.0), (x + t, -y, HEIGHT), stone)
    for number, px in enumerate(PILLARS_X):
        slab(collection, f"Pillar {number}", (px - PILLAR_HALF, y - 1.0 - PILLAR_HALF, 0.0),
              (px + PILLAR_HALF, y - 1.0 + PILLAR_HALF, PILLAR_HEIGHT), stone)

    sun = demo_sun(collection)
    sun.data.angle = math.radians(1.0)
    sun.rotation_euler = mathutils.Vector((0.0, 0.0, 1.0)).rotation_difference(
        mathutils.Vector(SUN_DIRECTION)).to_euler()

    volume = add_volume(collection, (0.0, 0.0, 1.4), (x - 0.1, y - 0.1, 1.35), "Courtyard Probes")
    settings = BakeSettings(resolution=(6, 6, 4))
    white = diffuse_material("Test White", (1.0, 1.0, 1.0))
    test_object = sphere(collection, "Test sphere", (-1.5, -1.0, 0.8), 0.3, white)
    return BenchScene("courtyard", volume, settings, test_object)
