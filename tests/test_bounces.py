"""Bounce accounting against closed forms: a probe holds what a diffuse surface at its position receives
in a render with the scene's own light paths (docs/capture.md, "Light paths").

In a closed box whose walls all emit Le and reflect with albedo a, a render with N bounces delivers
E / (pi Le) = 1 + a + ... + a^N to a surface inside (Cycles adds direct light at the last vertex too;
measured with a 2 cm white plane at 512 spp: 0.999, 1.598, 1.959, 2.304 for N = 0, 1, 2, 4). A capture
with the scene's bounces would hold one term more."""

import numpy as np
import pytest

pytestmark = pytest.mark.render

ALBEDO, EMISSION, HALF = 0.6, 0.5, 2.0


def _wall_material(bpy):
    """Diffuse of albedo ALBEDO plus emission of radiance EMISSION."""
    material = bpy.data.materials.new("wall")
    if material.node_tree is None:
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    nodes.clear()
    output = nodes.new("ShaderNodeOutputMaterial")
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1.0)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (EMISSION, EMISSION, EMISSION, 1.0)
    emission.inputs["Strength"].default_value = 1.0
    add = nodes.new("ShaderNodeAddShader")
    links.new(diffuse.outputs[0], add.inputs[0])
    links.new(emission.outputs[0], add.inputs[1])
    links.new(add.outputs[0], output.inputs["Surface"])
    return material


def _enclosure(bpy, bounces):
    """A closed 4 m box of emissive walls facing inwards and a one-probe volume off its centre."""
    import scenes

    scene = bpy.context.scene
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = 2
    scene.render.image_settings.linear_colorspace_settings.name = 'sRGB'  # a value restore can repeat
    scene.cycles.max_bounces = scene.cycles.diffuse_bounces = bounces
    scenes.world(scene)
    material = _wall_material(bpy)
    for axis in range(3):
        for sign in (1.0, -1.0):
            centre, normal = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            centre[axis], normal[axis] = sign * HALF, -sign
            scenes.quad(scene, f"wall {axis} {sign}", tuple(centre), tuple(normal), 2.0 * HALF + 1e-3, material)
    return scene, scenes.volume(scene, location=(0.3, -0.2, 0.1), scale=(0.5, 0.5, 0.5))


@pytest.mark.parametrize("bounces", [0, 1, 2, 4])
def test_enclosure_probe_holds_the_series_a_render_delivers(blender, bounces):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene, volume_object = _enclosure(blender, bounces)
    before = scene_state.snapshot(scene)
    settings = BakeSettings(resolution=(1, 1, 1), lmax=1, samples=32, capture_resolution=8,
                            gradient_mode="NONE", include_lamps=False)
    result = bake_volume(scene, volume_object, settings)
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []

    expected = sum(ALBEDO ** k for k in range(bounces + 1))
    normals = np.eye(3)[[0, 1, 2, 0, 1, 2]] * np.array([[1.0], [1.0], [1.0], [-1.0], [-1.0], [-1.0]])
    measured = result.volume.irradiance(np.tile([[0.3, -0.2, 0.1]], (6, 1)), normals)[:, 0] / (np.pi * EMISSION)
    noise = result.report["noise"]["max"]
    # Monte Carlo: 4 standard errors of L00 plus the band-1 leak of a noisy uniform field; one term
    # more (today's capture, 1 + ... + a^(N+1)) is 3 % or more above.
    np.testing.assert_allclose(measured, expected, rtol=4.0 * noise + 5e-3)
    assert abs(measured.mean() - (expected + ALBEDO ** (bounces + 1))) > 0.02 * expected
    assert result.report["capture_light_paths"]["emission_only"] == (bounces == 0)


