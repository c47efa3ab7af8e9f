"""Where the error at mesh surfaces comes from once the lamps' shadow visibility is right: the baked SH part.

On surface_points.py's points (``--count`` per scene, 1 mm off the faces, its Cycles plane truth from
``--cache``) or, with ``--free``, on accuracy_decomposition.py's free points, one bake per scene at its
default settings with ``visibility_refinement`` 4 (kept in ``--volumes``, so the analysis reruns without
baking). Errors against the truth, its noise taken out in quadrature per point, median / p90 / max in %:

- whole: ``volume.irradiance`` as it is (SH + on-the-fly lamps with the grid's visibility);
- SH part: the SH alone plus the lamps with visibility cast at the point (EXACT_VISIBILITY_RAYS rays), so
  only the baked part's error is left;
- candidates, each SH lookup a reweighting of ``ProbeVolume.lattice_corner_values`` (``sample_sh``; with
  every corner weight 1 it reproduces ``ProbeVolume.irradiance``, checked), plus the exact lamps:
  ``front`` (each trilinear corner's weight times max(FRONT_FLOOR, cos) of the direction from the point to
  the probe and the normal, renormalised: probes behind the face fade out), ``smooth`` (times
  ((1 + cos) / 2)^2 + 0.2, DDGI's smooth back-face weight), ``behind`` (times max(FRONT_FLOOR,
  min(1, 1 + cos)^2): only corners behind the face fade), ``blocked (ray cast)`` (times FRONT_FLOOR where a
  ray from the point to the probe hits geometry: the best a per-probe depth test could do), ``open side``
  (the SH read at the point moved towards the next probe layer the normal faces,
  ``visibility_grid.open_side_coordinates`` on the probe grid, as the finer visibility grid is read) and
  ``no gradients`` (the coefficients' trilinear blend alone); with ``--pad``, a second bake of the box
  grown on its four sides at the same probe spacing, read as the volume reads it and with ``behind``.

Then, surface points only, the SH part by kind of point (face: up / down / side by the normal; beyond the
outer probe layer, i.e. between it and the box face; with a trilinear corner of weight > 0.05 behind the face;
every corner behind it; with another face within NEAR along the survey rays; with a corner that is not a
valid probe) and the worst points one by one.

Run: nice .venv/bin/python benchmarks/surface_sh.py [--scenes demo room outdoor courtyard] [--free]
"""

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import surface_points  # noqa: E402
from benchmarks.bake_accuracy import cached_truth  # noqa: E402
from sh_probes_addon import sh, surface_error, validity, visibility_grid  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_addon.blender.lamps import lamp_visibility  # noqa: E402
from sh_probes_addon.volume import ProbeVolume  # noqa: E402

REFINEMENT = 4
EXACT_VISIBILITY_RAYS = surface_points.EXACT_VISIBILITY_RAYS
FRONT_FLOOR = 0.05
BEHIND_WEIGHT = 0.05  # a corner counts as behind the face from this trilinear weight on
NEAR = 0.3  # metres: another face this close makes a concave edge or corner


def cosines(points, normals, positions):
    """cos between the normals and the directions from the points to ``positions`` (N, 3)."""
    towards = positions - points
    distance = np.linalg.norm(towards, axis=1)
    return np.einsum("nc,nc->n", towards, normals) / np.maximum(distance, 1e-12)


def front_weight(points, normals, positions):
    return np.maximum(FRONT_FLOOR, cosines(points, normals, positions))


def smooth_weight(points, normals, positions):
    return ((1.0 + cosines(points, normals, positions)) / 2.0) ** 2 + 0.2


def behind_weight(points, normals, positions):
    """1 in front of the face, fading to FRONT_FLOOR straight behind it: the blend is left alone where no
    corner lies behind."""
    return np.maximum(FRONT_FLOOR, np.minimum(1.0, 1.0 + cosines(points, normals, positions)) ** 2)


