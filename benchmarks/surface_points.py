"""The on-the-fly lamps' shadow visibility at mesh surfaces, where people look, not in free space: points on
the visible mesh faces inside each scene's volume, at visibility refinement k = 1, 2, 4, with the visibility
grid looked up at the point itself and on the surface's open side (``visibility_grid.open_side_coordinates``).

Per scene (the benchmark scenes ``room`` (the demo room at 4 x 4 x 3), ``outdoor`` and ``courtyard``, and
``demo``: the demo room at its own default grid, 6 x 5 x 4): ``--count`` points drawn uniformly by area on
the mesh triangles, lifted ``LIFT`` (1 mm) off the face along its normal, kept where the lifted point lies
in the volume's box and in open space: no survey ray from it (``SURVEY`` directions over the normal's
hemisphere) hits a back face (it would be inside a solid) or any face nearer than ``CLEARANCE`` (a truth
plane there would be cut). The normal is the face's own. Then, for each refinement (one bake at the
scene's default settings, ``visibility_refinement`` = k) and each way of reading the grid (at the point; on
the open side, as ``ProbeVolume.irradiance`` reads a finer grid than the probes', marked *; refinement 1
is read at the point alone unless ``--open-side-at-1``):

- lamps: the on-the-fly lamps' direct light with the interpolated visibility against the same light with
  visibility cast at the point (EXACT_VISIBILITY_RAYS rays), relative to the whole irradiance (the plane
  truth; with ``--no-truth``, to the exact light floored at 5 % of its median over the lit points): the
  visibility grid's own share of the error, nothing of the capture's;
- whole: the relative error of the whole irradiance against the Cycles plane truth at the lifted point
  (``plane_truth``, ``--truth-samples`` spp x 16 px, cached in ``--cache``), the truth's noise taken out in
  quadrature per point (sqrt(max(0, e^2 - n^2))), as surface_accuracy.py scores it; ``--no-truth`` skips it.

Median, p90 and max of each, in %.

Run: nice .venv/bin/python benchmarks/surface_points.py [--scenes demo room outdoor courtyard] [--count 120]
     [--refinements 1 2 4] [--cache out/surface_points] [--free]
``--free``: accuracy_decomposition.py's free points instead (200, random normals, its truth cache).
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
from benchmarks.bake_accuracy import DEFAULT_GRIDS, cached_truth, query_points, truth_cache_path  # noqa: E402
from sh_probes_addon import surface_error, visibility_grid  # noqa: E402
from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import bake_volume  # noqa: E402
from sh_probes_addon.blender.lamps import lamp_visibility  # noqa: E402
from sh_probes_addon.settings import BakeSettings  # noqa: E402

LIFT = 1e-3  # metres off the face: the truth plane and the query point
CLEARANCE = 0.01  # metres: nearer geometry would cut the 1 cm truth plane
EXACT_VISIBILITY_RAYS = 256
SURVEY = visibility_grid.SURVEY_DIRECTIONS


def build(name, scene):
    """Scene ``name``'s volume object and default settings."""
    if name == "demo":
        room = demo_scene.build_room(scene)
        return room.volume, room.settings
    bench = scenes.build(name, scene)
    return bench.volume, bench.settings


def mesh_triangles(scene):
    """World triangles (T, 3, 3) of every mesh object in ``scene``, in their faces' winding, sorted by their
    corners' coordinates."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    found = []
    for obj in scene.objects:
        if obj.type != 'MESH':
            continue
        evaluated = obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        mesh.calc_loop_triangles()
        vertices = np.empty(3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", vertices)
        corners = np.empty(3 * len(mesh.loop_triangles), dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", corners)
        matrix = np.array(evaluated.matrix_world, dtype=np.float64)
        world = vertices.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
        found.append(world[corners.reshape(-1, 3)])
        evaluated.to_mesh_clear()
    triangles = np.concatenate(found)
    # calc_loop_triangles orders a smooth sphere's triangles differently from run to run: a fixed order
    # makes the drawn points, and so the truth cache, repeat.
    return triangles[np.lexsort(triangles.reshape(len(triangles), -1).T[::-1])]


def open_side(scene, point, normal):
    """True when ``point`` (lifted off its face) is in open space with nothing within CLEARANCE."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for direction in SURVEY:
        if direction @ normal < 0.0:
            direction = -direction  # the normal's hemisphere: the face itself lies behind the point
        hit, _, hit_normal, _, _, _ = scene.ray_cast(depsgraph, point.tolist(), direction.tolist())
        if hit and (np.dot(hit_normal, direction) > 0.0):
            return False  # a back face: the point is inside a solid
        if hit and scene.ray_cast(depsgraph, point.tolist(), direction.tolist(), distance=CLEARANCE)[0]:
            return False
    return True


