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


def test_capture_samples_land_uniformly_inside_their_pixel(blender, tmp_path):
    """Under a white world each pixel reads the mean sub-pixel position of its samples. Cycles puts every
    pixel's first sample at the centre whatever the seed (0.5 in every pixel, spread 0), which weighs
    the centre 1/N in an N-sample capture; the capture film skips it, so one sample per pixel lands
    uniformly: mean 1/2 and spread 1/sqrt(12) over the 32 x 32 pixels, and a second seed moves it."""
    import scenes
    from sh_probes_addon.blender import capture_io, osl_camera
    from sh_probes_addon.blender.capture_render import render_view_layer, use_capture_film, use_capture_samples
    from sh_probes_addon.blender.scene_state import SceneChanges

    size = 32
    scene = blender.context.scene
    scenes.world(scene, (1.0, 1.0, 1.0))
    camera = blender.data.cameras.new("sub-pixel probe")
    scene.camera = blender.data.objects.new("sub-pixel probe", camera)
    scene.collection.objects.link(scene.camera)
    osl_camera.configure_custom(camera, osl_camera.compile_source(PROBE_CAMERA.format(size=size), str(tmp_path)))
    changes = SceneChanges()
    use_capture_film(changes, scene)
    changes.set(scene.render, "resolution_x", size)
    changes.set(scene.render, "resolution_y", size)
    use_capture_samples(changes, scene.cycles, 1)
    reads = []
    for seed in (0, 1):
        stem = os.path.join(tmp_path, f"seed_{seed}")
        changes.set(scene.cycles, "seed", seed)
        changes.set(scene.render, "filepath", stem)
        passes, _ = capture_io.render_capture(scene, render_view_layer(scene), stem, "sub-pixel probe")
        reads.append(passes["combined"][..., :2].astype(np.float64))
    changes.restore()
    for read in reads:
        assert np.all((read >= 0.0) & (read < 1.0))
        np.testing.assert_allclose(read.mean(axis=(0, 1)), 0.5, atol=0.03)  # 1 / sqrt(12 * 1024) = 0.009
        np.testing.assert_allclose(read.std(axis=(0, 1)), 1.0 / math.sqrt(12.0), rtol=0.1)
    assert np.mean(np.abs(reads[0] - reads[1])) > 0.2  # independent per seed (1/3 for two uniforms)
