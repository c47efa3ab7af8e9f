"""plane_truth against closed forms: a Dirac sun (E = S max(0, cos theta), zero in shadow, and several
normals at one point), a constant world (E = pi L), a sunlit infinite wall seen with one bounce
(E = albedo S) and with none (E = 0), and an exact restore."""

import math

import numpy as np
import pytest

pytestmark = pytest.mark.render

SAMPLES = 8


def _scene(bpy):
    scene = bpy.context.scene
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = 2
    # A saved file names its output colour space; the factory scene leaves it unset, which no restore can repeat.
    scene.render.image_settings.linear_colorspace_settings.name = 'sRGB'
    return scene


def _sun(bpy, scene, strength, rotation=(0.0, 0.0, 0.0)):
    """A Dirac sun (angle 0); rotation (0, 0, 0) points it down, so its light arrives from +Z."""
    data = bpy.data.lights.new("sun", 'SUN')
    data.energy = strength
    data.angle = 0.0
    obj = bpy.data.objects.new("sun", data)
    obj.rotation_euler = rotation
    scene.collection.objects.link(obj)
    return obj


def test_sun_gives_strength_times_cosine_and_nothing_in_shadow(blender):
    import scenes
    from sh_probes_addon.blender.scene_state import snapshot
    from sh_probes_truth.plane import plane_truth

    scene = _scene(blender)
    scenes.world(scene)
    strength = 3.0
    tilt = math.radians(20.0)  # the sun's light arrives from (sin 20, 0, cos 20)
    _sun(blender, scene, strength, rotation=(0.0, tilt, 0.0))
    arrival = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    angles = np.radians([0.0, 35.0, 70.0, 89.0, 120.0, 180.0])
    normals = np.stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)], axis=1)
    points = np.stack([np.arange(len(angles)) * 0.5, np.zeros(len(angles)), np.zeros(len(angles))], axis=1)
    # A roof 1 m above one more point, which faces the sun, shades it completely.
    shaded = np.array([[0.0, 5.0, 0.0]])
    scenes.quad(scene, "roof", (shaded[0, 0] + math.tan(tilt), 5.0, 1.0), (0.0, 0.0, 1.0), 0.6)
    points = np.concatenate([points, shaded])
    normals = np.concatenate([normals, arrival[None]])
    before = snapshot(scene)

    irradiance = plane_truth(scene, points, normals, samples=SAMPLES)

    expected = strength * np.maximum(0.0, normals[:-1] @ arrival)
    np.testing.assert_allclose(irradiance[:-1], np.repeat(expected[:, None], 3, axis=1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(irradiance[-1], 0.0, atol=1e-4)
    assert snapshot(scene) == before


def test_normals_at_one_point_do_not_shade_each_other(blender):
    """Six axis normals at one point (six coincident planes, split over renders) under a sun from +Z."""
    import scenes
    from sh_probes_truth.plane import plane_truth, separated_layers

    scene = _scene(blender)
    scenes.world(scene)
    _sun(blender, scene, 2.0)
    normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.8, 0.6], [-0.8, 0.0, 0.6], [0.0, 0.0, -1.0]])
    points = np.zeros((5, 3))

    irradiance = plane_truth(scene, points, normals, samples=2)

    assert list(separated_layers(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.001], [1.0, 0.0, 0.0]]), 0.02)) == [0, 1, 0]
    np.testing.assert_allclose(irradiance[:, 1], 2.0 * np.maximum(normals[:, 2], 0.0), rtol=1e-4, atol=1e-5)


def test_constant_world_gives_pi_l_for_any_normal(blender, rng):
    import scenes
    from sh_probes_truth.plane import plane_truth

    scene = _scene(blender)
    radiance = np.array([0.5, 0.25, 2.0])
    scenes.world(scene, tuple(radiance))
    normals = rng.normal(size=(6, 3))
    points = rng.uniform(-3.0, 3.0, size=(6, 3))

    irradiance, error = plane_truth(scene, points, normals, samples=SAMPLES, with_error=True)

    np.testing.assert_allclose(irradiance, np.pi * np.tile(radiance, (6, 1)), rtol=5e-3)
    assert np.all(error <= 5e-3 * np.pi * radiance)


@pytest.mark.parametrize("bounces", [0, 1])
def test_truth_renders_with_the_scenes_own_bounces(blender, bounces):
    """A plane facing down at a floor under a sun: with one bounce it receives the floor's reflected
    sun (an infinite wall of albedo a under a sun S has radiance a S / pi, so E = a S), with none it
    receives nothing (the sun is behind it)."""
    import scenes
    from sh_probes_truth.plane import PLANE_SIZE, plane_truth

    scene = _scene(blender)
    scene.cycles.max_bounces = scene.cycles.diffuse_bounces = bounces
    scenes.world(scene)
    albedo, strength, height = 0.5, 2.0, 0.1
    _sun(blender, scene, strength)
    scenes.quad(scene, "floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 400.0, scenes.material("grey", (albedo,) * 3))

    irradiance = plane_truth(scene, [[0.0, 0.0, height]], [[0.0, 0.0, -1.0]], samples=SAMPLES)

    # The plane shades the floor below it: a patch of solid angle size^2 / h^2 at normal incidence.
    shadow = PLANE_SIZE ** 2 / height ** 2 / math.pi
    np.testing.assert_allclose(irradiance[0], bounces * albedo * strength * (1.0 - shadow), rtol=5e-3, atol=1e-6)
    assert scene.cycles.max_bounces == bounces


def test_bad_input_raises_and_leaves_the_scene_alone(blender):
    import scenes
    from sh_probes_addon.blender.scene_state import snapshot
    from sh_probes_addon.errors import BakeError
    from sh_probes_truth.plane import plane_truth

    scene = _scene(blender)
    scenes.world(scene, (1.0, 1.0, 1.0))
    override = scenes.material("override")
    before = snapshot(scene)
    for points, normals, message in (
        ([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], "non-zero length"),
        ([[0.0, 0.0, math.nan]], [[0.0, 0.0, 1.0]], "NaN"),
        ([[0.0, 0.0, 0.0]] * 2, [[0.0, 0.0, 1.0]], "differ in shape"),
    ):
        with pytest.raises(BakeError, match=message):
            plane_truth(scene, points, normals, samples=1)
    scene.view_layers[0].material_override = override
    with pytest.raises(BakeError, match="material override"):
        plane_truth(scene, [[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], samples=1)
    scene.view_layers[0].material_override = None
    assert snapshot(scene) == before
