"""The capture film's sub-pixel sample positions, measured in a Cycles render (bpy)."""

import math
import os

import numpy as np
import pytest

pytestmark = pytest.mark.render

# An OSL camera whose throughput is where each sample lands inside its pixel: (x, y) fractions, blue 1.
PROBE_CAMERA = """
shader sub_pixel_position(output point position = point(0, 0, 0), output vector direction = vector(0, 0, 1),
                          output color throughput = color(0))
{{
    point raster = camera_shader_raster_position();
    float x = raster[0] * {size}.0;
    float y = (1.0 - raster[1]) * {size}.0;
    throughput = color(x - floor(x), y - floor(y), 1.0);
}}
"""
SIZE = 32


@pytest.fixture
def sub_pixel_render(blender, tmp_path):
    """``render(samples, seed)``: the mean sub-pixel (x, y) of each pixel's samples, (SIZE, SIZE, 2), in a
    capture-film render under a white world, of a scene whose own sampling settings would correlate
    renders and pixels; the scene is restored afterwards."""
    import scenes
    from sh_probes_addon.blender import capture_io, osl_camera
    from sh_probes_addon.blender.capture_render import render_view_layer, use_capture_film, use_capture_samples
    from sh_probes_addon.blender.scene_state import SceneChanges

    scene = blender.context.scene
    # A user's scene at its worst for the capture: the blue-noise pattern of a new scene (5.0's empty
    # factory scene has Tabulated Sobol) and every pixel on one sample sequence.
    scene.cycles.sampling_pattern = 'AUTOMATIC'
    scene.cycles.scrambling_distance = 0.0
    scene.cycles.auto_scrambling_distance = True
    scenes.world(scene, (1.0, 1.0, 1.0))
    camera = blender.data.cameras.new("sub-pixel probe")
    scene.camera = blender.data.objects.new("sub-pixel probe", camera)
    scene.collection.objects.link(scene.camera)
    osl_camera.configure_custom(camera, osl_camera.compile_source(PROBE_CAMERA.format(size=SIZE), str(tmp_path)))
    changes = SceneChanges()
    use_capture_film(changes, scene)
    changes.set(scene.render, "resolution_x", SIZE)
    changes.set(scene.render, "resolution_y", SIZE)
    renders = []

    def render(samples, seed):
        use_capture_samples(changes, scene.cycles, samples)
        changes.set(scene.cycles, "seed", seed)
        stem = os.path.join(tmp_path, f"render_{len(renders)}")
        renders.append(stem)
        changes.set(scene.render, "filepath", stem)
        passes, _ = capture_io.render_capture(scene, render_view_layer(scene), stem, "sub-pixel probe")
        return passes["combined"][..., :2].astype(np.float64)

    yield render
    changes.restore()


def test_capture_samples_land_uniformly_inside_their_pixel(sub_pixel_render):
    """Under a white world each pixel reads the mean sub-pixel position of its samples. Cycles puts every
    pixel's first sample at the centre whatever the seed (0.5 in every pixel, spread 0), which weighs
    the centre 1/N in an N-sample capture; the capture film skips it, so one sample per pixel lands
    uniformly: mean 1/2 and spread 1/sqrt(12) over the 32 x 32 pixels (the scene's scrambling distance 0
    would put every pixel's sample at one place: spread 0), and a second seed moves it."""
    reads = [sub_pixel_render(1, seed) for seed in (0, 1)]
    for read in reads:
        assert np.all((read >= 0.0) & (read < 1.0))
        np.testing.assert_allclose(read.mean(axis=(0, 1)), 0.5, atol=0.03)  # 1 / sqrt(12 * 1024) = 0.009
        np.testing.assert_allclose(read.std(axis=(0, 1)), 1.0 / math.sqrt(12.0), rtol=0.1)
    assert np.mean(np.abs(reads[0] - reads[1])) > 0.2  # independent per seed (1/3 for two uniforms)


def test_a_capture_render_does_not_depend_on_the_renders_before_it(sub_pixel_render):
    """A render at 4 samples lands its samples where it did before a 32-sample render of the same
    session: a resumed bake renders what an uninterrupted one did. Under Cycles' blue-noise pattern
    (AUTOMATIC) it did not: it moved samples by up to 0.38 of a pixel."""
    before = sub_pixel_render(4, 5)
    sub_pixel_render(32, 9)
    after = sub_pixel_render(4, 5)
    np.testing.assert_array_equal(after, before)


def test_the_capture_film_renders_without_freestyle_and_gives_the_scene_back(blender):
    """Freestyle would draw its strokes over the capture's tiles (the bpy wheel crashed drawing them in the
    benchmark room), so the capture film turns it off, and restoring the changes turns it back on."""
    from sh_probes_addon.blender.capture_render import use_capture_film
    from sh_probes_addon.blender.scene_state import SceneChanges

    scene = blender.context.scene
    scene.render.use_freestyle = True
    changes = SceneChanges()
    use_capture_film(changes, scene)
    assert scene.render.use_freestyle is False
    changes.restore()
    assert scene.render.use_freestyle is True
