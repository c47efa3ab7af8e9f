"""What EEVEE does to the numbers a shader reads and writes: texture precision, filtering, film.

Run:   .venv/bin/python benchmarks/eevee_precision.py

Each measurement renders a plane filling an orthographic camera, its material an emission of the quantity
measured, with EEVEE at 1 TAA sample into a 32-bit EXR (docs/preview.md, "EEVEE"):

- atlas precision: a 1 x 1 float image holding 1 + 2^-12, read with a closest-texel lookup, minus 1, times
  2^12 (so the film's own precision does not matter): 1 when the texture keeps 32-bit floats, 0 when it is
  rounded to half floats; with ``use_half_precision`` off (as the preview's atlas) and on;
- film precision: a constant emission 1 + 2^-12 (0 in units of 2^-12 when the film holds half floats);
- 'Linear' filtering: a 2 x 1 image [0, 1] read across the frame from the first texel's centre to the
  second's, where exact bilinear filtering gives the pixel's position: the largest deviation from that
  ramp, and the same with 'Closest' lookups at the texel centres of a 512 x 1 image holding the ramp.
"""

import os
import shutil
import tempfile

import numpy as np
import OpenEXR

import common  # noqa: I001  (puts the repository on sys.path)
import bpy

from sh_probes_addon.blender.compat import eevee_engine, node_tree
from sh_probes_addon.blender.node_builder import NodeBuilder, socket
from tradeoff import silenced_stdout

WIDTH = 512


def _image(name, pixels, half=False):
    """A packed non-colour float image of RGBA ``pixels`` (width, 4), one row."""
    image = bpy.data.images.new(name, len(pixels), 1, alpha=True, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "CHANNEL_PACKED"
    image.use_half_precision = half
    image.pixels.foreach_set(np.asarray(pixels, dtype=np.float32).ravel())
    image.pack()
    return image


def _emission(material, image=None, interpolation="Closest", u_range=(0.0, 1.0), scale=1.0, offset=0.0,
              constant=None):
    """Emission of ``scale`` * (texel - ``offset``) with u running over ``u_range`` across the plane, or of
    ``constant``."""
    material.node_tree.nodes.clear()
    nodes = NodeBuilder(material.node_tree)
    emission = nodes.node("ShaderNodeEmission")
    if constant is not None:
        nodes.feed_inputs(emission, {"Color": (constant, constant, constant, 1.0)})
    else:
        x = nodes.separate(socket(nodes.node("ShaderNodeNewGeometry").outputs, "Position"))[0]
        # The plane spans x in [-1, 1]: u = low + (x + 1) / 2 (high - low).
        half_span = 0.5 * (u_range[1] - u_range[0])
        u = nodes.math("MULTIPLY_ADD", x, half_span, u_range[0] + half_span)
        texture = nodes.node("ShaderNodeTexImage", image=image, interpolation=interpolation, extension="EXTEND")
        nodes.feed_inputs(texture, {"Vector": nodes.combine(u, 0.5, 0.0)})
        value = nodes.vector("MULTIPLY_ADD", socket(texture.outputs, "Color"), (scale,) * 3, (-offset * scale,) * 3)
        nodes.feed_inputs(emission, {"Color": value})
    output = nodes.node("ShaderNodeOutputMaterial")
    nodes.feed_inputs(output, {"Surface": socket(emission.outputs, "Emission")})


def _render(scene, directory):
    """The frame's middle row, red channel, (WIDTH,) float64."""
    path = os.path.join(directory, "frame.exr")
    scene.render.filepath = path
    with silenced_stdout():
        bpy.ops.render.render(write_still=True)
    with OpenEXR.File(path) as exr:
        return np.array(exr.channels()["RGBA"].pixels, dtype=np.float64)[2, :, 0]


def main():
    scene = common.fresh_scene()
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    material = bpy.data.materials.new("Measured")
    node_tree(material)
    bpy.context.object.data.materials.append(material)
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.type = 'ORTHO'
    camera.data.ortho_scale = 2.0
    camera.location = (0.0, 0.0, 2.0)
    scene.collection.objects.link(camera)
    scene.camera = camera
    settings = scene.render
    settings.engine = eevee_engine()
    settings.resolution_x, settings.resolution_y, settings.resolution_percentage = WIDTH, 4, 100
    scene.eevee.taa_render_samples = 1
    scene.view_settings.view_transform = 'Standard'
    settings.image_settings.file_format = 'OPEN_EXR'
    settings.image_settings.color_depth = '32'
    ramp = (np.arange(WIDTH) + 0.5) / WIDTH  # pixel centres across the frame
    directory = tempfile.mkdtemp(prefix="sh_probes_eevee_precision_")
    rows = []
    try:
        for half in (False, True):
            _emission(material, _image(f"one {half}", [[1.0 + 2.0**-12, 0.0, 0.0, 1.0]], half), scale=2.0**12,
                      offset=1.0)
            rows.append([f"atlas texel 1 + 2^-12, use_half_precision {'on' if half else 'off'}",
                         f"(texel - 1) * 2^12 = {np.median(_render(scene, directory)):.3f}"])
        _emission(material, constant=1.0 + 2.0**-12)
        film = (np.median(_render(scene, directory)) - 1.0) * 2.0**12
        rows.append(["film: emission 1 + 2^-12", f"(rendered - 1) * 2^12 = {film:.3f}"])
        # u from the first texel's centre (0.25) to the second's (0.75): exact bilinear filtering gives the ramp.
        _emission(material, _image("pair", [[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]]), "Linear", (0.25, 0.75))
        linear = _render(scene, directory) - ramp
        rows.append(["'Linear' across one texel (2 x 1 image [0, 1])",
                     f"largest deviation {np.abs(linear).max():.4f}, "
                     f"at the middle {np.abs(linear[WIDTH // 2 - 8:WIDTH // 2 + 8]).max():.4f}"])
        pixels = np.zeros((WIDTH, 4))
        pixels[:, 0], pixels[:, 3] = ramp, 1.0
        _emission(material, _image("ramp", pixels), "Closest", (0.0, 1.0))
        rows.append(["'Closest' at texel centres (512 x 1 ramp image)",
                     f"largest deviation {np.abs(_render(scene, directory) - ramp).max():.2e}"])
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    print(f"\nEEVEE precision, Blender {bpy.app.version_string}, 1 TAA sample")
    print(common.markdown_table(["measurement", "result"], rows))


if __name__ == "__main__":
    main()
