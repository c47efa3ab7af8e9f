"""The bake sees what Cycles renders, in every form a real scene holds its objects.

One probe at the origin, a black world, a hard sun shining down (baked into the SH) and a point lamp of
radius 0 straight above (kept on the fly, so its visibility is stored), and a red emissive cube between
them, built in one of the forms of ``OCCLUDERS``. Independent truth:
- the cube renders: the capture sees red over the cube's solid angle (L00 red = Y00 * solid angle, from
  the exact rectangle formula) and both lamps are shadowed (L00 green exactly 0, point visibility 0);
- it does not render: no red at all (L00 red = L00 green) and the sun's L00 green = strength * Y00, point
  visibility 1; when it renders elsewhere (``ASIDE``), far from the lamps' rays, the lamps are unshadowed
  and the capture sees a little red, less than a tenth of the overhead cube's.
Lamps are checked the same way in the forms of ``LAMPS``. Paths with spaces and non-ASCII characters are
used for the library, the capture's temporary files, the scene file and the baked volume.
"""

import math
import os
import tempfile

import numpy as np
import pytest

pytestmark = pytest.mark.render

Y00 = 0.5 / math.sqrt(math.pi)
SUN_STRENGTH = 3.0
CUBE_HEIGHT = 2.0  # the occluding cube's centre, above the probe; its bottom face is at 1.5
CAPTURE_TOLERANCE = 0.25  # relative, on the capture's red L00 at 16 x 16 pixels and 8 samples
AWKWARD_DIRECTORY = os.path.join("dir with spaces", "ünïcødé")


def rectangle_solid_angle(x0, x1, y0, y1, height):
    """Exact solid angle of the rectangle [x0, x1] x [y0, y1] in the plane z = height, seen from the origin."""
    def corner(x, y):
        return math.atan2(x * y, height * math.sqrt(x * x + y * y + height * height))

    return corner(x1, y1) - corner(x0, y1) - corner(x1, y0) + corner(x0, y0)


ASIDE = "aside"
ONE_CUBE = rectangle_solid_angle(-0.5, 0.5, -0.5, 0.5, CUBE_HEIGHT - 0.5)
TWO_CUBES = rectangle_solid_angle(-0.5, 1.5, -0.5, 0.5, CUBE_HEIGHT - 0.5)  # the array: side faces hidden


def settings(lamp_mode="AUTO"):
    from sh_probes_addon.settings import BakeSettings

    return BakeSettings(resolution=(1, 1, 1), lmax=1, samples=8, capture_resolution=16, gradient_mode="NONE",
                        shadow_rays=1, dilation_radius=0, lamp_mode=lamp_mode)


def base_scene(bpy, with_lamps=True):
    from tests import scenes

    scene = bpy.context.scene
    scenes.world(scene)
    volume = scenes.volume(scene, scale=(0.25, 0.25, 0.25))
    lamps = {}
    if with_lamps:
        lamps["sun"] = add_lamp(bpy, scene.collection, "SUN", (0.0, 0.0, 5.0), energy=SUN_STRENGTH, angle=0.0)
        lamps["point"] = add_lamp(bpy, scene.collection, "POINT", (0.0, 0.0, 4.0), energy=100.0, shadow_soft_size=0.0)
    return scene, volume, lamps


def add_lamp(bpy, collection, kind, location, **values):
    light = bpy.data.lights.new(kind.lower(), kind)
    for name, value in values.items():
        setattr(light, name, value)
    obj = bpy.data.objects.new(kind.lower(), light)
    obj.location = location
    collection.objects.link(obj)
    return obj


def red():
    from tests import scenes

    return scenes.material("red", emission=(1.0, 0.0, 0.0))


