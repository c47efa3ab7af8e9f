"""What the preview material costs: EEVEE's uniform block, and frame times against a plain diffuse frame.

Run:   .venv-4.5/bin/python benchmarks/preview_cost.py uniforms [--orders 1 2 4] [--lamps 0 1 5 8] [--refinements 1 2]
           [--relocated]
       .venv/bin/python benchmarks/preview_cost.py frames [--engines CYCLES EEVEE] [--orders 2 4] [--refinements 1 2]
           [--repeats 5] [--relocated]
       .venv/bin/python benchmarks/preview_cost.py build [--orders 1 2 4] [--repeats 5]

Both use a volume of a 3 x 4 x 2 grid with gradients and on-the-fly lamps of every kind in turn (point,
sphere, spot, sun, rectangle, disc, ...; a round area lamp is 64 edges of node graph): only the graph's
structure matters, not the values (docs/preview.md, "Cost and structure"). With ``--relocated`` each
setting is measured again with two of its probes relocated, whose side weights the graph then computes
(docs/accuracy.md, "Relocated probes").

``uniforms``: EEVEE keeps a material's node constants in one uniform block, ``node_tree`` (unlinked
inputs that show their value, image textures' mapping matrices); Blender 4.5's EEVEE refuses to link a
shader whose block passes the GPU's limit (64 KB in software GL) and names both sizes only then
("Uniform block node_tree too big (SIZE/LIMIT)"). So each measurement renders, in its own Blender
process, the preview on a small plane with a known pad added to the material: PAD_TEXTURES image
textures with a texture mapping, PAD_BYTES each (measured: SIZE grows by exactly that per texture),
enough to pass the limit on their own. The block then is SIZE - PAD_TEXTURES PAD_BYTES. Printed per order,
lamp count and visibility refinement (2: the lamps' visibility in its own atlas), with the limit.

``frames``: a plane and a smooth sphere seen from above (FRAME_SIZE pixels, FRAME_SAMPLES samples), once
with a plain white diffuse material lit by the world only and once with the preview material of each
order and visibility refinement (5 lamps); each rendered once (EEVEE compiles its shaders then; that
frame's time is printed), then ``--repeats`` times: the median frame times (wall clock and this process's
CPU seconds) and their ratios.

``build``: seconds ``apply_preview`` takes to (re)build the node group, its inner groups and atlas per
order (5 lamps), median of ``--repeats`` rebuilds after a first build, and the main group's node count.
"""

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import common  # noqa: I001  (puts the repository on sys.path)
import bpy

from eevee_compare import render
from sh_probes_addon.blender import preview
from sh_probes_addon.blender.compat import eevee_engine, node_tree
from sh_probes_addon.blender.node_builder import NodeBuilder, socket

PAD_BYTES = 96  # an image texture's mapping in the block: a 4 x 4 matrix and two bounds (vec3 + padding)
PAD_TEXTURES = 683  # 65568 bytes: over the 64 KB limit on its own
FRAME_SIZE = 160
FRAME_SAMPLES = 4
TOO_BIG = re.compile(r"Uniform block node_tree too big \((\d+)/(\d+)\)")


