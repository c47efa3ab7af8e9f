"""The demo room and ``python -m sh_probes_addon demo --quick``: a valid volume, a closed room whose
window lets the sun in, the picture written and the error numbers finite."""

import math
import re

import numpy as np
import pytest


def _ray_escapes(bpy, scene, origin, direction):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    return not scene.ray_cast(depsgraph, origin, direction)[0]


def test_room_volume_spans_the_interior_and_the_window_lets_the_sun_in(addon):
    bpy = addon
    from mathutils import Vector

    from sh_probes_addon.blender import demo_scene, props
    from sh_probes_addon.volume import local_from_grid

    scene = bpy.context.scene
    room = demo_scene.build_room(scene, resolution=(3, 2, 2), samples=8)
    volume = room.volume
    assert volume.type == 'EMPTY' and volume.empty_display_type == 'CUBE' and volume.empty_display_size == 1.0
    assert volume.sh_probes.is_volume
    assert props.bake_settings_from_object(volume) == room.settings
    assert room.settings.resolution == (3, 2, 2) and room.settings.samples == 8

    # The box's corners are the room's interior corners; the probes sit at the cell centres.
    matrix = np.asarray(volume.matrix_world)
    corners = matrix @ np.array([[-1.0, -1.0, -1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]).T
    np.testing.assert_allclose(corners[:3].T, [demo_scene.ROOM_LOWER, demo_scene.ROOM_UPPER], atol=1e-6)
    probe = matrix @ local_from_grid((3, 2, 2), 1.0) @ np.array([0.0, 0.0, 0.0, 1.0])
    lower, upper = np.array(demo_scene.ROOM_LOWER), np.array(demo_scene.ROOM_UPPER)
    np.testing.assert_allclose(probe[:3], lower + (upper - lower) / np.array([6.0, 4.0, 4.0]), atol=1e-6)

    assert {obj.data.type for obj in scene.objects if obj.type == 'LIGHT'} == {'SUN', 'POINT'}
    assert all(obj.type == 'MESH' and obj.name in scene.objects for obj in room.preview_objects)
    assert len(room.preview_objects) == 3
    for obj in room.preview_objects:  # inside the volume's box
        centre = np.mean([obj.matrix_world @ Vector(c) for c in obj.bound_box], axis=0)
        assert np.all(centre > lower) and np.all(centre < upper)

    # A closed room: from its middle every axis direction hits a wall, except +X at the window's height.
    middle = tuple((lower + upper) / 2.0)
    escapes = {axis: _ray_escapes(bpy, scene, middle, axis) for axis in
               ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))}
    assert escapes == {axis: axis == (1, 0, 0) for axis in escapes}
    # The sun reaches the floor through the window: from the window's middle back along the sunlight.
    (y0, y1), (z0, z1) = demo_scene.WINDOW
    window = np.array([upper[0], (y0 + y1) / 2.0, (z0 + z1) / 2.0])
    sun = np.array(demo_scene.SUN_DIRECTION) / np.linalg.norm(demo_scene.SUN_DIRECTION)
    floor_spot = window - sun * (window[2] / sun[2])
    assert np.all(floor_spot[:2] > lower[:2]) and np.all(floor_spot[:2] < upper[:2])
    assert _ray_escapes(bpy, scene, tuple(floor_spot + (0.0, 0.0, 1e-3)), tuple(sun))
    sun_object = next(obj for obj in scene.objects if obj.type == 'LIGHT' and obj.data.type == 'SUN')
    towards_sun = np.asarray(sun_object.matrix_world)[:3, 2]  # a sun shines along its local -Z
    np.testing.assert_allclose(towards_sun, sun, atol=1e-6)


NUMBER = r"(-?[0-9.]+(?:e-?\d+)?|nan|inf)"


@pytest.mark.render
@pytest.mark.slow
def test_quick_demo_writes_the_picture_and_finite_errors(blender, tmp_path, capsys):
    from sh_probes_addon import cli
    from sh_probes_addon.commands import demo
    from sh_probes_addon.volume import ProbeVolume

    assert cli.main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out

    volume = ProbeVolume.load(str(tmp_path / "demo_volume.exr"))
    assert volume.resolution == demo.QUICK["resolution"] and volume.gradients is not None
    assert np.all(np.isfinite(volume.coefficients)) and volume.coefficients[..., 0, :].min() > 0.0

    picture = blender.data.images.load(str(tmp_path / "demo_preview.png"))
    width, height = demo.QUICK["width"], demo.QUICK["height"]
    assert tuple(picture.size) == (2 * width, 2 * height)
    pixels = np.array(picture.pixels[:]).reshape(2 * height, 2 * width, 4)[::-1, :, :3]  # rows top to bottom
    reference, heat = pixels[:height, :width], pixels[height:, width:]
    assert reference.mean() > 0.05  # the room is lit and exposed
    assert not np.allclose(reference, heat, atol=0.02)

    for label in ("preview with gradients", "preview without gradients", "reference noise floor"):
        match = re.search(rf"demo: {label} +vs reference: relative error median {NUMBER}, p90 {NUMBER}", out)
        assert match, (label, out)
        median, p90 = (float(value) for value in match.groups())
        assert math.isfinite(median) and math.isfinite(p90) and 0.0 <= median <= p90, (label, median, p90)
    previewed = int(re.search(r"(\d+) previewed pixels", out).group(1))
    assert previewed > 0
