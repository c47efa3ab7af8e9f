"""Distant lighting projected without rendering: environment maths (bpy-free), world node trees, images,
cube-map folders, the project-world CLI and operator, and one Cycles orientation check."""

import math
import os

import numpy as np
import OpenEXR
import pytest

from sh_probes_addon import environment, sh
from sh_probes_addon.errors import SHProbesError
from sh_probes_addon.volume import ProbeVolume

SQRT_4PI = math.sqrt(4.0 * math.pi)
ROTATION = (0.3, -0.5, 1.1)  # Euler XYZ, radians


def known_coefficients(lmax=3, seed=7):
    """A positive RGB function with known SH up to ``lmax``: a large constant plus random bands."""
    rng = np.random.default_rng(seed)
    coefficients = 0.2 * rng.standard_normal((sh.coeff_count(lmax), 3))
    coefficients[0] = 3.0 * SQRT_4PI
    return coefficients


def render_function(coefficients, directions):
    return sh.evaluate(directions, math.isqrt(len(coefficients)) - 1) @ coefficients


def equirect_of(coefficients, h=128, w=256):
    return render_function(coefficients, sh.equirect_directions(h, w))


# bpy-free -----------------------------------------------------------------------------------------


def test_constant_furnace_is_exact():
    image = np.full((32, 64, 3), 0.7)
    coefficients = environment.project_environment(4, image=image)
    np.testing.assert_allclose(coefficients[0], 0.7 * SQRT_4PI, rtol=1e-13)
    np.testing.assert_allclose(environment.constant_environment((0.7, 0.7, 0.7), 4),
                               np.pad(coefficients[:1], ((0, 24), (0, 0))), atol=2e-3)
    faces = np.full((6, 8, 8, 3), 0.7)
    cube = environment.project_environment(4, faces=faces)
    np.testing.assert_allclose(cube[0], 0.7 * SQRT_4PI, rtol=1e-13)
    np.testing.assert_allclose(cube[1:16], 0.0, atol=1e-13)  # bands 1-3 of a constant vanish on a cube by symmetry


def test_synthetic_equirect_recovers_its_coefficients():
    truth = known_coefficients()
    recovered = environment.project_environment(5, image=equirect_of(truth))
    # Midpoint rule: about (l pi / h)^2 / 24 relative per band, 3e-5 at l = 3 for h = 128.
    np.testing.assert_allclose(recovered[:16], truth, atol=1e-4 * np.abs(truth).max())
    np.testing.assert_allclose(recovered[16:], 0.0, atol=1e-4 * np.abs(truth).max())


def test_synthetic_cubemap_recovers_its_coefficients():
    truth = known_coefficients()
    faces = render_function(truth, sh.cubemap_directions(64))
    recovered = environment.project_environment(3, faces=faces)
    np.testing.assert_allclose(recovered, truth, atol=2e-4 * np.abs(truth).max())


def test_rotation_mapping_rotates_the_coefficients():
    truth = known_coefficients()
    lookup = environment.euler_xyz_matrix(ROTATION)
    # The world sees f(M d): the function carried along by M^T.
    expected = sh.rotate(truth, lookup.T)
    projected = environment.project_environment(3, image=equirect_of(truth), lookup_from_world=lookup)
    np.testing.assert_allclose(projected, expected, atol=2e-4 * np.abs(truth).max())


def test_scaling_mapping_keeps_the_integral_and_matches_brute_force():
    truth = known_coefficients(lmax=2)
    lookup = environment.mapping_matrix("POINT", (0, 0, 0), ROTATION, (1.5, 0.7, -1.2))
    projected = environment.project_environment(2, image=equirect_of(truth, 256, 512), lookup_from_world=lookup)
    # Brute force in world directions: sample f(normalize(M d)) on a fine equirect grid.
    world = sh.equirect_directions(512, 1024).reshape(-1, 3)
    looked_up = world @ lookup.T
    values = render_function(truth, looked_up / np.linalg.norm(looked_up, axis=-1, keepdims=True))
    brute = sh.project_samples(world, values, sh.equirect_solid_angles(512, 1024).ravel(), 2)
    np.testing.assert_allclose(projected, brute, atol=1e-3 * np.abs(truth).max())
    constant = environment.project_environment(0, image=np.ones((256, 512, 3)), lookup_from_world=lookup)
    np.testing.assert_allclose(constant[0], SQRT_4PI, rtol=1e-4)  # the Jacobian keeps the sphere's area