def volume(lmax, lamp_count, refinement=1, relocated=False):
    """A ProbeVolume with gradients and ``lamp_count`` on-the-fly lamps (point, sphere, spot, sun,
    rectangle, disc, ...) whose visibility grid is ``refinement`` times finer than the probes' (its own
    atlas and lookup when above 1), and, if ``relocated``, two relocated probes; only the graph's structure
    matters here, not the values."""
    from mathutils import Euler, Matrix

    from sh_probes_addon import sh, visibility_grid
    from sh_probes_addon.lamps import Lamp
    from sh_probes_addon.volume import ProbeVolume, local_from_grid

    def placed(location, rotation=(0.3, -0.2, 0.1)):
        matrix = Matrix.Translation(location) @ Euler(rotation).to_matrix().to_4x4()
        return [list(row) for row in matrix]

    kinds = [
        {"kind": "POINT", "radius": 0.15},
        {"kind": "POINT", "radius": 0.2, "soft_falloff": False},
        {"kind": "SPOT", "spot_size": math.radians(70.0), "spot_blend": 0.4},
        {"kind": "SUN", "angle": 0.2},
        {"kind": "AREA", "shape": "RECTANGLE", "size": 0.6, "size_y": 0.3},
        {"kind": "AREA", "shape": "DISK", "size": 0.5},
    ]
    lamps = []
    for number in range(lamp_count):
        settings = dict(kinds[number % len(kinds)])
        kind = settings.pop("kind")
        lamps.append(Lamp(kind, f"lamp {number}", (1.0, 1.0, 1.0), 10.0, placed((0.3 * number, 0.5, 1.5)),
                          mode="ON_THE_FLY", **settings))
    resolution = (3, 4, 2)
    count = sh.coeff_count(lmax)
    coefficients = np.ones(resolution + (count, 3))
    fine = visibility_grid.fine_resolution(resolution, refinement)
    relocation = np.zeros(resolution + (3,))
    if relocated:
        relocation[1, 1, 0] = (0.05, 0.0, 0.02)
        relocation[2, 3, 1] = (0.0, -0.04, 0.0)
    return ProbeVolume(resolution, local_from_grid(resolution, 1.0), lmax, coefficients,
                       np.zeros(resolution + (3, count, 3)), lamps=lamps, visibility_refinement=refinement,
                       lamp_visibility=np.ones((lamp_count,) + fine) if lamps else None, relocation=relocation)


def _colour_mix(nodes, a, b, factor):
    """Colour Mix node a + factor (b - a); only an unlinked ``b`` is a uniform (the
    other unlinked inputs are shader constants, hide_value)."""
    mix = nodes.node("ShaderNodeMix", data_type="RGBA", clamp_factor=False)
    nodes.feed_inputs(mix, {"A_Color": a, "B_Color": b, "Factor_Float": factor})
    for target in mix.inputs:
        target.hide_value = not (target.identifier == "B_Color" or target.is_linked)
    return socket(mix.outputs, "Result_Color")


def _tree_sum(nodes, colours, weight):
    """Pairwise colour mixes of ``colours`` down to one (a balanced tree keeps the shader's chains short)."""
    while len(colours) > 1:
        colours = [_colour_mix(nodes, colours[i], colours[i + 1], weight) if i + 1 < len(colours) else colours[i]
                   for i in range(0, len(colours), 2)]
    return colours[0]


def add_pad(material, textures):
    """Mix ``textures`` image texture nodes into the preview material's emission with weight 0. Each one
    has a texture mapping (a translation), whose matrix and bounds EEVEE keeps in the uniform block:
    PAD_BYTES each. Their weights are Backfacing (0 here), which varies per pixel, so no part of the pad
    can be folded into a constant."""
    image = bpy.data.images.new("Uniform Pad", 1, 1, float_buffer=True)
    nodes = NodeBuilder(material.node_tree)
    colours = []
    for number in range(textures):
        texture = nodes.node("ShaderNodeTexImage", image=image)
        texture.texture_mapping.translation = (1e-3 * (number + 1), 0.0, 0.0)
        colours.append(socket(texture.outputs, "Color"))
    emission = next(node for node in material.node_tree.nodes if node.bl_idname == "ShaderNodeEmission")
    diffuse = emission.inputs["Color"].links[0].from_socket
    backfacing = socket(nodes.node("ShaderNodeNewGeometry").outputs, "Backfacing")
    nodes.feed(emission.inputs["Color"], _colour_mix(nodes, diffuse, _tree_sum(nodes, colours, backfacing), backfacing))


def top_camera(scene, width):
    """The scene's camera: orthographic, ``width`` metres across, looking down from 10 m."""
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = width
    camera.location = (0.0, 0.0, 10.0)
    scene.collection.objects.link(camera)
    scene.camera = camera


def measure_one(lmax, lamp_count, refinement, relocated):
    """In this process: render the padded preview in EEVEE (4 x 4 pixels); EEVEE prints the block size."""
    scene = common.fresh_scene()
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.object
    top_camera(scene, 2.0)
    scene.render.resolution_x = scene.render.resolution_y = 4
    add_pad(preview.apply_preview([plane], volume(lmax, lamp_count, refinement, bool(relocated)), "Volume"),
            PAD_TEXTURES)
    scene.render.engine = eevee_engine()
    scene.eevee.taa_render_samples = 1
    scene.render.filepath = os.path.join(os.environ.get("TMPDIR", "/tmp"), "sh_probes_eevee_uniforms.png")
    bpy.ops.render.render(write_still=True)


