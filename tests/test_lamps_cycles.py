"""Lamps in Blender: extraction (``collect_lamps``), shadow rays (``lamp_visibility``) and units against Cycles.

Calibration: the irradiance a white diffuse plane at p facing n renders (pixel * pi) versus
``Lamp.exact_irradiance`` for the lamp ``collect_lamps`` extracts from the same scene. Each render test
renders a few small planes in one orthographic image (camera looking down -Z, direct light only, box filter
of one pixel) and compares the mean of a 4 x 4 pixel block per plane with the mean of the exact irradiance
at those pixels' points on the plane. Planes tilt up to 60 degrees: a Lambertian plane's pixel
value does not depend on the view direction.
"""

import math
import os

import numpy as np
import pytest

WIDTH, HEIGHT = 96, 16
SPACING = 12  # pixels between plane centres
TOLERANCE = 0.02


def configure_cycles(scene, samples):
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.max_bounces = 0  # direct light only
    cycles.pixel_filter_type = "BOX"
    cycles.filter_width = 1.0
    cycles.seed = 1
    scene.render.resolution_x, scene.render.resolution_y = WIDTH, HEIGHT
    scene.render.resolution_percentage = 100
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"


def white_material(bpy):
    material = bpy.data.materials.new("white")
    if material.node_tree is None:
        material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    diffuse.inputs["Roughness"].default_value = 0.0
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(diffuse.outputs[0], output.inputs["Surface"])
    return material


def add_plane(bpy, center, normal, size, material, name="plane"):
    from mathutils import Vector

    mesh = bpy.data.meshes.new(name)
    half = 0.5 * size
    mesh.from_pydata([(-half, -half, 0), (half, -half, 0), (half, half, 0), (-half, half, 0)], [], [(0, 1, 2, 3)])
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = center
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = Vector((0.0, 0.0, 1.0)).rotation_difference(Vector(normal))
    bpy.context.scene.collection.objects.link(obj)
    return obj


def add_light(bpy, kind, location=(0, 0, 0), rotation=(0, 0, 0), scale=(1, 1, 1), **settings):
    data = bpy.data.lights.new(kind.lower(), kind)
    for key, value in settings.items():
        setattr(data, key, value)
    obj = bpy.data.objects.new(kind.lower(), data)
    obj.location, obj.rotation_euler, obj.scale = location, rotation, scale
    bpy.context.scene.collection.objects.link(obj)
    return obj