def test_euler_and_mapping_matrices():
    quarter_z = environment.euler_xyz_matrix((0, 0, math.pi / 2))
    np.testing.assert_allclose(quarter_z @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    r = environment.euler_xyz_matrix(ROTATION)
    expected = (environment.euler_xyz_matrix((0, 0, ROTATION[2])) @ environment.euler_xyz_matrix((0, ROTATION[1], 0))
                @ environment.euler_xyz_matrix((ROTATION[0], 0, 0)))
    np.testing.assert_allclose(r, expected, atol=1e-15)
    scale = (2.0, 0.5, -3.0)
    point = environment.mapping_matrix("POINT", (0, 0, 0), ROTATION, scale)
    texture = environment.mapping_matrix("TEXTURE", (0, 0, 0), ROTATION, scale)
    np.testing.assert_allclose(texture @ point, np.eye(3), atol=1e-14)  # TEXTURE undoes POINT
    np.testing.assert_allclose(environment.mapping_matrix("VECTOR", (5, 5, 5), ROTATION, scale), point, atol=0)
    normal = environment.mapping_matrix("NORMAL", (5, 5, 5), ROTATION, scale)
    np.testing.assert_allclose(normal, r @ np.diag(1.0 / np.array(scale)), atol=1e-15)


@pytest.mark.parametrize("vector_type, location, scale, words", [
    ("POINT", (0.1, 0, 0), (1, 1, 1), "Location"),
    ("TEXTURE", (0, 0, -2), (1, 1, 1), "Location"),
    ("VECTOR", (0, 0, 0), (1, 0, 1), "zero Scale"),
])
def test_mapping_refuses_what_is_not_a_linear_map(vector_type, location, scale, words):
    with pytest.raises(SHProbesError, match=words):
        environment.mapping_matrix(vector_type, location, ROTATION, scale)


def test_project_environment_checks_its_input():
    with pytest.raises(ValueError, match="exactly one"):
        environment.project_environment(2)
    with pytest.raises(ValueError, match="image"):
        environment.project_environment(2, image=np.ones((4, 8)))
    with pytest.raises(ValueError, match="faces"):
        environment.project_environment(2, faces=np.ones((6, 4, 5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        environment.project_environment(2, image=np.full((4, 8, 3), np.nan))
    with pytest.raises(ValueError, match="invertible"):
        environment.project_environment(2, image=np.ones((4, 8, 3)), lookup_from_world=np.diag([1.0, 1.0, 0.0]))


def test_one_probe_volume_is_the_same_everywhere(tmp_path):
    truth = known_coefficients(lmax=2)
    volume = environment.one_probe_volume(truth, location=(1, 2, 3), size=2.0, metadata={"image": "x.exr"})
    assert volume.resolution == (1, 1, 1) and volume.lmax == 2 and volume.gradients is None
    np.testing.assert_allclose(volume.probe_positions().reshape(3), [1, 2, 3], atol=1e-15)
    points = np.array([[1, 2, 3], [100, -50, 7], [1.5, 2, 2]], dtype=float)
    normals = np.array([[0, 0, 1], [1, 0, 0], [0.3, -0.4, 0.5]])
    expected = sh.irradiance(truth.astype(np.float32).astype(np.float64), normals)
    np.testing.assert_allclose(volume.irradiance(points, normals), expected, rtol=1e-12)
    path = tmp_path / "world.exr"
    volume.save(path)
    assert ProbeVolume.load(path) == volume


# bpy: node trees, images, files ----------------------------------------------------------------------


def make_image(bpy, pixels_top_down, name="env", float_buffer=True, colorspace=None):
    h, w = pixels_top_down.shape[:2]
    image = bpy.data.images.new(name, w, h, float_buffer=float_buffer, alpha=True)
    if colorspace:  # before the pixels: changing it regenerates a generated image
        image.colorspace_settings.name = colorspace
    rgba = np.concatenate([pixels_top_down[::-1], np.ones((h, w, 1))], axis=-1).astype(np.float32)
    image.pixels.foreach_set(rgba.ravel())
    return image


def use_world_nodes(bpy, world):
    """Make the world render its node tree: 4.5 needs use_nodes; 5.0 always has and renders one (and
    deprecates use_nodes, so it is not touched there)."""
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    assert world.node_tree is not None


def environment_world(bpy, image, rotation=None, strength=1.0, multiply=None):
    """A world: [Texture Coordinate -> Mapping ->] Environment Texture [-> Mix multiply] -> Background."""
    world = bpy.data.worlds.new("World")
    use_world_nodes(bpy, world)
    tree = world.node_tree
    texture = tree.nodes.new("ShaderNodeTexEnvironment")
    texture.image = image
    if rotation is not None:
        mapping = tree.nodes.new("ShaderNodeMapping")
        mapping.inputs["Rotation"].default_value = rotation
        coordinates = tree.nodes.new("ShaderNodeTexCoord")
        tree.links.new(coordinates.outputs["Generated"], mapping.inputs["Vector"])
        tree.links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
    background = tree.nodes["Background"]
    background.inputs["Strength"].default_value = strength
    colour = texture.outputs["Color"]
    if multiply is not None:
        mix = tree.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.blend_type = "MULTIPLY"
        sockets = {socket.identifier: socket for socket in mix.inputs}
        sockets["Factor_Float"].default_value = 1.0
        sockets["B_Color"].default_value = (*multiply, 1.0)
        tree.links.new(colour, sockets["A_Color"])
        colour = next(socket for socket in mix.outputs if socket.identifier == "Result_Color")
    tree.links.new(colour, background.inputs["Color"])
    return world


def test_read_world_constant_setups(blender):
    from sh_probes_addon.blender import world as world_module

    world = blender.data.worlds.new("Plain")
    world.color = (0.1, 0.2, 0.3)
    if blender.app.version < (5, 0, 0):  # 4.5 renders world.color without nodes; 5.0 always has a node tree
        light = world_module.read_world(world)
        assert light.kind == "CONSTANT" and light.color == pytest.approx((0.1, 0.2, 0.3))
    use_world_nodes(blender, world)
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.5, 0.25, 1.0, 1.0)
    background.inputs["Strength"].default_value = 4.0
    light = world_module.read_world(world)
    np.testing.assert_allclose(light.coefficients(2)[0], np.array([2.0, 1.0, 4.0]) * SQRT_4PI, rtol=1e-6)
    np.testing.assert_allclose(light.coefficients(2)[1:], 0.0)


def test_read_world_environment_with_mapping_strength_and_multiplier(blender):
    from sh_probes_addon.blender import world as world_module

    truth = known_coefficients(lmax=2)
    image = make_image(blender, equirect_of(truth, 64, 128))
    world = environment_world(blender, image, rotation=ROTATION, strength=2.0, multiply=(1.0, 0.5, 0.25))
    light = world_module.read_world(world)
    assert light.kind == "ENVIRONMENT"
    np.testing.assert_allclose(light.lookup_from_world, environment.euler_xyz_matrix(ROTATION), atol=1e-6)
    expected = sh.rotate(truth, environment.euler_xyz_matrix(ROTATION).T) * [2.0, 1.0, 0.5]
    # float32 image pixels and a 64-row image: 1e-3 of the largest coefficient.
    np.testing.assert_allclose(light.coefficients(2), expected, atol=1e-3 * np.abs(expected).max())


def test_image_pixels_orientation_and_byte_decoding(blender):
    from sh_probes_addon.blender.world import image_pixels

    top_down = np.zeros((2, 4, 3))
    top_down[0] = 1.0  # top row white
    np.testing.assert_allclose(image_pixels(make_image(blender, top_down)), top_down)
    encoded = round(0.5 * 255) / 255
    decoded = ((encoded + 0.055) / 1.055) ** 2.4  # what Cycles renders (checked: 0.0514 for 64/255)
    byte_image = make_image(blender, np.full((2, 2, 3), 0.5), name="srgb", float_buffer=False, colorspace="sRGB")
    np.testing.assert_allclose(image_pixels(byte_image), decoded, rtol=1e-5)
    byte_image = make_image(blender, np.full((2, 2, 3), 0.5), name="data", float_buffer=False, colorspace="Non-Color")
    np.testing.assert_allclose(image_pixels(byte_image), encoded, rtol=1e-6)
    byte_image.colorspace_settings.name = "ACEScg"
    with pytest.raises(SHProbesError, match="colour space"):
        image_pixels(byte_image)


@pytest.mark.parametrize("setup, words", [
    ("sky", "Sky Texture"),
    ("linked_rotation", "Rotation of Mapping"),
    ("location", "Location"),
    ("mirror_ball", "MIRROR_BALL"),
    ("add_shader", "single Background"),
    ("object_coordinates", "Texture Coordinate.Object"),
    ("volume", "world volume"),
    ("no_image", "has no image"),
])
def test_read_world_refuses_setups_it_cannot_evaluate(blender, setup, words):
    from sh_probes_addon.blender import world as world_module

    world = environment_world(blender, make_image(blender, np.ones((4, 8, 3))), rotation=(0, 0, 0))
    tree = world.node_tree
    texture = tree.nodes["Environment Texture"]
    mapping = tree.nodes["Mapping"]
    background = tree.nodes["Background"]
    output = tree.nodes["World Output"]
    if setup == "sky":
        sky = tree.nodes.new("ShaderNodeTexSky")
        tree.links.new(sky.outputs["Color"], background.inputs["Color"])
    elif setup == "linked_rotation":
        tree.links.new(tree.nodes.new("ShaderNodeCombineXYZ").outputs["Vector"], mapping.inputs["Rotation"])
    elif setup == "location":
        mapping.inputs["Location"].default_value = (0, 0, 1)
    elif setup == "mirror_ball":
        texture.projection = "MIRROR_BALL"
    elif setup == "add_shader":
        add = tree.nodes.new("ShaderNodeAddShader")
        tree.links.new(background.outputs["Background"], add.inputs["Shader"])
        tree.links.new(add.outputs[0], output.inputs["Surface"])
    elif setup == "object_coordinates":
        tree.links.new(tree.nodes["Texture Coordinate"].outputs["Object"], mapping.inputs["Vector"])
    elif setup == "volume":
        tree.links.new(tree.nodes.new("ShaderNodeVolumeScatter").outputs[0], output.inputs["Volume"])
    elif setup == "no_image":
        texture.image = None
    with pytest.raises(SHProbesError, match=words):
        world_module.read_world(world)


def write_exr(path, top_down):
    channels = {"RGB": np.ascontiguousarray(top_down.astype(np.float32))}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(str(path))


def test_cli_projects_an_image_a_cubemap_and_a_blend(blender, tmp_path):
    from sh_probes_addon import cli

    truth = known_coefficients(lmax=2)
    write_exr(tmp_path / "env.exr", equirect_of(truth, 64, 128))
    assert cli.main(["project-world", "--image", str(tmp_path / "env.exr"), "--out", str(tmp_path / "a.exr")]) == 0
    from_image = ProbeVolume.load(tmp_path / "a.exr")
    assert from_image.lmax == 2 and from_image.resolution == (1, 1, 1)
    np.testing.assert_allclose(from_image.coefficients.reshape(-1, 3), truth, atol=1e-3 * np.abs(truth).max())

    cube = tmp_path / "cube"
    cube.mkdir()
    faces = render_function(truth, sh.cubemap_directions(16))
    for stem, face in zip(("px", "nx", "py", "ny", "pz", "nz"), faces):
        write_exr(cube / f"{stem}.exr", face)
    assert cli.main(["project-world", "--cubemap", str(cube), "--out", str(tmp_path / "c.exr"), "--order", "1"]) == 0
    from_cube = ProbeVolume.load(tmp_path / "c.exr")
    np.testing.assert_allclose(from_cube.coefficients.reshape(-1, 3), truth[:4], atol=2e-3 * np.abs(truth).max())

    os.remove(cube / "nz.exr")
    assert cli.main(["project-world", "--cubemap", str(cube), "--out", str(tmp_path / "d.exr")]) == 1
    assert not (tmp_path / "d.exr").exists()

    # A generated image would not survive the save.
    environment_file = blender.data.images.load(str(tmp_path / "env.exr"))
    blender.context.scene.world = environment_world(blender, environment_file, rotation=ROTATION, strength=0.5)
    blend = tmp_path / "scene.blend"
    blender.ops.wm.save_as_mainfile(filepath=str(blend))
    assert cli.main(["project-world", str(blend), "--out", str(tmp_path / "b.exr")]) == 0
    from_blend = ProbeVolume.load(tmp_path / "b.exr")
    expected = 0.5 * sh.rotate(truth, environment.euler_xyz_matrix(ROTATION).T)
    np.testing.assert_allclose(from_blend.coefficients.reshape(-1, 3), expected, atol=1e-3 * np.abs(expected).max())
    assert "Environment Texture" in from_blend.metadata["light"]


def test_cubemap_folder_naming(blender, tmp_path):
    from sh_probes_addon.blender.world import cubemap_files

    for stem in ("posx", "negx", "posy", "negy", "posz", "negz"):
        (tmp_path / f"{stem}.hdr").write_bytes(b"")
    assert [os.path.basename(p) for p in cubemap_files(str(tmp_path))][:2] == ["posx.hdr", "negx.hdr"]
    (tmp_path / "px.exr").write_bytes(b"")
    with pytest.raises(SHProbesError, match=r"face \+X .* given 2 times"):
        cubemap_files(str(tmp_path))


def test_operator_adds_a_one_probe_volume(addon):
    bpy = addon
    from sh_probes_addon.blender import props

    world = bpy.data.worlds.new("Grey")
    use_world_nodes(bpy, world)
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.25, 0.25, 0.25, 1.0)
    bpy.context.scene.world = world
    bpy.context.scene.cursor.location = (1.0, -2.0, 0.5)
    assert bpy.ops.sh_probes.project_world(lmax=1) == {'FINISHED'}
    obj = bpy.context.active_object
    volume = props.stored_volume(obj)
    assert volume.resolution == (1, 1, 1) and volume.lmax == 1
    np.testing.assert_allclose(volume.probe_positions().reshape(3), (1.0, -2.0, 0.5), atol=1e-6)
    np.testing.assert_allclose(volume.irradiance([[5.0, 5.0, 5.0]], [[0.0, 1.0, 0.0]]), [[math.pi * 0.25] * 3],
                               rtol=1e-6)


def panorama_coefficients(blender, path, lmax=2):
    """The scene's world rendered by Cycles through an equirect panorama camera (+X at the centre,
    Z up), 64 x 32 at 4 samples, projected to SH."""
    scene = blender.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 4
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 64, 32, 100
    scene.render.filter_size = 0.01
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(path)
    camera_data = blender.data.cameras.new("Panorama")
    camera_data.type = "PANO"
    camera_data.panorama_type = "EQUIRECTANGULAR"
    camera = blender.data.objects.new("Panorama", camera_data)
    camera.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)  # looking along +X, Z up
    scene.collection.objects.link(camera)
    scene.camera = camera
    blender.ops.render.render(write_still=True)
    rendered = OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels[..., :3].astype(np.float64)
    assert rendered.max() > 0.5, "the panorama rendered black"
    return sh.project_equirect(rendered, lmax)


@pytest.mark.render
def test_orientation_matches_a_cycles_panorama(blender, tmp_path):
    """Cycles renders the world through an equirect panorama camera (+X at the centre, Z up): projecting
    that render must give what project_world computes from the node tree, with no render."""
    from sh_probes_addon.blender import world as world_module

    truth = known_coefficients(lmax=2)
    scene = blender.context.scene
    scene.world = environment_world(blender, make_image(blender, equirect_of(truth, 64, 128)),
                                    rotation=ROTATION, strength=2.0, multiply=(1.0, 0.5, 0.25))
    from_render = panorama_coefficients(blender, tmp_path / "panorama.exr")
    computed = world_module.read_world(scene.world).coefficients(2)
    # Measured: L00 within 7e-4, bands 1-2 within 1.3% of their largest entry (the 64 x 32 render's
    # quadrature and 4-sample jitter).
    np.testing.assert_allclose(computed[0], from_render[0], rtol=3e-3)
    directional = np.abs(computed[1:]).max()
    np.testing.assert_allclose(computed[1:], from_render[1:], atol=3e-2 * directional)
    wrong_way = sh.rotate(truth, environment.euler_xyz_matrix(ROTATION)) * [2.0, 1.0, 0.5]
    assert np.abs(wrong_way[1:] - from_render[1:]).max() > 0.5 * directional  # the check tells the frames apart


@pytest.mark.render
def test_chained_point_and_vector_mappings_compose_like_cycles(blender, tmp_path):
    """Texture <- POINT Mapping <- VECTOR Mapping <- Generated: the nearer Mapping applies last, and a
    Vector-type Mapping (its Location socket disabled) is read, as Cycles renders it."""
    from sh_probes_addon.blender import world as world_module

    truth = known_coefficients(lmax=2)
    world = blender.data.worlds.new("Chained mappings")
    use_world_nodes(blender, world)
    tree = world.node_tree
    texture = tree.nodes.new("ShaderNodeTexEnvironment")
    texture.image = make_image(blender, equirect_of(truth, 64, 128))
    near = tree.nodes.new("ShaderNodeMapping")
    near.inputs["Rotation"].default_value = (0.0, 0.0, 1.2)
    far = tree.nodes.new("ShaderNodeMapping")
    far.vector_type = "VECTOR"
    far.inputs["Rotation"].default_value = (1.0, 0.0, 0.0)
    coordinates = tree.nodes.new("ShaderNodeTexCoord")
    tree.links.new(texture.outputs["Color"], tree.nodes["Background"].inputs["Color"])
    tree.links.new(near.outputs[0], texture.inputs["Vector"])
    tree.links.new(far.outputs[0], near.inputs["Vector"])
    tree.links.new(coordinates.outputs["Generated"], far.inputs["Vector"])
    blender.context.scene.world = world

    from_render = panorama_coefficients(blender, tmp_path / "chained.exr")
    computed = world_module.read_world(world).coefficients(2)
    # Measured: L00 within 1.2e-3, bands 1-2 within 2.4% of their largest entry; the reversed
    # composition is off by about 1.07 of it.
    np.testing.assert_allclose(computed[0], from_render[0], rtol=3e-3)
    directional = np.abs(from_render[1:]).max()
    np.testing.assert_allclose(computed[1:], from_render[1:], atol=3e-2 * directional)
    near_matrix = environment.mapping_matrix("POINT", (0.0, 0.0, 0.0), (0.0, 0.0, 1.2), (1.0, 1.0, 1.0))
    far_matrix = environment.mapping_matrix("VECTOR", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    reversed_order = environment.project_environment(2, image=equirect_of(truth, 64, 128),
                                                     lookup_from_world=far_matrix @ near_matrix)
    assert np.abs(reversed_order[1:] - from_render[1:]).max() > 0.5 * directional  # the check tells the orders apart
