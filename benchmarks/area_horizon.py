"""On-the-fly area lamps across a surface's horizon: the cap model against the exact clipped polygon.

1. Accuracy (bpy-free). For each area shape, a 1 m lamp 1 m up facing down, 2000 random points 0.01 to
   0.95 m in front of it with random normals: the max error over the peak, against ``Lamp.exact_irradiance``
   (the true polygon, round shapes as 1024-gons, clipped point by point), of the cap about the emitter's
   vector irradiance (what DISK and ELLIPSE use on the fly) and of an
   equal-area M-gon clipped exactly (``lamp_shapes.clipped_polygon_irradiance``, what SQUARE and RECTANGLE
   use), for a few M.
2. Preview cost (``--preview``). Cycles on the CPU renders a frame whose every pixel shows the preview
   node group (``--width`` x 9/16 px, ``--samples`` spp, no bounces) with 0 and ``--lamps`` on-the-fly
   RECTANGLE lamps, built once with the cap graph (``preview_lamps.CLIPPED_AREA_SHAPES`` emptied) and
   once with the clipped graph, interleaved ``--repeats`` times; median CPU seconds and the cost per lamp.

Run: nice .venv/bin/python benchmarks/area_horizon.py [--preview]
"""

import argparse
import dataclasses
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import numpy as np  # noqa: E402

from sh_probes_addon import lamp_shapes  # noqa: E402
from sh_probes_addon.lamps import Lamp  # noqa: E402

SHAPES = (("SQUARE", 1.0, 1.0), ("RECTANGLE", 1.5, 0.5), ("DISK", 1.0, 1.0), ("ELLIPSE", 1.2, 0.6))
ROUND_VERTICES = (8, 16, 32, 64)
POINTS = 2000


def lamp_at(shape, size, size_y):
    matrix = np.eye(4)
    matrix[2, 3] = 1.0
    return Lamp("AREA", power=1.0, shape=shape, size=size, size_y=size_y, matrix_world=matrix)


def cap_irradiance(lamp, points, normals):
    """The unit cap about the emitter's vector irradiance V with pi sin^2(tau) = |V|, times the radiance."""
    vector, _ = lamp_shapes.vector_irradiance(lamp.emitter_polygon(), points, jacobian=False)
    length = np.linalg.norm(vector, axis=-1)
    tau = np.arcsin(np.sqrt(np.clip(length / np.pi, 0.0, 1.0)))
    cosine = np.einsum("na,na->n", normals, vector / length[:, None])
    return lamp_shapes.cap_irradiance(cosine, tau) * lamp.strength[0] * lamp.emitter_scale()


