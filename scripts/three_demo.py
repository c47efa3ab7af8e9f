"""The demo room for clients/three/example.html: its meshes and camera as glTF, its bake as a three.js grid,
and the page's screenshot from headless Chromium.

    .venv/bin/python scripts/three_demo.py [--volume out/demo_volume.exr] [--screenshot docs/three_demo.png]

Builds the room of ``blender/demo_scene.py``, bakes it with ``make demo``'s settings into out/demo_volume.exr
(or loads ``--volume``, e.g. the EXR ``make demo`` wrote), writes clients/three/demo/room.glb (meshes with their
colours, the demo camera; no lamps: in three.js the grid is the only light) and runs ``export-three`` into
clients/three/demo/.
With ``--screenshot`` it then serves clients/three on 127.0.0.1 and saves what example.html shows.
"""

import argparse
import base64
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402

from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_addon.blender.compat import node_tree  # noqa: E402
from sh_probes_addon.commands.demo import FULL  # noqa: E402
from sh_probes_addon.export_three import export_three  # noqa: E402
from sh_probes_addon.volume import ProbeVolume  # noqa: E402

DEMO = os.path.join(ROOT, "clients", "three", "demo")
SIZE = (2 * FULL["width"], 2 * FULL["height"])  # the size of docs/demo_preview.png, whose pictures are half that


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--volume", help="a baked demo volume (.exr) instead of baking one now")
    parser.add_argument("--screenshot", metavar="PNG", help="save example.html's picture here")
    args = parser.parse_args()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    room = demo_scene.build_room(scene, FULL["resolution"], FULL["samples"], FULL["capture_resolution"])
    if args.volume:
        volume = ProbeVolume.load(args.volume)
    else:
        started = time.perf_counter()
        volume = bake_volume(scene, room.volume, room.settings).volume
        os.makedirs(os.path.join(ROOT, "out"), exist_ok=True)
        volume.save(os.path.join(ROOT, "out", "demo_volume.exr"))
        print(f"three_demo: baked {volume.resolution} probes in {time.perf_counter() - started:.1f} s "
              "(out/demo_volume.exr)")
    os.makedirs(DEMO, exist_ok=True)
    _export_gltf(scene, os.path.join(DEMO, "room.glb"))
    report = export_three(volume, DEMO, name="demo room")
    error = report["irradiance_error_at_probes"]
    print(f"three_demo: wrote {DEMO}: irradiance error at the probes median {error['median']:.2%}, "
          f"p90 {error['p90']:.2%}, max {error['max']:.2%} ({report['lamps_baked']} lamps baked in)")
    if args.screenshot:
        _screenshot(args.screenshot)


def _export_gltf(scene, path):
    """The room's meshes and camera as GLB. glTF has no Diffuse or Emission BSDF, so each mesh first gets a
    Principled material of its colour (emitters: black base, the same emission); lamps stay out."""
    for obj in scene.objects:
        if obj.type != 'MESH':
            continue
        for slot in obj.material_slots:
            source = slot.material
            shader = next(node for node in source.node_tree.nodes if node.type in ('BSDF_DIFFUSE', 'EMISSION'))
            material = bpy.data.materials.new(source.name)
            principled = next(node for node in node_tree(material).nodes if node.type == 'BSDF_PRINCIPLED')
            colour = shader.inputs["Color"].default_value
            if shader.type == 'EMISSION':
                principled.inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
                principled.inputs["Emission Color"].default_value = colour
                principled.inputs["Emission Strength"].default_value = shader.inputs["Strength"].default_value
            else:
                principled.inputs["Base Color"].default_value = colour
            principled.inputs["Roughness"].default_value = 1.0
            slot.material = material
    scene.render.resolution_x, scene.render.resolution_y = SIZE  # the camera's aspect
    bpy.ops.export_scene.gltf(filepath=path, export_format='GLB', export_cameras=True, export_lights=False,
                              export_yup=True, export_apply=True, export_extras=False)


def _screenshot(path):
    sys.path.insert(0, os.path.join(ROOT, "tests"))  # the browser helper lives with the tests
    from headless_chromium import CLIENT, run_page, serve

    with serve({"/": CLIENT}) as (base, results):
        answer = run_page(base, results, f"/example.html?report&width={SIZE[0]}&height={SIZE[1]}", window=SIZE)
    if "error" in answer:
        raise SystemExit(f"three_demo: example.html failed: {answer['error']}")
    prefix = "data:image/png;base64,"
    with open(path, "wb") as stream:
        stream.write(base64.b64decode(answer["png"][len(prefix):]))
    print(f"three_demo: wrote {path} (exposure {answer['exposure']:.4g}, median linear value {answer['median']:.3g})")


if __name__ == "__main__":
    main()
