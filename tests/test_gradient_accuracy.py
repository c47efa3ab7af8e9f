"""Baked gradients against a Cycles plane truth in the demo room: the neighbour step
(gradients.neighbour_limited_gradients) keeps the gradients of probes next to geometry from extrapolating
across it (docs/gradients.md)."""

import dataclasses

import numpy as np
import pytest

pytestmark = [pytest.mark.render, pytest.mark.slow]


def _surface_points():
    """Points 5 mm off the demo room's cylinder (its side, facing out) and sphere (upper half), with normals."""
    angles = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    heights = np.array([0.15, 0.45, 0.75])
    side = np.stack(np.meshgrid(angles, heights, indexing="ij"), -1).reshape(-1, 2)
    cylinder_normals = np.stack([np.cos(side[:, 0]), np.sin(side[:, 0]), np.zeros(len(side))], -1)
    cylinder = np.array([0.9, -0.8, 0.0]) + 0.225 * cylinder_normals + side[:, 1:2] * [0.0, 0.0, 1.0]
    azimuth = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    sphere_normals = np.stack([0.8 * np.cos(azimuth), 0.8 * np.sin(azimuth), np.full(8, 0.6)], -1)
    sphere = np.array([-0.6, -0.1, 1.03]) + 0.255 * sphere_normals
    return np.concatenate([cylinder, sphere]), np.concatenate([cylinder_normals, sphere_normals])


def _relative_error(estimate, truth):
    return np.max(np.abs(estimate - truth), axis=-1) / np.max(truth, axis=-1)


def test_gradients_next_to_geometry_no_longer_spoil_the_irradiance(addon):
    bpy = addon
    from sh_probes_addon import partition, validity
    from sh_probes_addon.blender import demo_scene
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.volume import ProbeVolume
    from sh_probes_truth.plane import plane_truth

    scene = bpy.context.scene
    room = demo_scene.build_room(scene, resolution=(6, 5, 4), samples=8, capture_resolution=8)
    # Two parts: a part keeps the raw per-probe gradients, the merge applies the neighbour steps. The lamps'
    # visibility on the probes' own grid (refinement 1), as when the numbers below were measured.
    settings = dataclasses.replace(room.settings, probes_per_render=60, visibility_refinement=(1, 1, 1))
    parts = [bake_volume(scene, room.volume, dataclasses.replace(settings, part=(index, 2))).volume
             for index in range(2)]
    merged = partition.merge(parts)
    # The cylinder stands where two probes would be: they are relocated, just off its surface, by at most half
    # a cell (validity.relocation_offsets), and the volume keeps each move; the others stay put.
    relocated = merged.probe_state == validity.RELOCATED
    assert np.count_nonzero(relocated) >= 2
    moved = np.linalg.norm(merged.relocation, axis=-1)
    cell = np.min(np.linalg.norm(merged.world_from_grid[:3, :3], axis=0))
    assert np.all(moved[relocated] > 0.0) and np.all(moved[relocated] <= 0.5 * cell + 1e-6)
    assert np.all(moved[~relocated] == 0.0)
    raw = ProbeVolume(merged.resolution, merged.world_from_grid, merged.lmax, merged.coefficients,
                      gradients=parts[0].gradients + parts[1].gradients,  # each part is zero off its probes
                      probe_state=merged.probe_state, lamps=merged.lamps, lamp_visibility=merged.lamp_visibility,
                      relocation=merged.relocation)

    points, normals = _surface_points()
    reference = plane_truth(scene, points, normals, samples=256)

    def statistics(by_side):
        """Median and p90 of the errors without gradients, raw and limited, blending the relocated probes by
        side (as baked) or plainly."""
        def plainly(volume):
            return volume if by_side else volume.blended_plainly()
        errors = {name: _relative_error(plainly(volume).irradiance(points, normals, use_gradients=use), reference)
                  for name, volume, use in (("none", merged, False), ("raw", raw, True), ("limited", merged, True))}
        return ({name: float(np.median(error)) for name, error in errors.items()},
                {name: float(np.percentile(error, 90)) for name, error in errors.items()})

    # Measured with the half-step blend and the MC bound (docs/gradients.md), median / p90, before the capture's
    # bounce accounting and with the sun baked: 5.0 none 0.170 / 0.48, raw 0.201 / 1.94, limited 0.163 / 0.49.
    # Since then every lamp is on the fly (evaluated at the point, no gradient) and the gradients carry only
    # the indirect light. Blended plainly: 5.0 none 0.167 / 0.59, raw 0.190 / 1.72, limited 0.162 / 0.64;
    # by side (the relocated probes light only their own side): none 0.139 / 0.37, raw 0.129 / 0.36,
    # limited 0.110 / 0.36.
    median, p90 = statistics(by_side=False)
    assert p90["raw"] > 1.8 * p90["none"], p90  # the raw gradients spoil the worst points
    assert p90["limited"] < 1.2 * p90["none"], p90  # the neighbour step undoes that
    assert median["limited"] < 1.01 * median["none"] and median["limited"] < 0.95 * median["raw"], (median, p90)
    side_median, side_p90 = statistics(by_side=True)
    # By side the relocated probes' light no longer reaches the cylinder's far faces: every statistic falls.
    assert side_p90["limited"] < 0.75 * p90["limited"] and side_median["limited"] < 0.8 * median["limited"], (
        side_median, side_p90, median, p90)
    assert side_p90["raw"] < 1.2 * side_p90["none"], side_p90