def cube_mesh(bpy, name="cube"):
    """A closed unit cube about its origin, red."""
    mesh = bpy.data.meshes.new(name)
    h = 0.5
    mesh.from_pydata([(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)], [],
                     [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    mesh.materials.append(red())
    return mesh


def cube(bpy, collection, location=(0.0, 0.0, CUBE_HEIGHT), name="occluder"):
    obj = bpy.data.objects.new(name, cube_mesh(bpy, name))
    obj.location = location
    collection.objects.link(obj)
    return obj


def child_collection(bpy, scene, name):
    collection = bpy.data.collections.new(name)
    scene.collection.children.link(collection)
    return collection


def geometry_nodes(bpy, name, build):
    """A geometry node group Geometry -> build(nodes, links, input socket) -> Geometry."""
    group = bpy.data.node_groups.new(name, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    source = group.nodes.new("NodeGroupInput").outputs[0]
    group.links.new(build(group.nodes, group.links, source), group.nodes.new("NodeGroupOutput").inputs[0])
    return group


def translated(offset):
    def build(nodes, links, geometry):
        transform = nodes.new("GeometryNodeTransform")
        transform.inputs["Translation"].default_value = offset
        links.new(geometry, transform.inputs["Geometry"])
        return transform.outputs[0]

    return build


def library_cube(bpy, tmp_path, location=(0.0, 0.0, CUBE_HEIGHT)):
    """The cube written to a library .blend under an awkward path and linked back in (not yet in a scene)."""
    directory = tmp_path / AWKWARD_DIRECTORY
    directory.mkdir(parents=True, exist_ok=True)
    path = str(directory / "library ünï.blend")
    obj = bpy.data.objects.new("library cube", cube_mesh(bpy, "library cube"))
    obj.location = location
    bpy.data.libraries.write(path, {obj}, fake_user=True)
    mesh, material = obj.data, obj.data.materials[0]
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(mesh)
    bpy.data.materials.remove(material)
    with bpy.data.libraries.load(path, link=True) as (available, loaded):
        assert "library cube" in available.objects
        loaded.objects = ["library cube"]
    linked = loaded.objects[0]
    assert linked.library is not None and linked.library.filepath == path
    return linked


# Occluder forms: build(bpy, scene, tmp_path) and whether Cycles renders the cube, with its solid angle.


def local(bpy, scene, tmp_path):
    cube(bpy, scene.collection)


def linked(bpy, scene, tmp_path):
    scene.collection.objects.link(library_cube(bpy, tmp_path))


def library_override(bpy, scene, tmp_path):
    source = library_cube(bpy, tmp_path, location=(6.0, 0.0, CUBE_HEIGHT))  # the override moves it over the probe
    scene.collection.objects.link(source)
    override = source.override_create(remap_local_usages=True)
    override.location = (0.0, 0.0, CUBE_HEIGHT)
    assert override.override_library is not None and override.override_library.reference == source


def collection_instance(bpy, scene, tmp_path):
    props = bpy.data.collections.new("props")  # in no scene: only its instance renders
    cube(bpy, props, location=(0.0, 0.0, 0.0))
    instancer = bpy.data.objects.new("instancer", None)
    instancer.instance_type = "COLLECTION"
    instancer.instance_collection = props
    instancer.location = (0.0, 0.0, CUBE_HEIGHT)
    scene.collection.objects.link(instancer)


def geometry_nodes_instance(bpy, scene, tmp_path):
    material = red()

    def build(nodes, links, points):
        box = nodes.new("GeometryNodeMeshCube")
        box.inputs["Size"].default_value = (1.0, 1.0, 1.0)
        painted = nodes.new("GeometryNodeSetMaterial")
        painted.inputs["Material"].default_value = material
        links.new(box.outputs["Mesh"], painted.inputs["Geometry"])
        instances = nodes.new("GeometryNodeInstanceOnPoints")
        links.new(points, instances.inputs["Points"])
        links.new(painted.outputs[0], instances.inputs["Instance"])
        return instances.outputs[0]

    mesh = bpy.data.meshes.new("point")
    mesh.from_pydata([(0.0, 0.0, CUBE_HEIGHT)], [], [])  # a lone vertex renders nothing itself
    obj = bpy.data.objects.new("scatter", mesh)
    obj.modifiers.new("scatter", "NODES").node_group = geometry_nodes(bpy, "scatter", build)
    scene.collection.objects.link(obj)


def geometry_nodes_modifier(bpy, scene, tmp_path):
    obj = cube(bpy, scene.collection, location=(6.0, 0.0, CUBE_HEIGHT))
    obj.modifiers.new("move", "NODES").node_group = geometry_nodes(bpy, "move", translated((-6.0, 0.0, 0.0)))


def modifier_shown_in_render_only(bpy, scene, tmp_path):
    geometry_nodes_modifier(bpy, scene, tmp_path)
    bpy.data.objects["occluder"].modifiers["move"].show_viewport = False


def modifier_shown_in_viewport_only(bpy, scene, tmp_path):
    geometry_nodes_modifier(bpy, scene, tmp_path)
    bpy.data.objects["occluder"].modifiers["move"].show_render = False


def array_modifier(bpy, scene, tmp_path):
    obj = cube(bpy, scene.collection, location=(1.0, 0.0, CUBE_HEIGHT))
    array = obj.modifiers.new("array", "ARRAY")
    array.count = 2
    array.relative_offset_displace = (-1.0, 0.0, 0.0)  # the copy sits over the probe


def hidden_in_viewports(bpy, scene, tmp_path):
    cube(bpy, scene.collection).hide_viewport = True


def hidden_in_view_layer(bpy, scene, tmp_path):
    cube(bpy, scene.collection).hide_set(True)


def in_set_dressing(owner, flag):
    """The cube in a child collection "set dressing" whose collection or layer collection has ``flag`` on."""
    def build(bpy, scene, tmp_path):
        collection = child_collection(bpy, scene, "set dressing")
        cube(bpy, collection)
        layer_collection = bpy.context.view_layer.layer_collection.children["set dressing"]
        setattr(collection if owner == "collection" else layer_collection, flag, True)

    build.__name__ = f"in_{owner.replace(' ', '_')}_with_{flag}"
    return build


def hidden_from_render(bpy, scene, tmp_path):
    cube(bpy, scene.collection).hide_render = True


def instanced_by_hidden_instancer(bpy, scene, tmp_path):
    collection_instance(bpy, scene, tmp_path)
    bpy.data.objects["instancer"].hide_render = True


OCCLUDERS = {
    local: ONE_CUBE,
    linked: ONE_CUBE,
    library_override: ONE_CUBE,
    collection_instance: ONE_CUBE,
    geometry_nodes_instance: ONE_CUBE,
    geometry_nodes_modifier: ONE_CUBE,
    modifier_shown_in_render_only: ONE_CUBE,
    modifier_shown_in_viewport_only: ASIDE,  # the cube stays at x = 6
    array_modifier: TWO_CUBES,
    hidden_in_viewports: ONE_CUBE,
    hidden_in_view_layer: ONE_CUBE,
    in_set_dressing("collection", "hide_viewport"): ONE_CUBE,
    in_set_dressing("layer collection", "hide_viewport"): ONE_CUBE,
    hidden_from_render: None,
    in_set_dressing("collection", "hide_render"): None,
    in_set_dressing("layer collection", "exclude"): None,
    instanced_by_hidden_instancer: None,
}


def bake(bpy, scene, volume, lamp_mode="AUTO"):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume

    bpy.context.view_layer.update()
    before = scene_state.snapshot(scene)
    result = bake_volume(scene, volume, settings(lamp_mode))
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    return result


@pytest.mark.parametrize("build", list(OCCLUDERS), ids=lambda build: build.__name__)
def test_capture_and_shadow_rays_see_what_cycles_renders(blender, tmp_path, build):
    scene, volume, _ = base_scene(blender)
    build(blender, scene, tmp_path)
    result = bake(blender, scene, volume)
    l00 = result.volume.coefficients[0, 0, 0, 0].astype(np.float64)  # the capture alone: lamps are on the fly
    sun_visibility, point_visibility = result.volume.lamp_visibility[:, 0, 0, 0]
    assert [lamp["name"] for lamp in result.report["lamps"]] == ["sun", "point"]
    solid_angle = OCCLUDERS[build]
    assert abs(l00[1]) < 1e-6 and abs(l00[2]) < 1e-6  # the red cube is all the capture sees
    if solid_angle in (None, ASIDE):
        assert sun_visibility == point_visibility == 1.0
        assert 0.0 < l00[0] < 0.1 * Y00 * ONE_CUBE if solid_angle == ASIDE else abs(l00[0]) < 1e-6
    else:
        assert sun_visibility == point_visibility == 0.0
        assert l00[0] == pytest.approx(Y00 * solid_angle, rel=CAPTURE_TOLERANCE)


# Lamp forms: build(bpy, scene, tmp_path) returning whether the sun lights the probe.


def sun_in(bpy, collection):
    return add_lamp(bpy, collection, "SUN", (0.0, 0.0, 5.0), energy=SUN_STRENGTH, angle=0.0)


def lamp_hidden_in_viewports(bpy, scene, tmp_path):
    sun_in(bpy, scene.collection).hide_viewport = True


def lamp_hidden_in_view_layer(bpy, scene, tmp_path):
    sun_in(bpy, scene.collection).hide_set(True)


def lamp_in_collection_instance(bpy, scene, tmp_path):
    rig = bpy.data.collections.new("light rig")
    sun_in(bpy, rig)
    instancer = bpy.data.objects.new("rig instance", None)
    instancer.instance_type = "COLLECTION"
    instancer.instance_collection = rig
    scene.collection.objects.link(instancer)


def lamp_linked(bpy, scene, tmp_path):
    directory = tmp_path / AWKWARD_DIRECTORY
    directory.mkdir(parents=True, exist_ok=True)
    path = str(directory / "lights.blend")
    sun = sun_in(bpy, scene.collection)
    scene.collection.objects.unlink(sun)
    bpy.data.libraries.write(path, {sun}, fake_user=True)
    light = sun.data
    bpy.data.objects.remove(sun)
    bpy.data.lights.remove(light)
    with bpy.data.libraries.load(path, link=True) as (_, loaded):
        loaded.objects = ["sun"]
    scene.collection.objects.link(loaded.objects[0])


def lamp_hidden_from_render(bpy, scene, tmp_path):
    sun_in(bpy, scene.collection).hide_render = True


LAMPS = {
    lamp_hidden_in_viewports: True,
    lamp_hidden_in_view_layer: True,
    lamp_in_collection_instance: True,
    lamp_linked: True,
    lamp_hidden_from_render: False,
}


@pytest.mark.parametrize("build", list(LAMPS), ids=lambda build: build.__name__)
def test_lamps_light_the_probe_as_cycles_renders_them(blender, tmp_path, build):
    scene, volume, _ = base_scene(blender, with_lamps=False)
    build(blender, scene, tmp_path)
    result = bake(blender, scene, volume, lamp_mode="BAKED")
    expected = SUN_STRENGTH * Y00 if LAMPS[build] else 0.0
    assert result.volume.coefficients[0, 0, 0, 0, 1] == pytest.approx(expected, rel=1e-6, abs=1e-7)
    assert len(result.report["lamps"]) == int(LAMPS[build])


def test_shadow_geometry_is_read_in_render_form_and_the_scene_put_back(blender):
    """Occluders and lamps are read with render visibility, and the viewport state is restored after."""
    from sh_probes_addon.blender import lamps, scene_state

    scene, _, _ = base_scene(blender)
    hidden = cube(blender, scene.collection)
    hidden.hide_viewport = True
    local_hidden = cube(blender, scene.collection, location=(0.0, 0.0, -2.0), name="under")
    local_hidden.hide_set(True)
    blender.data.objects["sun"].hide_viewport = True
    moved = cube(blender, scene.collection, location=(6.0, 0.0, 0.0), name="moved")
    moved.modifiers.new("move", "NODES").node_group = geometry_nodes(blender, "move", translated((-6.0, 0.0, 0.0)))
    moved.modifiers["move"].show_viewport = False
    depsgraph = blender.context.evaluated_depsgraph_get()
    before = scene_state.snapshot(scene)
    assert {obj.name for obj in depsgraph.objects} == {"point", "moved", "probe volume"}  # the viewport's own view
    found = lamps.collect_lamps(depsgraph)
    occluders = lamps.Occluders(scene, depsgraph)
    assert sorted(lamp.name for lamp in found) == ["point", "sun"]
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    # Rays up, down and sideways through where the render puts each cube (the moved one at the origin).
    origins = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [6.0, 0.0, 1.0]])
    directions = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    assert occluders.occluded(origins, directions, np.full(4, 2.0))[0].tolist() == [True, True, True, False]
    assert {obj.name for obj in depsgraph.objects} == {"point", "moved", "probe volume"}


def test_awkward_paths_for_scene_capture_files_and_volume(blender, tmp_path, monkeypatch):
    """A .blend, the capture's temporary files and the baked volume under 'dir with spaces/ünïcødé'."""
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.volume import ProbeVolume

    directory = tmp_path / AWKWARD_DIRECTORY
    directory.mkdir(parents=True)
    scene, _, _ = base_scene(blender)
    linked(blender, scene, tmp_path)
    blend = str(directory / "scène à baker.blend")
    blender.ops.wm.save_as_mainfile(filepath=blend)
    blender.ops.wm.open_mainfile(filepath=blend)
    scratch = directory / "temp dir"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    scene = blender.context.scene
    result = bake_volume(scene, blender.data.objects["probe volume"], settings())
    assert os.listdir(scratch) == []  # the capture's files went there and were removed
    out = directory / "sortie ünï.exr"
    result.volume.save(out)
    assert ProbeVolume.load(out) == result.volume
    l00 = result.volume.coefficients[0, 0, 0, 0]
    assert abs(l00[1]) < 1e-6 and l00[0] == pytest.approx(Y00 * ONE_CUBE, rel=CAPTURE_TOLERANCE)
    assert sorted(os.listdir(directory)) == ["library ünï.blend", "scène à baker.blend", "sortie ünï.exr",
                                             "temp dir"]


def test_a_view_layer_with_a_long_name_bakes_and_keeps_its_name(blender):
    """Blender 4.5 cuts EXR channel names at 63 bytes, which a 63-character view layer name overflows."""
    from tests import scenes

    scene, volume, _ = base_scene(blender, with_lamps=False)
    scenes.world(scene, (0.5, 0.5, 0.5))
    name = "Layer ünïcødé " + "x" * 45
    blender.context.view_layer.name = name
    assert blender.context.view_layer.name == name and len(name.encode("utf-8")) == 63  # Blender's longest
    result = bake(blender, scene, volume)
    assert blender.context.view_layer.name == name
    np.testing.assert_allclose(result.volume.coefficients[0, 0, 0, 0], 0.5 * math.sqrt(4.0 * math.pi), rtol=1e-4)
