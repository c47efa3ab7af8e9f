"""The bake end to end on tiny Cycles renders, each against an independent truth.

Truths: a constant world (pi L everywhere), closed-form solid angles and view factors of squares
lit by a sun, the axes of the orientation scene, the panorama capture path, finite differences of
the whole bake, positions computed from the Empty's own transform, scene snapshots, and bit-exact
reruns and merges.
"""

import math
import os
import tempfile

import numpy as np
import pytest

pytestmark = pytest.mark.render

Y00 = 1.0 / math.sqrt(4.0 * math.pi)
Y1 = math.sqrt(3.0 / (4.0 * math.pi))


def _bake(scene, volume, capture_path=None, **settings):
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    return bake_volume(scene, volume, BakeSettings(**settings), capture_path=capture_path)


# Furnace ------------------------------------------------------------------------------------------


def test_furnace_world_gives_pi_l_everywhere(blender):
    """A constant world, with a convex white (albedo 1) box among the probes: every ray, direct or
    bounced off the box, carries L, so E = pi L for every normal at every probe."""
    import scenes

    scene = blender.context.scene
    radiance = np.array([0.5, 0.25, 1.0])
    scenes.world(scene, tuple(radiance))
    scenes.box(scene, "white", (0.0, 0.0, 0.0), 0.25, scenes.material("white", (1.0, 1.0, 1.0)))
    volume = scenes.volume(scene, (0.1, 0.0, 0.0), (0.8, 0.6, 0.5))
    result = _bake(scene, volume, resolution=(2, 2, 2), samples=8, capture_resolution=8, gradient_mode="NONE")
    probes = result.volume.probe_positions().reshape(-1, 3)
    normals = np.random.default_rng(7).normal(size=(len(probes), 3))
    irradiance = result.volume.irradiance(probes, normals)
    assert result.report["probes"]["invalid_found"] == 0
    np.testing.assert_allclose(irradiance, np.broadcast_to(np.pi * radiance, irradiance.shape), rtol=5e-3)


@pytest.mark.parametrize("volume_in_world, override", [(False, False), (True, False), (False, True)],
                         ids=["plain", "with a world volume", "as the view layer's world override"])
