"""What Cycles' centred first sample does to a capture (docs/capture.md, "Sub-pixel positions").

Cycles puts every pixel's first sample at the pixel's centre, whatever the seed; the capture film skips
it (``capture_render.CENTRED_SAMPLES``). This bakes one benchmark scene's probes with the centred sample
kept and skipped, at a low and a high sample count, two seeds each, and compares the mean of the two
seeds' irradiance at the held-back points of ``surface_accuracy.py`` (same seed, same truth cache):

- low - high: the signed change from the high to the low sample count, median over the points and the
  share of points where it is positive: a bias that shrinks as 1 / samples shows here, noise averages out;
- against the plane truth: median of |error| per bake, and the signed median.

Run: nice .venv/bin/python benchmarks/capture_subpixel.py [--scene outdoor] --truth-cache out/surface_truth
"""

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.surface_accuracy import add_truth_arguments, percent, scene_with_truth  # noqa: E402
from sh_probes_addon.blender import capture_render  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_addon.capture import LUMINANCE  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="outdoor")
    parser.add_argument("--samples", nargs=2, type=int, default=[8, 32], metavar=("LOW", "HIGH"))
    parser.add_argument("--resolution", nargs=3, type=int, default=[7, 8, 6])
    parser.add_argument("--capture-resolution", type=int, default=20)
    add_truth_arguments(parser)
    args = parser.parse_args(argv)

    bench, (points, normals, truth, _), _ = scene_with_truth(args.scene, args)
    truth_luminance = truth @ LUMINANCE
    rows = []
    for skipped in (0, capture_render.CENTRED_SAMPLES):
        capture_render.CENTRED_SAMPLES = skipped  # every capture render from here on
        means = {}
        for samples in args.samples:
            estimates = []
            for seed in (0, 1):
                settings = dataclasses.replace(
                    bench.settings, resolution=tuple(args.resolution), capture_resolution=args.capture_resolution,
                    lmax=4, visibility_refinement=(4, 4, 4), gradient_mode="NONE", samples=samples, seed=seed)
                volume = bake_volume(bpy.context.scene, bench.volume, settings).volume
                estimates.append(volume.irradiance(points, normals) @ LUMINANCE)
            means[samples] = np.mean(estimates, axis=0)
            signed = (np.asarray(estimates) - truth_luminance) / truth_luminance
            rows.append((f"centred sample {'skipped' if skipped else 'kept'}", str(samples),
                         " / ".join(percent(np.median(np.abs(s))) for s in signed),
                         percent(np.median(signed)), "-", "-"))
        change = (means[args.samples[0]] - means[args.samples[1]]) / truth_luminance
        rows[-1] = rows[-1][:4] + (percent(np.median(change)), f"{np.mean(change > 0):.2f}")
    print(f"\n{args.scene}, {'x'.join(map(str, args.resolution))} probes at {args.capture_resolution} px, order 4, "
          f"visibility refinement 4, no gradients, seeds 0 and 1; {len(points)} held-back points; errors in %\n")
    print(common.markdown_table(("capture film", "spp", "|error| median, seed 0 / 1", "signed median",
                                 "low - high, median", "low - high > 0"), rows))


if __name__ == "__main__":
    main()
