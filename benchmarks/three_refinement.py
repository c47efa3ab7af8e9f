"""What a refined visibility grid is worth in sh_probes and what is left of it in a three.js export (bpy-free).

A synthetic floor under a sun with a straight shadow edge, so the truth is closed form: a volume of
8 x 8 x 2 probes over the box [0, 4] x [0, 4] x [0, 1] m, a sun of irradiance 1 from 60 degrees elevation
(towards +x), an ambient sky of radiance 0.25 / pi (irradiance 0.25 on the floor) in the SH, and a wall
whose shadow covers the points with x < 1.7 + 0.3 y + 0.5 z (hard, no penumbra: the sun has no angle).
The visibility grid holds the exact step at its nodes, as shadow rays with no noise would. At POINTS
random points inside the lattice of probe centres within one probe spacing (0.5 m) of the shadow edge
along x (elsewhere every refinement is exact in sh_probes), with normal +Z (floor-like), the relative
irradiance error |E - E_truth| / E_truth of

- sh_probes: ``ProbeVolume.irradiance`` of the volume (the sun on the fly, its visibility interpolated on
  the grid of each refinement), what the preview and the query command show;
- three.js: the ``export_three`` grid (the sun baked into order-2 SH at the probes, the visibility read at
  the probes) evaluated as three.js does, trilinear at the point moved half a cell along the normal;
- three.js resampled: the same, exported with ``--resolution`` k times the probes per axis (k the
  refinement), so the export's probes sit at the visibility grid's nodes.

Run: .venv/bin/python benchmarks/three_refinement.py  (prints median, p90 and max per refinement)
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from sh_probes_addon import export_three, sh  # noqa: E402
from sh_probes_addon.lamps import Lamp  # noqa: E402
from sh_probes_addon.volume import ProbeVolume  # noqa: E402

RESOLUTION = (8, 8, 2)
BOX = np.array([4.0, 4.0, 1.0])
REFINEMENTS = (1, 2, 4, 8)
POINTS = 4000
AMBIENT = 0.25  # sky irradiance on the floor, relative to the sun's
ELEVATION = np.radians(60.0)


def beyond_edge(points):
    """Metres along x from the wall's shadow edge to ``points`` (..., 3), positive in the sun."""
    return points[..., 0] - (1.7 + 0.3 * points[..., 1] + 0.5 * points[..., 2])


def in_light(points):
    """The exact visibility of the sun: 1 beyond the wall's shadow edge, 0 before it."""
    return (beyond_edge(points) >= 0.0).astype(np.float64)


def sun():
    """A sun shining down towards +x at ELEVATION, of irradiance 1 on a surface facing it."""
    towards = np.array([np.cos(ELEVATION), 0.0, -np.sin(ELEVATION)])  # the light's travel direction
    z = -towards
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    matrix = np.eye(4)
    matrix[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    lamp = Lamp("SUN", name="sun", power=1.0, angle=0.0, mode="ON_THE_FLY", matrix_world=matrix)
    facing = lamp.direct_irradiance(np.zeros((1, 3)), z[None])[0]
    return Lamp("SUN", name="sun", power=1.0 / facing[0], angle=0.0, mode="ON_THE_FLY", matrix_world=matrix)


def volume(refinement):
    world_from_grid = np.eye(4)
    spacing = BOX / RESOLUTION
    world_from_grid[[0, 1, 2], [0, 1, 2]] = spacing
    world_from_grid[:3, 3] = 0.5 * spacing
    coefficients = np.zeros(RESOLUTION + (sh.coeff_count(2), 3))
    coefficients[..., 0, :] = AMBIENT / np.pi * np.sqrt(4.0 * np.pi)  # uniform radiance AMBIENT / pi
    shell = ProbeVolume(RESOLUTION, world_from_grid, 2, coefficients, lamps=[sun()],
                        visibility_refinement=refinement)
    return shell.replace(lamp_visibility=in_light(shell.visibility_positions())[None])


def statistics(errors):
    return f"median {np.median(errors):7.2%}  p90 {np.percentile(errors, 90):7.2%}  max {errors.max():7.2%}"


def main():
    rng = np.random.default_rng(16)
    spacing = BOX / RESOLUTION
    points = rng.uniform(0.5 * spacing, BOX - 0.5 * spacing, size=(20 * POINTS, 3))  # the lattice of probe centres
    points = points[np.abs(beyond_edge(points)) < spacing[0]][:POINTS]
    normals = np.tile([0.0, 0.0, 1.0], (POINTS, 1))
    lamp = sun()
    truth = AMBIENT + in_light(points)[:, None] * lamp.direct_irradiance(points, normals)
    print(f"{len(points)} floor points within {spacing[0]} m of the shadow edge, {RESOLUTION} probes, sun at "
          f"{np.degrees(ELEVATION):.0f} degrees, ambient {AMBIENT} of the sun; relative irradiance error")
    def error(values):
        return statistics(np.abs(values - truth)[:, 0] / truth[:, 0])

    def three_js(source, resolution=None):
        grid = export_three.to_three(export_three.prepare_volume(source, resolution)).to_volume()
        cell = np.abs(np.diag(grid.world_from_grid)[:3])
        return grid.irradiance(points + 0.5 * cell * normals, normals)

    for k in REFINEMENTS:
        source = volume(k)
        print(f"refinement {k}:\n  sh_probes           {error(source.irradiance(points, normals))}\n"
              f"  three.js            {error(three_js(source))}\n"
              f"  three.js resampled  {error(three_js(source, tuple(k * n for n in RESOLUTION)))}")


if __name__ == "__main__":
    main()
