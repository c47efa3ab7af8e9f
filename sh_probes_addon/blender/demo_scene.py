"""The built-in demo scene: a small furnished room, built in code, with an SH probe volume filling it.

``build_room(scene)`` adds to ``scene`` a closed room (walls of finite thickness) with a window in the
+X wall opening onto a sky world, a sun shining through the window onto the floor, a point lamp, an
emissive ceiling panel, a table and a shelf, diffuse white and coloured materials, three objects to
preview (a sphere on the table, a box and a cylinder on the floor) and a camera looking into the room.
It sets the scene's Cycles light paths to few bounces (enough for an all-diffuse room) and returns
``Room(volume, preview_objects, settings)``. The volume is an Empty of display type CUBE spanning
[-1, 1]^3 in its local frame, scaled to the room's interior; its probes sit at cell centres.
Used by ``make demo`` (commands/demo.py), the benchmarks and the tests; its building blocks
(materials, boxes, spheres) are ``scene_building``'s, its sky and sun (``demo_sky``, ``demo_sun``) light
the outdoor benchmark scene too.
"""

import math
from typing import NamedTuple

import bpy
import mathutils

from ..settings import BakeSettings
from . import props
from .compat import node_tree
from .scene_building import cylinder, diffuse_material, emission_material, mesh_object, slab, sphere

__all__ = ["Room", "ROOM_LOWER", "ROOM_UPPER", "WINDOW", "build_room", "demo_sky", "demo_sun"]

# The room's interior, in metres: x across (window in the +X wall), y in depth, z up.
ROOM_LOWER = (-2.0, -1.6, 0.0)
ROOM_UPPER = (2.0, 1.6, 2.4)
WALL = 0.1  # wall thickness
WINDOW = ((-0.7, 0.7), (0.9, 1.9))  # the +X wall's opening: y range, z range
SUN_DIRECTION = (0.62, 0.25, 0.74)  # towards the sun (the light arrives from here): through the window, onto the floor
WHITE = (0.8, 0.8, 0.8)


class Room(NamedTuple):
    """What ``build_room`` made: the probe volume Empty, the objects a preview is shown on, and the
    BakeSettings to bake the volume with (``bake_volume(scene, room.volume, room.settings)``)."""

    volume: bpy.types.Object
    preview_objects: list
    settings: BakeSettings


def build_room(scene, resolution=(6, 5, 4), samples=32, capture_resolution=12, lmax=2, gradient_mode="ANALYTIC",
               name="Demo Room"):
    """Build the demo room in ``scene`` (its world and camera are replaced); returns a Room.

    The bake settings (probe grid ``resolution``, capture ``samples`` and ``capture_resolution``, SH order
    ``lmax``, ``gradient_mode``) come back in the Room; smaller values give a cheaper bake for tests and
    benchmarks. When the add-on is registered the volume object carries them too.
    """
    settings = BakeSettings(resolution=tuple(resolution), lmax=lmax, samples=samples,
                            capture_resolution=capture_resolution, gradient_mode=gradient_mode)
    collection = bpy.data.collections.new(name)
    scene.collection.children.link(collection)
    demo_sky(scene)
    _light_paths(scene.cycles)

    white = diffuse_material("Demo White", WHITE)
    floor = diffuse_material("Demo Floor", (0.55, 0.42, 0.3))
    wood = diffuse_material("Demo Wood", (0.6, 0.25, 0.12))
    green = diffuse_material("Demo Green", (0.2, 0.5, 0.25))
    blue = diffuse_material("Demo Blue", (0.2, 0.3, 0.7))
    (x0, y0, z0), (x1, y1, z1) = ROOM_LOWER, ROOM_UPPER
    t = WALL
    slab(collection, "Floor", (x0 - t, y0 - t, z0 - t), (x1 + t, y1 + t, z0), floor)
    slab(collection, "Ceiling", (x0 - t, y0 - t, z1), (x1 + t, y1 + t, z1 + t), white)
    slab(collection, "Wall -X", (x0 - t, y0, z0), (x0, y1, z1), white)
    slab(collection, "Wall -Y", (x0, y0 - t, z0), (x1, y0, z1), blue)
    slab(collection, "Wall +Y", (x0, y1, z0), (x1, y1 + t, z1), white)
    (wy0, wy1), (wz0, wz1) = WINDOW
    # The +X wall in four pieces around the window's opening.
    slab(collection, "Wall +X below", (x1, y0, z0), (x1 + t, y1, wz0), white)
    slab(collection, "Wall +X above", (x1, y0, wz1), (x1 + t, y1, z1), white)
    slab(collection, "Wall +X left", (x1, y0, wz0), (x1 + t, wy0, wz1), white)
    slab(collection, "Wall +X right", (x1, wy1, wz0), (x1 + t, y1, wz1), white)

    # Furniture: a table (top and four legs) and a shelf against the +Y wall.
    slab(collection, "Table top", (-1.2, -0.5, 0.72), (0.0, 0.3, 0.78), wood)
    for number, (lx, ly) in enumerate(((-1.15, -0.45), (-0.05, -0.45), (-1.15, 0.25), (-0.05, 0.25))):
        slab(collection, f"Table leg {number}", (lx - 0.04, ly - 0.04, 0.0), (lx + 0.04, ly + 0.04, 0.72), wood)
    slab(collection, "Shelf", (-1.9, 1.15, 0.0), (-0.7, 1.6, 1.6), green)

    preview_objects = [
        sphere(collection, "Preview sphere", (-0.6, -0.1, 1.03), 0.25, white),
        slab(collection, "Preview box", (0.9, 0.7, 0.0), (1.4, 1.2, 0.5), white),
        cylinder(collection, "Preview cylinder", (0.9, -0.8, 0.0), 0.22, 0.9, white),
    ]

    _panel(collection, "Ceiling panel", (-0.6, -0.1, z1 - 0.01), (0.9, 0.45), strength=6.0)
    demo_sun(collection)
    _point_lamp(collection, (-1.3, 0.9, 1.9), power=60.0)
    _camera(scene, collection)
    volume = _volume(collection, settings, name + " Probes")
    bpy.context.view_layer.update()
    return Room(volume, preview_objects, settings)