def test_a_world_that_shows_the_camera_a_backdrop_lights_the_probes_as_it_lights_surfaces(blender, volume_in_world,
                                                                                          override):
    """The world's Light Path 'Is Camera Ray' picks a dark backdrop for the camera and a constant sky L
    for every other ray, so a surface anywhere receives E = pi L, with the white box bouncing L too; the
    probes' camera rays stand for a surface's diffuse rays and must see L. The user's world is untouched.
    With a world volume the geometry pass renders under a plain world and the radiance pass switches
    back, to the copy. As a view layer's world override it is the override that is copied."""
    import scenes
    from sh_probes_addon.blender import scene_state

    scene = blender.context.scene
    sky, backdrop = np.array([0.5, 0.25, 1.0]), (0.02, 0.02, 0.02)
    scene_world = scenes.world(scene, (5.0, 0.0, 0.0)) if override else None  # what the override hides
    world = scenes.world(scene, tuple(sky))
    if override:
        scene.world, blender.context.view_layer.world_override = scene_world, world
    tree = world.node_tree
    background = next(node for node in tree.nodes if node.type == 'BACKGROUND')
    light_path, mix = tree.nodes.new("ShaderNodeLightPath"), tree.nodes.new("ShaderNodeMixRGB")
    mix.inputs["Color1"].default_value = tuple(sky) + (1.0,)
    mix.inputs["Color2"].default_value = backdrop + (1.0,)
    tree.links.new(light_path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    tree.links.new(mix.outputs["Color"], background.inputs["Color"])
    if volume_in_world:  # a clear volume shader: it changes no light, only how the bake renders the world
        scatter = tree.nodes.new("ShaderNodeVolumeScatter")
        scatter.inputs["Density"].default_value = 0.0
        tree.links.new(scatter.outputs["Volume"], next(node for node in tree.nodes
                                                        if node.type == 'OUTPUT_WORLD').inputs["Volume"])
    scenes.box(scene, "white", (0.0, 0.0, 0.0), 0.25, scenes.material("white", (1.0, 1.0, 1.0)))
    volume = scenes.volume(scene, (0.1, 0.0, 0.0), (0.8, 0.6, 0.5))
    before = scene_state.snapshot(scene)
    result = _bake(scene, volume, resolution=(2, 2, 2), samples=8, capture_resolution=8, gradient_mode="NONE")
    assert scene_state.snapshot(scene) == before and len(blender.data.worlds) == 1 + override
    assert (blender.context.view_layer.world_override if override else scene.world) == world
    probes = result.volume.probe_positions().reshape(-1, 3)
    normals = np.random.default_rng(7).normal(size=(len(probes), 3))
    irradiance = result.volume.irradiance(probes, normals)
    np.testing.assert_allclose(irradiance, np.broadcast_to(np.pi * sky, irradiance.shape), rtol=5e-3)


def test_a_world_volume_does_not_fog_the_geometry_pass(blender):
    """A probe inside a closed box sees only back faces, so it is invalid; a dense absorbing world volume
    (transmittance exp(-40) across the box) must not hide those faces from the geometry pass, which
    would then read misses and keep the probe. The probe beside the box stays valid."""
    import scenes

    scene = blender.context.scene
    world = scenes.world(scene, (0.5, 0.5, 0.5))
    absorption = world.node_tree.nodes.new("ShaderNodeVolumeAbsorption")
    absorption.inputs["Density"].default_value = 80.0
    output = next(node for node in world.node_tree.nodes if node.type == 'OUTPUT_WORLD')
    world.node_tree.links.new(absorption.outputs["Volume"], output.inputs["Volume"])
    scenes.box(scene, "closed", (-0.5, 0.0, 0.0), 0.25, scenes.material("white"))
    volume = scenes.volume(scene, (0.0, 0.0, 0.0), (1.0, 0.3, 0.3))
    result = _bake(scene, volume, resolution=(2, 1, 1), samples=4, capture_resolution=8, gradient_mode="NONE")
    assert result.report["probes"]["invalid_found"] == 1
    assert scene.world == world and output.inputs["Volume"].is_linked  # the user's world is back


# Sun over a plane ---------------------------------------------------------------------------------

SUN_STRENGTH = 3.0
ALBEDO = 0.5
GROUND_HALF = 50.0
ROOF_HALF = 1.5


def _square_solid_angle(half, height):
    """Solid angle of a square of half side ``half`` seen from ``height`` above its centre."""
    return 4.0 * math.asin(half * half / (half * half + height * height))


def _square_view_factor(half, height):
    """(1 / pi) * integral of cos(theta) over that square: four corner rectangles (Howell's B-3)."""
    a = half / height
    s = math.sqrt(1.0 + a * a)
    return 4.0 * (2.0 * a / s * math.atan(a / s)) / (2.0 * math.pi)


def _sun_scene(blender, roof):
    """A grey ground, a sun of angle 0 straight down, optionally a black roof above the probes, and
    two probes above the ground's centre at heights 0.75 and 1.25."""
    import scenes

    scene = blender.context.scene
    scenes.world(scene)
    scenes.quad(scene, "ground", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 2.0 * GROUND_HALF,
                scenes.material("ground", (ALBEDO,) * 3))
    if roof:
        scenes.quad(scene, "roof", (0.0, 0.0, 3.0), (0.0, 0.0, -1.0), 2.0 * ROOF_HALF,
                    scenes.material("black", (0.0, 0.0, 0.0)))
    light = blender.data.lights.new("sun", 'SUN')
    light.energy = SUN_STRENGTH
    light.angle = 0.0
    scene.collection.objects.link(blender.data.objects.new("sun", light))
    volume = scenes.volume(scene, (0.0, 0.0, 1.0), (0.01, 0.01, 0.5))
    # 32 px tiles: the ground's horizon cuts pixels in half, which costs band 1 about 5 / R^2 of the
    # ground's share (2 % at 16 px, 0.5 % at 32); enough samples that those halves are estimated well.
    return _bake(scene, volume, resolution=(1, 1, 2), lmax=1, samples=128, capture_resolution=32,
                 gradient_mode="NONE", lamp_mode="BAKED")


@pytest.mark.parametrize("roof", [False, True], ids=["open", "roof"])
def test_sun_over_a_plane_matches_the_closed_form(blender, roof):
    """Open: the sun's Dirac plus the lit ground (radiance a S / pi over the square below).
    Roof: the probes are in shadow (no direct light), and the ground is dark in the roof's shadow,
    so only the indirect light of the lit ground around the shadow is left."""
    result = _sun_scene(blender, roof)
    coefficients = result.volume.coefficients.reshape(-1, 4, 3)
    heights = result.volume.probe_positions().reshape(-1, 3)[:, 2]
    np.testing.assert_allclose(heights, [0.75, 1.25], atol=1e-6)
    ground = ALBEDO * SUN_STRENGTH / math.pi
    for height, probe in zip(heights, coefficients):
        solid_angle = _square_solid_angle(GROUND_HALF, height)
        view_factor = _square_view_factor(GROUND_HALF, height)
        if roof:
            solid_angle -= _square_solid_angle(ROOF_HALF, height)
            view_factor -= _square_view_factor(ROOF_HALF, height)
        direct = 0.0 if roof else SUN_STRENGTH
        expected_00 = Y00 * (direct + ground * solid_angle)
        expected_z = Y1 * (direct - ground * math.pi * view_factor)
        np.testing.assert_allclose(probe[0], expected_00, rtol=5e-3)
        np.testing.assert_allclose(probe[2], expected_z, rtol=2e-2 if roof else 1e-2)
        # Symmetric about Z, to the capture's noise (under the roof c_00 is the ground's light alone, smaller
        # than the open case's, so the same noise is a larger part of it).
        np.testing.assert_allclose(probe[[1, 3]], 0.0, atol=(5e-3 if roof else 2e-3) * expected_00)
    assert result.report["lamps"] == [{"name": "sun", "kind": "SUN", "mode": "BAKED"}]


def test_square_view_factor_against_quadrature():
    """The closed forms above, checked by midpoint quadrature over the square."""
    half, height, n = 1.5, 0.75, 1500
    x = (np.arange(n) + 0.5) / n * 2.0 * half - half
    xx, yy = np.meshgrid(x, x)
    r2 = xx**2 + yy**2 + height**2
    area = (2.0 * half / n) ** 2
    assert math.isclose(np.sum(height / r2**1.5) * area, _square_solid_angle(half, height), rel_tol=1e-5)
    assert math.isclose(np.sum(height**2 / r2**2) * area / math.pi, _square_view_factor(half, height), rel_tol=1e-5)


# Orientation and the fallback path ----------------------------------------------------------------


@pytest.fixture
def orientation(blender):
    import scenes

    scene = blender.context.scene
    scenes.orientation_scene(scene)
    return scene, scenes.volume(scene, scale=(0.2, 0.2, 0.2))


def test_orientation_scene_maps_every_axis(orientation):
    """Each channel is lit from three axis directions, so its band-1 vector (stored y, z, x) points
    along the sum of those axes."""
    import scenes

    scene, volume = orientation
    result = _bake(scene, volume, resolution=(1, 1, 1), lmax=1, samples=8, capture_resolution=16,
                   gradient_mode="NONE", emissive_lamps=False)  # the emitters in the capture, not lamps
    band1 = result.volume.coefficients.reshape(4, 3)[[3, 1, 2]]  # rows x, y, z; columns r, g, b
    expected = np.zeros((3, 3))
    for axis, color in scenes.ORIENTATION.items():
        expected += np.outer(axis, color)
    cosines = np.sum(band1 * expected, axis=0) / (np.linalg.norm(band1, axis=0) * np.linalg.norm(expected, axis=0))
    assert np.all(cosines > 0.998), cosines


def test_panorama_fallback_agrees_with_the_tiled_capture(orientation):
    scene, volume = orientation
    settings = dict(resolution=(1, 1, 1), lmax=2, samples=64, capture_resolution=32, gradient_mode="NONE",
                    emissive_lamps=False)
    tiled = _bake(scene, volume, **settings)
    panorama = _bake(scene, volume, capture_path="PANORAMA", **settings)
    assert (tiled.report["capture_path"], panorama.report["capture_path"]) == ("TILED", "PANORAMA")
    assert panorama.report["renders"] == 4  # geometry and radiance passes, two copies each, one probe
    a = tiled.volume.coefficients.reshape(9, 3)
    b = panorama.volume.coefficients.reshape(9, 3)
    # Both resolve the emitters' edges with different pixels (0.5 to 0.75 % of L00 apart measured).
    assert np.max(np.abs(a - b)) < 0.015 * np.max(np.abs(a[0])), np.abs(a - b) / np.abs(a[0])


# Gradients ----------------------------------------------------------------------------------------


def test_analytic_gradient_matches_finite_differences(blender):
    """Lambertian emitters only, none seen edge-on and none hiding another: the analytic gradient's
    assumptions hold, and it must agree with the re-rendered finite differences."""
    import scenes

    scene = blender.context.scene
    scenes.world(scene)
    scenes.box(scene, "glow", (1.5, 0.8, 0.9), 0.5, scenes.material("glow", emission=(1.0, 0.5, 0.25)))
    scenes.quad(scene, "floor", (0.0, 0.0, -1.5), (0.0, 0.0, 1.0), 3.0,
                scenes.material("floor", emission=(0.2, 0.4, 0.8)))
    volume = scenes.volume(scene, scale=(0.3, 0.3, 0.3))
    settings = dict(resolution=(2, 1, 1), samples=64, capture_resolution=32, fd_step=0.3,
                    emissive_lamps=False)  # both emitters in the capture, where the gradients are
    analytic = _bake(scene, volume, gradient_mode="ANALYTIC", **settings).volume.gradients
    finite = _bake(scene, volume, gradient_mode="FINITE_DIFFERENCE", **settings).volume.gradients
    difference = np.linalg.norm(analytic - finite) / np.linalg.norm(finite)
    assert difference < 0.08, difference
    # Not trivially small: the box pulls L00 towards +x, +y, +z, and the floor towards -z.
    assert np.min(finite[..., 0, 0, 0]) > 0.05


# Placement ----------------------------------------------------------------------------------------


def test_probe_positions_follow_a_rotated_scaled_empty(blender):
    """A small emitter at a known point: each probe's band-1 vector must point at it from where the
    Empty's own matrix (rotation and non-uniform scale) puts the probe."""
    import mathutils

    import scenes

    scene = blender.context.scene
    scenes.world(scene)
    target = np.array([0.2, -0.3, 2.5])
    scenes.box(scene, "target", tuple(target), 0.25, scenes.material("target", emission=(1.0, 1.0, 1.0)))
    volume = scenes.volume(scene, (0.3, -0.2, 0.1), (1.5, 0.7, 0.4))
    volume.rotation_euler = (0.4, -0.3, 0.8)
    blender.context.view_layer.update()
    result = _bake(scene, volume, resolution=(2, 2, 2), lmax=1, samples=8, capture_resolution=32,
                   gradient_mode="NONE")

    matrix = mathutils.Matrix.LocRotScale(mathutils.Vector((0.3, -0.2, 0.1)),
                                          mathutils.Euler((0.4, -0.3, 0.8)), mathutils.Vector((1.5, 0.7, 0.4)))
    local = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]  # C order, 2 per axis
    expected = np.array([tuple(matrix @ mathutils.Vector(point)) for point in local])
    np.testing.assert_allclose(result.volume.probe_positions().reshape(-1, 3), expected, atol=1e-6)

    band1 = result.volume.coefficients.reshape(8, 4, 3)[:, [3, 1, 2], 0]
    towards = target - expected
    cosines = np.sum(band1 * towards, axis=1) / (np.linalg.norm(band1, axis=1) * np.linalg.norm(towards, axis=1))
    assert np.degrees(np.arccos(np.min(cosines))) < 3.0, np.degrees(np.arccos(cosines))