def accuracy(seed):
    rng = np.random.default_rng(seed)
    rows = []
    for shape, size, size_y in SHAPES:
        lamp = lamp_at(shape, size, size_y)
        points = np.column_stack([rng.uniform(-1.5, 1.5, POINTS), rng.uniform(-1.5, 1.5, POINTS),
                                  rng.uniform(0.05, 0.99, POINTS)])
        normals = rng.normal(size=(POINTS, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        exact = lamp.exact_irradiance(points, normals)[:, 0]
        peak = exact.max()
        cells = [shape, f"{100 * np.abs(cap_irradiance(lamp, points, normals) - exact).max() / peak:.3g} %"]
        for vertices in ([4] if shape in ("SQUARE", "RECTANGLE") else ROUND_VERTICES):
            clipped = lamp_shapes.clipped_polygon_irradiance(lamp.emitter_polygon(vertices), points, normals)
            clipped = clipped * lamp.strength[0] * lamp.emitter_scale()  # every point is on the lit side
            cells.append(f"{vertices}-gon {100 * np.abs(clipped - exact).max() / peak:.2g} %")
        rows.append(cells)
    print(f"\nMax error over the peak against the exact clipped emitter, {POINTS} points, seed {seed}:\n")
    print(common.markdown_table(["shape", "cap", "clipped equal-area polygons"],
                                [row[:2] + [", ".join(row[2:])] for row in rows]))


def preview_cost(args):
    import bpy

    from sh_probes_addon.blender import preview, preview_lamps
    from sh_probes_addon.volume import ProbeVolume

    scene = common.fresh_scene()
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.location = (0.0, 0.0, 3.0)
    scene.collection.objects.link(camera)
    scene.camera = camera
    mesh = bpy.data.meshes.new("Preview screen")
    mesh.from_pydata([(-3.0, -3.0, 0.0), (3.0, -3.0, 0.0), (3.0, 3.0, 0.0), (-3.0, 3.0, 0.0)], [], [(0, 1, 2, 3)])
    screen = bpy.data.objects.new("Preview screen", mesh)
    scene.collection.objects.link(screen)
    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y = args.width, args.width * 9 // 16
    scene.cycles.samples = args.samples
    scene.cycles.max_bounces = 0
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.render.filepath = os.path.join(tempfile.mkdtemp(prefix="sh_probes_area_horizon_"), "frame")
    resolution = (3, 3, 3)
    world_from_grid = np.diag([3.0, 3.0, 1.0, 1.0])
    world_from_grid[:3, 3] = (-3.0, -3.0, -0.5)
    coefficients = np.zeros(resolution + (9, 3))
    coefficients[..., 0, :] = 1.0
    panel = Lamp("AREA", "panel", power=30.0, shape="RECTANGLE", size=0.6, size_y=0.3, mode="ON_THE_FLY",
                 matrix_world=((1, 0, 0, -0.3), (0, 0.8, -0.6, -0.4), (0, 0.6, 0.8, 0.4), (0, 0, 0, 1)))
    clipped_shapes = preview_lamps.CLIPPED_AREA_SHAPES
    seconds = {}
    for _ in range(args.repeats):
        for graph, shapes in (("cap", ()), ("clipped", clipped_shapes)):
            preview_lamps.CLIPPED_AREA_SHAPES = shapes
            for count in (0, args.lamps):
                lamps = [dataclasses.replace(panel, name=f"panel {n}") for n in range(count)]
                volume = ProbeVolume(resolution, world_from_grid, 2, coefficients, lamps=lamps)
                preview.apply_preview([screen], volume, "Volume")
                bpy.ops.render.render(write_still=False)  # warm-up: the shader compiles
                timing = common.Timing()
                timing.run(bpy.ops.render.render, write_still=False)
                seconds.setdefault((graph, count), []).append(timing.cpu)
                preview.remove_preview([screen])
    preview_lamps.CLIPPED_AREA_SHAPES = clipped_shapes
    median = {key: float(np.median(values)) for key, values in seconds.items()}
    rows = []
    for graph in ("cap", "clipped"):
        per_lamp = (median[(graph, args.lamps)] - median[(graph, 0)]) / args.lamps
        rows.append([graph, f"{median[(graph, 0)]:.3f} s", f"{median[(graph, args.lamps)]:.3f} s",
                     f"{per_lamp:.4f} s ({100 * per_lamp / median[(graph, 0)]:.1f} % of 0 lamps)"])
    ratio = ((median[("clipped", args.lamps)] - median[("clipped", 0)])
             / (median[("cap", args.lamps)] - median[("cap", 0)]))
    print(f"\nPreview cost: {args.width} x {args.width * 9 // 16} px, {args.samples} spp, every pixel on the "
          f"preview, CPU seconds, median of {args.repeats} interleaved renders; Blender {bpy.app.version_string}.\n")
    print(common.markdown_table(["area graph", "0 lamps", f"{args.lamps} lamps", "per lamp"], rows))
    print(f"\nper-lamp cost, clipped / cap: {ratio:.2f}; {args.lamps}-lamp frame, clipped / cap: "
          f"{median[('clipped', args.lamps)] / median[('cap', args.lamps)]:.3f}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preview", action="store_true", help="time the preview's area graphs in Cycles too")
    parser.add_argument("--lamps", type=int, default=8)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    accuracy(args.seed)
    if args.preview:
        preview_cost(args)


if __name__ == "__main__":
    main()
