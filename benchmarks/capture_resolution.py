"""Auto's capture-resolution error estimate (``quality.resolution_errors``) against the real error
(docs/quality.md, "Capture resolution").

Per benchmark scene: up to ``--probes`` probes of its default grid (every k-th probe, valid ones only),
captured once at ``--reference`` px with two copies. Both layouts nest (a tile pixel at R is the union of
(reference / R)^2 reference pixels, and Cycles' pixel value is the mean over its area), so the block means
are the capture at R = 8, 12, 16, 24 with the same rays. At each R, per probe:

- real: err(c_R - c_reference) (``quality.relative_irradiance_error``), the copies' half difference taken
  the same way and removed in quadrature, so the reference's noise does not count;
- estimate: ``resolution_errors`` of the two copies at R, as Auto calls it after a first pass, with the
  batch's convergence order it measured (binning R to R/2 and R/4), and the first-order estimate it
  replaced (err(c_R - c_(R/2)) itself, the change over 2^p - 1 at p = 1).

It prints median / p90 / max of both, the ratio estimate / real of each, the convergence order of the
real error between successive R (log of the median ratio over log of the resolution ratio), and the
order ``resolution_errors`` measured, and the first-order estimate's ratio. The reference's own error
is in "real" too: at order p it is (R / reference)^p of the error at R (under 7% at R = 24 for p = 2).

The analytic check needs no render: a unit-radiance cap over a dim sky rendered exactly into tiles at
each R (each pixel the mean of its area, by the midpoint rule on a 960 x 960 sub-grid), projected, against
sh's closed-form disc: the real error there is independent of the capture's code path.

With ``--auto-tolerances`` it also bakes each scene with Auto at those tolerances and prints what the
estimate decided there (the report's ``resolution`` section): the first pass's median and p90, the order
measured, the capture resolution chosen, the probes captured again, the kept grid and the CPU seconds
(benchmarks/surface_accuracy.py measures the same bakes' error at surfaces).

Run: nice .venv/bin/python benchmarks/capture_resolution.py [--scenes outdoor courtyard room] [--probes 48]
     [--auto-tolerances 0.03 0.01]
"""

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import numpy as np  # noqa: E402

from sh_probes_addon import capture, quality, sh, surface_error  # noqa: E402

RESOLUTIONS = (8, 12, 16, 24)
CAP_AXIS = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
CAP_SKY = 0.05
CAP_HALF_ANGLES = (0.05, 0.1, 0.15, 0.25, 0.4, 0.6)
LMAX = quality.AUTO_REFERENCE_ORDER


def coarsened(images, resolution, factor):
    """Tiles (n, R*R, C) at ``resolution`` as tiles at resolution / factor: each pixel the mean of its block."""
    coarse = resolution // factor
    blocks = images.reshape(images.shape[0], coarse, factor, coarse, factor, images.shape[-1])
    return blocks.mean(axis=(2, 4)).reshape(images.shape[0], coarse * coarse, images.shape[-1])


def real_and_estimate(copy_a, copy_b, reference):
    """{R: (real (n,), estimate (n,), the batch's measured order)} of tiles (n, reference^2, 3) at ``reference`` px."""
    basis = capture.pixel_basis(reference, LMAX)
    mean, half = 0.5 * (copy_a + copy_b), 0.5 * (copy_a - copy_b)
    fine, fine_noise = capture.project(mean, basis), capture.project(half, basis)
    result = {}
    for resolution in RESOLUTIONS:
        factor = reference // resolution
        coarse_basis = capture.pixel_basis(resolution, LMAX)
        a, b = coarsened(copy_a, reference, factor), coarsened(copy_b, reference, factor)
        signal = quality.relative_irradiance_error(capture.project(0.5 * (a + b), coarse_basis) - fine, fine)
        noise = quality.relative_irradiance_error(capture.project(0.5 * (a - b), coarse_basis) - fine_noise, fine)
        estimate, _, order = quality.resolution_errors(a, b, resolution, resolution, coarse_basis)
        result[resolution] = (surface_error.removed_in_quadrature(signal, noise), estimate, order)
    return result


def cap_tile(resolution, half_angle, fine=960):
    """The cap as a tile at ``resolution`` would hold it, (1, R*R, 3)."""
    sub = fine // resolution
    directions = capture.tile_directions(resolution * sub).reshape(resolution, sub, resolution, sub, 3)
    inside = (directions @ CAP_AXIS >= math.cos(half_angle)).mean(axis=(1, 3)).reshape(-1)
    return np.repeat((inside + CAP_SKY)[:, None], 3, axis=1)[None]


def cap_rows():
    """{R: (real (caps,), estimate (caps,), measured order)} of the analytic caps, one render batch (one order),
    against sh's closed form."""
    truths = [np.repeat((sh.disc(CAP_AXIS, angle, LMAX) + CAP_SKY * sh.disc(CAP_AXIS, math.pi, LMAX))[:, None], 3,
                        axis=1)[None] for angle in CAP_HALF_ANGLES]
    result = {}
    for resolution in RESOLUTIONS:
        basis = capture.pixel_basis(resolution, LMAX)
        tiles = np.concatenate([cap_tile(resolution, angle) for angle in CAP_HALF_ANGLES])
        real = quality.relative_irradiance_error(capture.project(tiles, basis) - np.concatenate(truths),
                                                 np.concatenate(truths))
        estimate, _, order = quality.resolution_errors(tiles, tiles, resolution, resolution, basis)
        result[resolution] = (real, estimate, order)
    return result


def stats(values):
    return float(np.median(values)), float(np.percentile(values, 90)), float(np.max(values))


