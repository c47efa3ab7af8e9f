"""Bake accuracy on the demo room (sh_probes_addon.blender.demo_scene: window and sky, sun, point lamp,
emissive ceiling panel, furniture) against Cycles ground truth (``sh_probes_truth.plane.plane_truth``).

40 random points, uniform in the probe volume and at least ``MARGIN`` from every mesh's bounding box and
every lamp, each with a uniform random normal. For each bake the irradiance the volume returns
(``ProbeVolume.irradiance``, with gradients when the bake has them) is compared with the truth: the
relative error of a point is |E - E_truth| / |E_truth| over the RGB vector. Bakes: gradients NONE,
ANALYTIC and FINITE_DIFFERENCE with the default lamp storage (AUTO: every lamp on the fly here),
then all lamps BAKED and all lamps ON_THE_FLY with analytic gradients, and the default with the emissive
ceiling panel left in the capture (``emissive_lamps`` off) instead of an area lamp. Target: median <= 3 % with
gradients. The truth's own noise (standard error from its pixel spread) is printed so the error floor is
known. A second table bakes the room, the outdoor scene (benchmarks/scenes/outdoor: sun, sky, wall
and block) and the courtyard (benchmarks/scenes/courtyard: sun, sky, walls, pillars) at the default
BakeSettings (order 2, 64 samples, capture 16, analytic gradients, lamps AUTO, emissive meshes as area
lamps, visibility refinement 4) on the grids DEFAULT_GRIDS, scored the same way (``--defaults-only``: this
table alone; ``--points N`` scores it at N points instead of 40), each bake also with its relocated probes
blended plainly, as before they lit only their own side (docs/accuracy.md, "Relocated probes"). The truths
are cached in ``--cache`` (shared with accuracy_decomposition.py).

Run: nice .venv/bin/python benchmarks/bake_accuracy.py [--quick]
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
from benchmarks.scenes import free_points, random_normals  # noqa: E402
from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_truth.plane import plane_truth  # noqa: E402
from sh_probes_addon.settings import BakeSettings  # noqa: E402

POINTS = 40
MARGIN = 0.15  # metres from any mesh's bounding box and any lamp
TARGET_MEDIAN = 0.03
BAKES = (  # (gradient mode, lamp mode, emissive meshes as lamps)
    ("NONE", "AUTO", True),
    ("ANALYTIC", "AUTO", True),
    ("FINITE_DIFFERENCE", "AUTO", True),
    ("ANALYTIC", "BAKED", True),
    ("ANALYTIC", "ON_THE_FLY", True),
    ("ANALYTIC", "AUTO", False),
)
DEFAULT_GRIDS = {"room": (8, 7, 5), "outdoor": (6, 6, 4), "courtyard": (6, 6, 4)}


def query_points(scene, volume, rng, count=POINTS):
    """``count`` free points (MARGIN clear of meshes, and of every local lamp's surface) and random unit normals."""
    lamps = [obj for obj in scene.objects if obj.type == 'LIGHT' and obj.data.type != 'SUN']
    centres = np.array([tuple(obj.matrix_world.translation) for obj in lamps]).reshape(-1, 3)
    radii = np.array([obj.data.shadow_soft_size for obj in lamps])
    candidates = free_points(scene, volume, 4 * count, rng, margin=MARGIN)
    clearance = np.linalg.norm(candidates[:, None, :] - centres[None], axis=2) - radii
    points = candidates[np.all(clearance > MARGIN, axis=1)]
    if len(points) < count:
        raise RuntimeError("not enough free points in the room")
    return points[:count], random_normals(count, rng)


def relative_errors(estimate, truth):
    return np.linalg.norm(estimate - truth, axis=1) / np.linalg.norm(truth, axis=1)


def cached_truth(scene, points, normals, samples, path):
    """plane_truth (16 pixels per point) and its standard error at ``points``, read from the .npz ``path`` when
    it holds the same points and normals, else rendered and written there (no cache when ``path`` is empty)."""
    if path and os.path.exists(path):
        data = np.load(path)
        if np.array_equal(data["points"], points) and np.array_equal(data["normals"], normals):
            return data["truth"], data["error"]
    truth, error = plane_truth(scene, points, normals, samples=samples, pixels=4, with_error=True)
    if path:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.savez(path, points=points, normals=normals, truth=truth, error=error)
    return truth, error


def truth_cache_path(cache, tag, seed, samples):
    """The file in the folder ``cache`` (empty: none) for the truth of scene ``tag`` at ``seed`` and ``samples``;
    accuracy_decomposition.py and this benchmark share it."""
    return cache and os.path.join(cache, f"{tag}_{seed}_{samples}.npz")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a coarser, noisier bake and truth (< 3 minutes)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--skip-defaults", action="store_true", help="leave out the default-settings table")
    parser.add_argument("--defaults-only", action="store_true", help="only the default-settings table")
    parser.add_argument("--points", type=int, default=POINTS,
                        help=f"random points per scene of the default-settings table (default {POINTS}; 200 shares "
                             "accuracy_decomposition.py --count 200's points and truth)")
    parser.add_argument("--cache", default="out/truth_cache",
                        help="folder of cached truths, shared with accuracy_decomposition.py ('' for none)")
    args = parser.parse_args(argv)
    if args.quick:
        grid, samples, capture_resolution, truth_samples = (5, 4, 3), 32, 8, 1024
    else:
        grid, samples, capture_resolution, truth_samples = (8, 7, 5), 64, 12, 4096
    if args.defaults_only:
        defaults_table(args, truth_samples)
        return

    scene = common.fresh_scene()
    room = demo_scene.build_room(scene, resolution=grid, samples=samples, capture_resolution=capture_resolution)
    rng = np.random.default_rng(args.seed)
    points, normals = query_points(scene, room.volume, rng)
    truth_time = common.Timing()
    truth, truth_error = truth_time.run(cached_truth, scene, points, normals, truth_samples,
                                        truth_cache_path(args.cache, "room", args.seed, truth_samples))
    truth_noise = np.linalg.norm(truth_error, axis=1) / np.linalg.norm(truth, axis=1)

    rows = []
    for gradient_mode, lamp_mode, emissive_lamps in BAKES:
        settings = dataclasses.replace(room.settings, gradient_mode=gradient_mode, lamp_mode=lamp_mode,
                                       emissive_lamps=emissive_lamps)
        timing = common.Timing()
        volume = timing.run(bake_volume, scene, room.volume, settings).volume
        estimate = volume.irradiance(points, normals, use_gradients=gradient_mode != "NONE")
        errors = relative_errors(estimate, truth)
        median = float(np.median(errors))
        rows.append((gradient_mode, lamp_mode, "area lamp" if emissive_lamps else "captured", f"{100 * median:.2f} %",
                     f"{100 * np.percentile(errors, 90):.2f} %", f"{100 * errors.max():.2f} %", f"{timing.wall:.1f} s",
                     common.verdict(median <= TARGET_MEDIAN) if gradient_mode != "NONE" else "-"))

    print(f"Demo room, {'x'.join(map(str, grid))} probes, SH order {room.settings.lmax}, {samples} samples per "
          f"direction, capture resolution {capture_resolution}; {POINTS} random points at least {MARGIN} m from "
          f"meshes and lamps, random normals (seed {args.seed}); Blender {bpy.app.version_string}.")
    print(f"Truth: plane_truth, {truth_samples} samples x 16 pixels per point, {truth_time.wall:.1f} s (read from "
          f"the cache if it was there); its own "
          f"relative standard error: median {100 * np.median(truth_noise):.2f} %, "
          f"max {100 * truth_noise.max():.2f} %.\n")
    headers = ("gradients", "lamps", "ceiling panel", "median error", "p90 error", "max error", "bake wall",
               f"median <= {100 * TARGET_MEDIAN:g} %")
    print(common.markdown_table(headers, rows))
    if not args.skip_defaults:
        print()
        defaults_table(args, truth_samples)


def defaults_table(args, truth_samples):
    """The default BakeSettings on the room and the outdoor scene: median / p90 / max error."""
    rows = []
    for name, grid in DEFAULT_GRIDS.items():
        scene = common.fresh_scene()
        if name == "room":
            volume = demo_scene.build_room(scene, resolution=grid).volume
        else:
            volume = scenes.build(name, scene).volume
        points, normals = query_points(scene, volume, np.random.default_rng(args.seed), args.points)
        tag = name if args.points == POINTS else f"{name}_{args.points}_points"  # accuracy_decomposition's too
        truth = cached_truth(scene, points, normals, truth_samples,
                             truth_cache_path(args.cache, tag, args.seed, truth_samples))[0]
        timing = common.Timing()
        baked = timing.run(bake_volume, scene, volume, BakeSettings(resolution=grid)).volume
        errors = relative_errors(baked.irradiance(points, normals), truth)
        # The same bake with its relocated probes blended plainly, as before they lit only their own side.
        plain = relative_errors(baked.blended_plainly().irradiance(
            points, normals), truth)
        moved = int(np.count_nonzero(np.any(baked.relocation != 0.0, axis=-1)))
        rows.append((name, "x".join(map(str, grid)), f"{100 * np.median(errors):.2f} %",
                     f"{100 * np.percentile(errors, 90):.2f} %", f"{100 * errors.max():.2f} %",
                     *common.sampling_spread(errors), f"{timing.wall:.1f} s", f"{timing.cpu:.1f} s", moved,
                     " / ".join(f"{100 * value:.2f}" for value in (np.median(plain), np.percentile(plain, 90),
                                                                   plain.max()))))
    defaults = BakeSettings()
    print(f"Default settings (order {defaults.lmax}, {defaults.samples} samples, "
          f"capture {defaults.capture_resolution}, "
          f"{defaults.gradient_mode.lower()} gradients, lamps {defaults.lamp_mode}, visibility refinement "
          f"{'x'.join(map(str, defaults.visibility_refinement))}), {args.points} random points per scene "
          f"(seed {args.seed}), truth {truth_samples} samples x 16 pixels.\n")
    print("The 5-95% columns: the median's and the p90's range over bootstrap resamples of the points, what "
          "their sampling leaves uncertain.\n")
    print(common.markdown_table(("scene", "grid", "median error", "p90 error", "max error", "median 5-95%",
                                 "p90 5-95%", "bake wall", "bake CPU", "relocated probes",
                                 "blended plainly: median / p90 / max %"), rows))


if __name__ == "__main__":
    main()
