"""An emissive card as an area lamp or in the capture (docs/lamps.md, "Emissive meshes"): a one-probe
volume 0.7 m below a 0.5 m card of radiance 8 over a grey floor, black world, two bounces, baked both
ways at 256 spp (order 2, capture 16), against plane truth at 4096 spp for five normals.

Run: nice .venv/bin/python benchmarks/emissive_card.py
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402
from sh_probes_addon.settings import BakeSettings  # noqa: E402
from tests import scenes  # noqa: E402

POINT = (0.15, -0.1, 0.9)
NORMALS = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8], [1.0, 0.0, 0.0], [0.8, 0.0, -0.6]])


def main():
    scene = common.fresh_scene()
    scene.cycles.max_bounces = scene.cycles.diffuse_bounces = 2
    scenes.world(scene)
    scenes.quad(scene, "floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 6.0, scenes.material("grey", (0.5,) * 3))
    scenes.quad(scene, "card", (0.0, 0.0, 1.6), (0.0, 0.0, -1.0), 0.5, scenes.material("card", emission=(8.0,) * 3))
    volume_object = scenes.volume(scene, location=POINT, scale=(0.01, 0.01, 0.01))
    points = np.tile(POINT, (len(NORMALS), 1))
    truth, error = plane_truth(scene, points, NORMALS, samples=4096, pixels=4, with_error=True)
    print(f"Blender {bpy.app.version_string}; normals {NORMALS.tolist()}; truth relative noise "
          f"{np.round(error[:, 0] / truth[:, 0], 4).tolist()}")
    for emissive_lamps in (False, True):
        settings = BakeSettings(resolution=(1, 1, 1), samples=256, gradient_mode="NONE", emissive_lamps=emissive_lamps)
        volume = bake_volume(scene, volume_object, settings).volume
        ratio = volume.irradiance(points, NORMALS)[:, 0] / truth[:, 0]
        print(f"card {'as an area lamp' if emissive_lamps else 'in the capture'}: baked / truth "
              f"{np.round(ratio, 4).tolist()} (from {ratio.min():.3f} to {ratio.max():.3f})")


if __name__ == "__main__":
    main()
