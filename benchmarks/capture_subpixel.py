"""What Cycles' sample positions do to a capture (docs/capture.md, "Sub-pixel positions", "Sampling pattern").

Two comparisons of the capture film, each baking one benchmark scene's probes both ways, at a low and a
high sample count, two seeds each, scored at the held-back points of ``surface_accuracy.py`` (same seed,
same truth cache):

- ``--compare centred`` (default): Cycles puts every pixel's first sample at the pixel's centre, whatever
  the seed; the capture film skips it (``capture_render.CENTRED_SAMPLES``). Kept against skipped.
- ``--compare pattern``: Cycles' blue-noise pattern against Tabulated Sobol, the one the capture film
  sets (``capture_render.SAMPLING_PATTERN``), centred sample skipped.
- ``--compare scrambling``: a scene's scrambling distance 0 (what the film would render if it kept the
  scene's) against 1, the film's (``capture_render.SCRAMBLING_DISTANCE``).

Columns: against the plane truth, median of |error| per bake and the signed median; the median
seed 0 - seed 1 difference (noise) and the bake's own two-copy noise estimate (the report's median
relative L00 noise, seed 0); low - high, the signed change from the high to the low sample count
of the mean of the two seeds, median over the points and the share of points where it is positive (a bias
that shrinks as 1 / samples shows there, noise averages out).

Run: nice .venv/bin/python benchmarks/capture_subpixel.py [--scene outdoor] [--compare pattern] \
         --truth-cache out/surface_truth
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

# Per comparison: (row label, capture_render module settings for its bakes).
FILMS = {
    "centred": (("centred sample kept", {"CENTRED_SAMPLES": 0}),
                ("centred sample skipped", {"CENTRED_SAMPLES": capture_render.CENTRED_SAMPLES})),
    "pattern": (("blue noise", {"SAMPLING_PATTERN": 'BLUE_NOISE'}),
                ("Tabulated Sobol", {"SAMPLING_PATTERN": 'TABULATED_SOBOL'})),
    "scrambling": (("scrambling distance 0", {"SCRAMBLING_DISTANCE": 0.0}),
                   ("scrambling distance 1", {"SCRAMBLING_DISTANCE": 1.0})),
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="outdoor")
    parser.add_argument("--compare", choices=sorted(FILMS), default="centred")
    parser.add_argument("--samples", nargs=2, type=int, default=[8, 32], metavar=("LOW", "HIGH"))
    parser.add_argument("--resolution", nargs=3, type=int, default=[7, 8, 6])
    parser.add_argument("--capture-resolution", type=int, default=20)
    add_truth_arguments(parser)
    args = parser.parse_args(argv)

    bench, (points, normals, truth, _), _ = scene_with_truth(args.scene, args)
    truth_luminance = truth @ LUMINANCE
    rows = []
    for label, film in FILMS[args.compare]:
        for name, value in film.items():
            setattr(capture_render, name, value)  # every capture render from here on
        means = {}
        for samples in args.samples:
            estimates, noise = [], []
            for seed in (0, 1):
                settings = dataclasses.replace(
                    bench.settings, resolution=tuple(args.resolution), capture_resolution=args.capture_resolution,
                    lmax=4, visibility_refinement=(4, 4, 4), gradient_mode="NONE", samples=samples, seed=seed)
                result = bake_volume(bpy.context.scene, bench.volume, settings)
                estimates.append(result.volume.irradiance(points, normals) @ LUMINANCE)
                noise.append(result.report["noise"]["median"])
            means[samples] = np.mean(estimates, axis=0)
            signed = (np.asarray(estimates) - truth_luminance) / truth_luminance
            rows.append((label, str(samples), " / ".join(percent(np.median(np.abs(s))) for s in signed),
                         percent(np.median(signed)), percent(np.median(np.abs(signed[0] - signed[1]))),
                         percent(noise[0]), "-", "-"))
        change = (means[args.samples[0]] - means[args.samples[1]]) / truth_luminance
        rows[-1] = rows[-1][:6] + (percent(np.median(change)), f"{np.mean(change > 0):.2f}")
    print(f"\n{args.scene}, {'x'.join(map(str, args.resolution))} probes at {args.capture_resolution} px, order 4, "
          f"visibility refinement 4, no gradients, seeds 0 and 1; {len(points)} held-back points; errors in %\n")
    print(common.markdown_table(("capture film", "spp", "|error| median, seed 0 / 1", "signed median",
                                 "seed 0 - 1, median", "noise estimate, median", "low - high, median",
                                 "low - high > 0"), rows))


if __name__ == "__main__":
    main()