def block_size(lmax, lamp_count, refinement, relocated):
    """(block bytes, limit bytes) of the preview of an order-``lmax`` volume with ``lamp_count`` lamps."""
    command = [sys.executable, os.path.abspath(__file__), "uniforms", "--one", str(lmax), str(lamp_count),
               str(refinement), str(int(relocated))]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    sizes = TOO_BIG.findall(result.stdout + result.stderr)
    if not sizes:
        raise SystemExit(f"order {lmax}, {lamp_count} lamps: EEVEE printed no block size\n{result.stdout[-2000:]}")
    size, limit = map(int, sizes[-1])
    return size - PAD_BYTES * PAD_TEXTURES, limit


def frames_scene():
    """A plane and a smooth sphere under an orthographic camera looking down; returns (scene, objects)."""
    scene = common.fresh_scene()
    bpy.ops.mesh.primitive_plane_add(size=3.2, location=(0.0, 0.0, -0.6), rotation=(0.25, -0.15, 0.0))
    plane = bpy.context.object
    bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16, radius=0.55, location=(0.35, 0.15, 0.05))
    sphere = bpy.context.object
    bpy.ops.object.shade_smooth()
    top_camera(scene, 3.2)
    world = bpy.data.worlds.new("Grey")
    world.color = (0.3, 0.3, 0.3)
    scene.world = world
    return scene, [plane, sphere]


def plain_material():
    """White diffuse: the default node tree's Principled BSDF with base colour 1 and roughness 1."""
    material = bpy.data.materials.new("Plain")
    principled = next(node for node in node_tree(material).nodes if node.bl_idname == "ShaderNodeBsdfPrincipled")
    socket(principled.inputs, "Base Color").default_value = (1.0, 1.0, 1.0, 1.0)
    socket(principled.inputs, "Roughness").default_value = 1.0
    return material


def frame_seconds(scene, engine, repeats, directory):
    """(wall, CPU) seconds of the warm-up frame (EEVEE compiles the material's shaders then) and of
    ``repeats`` more. CPU seconds are this process's, render threads included: on a machine shared with
    other work they move far less than the wall clock."""
    seconds = []
    for number in range(repeats + 1):
        started, started_cpu = time.perf_counter(), time.process_time()
        render(scene, engine, FRAME_SIZE, FRAME_SAMPLES, directory, f"frame{number}")
        seconds.append((time.perf_counter() - started, time.process_time() - started_cpu))
    return seconds[0], seconds[1:]


def _medians(seconds):
    return tuple(statistics.median(column) for column in zip(*seconds))


def frames(engines, orders, refinements, repeats, relocations):
    scene, objects = frames_scene()
    white = plain_material()
    rows = []
    with tempfile.TemporaryDirectory(prefix="sh_probes_preview_cost_") as directory:
        for engine in engines:
            engine = eevee_engine() if engine == "EEVEE" else engine
            for obj in objects:
                obj.data.materials.clear()
                obj.data.materials.append(white)
            plain_first, plain_seconds = frame_seconds(scene, engine, repeats, directory)
            print(f"{engine}: plain {plain_first}, then {plain_seconds}", flush=True)
            plain, plain_cpu = _medians(plain_seconds)
            for lmax in orders:
                for refinement in refinements:
                    for relocated in relocations:
                        preview.apply_preview(objects, volume(lmax, 5, refinement, relocated), "Volume")
                        preview_first, previewed = frame_seconds(scene, engine, repeats, directory)
                        preview.remove_preview(objects)
                        print(f"{engine}, order {lmax}, refinement {refinement}, relocated {relocated}: preview "
                              f"{preview_first}, then {previewed}", flush=True)
                        wall, cpu = _medians(previewed)
                        rows.append([engine, lmax, refinement, 2 if relocated else 0,
                                     f"{plain_first[0]:.1f} / {preview_first[0]:.1f}", f"{plain:.2f} / {plain_cpu:.2f}",
                                     f"{wall:.2f} / {cpu:.2f}", f"{wall / plain:.2f}", f"{cpu / plain_cpu:.2f}"])
    print(f"\nFrame times, {FRAME_SIZE} x {FRAME_SIZE} px, {FRAME_SAMPLES} samples, 5 lamps, median of {repeats} "
          f"after a first frame, Blender {bpy.app.version_string}")
    print(common.markdown_table(["engine", "order", "visibility refinement", "relocated probes",
                                 "first frame wall s (plain / preview)",
                                 "plain diffuse s (wall / CPU)", "preview s (wall / CPU)", "wall ratio", "CPU ratio"],
                                rows))