def blocked_weight(scene):
    """FRONT_FLOOR for a corner probe that geometry hides from the point (a ray cast in the scene), else 1:
    what a per-probe visibility (depth) test could at best give."""
    depsgraph = bpy.context.evaluated_depsgraph_get()

    def weight(points, normals, positions):
        result = np.ones(len(points))
        for number, (point, position) in enumerate(zip(points, positions)):
            towards = position - point
            distance = np.linalg.norm(towards)
            if distance > 1e-6 and scene.ray_cast(depsgraph, point.tolist(), (towards / distance).tolist(),
                                                  distance=distance)[0]:
                result[number] = FRONT_FLOOR
        return result
    return weight


def corner_cosines(volume, points, normals, index):
    """cos between the normals and the directions from the points to the corner probes ``index`` (N, 3)."""
    return cosines(points, normals, volume.probe_positions()[tuple(index.T)])


def sample_sh(volume, points, normals, corner_weight=None, open_side=False, use_gradients=True):
    """The volume's SH (N, K, 3) at ``points`` as ``ProbeVolume.sample`` blends it, each trilinear corner's
    weight times ``corner_weight(points, normals, corner positions)`` (None: 1) and renormalised;
    ``open_side``: the corner weights taken at the point moved to the probe layer the normal faces."""
    grid = volume.grid_coordinates(points)
    if open_side:
        directions = normals @ volume.grid_from_world[:3, :3].T
        grid = visibility_grid.open_side_coordinates(grid, directions)
    total = np.zeros((len(grid), sh.coeff_count(volume.lmax), 3))
    weights = np.zeros(len(grid))
    for index, weight, value in volume.lattice_corner_values(grid, use_gradients):
        if corner_weight is not None:
            weight = weight * corner_weight(points, normals, volume.probe_positions()[tuple(index.T)])
        total += weight[:, None, None] * value
        weights += weight
    return total / weights[:, None, None]


def noise_free(estimate, truth, noise):
    relative = np.linalg.norm(estimate - truth, axis=1) / np.linalg.norm(truth, axis=1)
    return surface_error.removed_in_quadrature(relative, noise)


def point_kinds(volume, points, normals):
    """Per point: face ('up', 'down', 'side'), beyond the outer probe layer, a corner behind the face, a
    corner not valid, the trilinear weight of the corners in front of the face, distance to the nearest
    probe (m)."""
    face = np.where(normals[:, 2] > 0.7, "up", np.where(normals[:, 2] < -0.7, "down", "side"))
    grid = volume.grid_coordinates(points)
    beyond = np.any((grid < 0.0) | (grid > np.asarray(volume.resolution) - 1.0), axis=1)
    behind = np.zeros(len(points), dtype=bool)
    not_valid = np.zeros(len(points), dtype=bool)
    in_front = np.zeros(len(points))
    for index, weight in visibility_grid.lattice_corners(grid, volume.resolution):
        cosine = corner_cosines(volume, points, normals, index)
        behind |= (weight > BEHIND_WEIGHT) & (cosine < 0.0)
        in_front += np.where(cosine > 0.0, weight, 0.0)
        not_valid |= (weight > BEHIND_WEIGHT) & (volume.probe_state[tuple(index.T)] != validity.VALID)
    positions = volume.probe_positions().reshape(-1, 3)
    nearest = np.min(np.linalg.norm(points[:, None] - positions[None], axis=2), axis=1)
    return face, beyond, behind, not_valid, in_front, nearest


