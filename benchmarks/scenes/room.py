"""Room: the add-on's demo room (sh_probes_addon.blender.demo_scene.build_room), lit through a window by
a sun and sky, plus a point lamp and an emissive ceiling panel."""

from sh_probes_addon.blender.demo_scene import build_room

from . import BenchScene


def build(scene):
    room = build_room(scene, resolution=(4, 4, 3), samples=32, capture_resolution=12, name="Bench Room")
    return BenchScene("room", room.volume, room.settings, room.preview_objects[0])