# --- Helpers -----------------------------------------------------------------------------------------


def demo_sky(scene):
    """A sky world: a blue zenith fading to a pale horizon, and a dim ground below it."""
    world = bpy.data.worlds.new("Demo Sky")
    tree = node_tree(world)
    nodes, links = tree.nodes, tree.links
    background = next(node for node in nodes if node.type == 'BACKGROUND')
    coordinates = nodes.new("ShaderNodeTexCoord")
    height = nodes.new("ShaderNodeSeparateXYZ")
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.interpolation = 'LINEAR'
    elements = ramp.color_ramp.elements
    ground, horizon, zenith = elements[0], elements[1], elements.new(1.0)
    ground.position, ground.color = 0.45, (0.25, 0.22, 0.2, 1.0)
    horizon.position, horizon.color = 0.5, (0.9, 0.95, 1.0, 1.0)
    zenith.color = (0.3, 0.5, 1.0, 1.0)
    to_unit = nodes.new("ShaderNodeMapRange")  # z in [-1, 1] -> [0, 1]
    to_unit.inputs["From Min"].default_value = -1.0
    links.new(coordinates.outputs["Generated"], height.inputs["Vector"])
    links.new(height.outputs["Z"], to_unit.inputs["Value"])
    links.new(to_unit.outputs["Result"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], background.inputs["Color"])
    background.inputs["Strength"].default_value = 1.5
    scene.world = world


def _light_paths(cycles):
    """Few bounces: an all-diffuse room converges with them, and the bake and the references all honour them."""
    cycles.max_bounces = 4
    cycles.diffuse_bounces = 3
    cycles.glossy_bounces = 0
    cycles.transmission_bounces = 0
    cycles.volume_bounces = 0
    cycles.transparent_max_bounces = 2
    cycles.caustics_reflective = cycles.caustics_refractive = False


def _panel(collection, name, centre, size, strength):
    """An emissive rectangle facing down (-Z), seen by camera rays (the bake captures it as radiance)."""
    material = emission_material(name, (1.0, 0.9, 0.75), strength)
    half_x, half_y = size[0] / 2.0, size[1] / 2.0

    def build(bm):
        corners = [bm.verts.new(v) for v in ((-half_x, -half_y, 0.0), (-half_x, half_y, 0.0),
                                             (half_x, half_y, 0.0), (half_x, -half_y, 0.0))]
        bm.faces.new(corners)  # this winding gives the normal -Z

    return mesh_object(collection, name, build, centre, material)


def demo_sun(collection):
    light = bpy.data.lights.new("Demo Sun", 'SUN')
    light.energy = 3.0
    light.color = (1.0, 0.93, 0.8)
    light.angle = math.radians(1.0)
    obj = bpy.data.objects.new("Demo Sun", light)
    # A sun lamp shines along its local -Z: point local +Z at the sun.
    obj.rotation_euler = mathutils.Vector((0.0, 0.0, 1.0)).rotation_difference(
        mathutils.Vector(SUN_DIRECTION)).to_euler()
    obj.location = (4.0, 1.5, 4.0)
    collection.objects.link(obj)
    return obj


def _point_lamp(collection, location, power):
    light = bpy.data.lights.new("Demo Lamp", 'POINT')
    light.energy = power
    light.color = (1.0, 0.8, 0.55)
    light.shadow_soft_size = 0.1
    obj = bpy.data.objects.new("Demo Lamp", light)
    obj.location = location
    collection.objects.link(obj)
    return obj


def _camera(scene, collection):
    """A wide camera in the -Y, -X corner looking across the room towards the window and the table."""
    camera = bpy.data.objects.new("Demo Camera", bpy.data.cameras.new("Demo Camera"))
    camera.data.lens = 16.0
    camera.location = (-1.8, -1.5, 1.7)
    target = mathutils.Vector((0.2, 0.2, 0.7))
    camera.rotation_euler = (target - camera.location).to_track_quat('-Z', 'Y').to_euler()
    collection.objects.link(camera)
    scene.camera = camera
    return camera


def _volume(collection, settings, name):
    """The probe volume Empty: its [-1, 1]^3 box is the room's interior."""
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = 'CUBE'
    obj.empty_display_size = 1.0
    obj.location = [(a + b) / 2.0 for a, b in zip(ROOM_LOWER, ROOM_UPPER)]
    obj.scale = [(b - a) / 2.0 for a, b in zip(ROOM_LOWER, ROOM_UPPER)]
    collection.objects.link(obj)
    if hasattr(obj, "sh_probes"):  # the add-on is registered: the volume carries its settings
        obj.sh_probes.is_volume = True
        props.apply_settings_to_object(obj, settings)
    return obj