def nearest_other_geometry(scene, points, normals):
    """Distance (N,) from each point to the nearest geometry along the SURVEY directions over its normal's
    hemisphere (inf: none): how close another face is (a concave edge or corner)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    result = np.full(len(points), np.inf)
    for number, (point, normal) in enumerate(zip(points, normals)):
        for direction in surface_points.SURVEY:
            direction = direction if direction @ normal >= 0.0 else -direction
            hit, location, _, _, _, _ = scene.ray_cast(depsgraph, point.tolist(), direction.tolist())
            if hit:
                result[number] = min(result[number], np.linalg.norm(np.array(location) - point))
    return result


def hit_object(scene, point, normal):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    hit, _, _, _, obj, _ = scene.ray_cast(depsgraph, point.tolist(), (-normal).tolist(), distance=0.01)
    return obj.name if hit else "?"


def baked(scene, volume_object, settings, path):
    if path and os.path.exists(path):
        return ProbeVolume.load(path)
    volume = bake_volume(scene, volume_object, dataclasses.replace(settings, visibility_refinement=REFINEMENT)).volume
    if path:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        volume.save(path)
    return volume


def padded_bake(scene, volume_object, settings, pad):
    """A bake of the volume with its box grown by ``pad`` metres on the four sides (x and y) and its probe
    counts there grown to keep about the same spacing: probes beyond faces that the outer layer saw from
    behind."""
    half = np.array(volume_object.scale, dtype=np.float64) * volume_object.empty_display_size
    grown = half + np.array([pad, pad, 0.0])
    resolution = tuple(max(1, round(n * g / h)) for n, g, h in zip(settings.resolution, grown, half))
    original = tuple(volume_object.scale)
    volume_object.scale = tuple(np.array(original) * grown / half)
    bpy.context.view_layer.update()
    try:
        return bake_volume(scene, volume_object, dataclasses.replace(
            settings, resolution=resolution, visibility_refinement=REFINEMENT)).volume
    finally:
        volume_object.scale = original
        bpy.context.view_layer.update()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=None, choices=("demo", "room", "outdoor", "courtyard"))
    parser.add_argument("--count", type=int, default=120)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--truth-samples", type=int, default=256)
    parser.add_argument("--cache", default="out/surface_points")
    parser.add_argument("--volumes", default="out/surface_sh", help="baked volumes kept here ('' : none)")
    parser.add_argument("--free", action="store_true", help="accuracy_decomposition.py's free points instead")
    parser.add_argument("--free-count", type=int, default=200)
    parser.add_argument("--free-cache", default="/work/main/out/truth_cache")
    parser.add_argument("--worst", type=int, default=8)
    parser.add_argument("--pad", type=float, default=0.0,
                        help="also bake the box grown by this much in x and y (same spacing) at the same points")
    args = parser.parse_args(argv)
    names = args.scenes or (["room", "outdoor", "courtyard"] if args.free else ["demo", "room", "outdoor", "courtyard"])

    rows, kind_rows = [], []
    for name in names:
        scene = common.fresh_scene()
        if args.free:
            points, normals, truth, noise, volume_object, settings = surface_points.free_space(name, args)
            label = f"{name} (free)"
        else:
            volume_object, settings = surface_points.build(name, scene)
            points, normals = surface_points.surface_points(scene, volume_object, args.count,
                                                            np.random.default_rng(args.seed))
            path = os.path.join(args.cache, f"{name}_{args.count}_{args.seed}_{args.truth_samples}.npz")
            truth, error = cached_truth(scene, points, normals, args.truth_samples, path)
            noise = np.linalg.norm(error, axis=1) / np.linalg.norm(truth, axis=1)
            label = name
        tag = f"{name}_free" if args.free else name
        volume = baked(scene, volume_object, settings, args.volumes and os.path.join(args.volumes, f"{tag}_k4.npz"))
        exact = lamp_visibility(scene, bpy.context.evaluated_depsgraph_get(), volume.lamps, points,
                                EXACT_VISIBILITY_RAYS, seed=1)
        lit = [np.asarray(lamp.direct_irradiance(points, normals), dtype=np.float64) for lamp in volume.lamps]
        exact_lamps = sum((seen[:, None] * light for seen, light in zip(exact, lit)), np.zeros_like(truth))
        unlit = volume.irradiance(points, normals, include_lamps=False)
        check = sh.irradiance(sample_sh(volume, points, normals), normals)
        assert np.allclose(check, unlit, rtol=1e-9, atol=1e-9), "sample_sh does not reproduce the volume"
        whole = volume.irradiance(points, normals)
        candidates = {
            "whole (as baked)": whole,
            "SH part (exact lamps)": unlit + exact_lamps,
            "front": sh.irradiance(sample_sh(volume, points, normals, front_weight), normals) + exact_lamps,
            "smooth": sh.irradiance(sample_sh(volume, points, normals, smooth_weight), normals) + exact_lamps,
            "behind": sh.irradiance(sample_sh(volume, points, normals, behind_weight), normals) + exact_lamps,
            "blocked (ray cast)": sh.irradiance(sample_sh(volume, points, normals, blocked_weight(scene)), normals)
            + exact_lamps,
            "open side": sh.irradiance(sample_sh(volume, points, normals, open_side=True), normals) + exact_lamps,
            "no gradients": sh.irradiance(sample_sh(volume, points, normals, use_gradients=False), normals)
            + exact_lamps,
        }
        if args.pad > 0.0:
            padded = padded_bake(scene, volume_object, settings, args.pad)
            grown_name = f"box grown {args.pad:g} m ({'x'.join(map(str, padded.resolution))})"
            candidates[grown_name + ", behind"] = (
                sh.irradiance(sample_sh(padded, points, normals, behind_weight), normals) + exact_lamps)
            candidates[grown_name] = padded.irradiance(points, normals, include_lamps=False) + exact_lamps
        grid = "x".join(map(str, volume.resolution))
        for what, estimate in candidates.items():
            rows.append((label, grid, what, surface_points.summary(noise_free(estimate, truth, noise))))
            print("ROW | " + " | ".join(rows[-1]), flush=True)
        if args.free:
            continue
        errors = noise_free(unlit + exact_lamps, truth, noise)
        face, beyond, behind, not_valid, in_front, nearest = point_kinds(volume, points, normals)
        near = nearest_other_geometry(scene, points, normals)
        lamp_share = np.linalg.norm(whole - unlit - exact_lamps, axis=1) / np.linalg.norm(truth, axis=1)
        for kind, mask in (("face up", face == "up"), ("face down", face == "down"), ("face side", face == "side"),
                           ("beyond outer probe layer", beyond), ("inside the lattice", ~beyond),
                           ("corner behind the face", behind), ("no corner behind", ~behind),
                           (f"other geometry within {NEAR:g} m", near < NEAR),
                           (f"no other geometry within {NEAR:g} m", near >= NEAR),
                           ("every corner behind (front weight < 0.05)", in_front < BEHIND_WEIGHT),
                           ("corner not valid", not_valid)):
            if np.any(mask):
                kind_rows.append((name, kind, int(mask.sum()), surface_points.summary(errors[mask])))
        if args.pad > 0.0:
            grown = noise_free(candidates[list(candidates)[-1]], truth, noise)
            for kind, mask in (("box grown: every corner behind", in_front < BEHIND_WEIGHT),
                               ("box grown: the rest", in_front >= BEHIND_WEIGHT)):
                if np.any(mask):
                    kind_rows.append((name, kind, int(mask.sum()), surface_points.summary(grown[mask])))
        print(f"\n{name}: worst SH-part points (error %, object, normal, beyond, behind, not valid, nearest probe m,"
              " front weight, lamps' share %, front %)")
        front = noise_free(candidates["front"], truth, noise)
        for number in np.argsort(errors)[::-1][:args.worst]:
            print(f"  {100 * errors[number]:7.2f}  {hit_object(scene, points[number], normals[number]):>14}  "
                  f"n=({normals[number][0]:+.2f},{normals[number][1]:+.2f},{normals[number][2]:+.2f})  "
                  f"{beyond[number]!s:>5} {behind[number]!s:>5} {not_valid[number]!s:>5}  "
                  f"{nearest[number]:.2f}  {in_front[number]:.2f}  "
                  f"{100 * lamp_share[number]:6.2f}  {100 * front[number]:7.2f}", flush=True)

    print(f"\nBlender {bpy.app.version_string}; visibility refinement {REFINEMENT}; errors in %, median / p90 / max, "
          "against the plane truth, its noise taken out.\n")
    print(common.markdown_table(("scene", "grid", "lookup", "error"), rows))
    if kind_rows:
        print("\nSH part by kind of point:\n")
        print(common.markdown_table(("scene", "points", "count", "SH part error"), kind_rows))


if __name__ == "__main__":
    main()