@pytest.mark.parametrize("lamp_bounces", [0, 1, 1024])
def test_a_lamps_own_bounce_limit_reaches_one_bounce_fewer(blender, lamp_bounces):
    """A sun S straight down on a floor of albedo a, one scene bounce: the floor's radiance a S / pi
    fills the lower hemisphere, so L00 = sqrt(4 pi) a S / (2 pi). A lamp limited to 0 bounces lights only
    the surface itself (left to the analytic lamps), so the capture must see a dark floor."""
    import math

    import scenes
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene = blender.context.scene
    scene.render.image_settings.linear_colorspace_settings.name = 'sRGB'
    scene.cycles.max_bounces = scene.cycles.diffuse_bounces = 1
    scenes.world(scene)
    albedo, strength = 0.5, 2.0
    scenes.quad(scene, "floor", (0.0, 0.0, -0.5), (0.0, 0.0, 1.0), 400.0, scenes.material("grey", (albedo,) * 3))
    sun = blender.data.lights.new("sun", 'SUN')
    sun.energy, sun.angle = strength, 0.0
    sun.cycles.max_bounces = lamp_bounces
    scene.collection.objects.link(blender.data.objects.new("sun", sun))
    volume_object = scenes.volume(scene, scale=(0.1, 0.1, 0.1))
    before = scene_state.snapshot(scene)
    settings = BakeSettings(resolution=(1, 1, 1), lmax=1, samples=64, capture_resolution=16,
                            gradient_mode="NONE", include_lamps=False)
    result = bake_volume(scene, volume_object, settings)
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    assert sun.energy == strength and sun.cycles.max_bounces == lamp_bounces
    l00 = result.volume.coefficients.reshape(-1, 4, 3)[0, 0]
    expected = min(lamp_bounces, 1) * math.sqrt(4.0 * math.pi) * albedo * strength / (2.0 * math.pi)
    np.testing.assert_allclose(l00, expected, rtol=1e-2, atol=1e-6)


def test_fast_gi_and_bounces_are_restored_and_reported(blender):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene, volume_object = _enclosure(blender, 5)
    cycles = scene.cycles
    cycles.diffuse_bounces, cycles.glossy_bounces, cycles.use_fast_gi, cycles.ao_bounces_render = 3, 2, True, 3
    before = scene_state.snapshot(scene)
    result = bake_volume(scene, volume_object, BakeSettings(resolution=(1, 1, 1), lmax=0, samples=2,
                                                            capture_resolution=4, gradient_mode="NONE"))
    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    assert result.report["capture_light_paths"] == {
        "max_bounces": 4, "diffuse_bounces": 2, "ao_bounces_render": 2, "emission_only": False}
    assert result.report["light_paths"]["max_bounces"] == 5



# Free points of the demo room (clear of its furniture, lamps and the sun patch's edges) and normals.
ROOM_POINTS = np.array([[0.5, 0.0, 1.2], [-1.0, -1.0, 1.6], [1.4, 0.6, 1.5], [0.2, 0.9, 0.5],
                        [-0.3, -1.2, 0.4], [1.6, -0.4, 0.3]])
ROOM_NORMALS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -0.6, -0.8], [-0.6, 0.0, 0.8],
                         [0.0, 1.0, 0.0], [0.48, 0.6, -0.64]])


@pytest.mark.slow
def test_a_probe_at_a_point_holds_the_plane_truth_of_the_demo_room(addon):
    """A one-probe volume baked exactly at each point (no interpolation; lamps on the fly, so only the
    captured light is truncated) against the plane truth, at 256 spp. Order 4: at order 2 the truncation
    of the small bright ceiling panel alone costs 2 % here (measured median 2.0 %, order 4 0.4 %, order 6
    0.45 %). With the scene's own bounces in the capture every point read 5 % to 18 % too bright."""
    import scenes
    from sh_probes_addon.blender import demo_scene
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings
    from sh_probes_truth.plane import plane_truth

    scene = addon.context.scene
    demo_scene.build_room(scene, resolution=(1, 1, 1))
    settings = BakeSettings(resolution=(1, 1, 1), lmax=4, samples=256, capture_resolution=24,
                            lamp_mode="ON_THE_FLY")
    estimate = np.empty((len(ROOM_POINTS), 3))
    for number, (point, normal) in enumerate(zip(ROOM_POINTS, ROOM_NORMALS)):
        probe = scenes.volume(scene, location=tuple(point), scale=(0.05, 0.05, 0.05), name=f"probe {number}")
        estimate[number] = bake_volume(scene, probe, settings).volume.irradiance(point[None], normal[None])[0]
    reference, error = plane_truth(scene, ROOM_POINTS, ROOM_NORMALS, samples=4096, pixels=4, with_error=True)
    relative = np.linalg.norm(estimate - reference, axis=1) / np.linalg.norm(reference, axis=1)
    assert np.all(np.linalg.norm(error, axis=1) < 0.01 * np.linalg.norm(reference, axis=1))  # the truth's noise
    assert np.median(relative) < 0.01, relative
