"""Auto's check probes against Cycles: how right is the truth Auto's surface-error estimate compares with?

Bakes one benchmark scene with ``--quality auto``, keeps the check probes of its last grid (wrapping
``bake_auto.AutoRounds.bake_checks``), and renders plane truth (``sh_probes_truth.plane.plane_truth``) at
them, ``NORMALS`` random normals each. Prints the median relative irradiance error of the check probes' own irradiance
(``surface_error.check_irradiance``) against that truth, of the volume against it, of the volume against
the check probes (what the estimate measures, without its noise correction), the truth's own noise, and
the estimate Auto reported.

Run: nice .venv/bin/python benchmarks/surface_check_truth.py [--scene outdoor] [--tolerance 0.01]
"""

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import scenes  # noqa: E402
from sh_probes_addon import surface_error  # noqa: E402
from sh_probes_addon.blender import bake as bake_module  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402

NORMALS = 4


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="outdoor", choices=scenes.SCENES)
    parser.add_argument("--tolerance", type=float, default=0.01)
    parser.add_argument("--truth-samples", type=int, default=1024)
    args = parser.parse_args(argv)

    bench = scenes.build(args.scene, common.fresh_scene())
    kept = {}
    capture_checks = bake_module.Bake.bake_checks

    def recording(bake):
        kept["checks"], kept["lamps"] = capture_checks(bake), list(bake.on_the_fly)
        return kept["checks"]

    bake_module.Bake.bake_checks = recording
    settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=args.tolerance)
    result = bake_module.bake_volume(bpy.context.scene, bench.volume, settings)
    checks = kept["checks"]
    normals = surface_error.random_normals(len(checks.points) * NORMALS, np.random.default_rng(3)).reshape(
        len(checks.points), NORMALS, 3)
    seen = surface_error.check_irradiance(checks.coefficients, kept["lamps"], checks.visibility, checks.points, normals)
    points = np.repeat(checks.points, NORMALS, axis=0)
    truth, error = plane_truth(bpy.context.scene, points, normals.reshape(-1, 3), samples=args.truth_samples,
                               pixels=4, with_error=True)
    truth = truth.reshape(seen.shape)
    volume = result.volume.irradiance(points, normals.reshape(-1, 3)).reshape(seen.shape)
    noise = np.linalg.norm(error, axis=1) / np.linalg.norm(truth.reshape(-1, 3), axis=1)

    def median(a, b):
        return f"{100 * np.median(surface_error.surface_errors(a, b)):.2f} %"

    print(f"{args.scene}, auto {args.tolerance:g}, {len(checks.points)} check probes x {NORMALS} normals, truth "
          f"{args.truth_samples} spp x 16 px (its noise: median {100 * np.median(noise):.2f} %); medians:")
    print(f"  check probes against the truth  {median(seen, truth)}")
    print(f"  volume against the truth        {median(volume, truth)}")
    print(f"  volume against the check probes {median(volume, seen)}")
    print(f"  Auto's reported estimate        {100 * result.report['auto']['surface']['median']:.2f} % "
          f"(over its own {surface_error.CHECK_NORMALS} normals per check probe)")


if __name__ == "__main__":
    main()