def surface_points(scene, volume, count, rng):
    """``count`` points (count, 3) lifted LIFT off the visible mesh faces inside ``volume``'s box, uniform by
    area, and their face normals (count, 3)."""
    triangles = mesh_triangles(scene)
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    keep = area > 0.0
    triangles, cross, area = triangles[keep], cross[keep], area[keep]
    normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    local_from_world = np.linalg.inv(np.array(volume.matrix_world, dtype=np.float64))
    found_points, found_normals = [], []
    for _ in range(200):
        chosen = rng.choice(len(triangles), size=4 * count, p=area / area.sum())
        a, b = rng.uniform(size=(2, len(chosen)))
        flip = a + b > 1.0
        a, b = np.where(flip, 1.0 - a, a), np.where(flip, 1.0 - b, b)
        corners = triangles[chosen]
        edges = corners[:, 1:] - corners[:, :1]
        points = corners[:, 0] + a[:, None] * edges[:, 0] + b[:, None] * edges[:, 1]
        points = points + LIFT * normals[chosen]
        local = points @ local_from_world[:3, :3].T + local_from_world[:3, 3]
        inside = np.all(np.abs(local) <= volume.empty_display_size, axis=1)
        for point, normal in zip(points[inside], normals[chosen][inside]):
            if open_side(scene, point, normal):
                found_points.append(point)
                found_normals.append(normal)
                if len(found_points) == count:
                    return np.array(found_points), np.array(found_normals)
    raise RuntimeError(f"found only {len(found_points)} surface points in {volume.name!r}")


def lamp_light(volume, exact, points, normals, open_side):
    """The on-the-fly lamps' light (N, 3) with the volume's visibility read at the points or on the open
    side (``open_side``), and with the visibility ``exact`` (L, N) cast at the points."""
    lit = np.stack([lamp.direct_irradiance(points, normals) for lamp in volume.lamps])  # (L, N, 3)
    seen = volume.visibility_at(points, normals, open_side=open_side)
    return np.einsum("ln,lnc->nc", seen, lit), np.einsum("ln,lnc->nc", exact, lit)


def lamp_errors(estimate, exact, truth):
    """|estimate - exact| (N,) relative to the whole irradiance ``truth`` (N, 3), or without one to ``exact``
    floored at 5 % of its median over the lit points."""
    if truth is not None:
        scale = np.linalg.norm(truth, axis=1)
    else:
        size = np.linalg.norm(exact, axis=1)
        scale = np.maximum(size, 0.05 * np.median(size[size > 0.0]))
    return np.linalg.norm(estimate - exact, axis=1) / scale


def summary(errors):
    return " / ".join(f"{100 * value:.2f}" for value in np.percentile(errors, [50, 90, 100]))