def build(orders, repeats):
    common.fresh_scene()
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.object
    rows = []
    for lmax in orders:
        probes = volume(lmax, 5)
        seconds = []
        for _ in range(repeats + 1):
            started, started_cpu = time.perf_counter(), time.process_time()
            preview.apply_preview([plane], probes, "Volume")
            seconds.append((time.perf_counter() - started, time.process_time() - started_cpu))
        node_count = len(bpy.data.node_groups[preview.preview_name("Volume")].nodes)
        print(f"order {lmax}: first {seconds[0]} s, then {seconds[1:]}, {node_count} nodes", flush=True)
        wall, cpu = _medians(seconds[1:])
        rows.append([lmax, f"{seconds[0][0]:.2f} / {seconds[0][1]:.2f}", f"{wall:.2f} / {cpu:.2f}", node_count])
    print(f"\nBuilding the preview (5 lamps, gradients), median of {repeats} rebuilds, "
          f"Blender {bpy.app.version_string}")
    print(common.markdown_table(["order", "first build s (wall / CPU)", "rebuild s (wall / CPU)", "main group nodes"],
                                rows))


def uniforms(orders, lamp_counts, refinements, relocations):
    rows = []
    for lmax in orders:
        for lamp_count in lamp_counts:
            for refinement in refinements if lamp_count else [1]:
                for relocated in relocations:
                    size, limit = block_size(lmax, lamp_count, refinement, relocated)
                    rows.append([lmax, lamp_count, refinement, 2 if relocated else 0, size,
                                 f"{100.0 * size / limit:.1f}%"])
                    print(f"order {lmax}, {lamp_count} lamps, refinement {refinement}, relocated {relocated}: "
                          f"{size} bytes of {limit}", flush=True)
    print(f"\nEEVEE's node_tree uniform block of the preview material (gradients on), Blender {bpy.app.version_string}")
    print(common.markdown_table(["order", "on-the-fly lamps", "visibility refinement", "relocated probes",
                                 "block bytes", "share of the limit"], rows))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    uniform_parser = commands.add_parser("uniforms", help="EEVEE's uniform block against order and lamps")
    uniform_parser.add_argument("--orders", nargs="+", type=int, default=[1, 2, 4])
    uniform_parser.add_argument("--lamps", nargs="+", type=int, default=[0, 1, 5, 8])
    uniform_parser.add_argument("--refinements", nargs="+", type=int, default=[1, 2])
    uniform_parser.add_argument("--relocated", action="store_true", help="also with two relocated probes")
    uniform_parser.add_argument("--one", nargs=4, type=int, help=argparse.SUPPRESS)
    frame_parser = commands.add_parser("frames", help="frame times against a plain diffuse frame")
    frame_parser.add_argument("--engines", nargs="+", choices=["CYCLES", "EEVEE"], default=["CYCLES", "EEVEE"])
    frame_parser.add_argument("--orders", nargs="+", type=int, default=[2, 4])
    frame_parser.add_argument("--refinements", nargs="+", type=int, default=[1])
    frame_parser.add_argument("--repeats", type=int, default=5)
    frame_parser.add_argument("--relocated", action="store_true", help="also with two relocated probes")
    build_parser = commands.add_parser("build", help="seconds to build the node group per order")
    build_parser.add_argument("--orders", nargs="+", type=int, default=[1, 2, 4])
    build_parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if args.command == "frames":
        frames(args.engines, args.orders, args.refinements, args.repeats,
               [False, True] if args.relocated else [False])
    elif args.command == "build":
        build(args.orders, args.repeats)
    elif args.one:
        measure_one(*args.one)
    else:
        uniforms(args.orders, args.lamps, args.refinements, [False, True] if args.relocated else [False])


if __name__ == "__main__":
    main()