# Scene integrity ----------------------------------------------------------------------------------


@pytest.fixture
def user_scene(blender):
    """A scene as a user leaves it: EEVEE, own camera, a lamp, a selection, frame 7, denoising on, Freestyle
    lines on (the capture turns them off: the bpy wheel crashed drawing them), a new scene's blue-noise
    pattern and a short scrambling distance (the capture film's are its own), and a second view layer
    while the one the bake renders through is off for rendering (the capture's layer renders alone:
    before, the first failed Blender's EXR writer and the second wrote no passes)."""
    import scenes

    scene = blender.context.scene
    scenes.world(scene, (0.3, 0.3, 0.3))
    cube = scenes.box(scene, "cube", (0.0, 0.0, 0.0), 0.3, scenes.material("red", (0.8, 0.1, 0.1)))
    camera = blender.data.objects.new("camera", blender.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    light = blender.data.objects.new("lamp", blender.data.lights.new("lamp", 'POINT'))
    light.location = (1.0, 1.0, 2.0)
    scene.collection.objects.link(light)
    scene.render.engine = 'BLENDER_EEVEE_NEXT' if blender.app.version < (5, 0, 0) else 'BLENDER_EEVEE'
    scene.cycles.samples = 37
    scene.cycles.use_denoising = True
    scene.render.use_freestyle = True
    if not blender.context.view_layer.freestyle_settings.linesets:
        blender.context.view_layer.freestyle_settings.linesets.new("lines")
    scene.cycles.sampling_pattern = 'AUTOMATIC'
    scene.cycles.scrambling_distance = 0.3
    scene.view_layers.new("other layer")
    blender.context.view_layer.use = False
    scene.render.resolution_x = 640
    scene.frame_set(7)
    cube.select_set(True)
    blender.context.view_layer.objects.active = cube
    volume = scenes.volume(scene, scale=(1.0, 1.0, 1.0))
    return scene, volume


def _settings():
    from sh_probes_addon.settings import BakeSettings

    return BakeSettings(resolution=(2, 1, 1), lmax=1, samples=2, capture_resolution=4, probes_per_render=1)


@pytest.fixture
def capture_dirs(monkeypatch, tmp_path):
    """The bake's temporary directories go to a private folder, so that other processes' cannot mix in;
    returns a function listing what is left there."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return lambda: sorted(os.listdir(folder))


def test_scene_is_unchanged_after_a_bake(user_scene, capture_dirs):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume

    scene, volume = user_scene
    before = scene_state.snapshot(scene)
    result = bake_volume(scene, volume, _settings())
    assert result.report["renders"] == 4  # two render chunks: a geometry and a radiance render each
    assert scene_state.snapshot(scene) == before
    assert capture_dirs() == []


@pytest.mark.parametrize("fault", [RuntimeError("injected render failure"), KeyboardInterrupt()],
                         ids=["exception", "interrupt"])
def test_scene_is_unchanged_after_a_failed_render(user_scene, capture_dirs, monkeypatch, fault):
    """The fault strikes the third render: the second chunk's geometry pass, after a whole chunk."""
    from sh_probes_addon.blender import bake as bake_module
    from sh_probes_addon.blender import capture_render, scene_state
    from sh_probes_addon.errors import BakeCancelled, BakeError

    scene, volume = user_scene
    original = capture_render.CaptureRenderer.render
    calls = []

    def failing_render(self, *args):
        calls.append(capture_dirs())  # the bake's images are in the private folder while it renders
        passes = original(self, *args)
        if len(calls) == 3:
            raise fault
        return passes

    monkeypatch.setattr(capture_render.CaptureRenderer, "render", failing_render)
    before = scene_state.snapshot(scene)
    expected = BakeCancelled if isinstance(fault, KeyboardInterrupt) else BakeError
    with pytest.raises(expected) as raised:
        bake_module.bake_volume(scene, volume, _settings())
    assert len(calls) == 3 and all(len(listed) == 1 for listed in calls)
    if expected is BakeError:
        assert not isinstance(raised.value, BakeCancelled) and "injected render failure" in str(raised.value)
    assert scene_state.snapshot(scene) == before
    assert capture_dirs() == []


def test_scene_is_unchanged_after_a_cancel(user_scene):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import Bake
    from sh_probes_addon.errors import BakeError

    scene, volume = user_scene
    before = scene_state.snapshot(scene)
    bake = Bake(scene, volume, _settings())
    bake.start()
    assert bake.step() is False  # one of two chunks rendered
    bake.cancel()
    assert scene_state.snapshot(scene) == before
    with pytest.raises(BakeError):
        bake.finish()


# Determinism --------------------------------------------------------------------------------------


def test_same_seed_is_bit_identical_and_chunks_merge_to_the_whole(blender):
    """Rerunning a bake, or baking it as two parts and merging them, gives the same bits; another
    seed gives other noise (so the comparison can fail)."""
    import scenes
    from sh_probes_addon import partition

    scene = blender.context.scene
    scenes.world(scene, (0.4, 0.5, 0.6))
    scenes.quad(scene, "floor", (0.0, 0.0, -0.6), (0.0, 0.0, 1.0), 4.0, scenes.material("floor", (0.7, 0.6, 0.5)))
    scenes.box(scene, "cube", (0.3, 0.2, 0.0), 0.15, scenes.material("cube", (0.2, 0.8, 0.3)))
    volume = scenes.volume(scene, scale=(0.6, 0.4, 0.3))
    settings = dict(resolution=(2, 1, 2), lmax=2, samples=4, capture_resolution=8, probes_per_render=2, seed=5)
    whole = _bake(scene, volume, **settings).volume
    again = _bake(scene, volume, **settings).volume
    assert whole.allclose(again, rtol=0.0, atol=0.0), whole.differences(again)
    parts = [_bake(scene, volume, part=(index, 2), **settings).volume for index in range(2)]
    merged = partition.merge(parts[::-1])
    assert merged.allclose(whole, rtol=0.0, atol=0.0), merged.differences(whole)
    other = _bake(scene, volume, **(settings | {"seed": 6})).volume
    assert not np.array_equal(other.coefficients, whole.coefficients)