def free_space(name, args):
    """accuracy_decomposition.py's free points of scene ``name`` (``--free-count``, its truth cache
    ``--free-cache``, 4096 spp), its scene and grid (``bake_accuracy.DEFAULT_GRIDS``): points, normals,
    truth, relative noise, the volume object and the settings."""
    scene = bpy.context.scene
    if name == "room":
        volume_object = demo_scene.build_room(scene, resolution=DEFAULT_GRIDS["room"]).volume
    else:
        volume_object = scenes.build(name, scene).volume
    points, normals = query_points(scene, volume_object, np.random.default_rng(args.seed), args.free_count)
    tag = f"{name}_{args.free_count}_points"
    path = truth_cache_path(args.free_cache, tag, args.seed, 4096)
    if not os.path.exists(path):
        raise SystemExit(f"no free-space truth at {path}: run accuracy_decomposition.py --count {args.free_count}")
    truth, error = cached_truth(scene, points, normals, 4096, path)
    noise = np.linalg.norm(error, axis=1) / np.linalg.norm(truth, axis=1)
    return points, normals, truth, noise, volume_object, BakeSettings(resolution=DEFAULT_GRIDS[name])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["demo", "room", "outdoor", "courtyard"],
                        choices=("demo", "room", "outdoor", "courtyard"))
    parser.add_argument("--count", type=int, default=120)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--refinements", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--open-side-at-1", action="store_true",
                        help="also read refinement 1 on the open side (the volume reads it at the point)")
    parser.add_argument("--truth-samples", type=int, default=256)
    parser.add_argument("--cache", default="out/surface_points")
    parser.add_argument("--no-truth", action="store_true", help="the lamps' part only (no truth renders)")
    parser.add_argument("--free", action="store_true",
                        help="free points instead (accuracy_decomposition.py's: room, outdoor, courtyard)")
    parser.add_argument("--free-count", type=int, default=200)
    parser.add_argument("--free-cache", default="/work/main/out/truth_cache")
    args = parser.parse_args(argv)

    rows = []
    for name in args.scenes:
        scene = common.fresh_scene()
        truth = noise = None
        if args.free:
            points, normals, truth, noise, volume_object, settings = free_space(name, args)
            name = f"{name} (free)"
        else:
            volume_object, settings = build(name, scene)
            points, normals = surface_points(scene, volume_object, args.count, np.random.default_rng(args.seed))
        if not args.no_truth and not args.free:
            path = os.path.join(args.cache, f"{name}_{args.count}_{args.seed}_{args.truth_samples}.npz")
            truth, error = cached_truth(scene, points, normals, args.truth_samples, path)
            noise = np.linalg.norm(error, axis=1) / np.linalg.norm(truth, axis=1)
            print(f"{name}: truth noise median {100 * np.median(noise):.2f} %", flush=True)
        exact = None
        for k in args.refinements:
            result = bake_volume(scene, volume_object, dataclasses.replace(settings, visibility_refinement=k))
            volume = result.volume
            if exact is None:
                exact = lamp_visibility(scene, bpy.context.evaluated_depsgraph_get(), volume.lamps, points,
                                        EXACT_VISIBILITY_RAYS, seed=1)
            unlit = volume.irradiance(points, normals, include_lamps=False)
            for open_side in (False, True) if k > 1 or args.open_side_at_1 else (False,):
                estimate, lamps_truth = lamp_light(volume, exact, points, normals, open_side)
                whole = "-"
                if truth is not None:
                    relative = np.linalg.norm(unlit + estimate - truth, axis=1) / np.linalg.norm(truth, axis=1)
                    whole = summary(surface_error.removed_in_quadrature(relative, noise))
                own = open_side == visibility_grid.reads_open_side(volume.visibility_refinement)
                row = (name, "x".join(map(str, volume.resolution)), k,
                       ("open side" if open_side else "at the point") + (" *" if own else ""),
                       summary(lamp_errors(estimate, lamps_truth, truth)), whole)
                rows.append(row)
                print("ROW | " + " | ".join(map(str, row)), flush=True)

    where = (f"{args.free_count} free points per scene (accuracy_decomposition.py's, random normals), truth 4096 spp"
             if args.free else f"{args.count} surface points per scene (seed {args.seed}), {LIFT * 1e3:g} mm off the "
             f"faces, truth {args.truth_samples} spp x 16 px")
    print(f"\nBlender {bpy.app.version_string}; {where}; errors in %, median / p90 / max; lamps' light: against "
          f"visibility cast at the point ({EXACT_VISIBILITY_RAYS} rays), relative to the whole irradiance; whole "
          "irradiance: against the plane truth, its noise taken out.\n")
    print(common.markdown_table(("scene", "grid", "refinement", "visibility read",
                                 "lamps' light", "whole irradiance"), rows))


if __name__ == "__main__":
    main()