def plane_scene(bpy, pixel, planes):
    """A camera over a row of planes. ``planes``: (slot, z, normal) with slot -3..3 along x; ``pixel`` the
    pixel size (m). Returns, per plane, the (16, 3) points under its 4 x 4 pixel block and the block's slices."""
    scene = bpy.context.scene
    camera = bpy.data.cameras.new("camera")
    camera.type = "ORTHO"
    camera.ortho_scale = WIDTH * pixel
    camera.clip_end = 1000.0
    camera_object = bpy.data.objects.new("camera", camera)
    camera_object.location = (0.0, 0.0, 50.0)
    scene.collection.objects.link(camera_object)
    scene.camera = camera_object
    material = white_material(bpy)
    blocks = []
    offsets = (np.arange(4) - 1.5) * pixel
    for slot, z, normal in planes:
        normal = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
        center = np.array([slot * SPACING * pixel, 0.0, z])
        add_plane(bpy, center, normal, 8 * pixel / normal[2], material)
        x, y = np.meshgrid(center[0] + offsets, offsets[::-1])  # image rows run from +y down
        heights = z - (normal[0] * (x - center[0]) + normal[1] * y) / normal[2]
        points = np.stack([x, y, heights], axis=-1).reshape(-1, 3)
        column = WIDTH // 2 + slot * SPACING - 2
        blocks.append((points, normal, (slice(HEIGHT // 2 - 2, HEIGHT // 2 + 2), slice(column, column + 4))))
    return blocks


def render(bpy, tmp_path, name):
    import OpenEXR

    scene = bpy.context.scene
    scene.render.filepath = os.path.join(str(tmp_path), f"{name}.exr")
    bpy.ops.render.render(write_still=True)
    return np.array(OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels)[..., :3]


def measure(bpy, tmp_path, name, blocks, samples=64):
    """Rendered and exact irradiance per plane (n_planes, 3) and the pixel noise of each block's mean."""
    from sh_probes_addon.blender.lamps import collect_lamps

    configure_cycles(bpy.context.scene, samples)
    image = render(bpy, tmp_path, name)
    (lamp,) = collect_lamps(bpy.context.evaluated_depsgraph_get())
    rendered, exact, noise = [], [], []
    for points, normal, (rows, columns) in blocks:
        block = math.pi * image[rows, columns].reshape(-1, 3)
        truth = lamp.exact_irradiance(points, np.tile(normal, (len(points), 1)))
        rendered.append(block.mean(axis=0))
        exact.append(truth.mean(axis=0))
        noise.append(np.max(np.std(block - truth, axis=0)) / math.sqrt(len(block)))  # standard error of the mean
    return np.array(rendered), np.array(exact), np.array(noise), lamp


def assert_calibrated(rendered, exact, noise, floor):
    """Within TOLERANCE of the exact value (lit planes), or below ``floor`` where the lamp gives nothing."""
    for got, want, sigma in zip(rendered, exact, noise):
        if want[0] > floor:
            np.testing.assert_allclose(got, want, rtol=TOLERANCE)
            assert sigma < 0.25 * TOLERANCE * want[0]  # the render itself is precise enough to judge
        else:
            assert np.all(np.abs(got) <= floor)


TILTS = [(0, 0, 1), (0.5, 0, 1), (-0.8, 0.3, 1), (0, 1.2, 1), (1.7, 0, 1)]


@pytest.mark.render
def test_sun_strength_is_irradiance_and_a_roof_shadows_it(blender, tmp_path):
    from mathutils import Euler, Vector

    from sh_probes_addon.blender.lamps import lamp_visibility

    rotation = (math.radians(35), 0, math.radians(20))
    add_light(blender, "SUN", rotation=rotation, energy=2.5, color=(1.0, 0.8, 0.5), angle=math.radians(0.5))
    planes = [(slot - 2, 0.0, TILTS[slot]) for slot in range(5)] + [(3, 0.0, (0, 0, 1))]
    blocks = plane_scene(blender, 0.02, planes)
    # A roof 10 cm over the last plane, towards the sun, invisible to the camera: it still casts Cycles' shadow.
    incident = np.array(Euler(rotation).to_matrix() @ Vector((0, 0, 1)))
    roof_centre = blocks[5][0].mean(axis=0) + 0.1 * incident / incident[2]
    roof = add_plane(blender, roof_centre, (0, 0, 1), 0.16, blender.data.materials["white"], "roof")
    roof.visible_camera = False
    rendered, exact, noise, lamp = measure(blender, tmp_path, "sun", blocks)
    assert_calibrated(rendered[:5], exact[:5], noise[:5], floor=1e-3)
    assert exact[0, 0] == pytest.approx(2.5 * math.cos(math.radians(35)), rel=1e-4)
    depsgraph = blender.context.evaluated_depsgraph_get()
    centres = np.array([points.mean(axis=0) for points, _, _ in blocks])
    visibility = lamp_visibility(blender.context.scene, depsgraph, [lamp], centres, 4, seed=0)[0]
    np.testing.assert_array_equal(visibility, [1, 1, 1, 1, 1, 0])
    assert np.all(rendered[5] < 1e-3 * exact[5, 0])  # the roofed plane: no direct light, as visibility says


@pytest.mark.render
def test_wide_sun_disc_is_normalised_to_its_strength(blender, tmp_path):
    add_light(blender, "SUN", rotation=(math.radians(50), 0, 0), energy=1.0, angle=math.radians(60))
    blocks = plane_scene(blender, 0.02, [(slot - 2, 0.0, TILTS[slot]) for slot in range(5)])
    rendered, exact, noise, _ = measure(blender, tmp_path, "wide_sun", blocks, samples=128)
    assert_calibrated(rendered, exact, noise, floor=1e-3)


@pytest.mark.render
@pytest.mark.parametrize("soft_falloff", [True, False])
def test_point_power_and_radius(blender, tmp_path, soft_falloff):
    add_light(blender, "POINT", location=(0.05, 0.1, 0.6), energy=40.0, shadow_soft_size=0.25,
              use_soft_falloff=soft_falloff)
    blocks = plane_scene(blender, 0.02, [(slot - 2, 0.0, TILTS[slot]) for slot in range(5)])
    rendered, exact, noise, lamp = measure(blender, tmp_path, f"point_{soft_falloff}", blocks, samples=128)
    assert lamp.soft_falloff == soft_falloff
    assert_calibrated(rendered, exact, noise, floor=1e-3)


@pytest.mark.render
def test_spot_cone_blend_and_scale(blender, tmp_path):
    add_light(blender, "SPOT", location=(0.0, 0.0, 1.0), rotation=(0.0, math.radians(10), 0.0), scale=(1.4, 1.0, 1.0),
              energy=200.0, shadow_soft_size=0.01, spot_size=math.radians(50), spot_blend=0.6)
    slots = [(slot - 3, 0.0, (0, 0, 1)) for slot in range(7)]
    blocks = plane_scene(blender, 0.03, slots)
    rendered, exact, noise, lamp = measure(blender, tmp_path, "spot", blocks, samples=128)
    factors = lamp.spot_attenuation(np.array([points.mean(axis=0) for points, _, _ in blocks]))
    assert np.any((factors > 0.1) & (factors < 0.9)) and np.any(factors == 0.0)  # blend and outside covered
    assert_calibrated(rendered, exact, noise, floor=2e-3 * exact.max())


@pytest.mark.render
@pytest.mark.parametrize("shape", ["RECTANGLE", "ELLIPSE"])
def test_area_power_shape_and_one_sidedness(blender, tmp_path, shape):
    add_light(blender, "AREA", location=(0.1, 0.0, 0.5), rotation=(math.radians(20), math.radians(-15), 0.3),
              scale=(1.2, 1.0, 1.0), energy=30.0, shape=shape, size=0.6, size_y=0.3)
    blocks = plane_scene(blender, 0.02, [(slot - 2, 0.0, TILTS[slot]) for slot in range(5)])
    rendered, exact, noise, _ = measure(blender, tmp_path, f"area_{shape}", blocks, samples=128)
    assert_calibrated(rendered, exact, noise, floor=1e-3)


@pytest.mark.render
def test_exposure_temperature_normalize_and_light_nodes(blender, tmp_path):
    light = add_light(blender, "AREA", location=(0.0, 0.0, 0.6), energy=2.0, size=0.4, exposure=1.5,
                      normalize=False, use_temperature=True, temperature=3500.0, color=(0.9, 1.0, 0.8)).data
    from sh_probes_addon.blender.compat import node_tree

    emission = next(node for node in node_tree(light).nodes if node.type == "EMISSION")
    emission.inputs["Color"].default_value = (1.0, 0.6, 0.3, 1.0)
    emission.inputs["Strength"].default_value = 0.7
    blocks = plane_scene(blender, 0.02, [(slot - 2, 0.0, TILTS[slot]) for slot in range(5)])
    rendered, exact, noise, lamp = measure(blender, tmp_path, "area_settings", blocks, samples=128)
    assert_calibrated(rendered, exact, noise, floor=1e-3)
    assert exact[0, 0] > 2.0 * exact[0, 2]  # a warm tint, from the temperature and the node colour


# Extraction and shadow rays (no render) ---------------------------------------------------------------------


def test_collect_lamps_keeps_what_lights_diffuse_surfaces_in_the_render(blender):
    from sh_probes_addon.blender.lamps import collect_lamps

    scene = blender.context.scene
    add_light(blender, "SUN", energy=2.0)
    add_light(blender, "POINT", energy=10.0).hide_render = True
    add_light(blender, "POINT", energy=0.0)
    add_light(blender, "AREA", energy=10.0).data.cycles.is_portal = True
    add_light(blender, "SPOT", energy=10.0).visible_diffuse = False
    hidden = blender.data.collections.new("hidden")
    hidden.hide_render = True
    scene.collection.children.link(hidden)
    inside = add_light(blender, "POINT", energy=10.0)
    scene.collection.objects.unlink(inside)
    hidden.objects.link(inside)
    # A collection that is only instanced, twice, by empties.
    source = blender.data.collections.new("source")
    instanced = add_light(blender, "POINT", location=(0.0, 0.0, 1.0), energy=5.0, shadow_soft_size=0.2)
    scene.collection.objects.unlink(instanced)
    source.objects.link(instanced)
    for x in (1.0, -3.0):
        empty = blender.data.objects.new(f"instancer{x}", None)
        empty.instance_type, empty.instance_collection, empty.location = "COLLECTION", source, (x, 0.0, 0.0)
        scene.collection.objects.link(empty)
    notes = []
    lamps = collect_lamps(blender.context.evaluated_depsgraph_get(), notes=notes)
    assert sorted(lamp.kind for lamp in lamps) == ["POINT", "POINT", "SUN"]
    points = sorted((lamp for lamp in lamps if lamp.kind == "POINT"), key=lambda lamp: lamp.position[0])
    np.testing.assert_allclose([lamp.position for lamp in points], [[-3.0, 0.0, 1.0], [1.0, 0.0, 1.0]], atol=1e-6)
    assert len({lamp.name for lamp in lamps}) == 3 and points[0].radius == pytest.approx(0.2)
    assert {lamp.mode for lamp in lamps} == {"ON_THE_FLY"}
    assert any("diffuse" in note for note in notes)
    forced = collect_lamps(blender.context.evaluated_depsgraph_get(), lamp_mode="BAKED")
    assert {lamp.mode for lamp in forced} == {"BAKED"}


def test_collect_lamps_says_when_a_lamp_links_its_light_or_shadows(blender):
    """Light Linking sets which objects a lamp lights or which cast its shadows; a probe is no object, so
    the lamp is kept as every object receives it, and the bake says so."""
    from sh_probes_addon.blender.lamps import collect_lamps

    receivers = blender.data.collections.new("receivers")
    add_light(blender, "POINT", energy=10.0).light_linking.receiver_collection = receivers
    add_light(blender, "SUN", energy=2.0)
    notes = []
    lamps = collect_lamps(blender.context.evaluated_depsgraph_get(), notes=notes)
    assert sorted(lamp.kind for lamp in lamps) == ["POINT", "SUN"]
    assert len(notes) == 1 and "Light Linking" in notes[0] and "every object" in notes[0]


def test_lamp_visibility_fractions_determinism_and_bvh_paths(blender):
    from sh_probes_addon.blender.lamps import Occluders, collect_lamps, lamp_visibility

    scene = blender.context.scene
    add_light(blender, "SUN", energy=1.0, angle=math.radians(30))  # shining straight down
    material = white_material(blender)
    # A half-plane x < 0 at z = 1, built as a strip with an array modifier (the evaluated copy must shadow).
    strip = add_plane(blender, (-0.5, 0.0, 1.0), (0, 0, 1), 1.0, material, "strip")
    strip.scale = (1.0, 10.0, 1.0)
    array = strip.modifiers.new("array", "ARRAY")
    array.count, array.relative_offset_displace = 10, (-1.0, 0.0, 0.0)
    shadowless = add_plane(blender, (5.0, 0.0, 1.0), (0, 0, 1), 2.0, material, "shadowless")
    shadowless.visible_shadow = False
    depsgraph = blender.context.evaluated_depsgraph_get()
    lamps = collect_lamps(depsgraph)
    points = np.array([[0.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [2.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.15, 0.0, 0.0]])
    visibility = lamp_visibility(scene, depsgraph, lamps, points, 64, seed=3)
    assert visibility.shape == (1, 5) and visibility.dtype == np.float32
    assert abs(visibility[0, 0] - 0.5) < 0.05  # under the edge: half the sun's disc
    assert visibility[0, 1] == 0.0 and visibility[0, 2] == 1.0 and visibility[0, 3] == 1.0
    # In the penumbra 0.15 m off the edge: the part of the 15-degree cone with tan(theta) cos(phi) > -0.15.
    mu, phi = np.meshgrid(1 - (np.arange(400) + 0.5) / 400 * (1 - math.cos(math.radians(15))),
                          (np.arange(400) + 0.5) / 400 * 2 * math.pi)
    lit = np.mean(np.sqrt(1 - mu**2) / mu * np.cos(phi) > -0.15)
    assert 0.6 < lit < 0.9 and abs(visibility[0, 4] - lit) < 0.05
    # A probe's rays depend on (seed, lamp, probe id) only: any chunking or order gives the same fractions.
    order = np.array([4, 2, 0, 3, 1])
    chunk = lamp_visibility(scene, depsgraph, lamps, points[order], 64, seed=3, probe_ids=order)
    np.testing.assert_array_equal(chunk, visibility[:, order])
    separate = Occluders(scene, depsgraph, merge_budget=0)  # every object in its own BVH, culled by boxes
    np.testing.assert_array_equal(
        lamp_visibility(scene, depsgraph, lamps, points, 64, seed=3, occluders=separate), visibility)
    lamps[0].cast_shadow = False
    assert np.all(lamp_visibility(scene, depsgraph, lamps, points, 64, seed=3) == 1.0)