def report(name, rows):
    """Print the table of one scene's {R: (real, estimate, order)} and the real error's convergence order."""
    print(f"\n## {name}\n")
    table = []
    for resolution, (real, estimate, order) in rows.items():
        r, e = stats(real), stats(estimate)
        ratio = np.divide(estimate, real, out=np.full_like(real, np.inf), where=real > 0.0)
        table.append([resolution, len(real), f"{order:.2f}"] + [f"{value:.4f}" for value in r + e]
                     + [f"{e[0] / r[0]:.2f}", f"{e[1] / r[1]:.2f}", f"{np.median(ratio):.2f}",
                        f"{np.percentile(ratio, 10):.2f}", f"{e[0] * (2.0**order - 1.0) / r[0]:.2f}"])
    print(common.markdown_table(["R", "probes", "measured order", "real median", "real p90", "real max",
                                 "estimate median", "estimate p90", "estimate max", "ratio of medians", "ratio of p90s",
                                 "median ratio", "p10 ratio", "first order: ratio of medians"], table))
    resolutions = list(rows)
    orders = []
    for low, high in zip(resolutions, resolutions[1:]):
        order = math.log(np.median(rows[low][0]) / np.median(rows[high][0])) / math.log(high / low)
        orders.append(f"{low}->{high}: {order:.2f}")
    print(f"\nconvergence order of the real error's median: {', '.join(orders)}")


def scene_captures(name, probes, reference, samples):
    """(copy_a, copy_b) tiles (n, reference^2, 3) of up to ``probes`` valid probes of ``name``'s default grid."""
    import dataclasses

    from benchmarks import scenes
    from sh_probes_addon import validity
    from sh_probes_addon.blender.bake import Bake

    scene = common.fresh_scene()
    bench = scenes.build(name, scene)
    settings = dataclasses.replace(bench.settings, quality="FIXED", lmax=LMAX, capture_resolution=reference,
                                   samples=samples)
    bake = Bake(scene, bench.volume, settings)
    bake.start()
    total = int(np.prod(settings.resolution))
    flat = np.arange(0, total, max(1, total // probes))[:probes]
    positions = capture.grid_positions(bake.world_from_grid, capture.grid_indices(settings.resolution, flat))
    with bake.prepared_renderer("sh_probes_resolution_") as renderer:
        survey = renderer.survey(positions, 1)
        valid = ~validity.invalid_mask(survey.backface_fraction, settings.validity_threshold)
        _, copy_a, copy_b = renderer.radiance(positions[valid], 2, bake.samples_per_copy)
    return copy_a, copy_b


def auto_decisions(name, tolerances):
    """Bake ``name`` with Auto at each tolerance; print the capture-resolution decisions of its kept grid."""
    import dataclasses

    from benchmarks import scenes
    from sh_probes_addon.blender.bake import bake_volume

    rows = []
    for tolerance in tolerances:
        scene = common.fresh_scene()
        bench = scenes.build(name, scene)
        settings = dataclasses.replace(bench.settings, quality="AUTO", tolerance=tolerance)
        timing = common.Timing()
        result = timing.run(bake_volume, scene, bench.volume, settings)
        section = result.report["auto"]["resolution"]
        orders = [record["order"] for record in section["chunks"]]
        rows.append([name, tolerance, section["working"], f"{section['error_median_first']:.4f}",
                     f"{section['error_p90_first']:.4f}", f"{min(orders):.2f}-{max(orders):.2f}",
                     f"{section['target']:.4f}", section["chosen_max"], section["probes_again"],
                     "x".join(map(str, result.volume.resolution)), f"{timing.cpu:.1f}"])
    print(f"\n## Auto's decisions: {name}\n")
    print(common.markdown_table(["scene", "T", "first pass px", "first median", "first p90", "order", "target",
                                 "capture chosen", "probes again", "grid", "CPU s"], rows))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="*", default=["outdoor", "courtyard", "room"])
    parser.add_argument("--probes", type=int, default=48, help="probes per scene, every k-th of its default grid")
    parser.add_argument("--reference", type=int, default=96, help="reference capture resolution (a multiple of 48)")
    parser.add_argument("--samples", type=int, default=16, help="samples per pixel of the reference, both copies")
    parser.add_argument("--cache", help="folder for the reference captures (.npz per scene), read when present")
    parser.add_argument("--auto-tolerances", nargs="*", type=float, default=[],
                        help="also bake each scene with Auto at these tolerances and print its decisions")
    args = parser.parse_args(argv)
    if args.reference % 48:
        parser.error("--reference must be a multiple of 48")
    report("analytic caps (closed form, half angles " + ", ".join(map(str, CAP_HALF_ANGLES)) + ")", cap_rows())
    for name in args.scenes:
        path = args.cache and os.path.join(args.cache, f"{name}_{args.reference}_{args.samples}_{args.probes}.npz")
        if path and os.path.exists(path):
            stored = np.load(path)
            copy_a, copy_b = stored["copy_a"], stored["copy_b"]
        else:
            timing = common.Timing()
            copy_a, copy_b = timing.run(scene_captures, name, args.probes, args.reference, args.samples)
            print(f"\n{name}: reference captured in {timing.cpu:.1f} CPU s")
            if path:
                os.makedirs(args.cache, exist_ok=True)
                np.savez(path, copy_a=copy_a, copy_b=copy_b)
        report(f"{name} ({args.reference} px reference, {args.samples} spp)",
               real_and_estimate(copy_a, copy_b, args.reference))
        if args.auto_tolerances:
            auto_decisions(name, args.auto_tolerances)


if __name__ == "__main__":
    main()
