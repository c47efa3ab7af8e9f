"""export-three (bpy-free): the frame change, the grid layout, what three.js cannot hold, files and CLI.

Truth here is three.js's own SH9 formulas (the constants of its shader, lightprobes_pars_fragment in three
0.187, written out below), closed forms and round trips, never the exporter's code path.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from sh_probes_addon import cli, sh
from sh_probes_addon.errors import SHProbesError
from sh_probes_addon.export_three import (
    THREE_FROM_BLENDER,
    export_three,
    load_three,
    prepare_volume,
    to_three,
    truncation_error,
    visibility_towards_lamps,
)
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.volume import ProbeVolume, local_from_grid

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def three_basis(d):
    """three.js's SH9 basis at directions (N, 3) in its own frame (SphericalHarmonics3 / the grid's bake)."""
    x, y, z = d.T
    return np.stack([np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
                     1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
                     0.546274 * (x * x - y * y)], axis=-1)


def three_irradiance(c, n):
    """getLightProbeGridIrradiance's polynomial (before its clamp at 0): c (N, 9, 3), n (N, 3) -> (N, 3)."""
    x, y, z = (n.T[..., None])
    return (c[:, 0] * 0.886227 + c[:, 1] * 2 * 0.511664 * y + c[:, 2] * 2 * 0.511664 * z
            + c[:, 3] * 2 * 0.511664 * x + c[:, 4] * 2 * 0.429043 * x * y + c[:, 5] * 2 * 0.429043 * y * z
            + c[:, 6] * (0.743125 * z * z - 0.247708) + c[:, 7] * 2 * 0.429043 * x * z
            + c[:, 8] * 0.429043 * (x * x - y * y))


def blender_to_three(v):
    x, y, z = np.moveaxis(np.asarray(v, dtype=np.float64), -1, 0)
    return np.stack([x, z, -y], axis=-1)


def uniform_volume(coefficients, resolution=(1, 1, 1), world_from_grid=None, **fields):
    coefficients = np.asarray(coefficients, dtype=np.float64)
    lmax = int(round(math.sqrt(coefficients.shape[0]))) - 1
    field = np.broadcast_to(coefficients, tuple(resolution) + coefficients.shape)
    matrix = local_from_grid(resolution) if world_from_grid is None else world_from_grid
    return ProbeVolume(resolution, matrix, lmax, field, **fields)


def unit_vectors(rng, count):
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# The frame ---------------------------------------------------------------------------------------


def test_frame_matrix_is_the_y_up_rotation():
    assert np.array_equal(THREE_FROM_BLENDER @ [1, 0, 0], [1, 0, 0])
    assert np.array_equal(THREE_FROM_BLENDER @ [0, 0, 1], [0, 1, 0])  # Blender up is three.js up
    assert np.array_equal(THREE_FROM_BLENDER @ [0, 1, 0], [0, 0, -1])  # Blender forward is three.js -Z
    assert np.linalg.det(THREE_FROM_BLENDER) == pytest.approx(1.0)


@pytest.mark.parametrize("axis, index, sign", [
    ((1, 0, 0), 3, 1), ((-1, 0, 0), 3, -1),   # Blender +-X: three.js +-x, coefficient 3
    ((0, 0, 1), 1, 1), ((0, 0, -1), 1, -1),   # Blender +-Z: three.js +-y, coefficient 1
    ((0, 1, 0), 2, -1), ((0, -1, 0), 2, 1),   # Blender +-Y: three.js -+z, coefficient 2
])
def test_band_1_signs_per_axis(axis, index, sign):
    grid = to_three(uniform_volume(sh.directional(np.array(axis, dtype=np.float64), 1)[:, None] * [1, 1, 1]))
    band1 = grid.coefficients[0, 0, 0, 1:4, 0]
    expected = np.zeros(3)
    expected[index - 1] = sign * math.sqrt(3 / (4 * math.pi))
    np.testing.assert_allclose(band1, expected, atol=1e-7)


@pytest.mark.parametrize("axis, peak", [((1, 0, 0), (1, 0, 0)), ((0, 1, 0), (0, 0, -1)), ((0, 0, 1), (0, 1, 0)),
                                        ((0.6, -0.48, 0.64), (0.6, 0.64, 0.48))])
def test_a_lobe_points_where_three_js_sees_it(axis, peak):
    """A band-2 lobe about a Blender axis peaks, under three.js's own basis, at that axis in three.js's frame."""
    lobe = sh.directional(np.array(axis, dtype=np.float64), 2)
    c = to_three(uniform_volume(lobe[:, None] * [1, 1, 1])).coefficients[0, 0, 0, :, 0].astype(np.float64)
    directions = unit_vectors(np.random.default_rng(3), 20000)
    values = three_basis(directions) @ c
    best = directions[np.argmax(values)]
    assert np.dot(best, peak) > 0.999
    assert three_basis(np.array([peak], dtype=np.float64))[0] @ c == pytest.approx(values.max(), rel=1e-3)


def test_radiance_and_irradiance_identities(rng):
    """Any bands 0-2 function: f_blender(d) = f_three(R d) with three.js's basis, and E likewise with its
    irradiance polynomial (its constants have 6 digits, hence 2e-5)."""
    c = rng.normal(size=(9, 3))
    three = to_three(uniform_volume(c)).coefficients[0, 0, 0].astype(np.float64)
    d = unit_vectors(rng, 500)
    np.testing.assert_allclose(three_basis(blender_to_three(d)) @ three, sh.evaluate(d, 2) @ c, atol=2e-5)
    e_three = three_irradiance(np.broadcast_to(three, (500, 9, 3)), blender_to_three(d))
    np.testing.assert_allclose(e_three, sh.irradiance(c, d), atol=2e-5)
    # A constant radiance L gives pi L in three.js too.
    constant = to_three(uniform_volume(np.r_[[math.sqrt(4 * math.pi)], np.zeros(8)][:, None] * [1, 2, 3]))
    e = three_irradiance(constant.coefficients[0, 0].astype(np.float64), blender_to_three(d[:1]))
    np.testing.assert_allclose(e, [[math.pi, 2 * math.pi, 3 * math.pi]], rtol=2e-6)


# The grid ------------------------------------------------------------------------------------------


def test_grid_axes_bounds_and_probe_order(rng):
    """Probe (a, b, c) of the three.js grid, at its cell centre in three.js's bounds, holds the value the
    Blender volume has at the same world point (an affine field in L00)."""
    resolution = (4, 3, 2)
    world = np.eye(4)
    world[:3, :3] = np.diag([0.5, 0.25, 1.0])
    world[:3, 3] = [-1.0, 2.0, 0.5]
    probe_positions = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1) @ world[:3, :3].T + world[:3, 3]
    field = np.zeros(resolution + (9, 3))
    field[..., 0, 0] = probe_positions @ [1.0, 10.0, 100.0] + 7.0
    grid = to_three(ProbeVolume(resolution, world, 2, field))
    assert grid.resolution == (4, 2, 3)
    np.testing.assert_allclose(grid.bounds_min, [-1.25, 0.0, -2.625])
    np.testing.assert_allclose(grid.bounds_max, [0.75, 2.0, -1.875])
    cell = (grid.bounds_max - grid.bounds_min) / grid.resolution
    for index in np.ndindex(*grid.resolution):
        centre_three = grid.bounds_min + (np.array(index) + 0.5) * cell
        centre_blender = THREE_FROM_BLENDER.T @ centre_three
        assert grid.coefficients[index][0, 0] == pytest.approx(centre_blender @ [1, 10, 100] + 7.0, rel=1e-6)


def test_files_round_trip(tmp_path, rng):
    resolution = (3, 2, 4)
    source = ProbeVolume(resolution, local_from_grid(resolution, 2.0), 2, rng.normal(size=resolution + (9, 3)))
    export_three(source, tmp_path)
    loaded = load_three(tmp_path / "probes.json")
    back = loaded.to_volume()
    np.testing.assert_allclose(back.world_from_grid, source.world_from_grid, atol=1e-12)
    np.testing.assert_allclose(back.coefficients, source.coefficients, atol=1e-5)
    description = json.loads((tmp_path / "probes.json").read_text())
    assert description["resolution"] == [3, 4, 2]
    assert description["coefficients"]["byteLength"] == os.path.getsize(tmp_path / "probes.bin") == 24 * 27 * 4
    # [z][y][x][sh][rgb]: the first 27 floats are probe (0, 0, 0), the next 27 probe (1, 0, 0).
    raw = np.fromfile(tmp_path / "probes.bin", dtype="<f4")
    np.testing.assert_array_equal(raw[27:54], loaded.coefficients[1, 0, 0].ravel())
    assert description["export"]["irradiance_error_at_probes"]["max"] < 1e-5


def test_mirrored_volume_exports_like_its_unmirrored_twin(tmp_path, rng):
    resolution = (3, 2, 2)
    coefficients = rng.normal(size=resolution + (9, 3))
    plain = ProbeVolume(resolution, local_from_grid(resolution), 2, coefficients)
    mirror = np.diag([-1.0, 1.0, -1.0, 1.0])
    mirrored = ProbeVolume(resolution, mirror @ local_from_grid(resolution), 2, coefficients[::-1, :, ::-1])
    a, b = to_three(prepare_volume(plain)), to_three(prepare_volume(mirrored))
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    np.testing.assert_allclose(a.bounds_min, b.bounds_min)


# What three.js cannot hold ---------------------------------------------------------------------------


def test_truncation_error_is_the_dropped_irradiance(rng):
    """Against the RMS over the sphere by quadrature (1024 x 2048 equirect) of the bands-3-and-up irradiance."""
    c = rng.normal(size=(25, 3))
    c[0] += 8.0
    volume = uniform_volume(c)
    h, w = 256, 512
    directions = sh.equirect_directions(h, w).reshape(-1, 3)
    weights = sh.equirect_solid_angles(h, w).ravel()
    full = sh.irradiance(c, directions)
    truncated = sh.irradiance(c[:9], directions)
    truth = math.sqrt(np.sum(weights[:, None] * (full - truncated) ** 2) / np.sum(weights[:, None] * full**2))
    assert truncation_error(volume)[0, 0, 0] == pytest.approx(truth, rel=1e-4)
    assert truth > 1e-3
    # Band 3 carries no irradiance (A_3 = 0): dropping it costs nothing.
    band3 = np.zeros((16, 3))
    band3[0], band3[9:] = 1.0, rng.normal(size=(7, 3))
    assert truncation_error(uniform_volume(band3))[0, 0, 0] == 0.0


def test_on_the_fly_lamp_is_baked_with_its_visibility(tmp_path):
    """A sun of irradiance E0 from d, half visible: three.js gets its order-2 Dirac, E(d) = 0.5 E0 (1/4 + 1/2 +
    5/16) and E(-d) = 0.5 E0 (1/4 - 1/2 + 5/16): sum_l A_l (2l + 1) / (4 pi) P_l(+-1) for l <= 2."""
    d = np.array([0.36, 0.48, 0.8])
    lamp = Lamp("SUN", power=3.0, angle=0.0, mode="ON_THE_FLY",
                matrix_world=np.block([[_rotation_to(-d), np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
    e0 = lamp.direct_irradiance(np.zeros((1, 3)), d[None])[0]
    volume = uniform_volume(np.zeros((9, 3)), (2, 2, 2), lamps=[lamp], lamp_visibility=np.full((1, 2, 2, 2), 0.5))
    report = export_three(volume, tmp_path)
    assert report["lamps_baked"] == 1
    back = load_three(tmp_path / "probes.json")
    c = back.coefficients[1, 0, 1].astype(np.float64)
    np.testing.assert_allclose(three_irradiance(c[None], blender_to_three(d)[None])[0], 0.5 * e0 * 1.0625, rtol=1e-5)
    np.testing.assert_allclose(three_irradiance(c[None], blender_to_three(-d)[None])[0], 0.5 * e0 * 0.0625, rtol=1e-5)
    assert report["irradiance_error_at_probes"]["max"] > 0.05  # the order-2 lobe is not a cosine


def test_a_refined_visibility_grid_is_read_at_the_probes():
    """Refinement (2, 1, 1) of 2 probes: nodes at grid x -1/4, 1/4, 3/4, 5/4 seen 0, 1, 0.2, 0.6. Each probe sits
    midway between two nodes, so three.js gets the sun at visibility 0.5 and 0.4, as a probe-grid volume with
    those values exports; the refinement itself is gone, unless the export is resampled onto the nodes."""
    d = np.array([0.0, 0.6, 0.8])
    lamp = Lamp("SUN", power=2.0, angle=0.0, mode="ON_THE_FLY",
                matrix_world=np.block([[_rotation_to(-d), np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
    refined = uniform_volume(np.zeros((9, 3)), (2, 1, 1), lamps=[lamp], visibility_refinement=(2, 1, 1),
                             lamp_visibility=np.array([0.0, 1.0, 0.2, 0.6]).reshape(1, 4, 1, 1))
    at_probes = uniform_volume(np.zeros((9, 3)), (2, 1, 1), lamps=[lamp],
                               lamp_visibility=np.array([0.5, 0.4]).reshape(1, 2, 1, 1))
    prepared = prepare_volume(refined)
    assert prepared.visibility_refinement == (1, 1, 1) and not prepared.lamps
    np.testing.assert_allclose(prepared.coefficients, prepare_volume(at_probes).coefficients, rtol=1e-6, atol=1e-7)
    e0 = lamp.direct_irradiance(np.zeros((1, 3)), d[None])[0]
    c = to_three(prepared).coefficients[:, 0, 0].astype(np.float64)  # three.js (a, 0, 0): Blender (a, 0, 0)
    np.testing.assert_allclose(three_irradiance(c, np.tile(blender_to_three(d), (2, 1))),
                               np.outer([0.5, 0.4], e0 * 1.0625), rtol=1e-5)
    # Resampled onto 4 probes, which sit at the 4 nodes: the lamp is baked there with each node's value.
    c = to_three(prepare_volume(refined, resolution=(4, 1, 1))).coefficients[:, 0, 0].astype(np.float64)
    np.testing.assert_allclose(three_irradiance(c, np.tile(blender_to_three(d), (4, 1))),
                               np.outer([0.0, 1.0, 0.2, 0.6], e0 * 1.0625), rtol=1e-5, atol=1e-6 * e0.max())


def test_a_refined_visibility_grid_is_read_facing_the_lamp():
    """The same nodes with the sun low from +x: a surface at a probe facing the sun reads the node layer
    towards +x on the open side (probe 0: the node at 1/4, seen 1; probe 1: 5/4, seen 0.6), not the blend
    0.5 and 0.4 at the point, and so does the export: three.js facing the sun shows what
    ``ProbeVolume.irradiance`` gives there, to the order-2 lobe of the sun."""
    d = np.array([0.8, 0.0, 0.6])
    lamp = Lamp("SUN", power=2.0, angle=0.0, mode="ON_THE_FLY",
                matrix_world=np.block([[_rotation_to(-d), np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
    refined = uniform_volume(np.zeros((9, 3)), (2, 1, 1), lamps=[lamp], visibility_refinement=(2, 1, 1),
                             lamp_visibility=np.array([0.0, 1.0, 0.2, 0.6]).reshape(1, 4, 1, 1))
    positions = refined.probe_positions().reshape(-1, 3)
    np.testing.assert_allclose(visibility_towards_lamps(refined, positions), [[1.0, 0.6]], atol=1e-12)
    np.testing.assert_allclose(refined.visibility_at(positions), [[0.5, 0.4]], atol=1e-12)
    facing = refined.irradiance(positions, np.tile(d, (2, 1)))
    e0 = lamp.direct_irradiance(np.zeros((1, 3)), d[None])[0]
    np.testing.assert_allclose(facing, np.outer([1.0, 0.6], e0), rtol=1e-6)  # float32 visibility
    c = to_three(prepare_volume(refined)).coefficients[:, 0, 0].astype(np.float64)
    np.testing.assert_allclose(three_irradiance(c, np.tile(blender_to_three(d), (2, 1))),
                               np.outer([1.0, 0.6], e0 * 1.0625), rtol=1e-5)


def _rotation_to(direction):
    """A rotation whose local -Z axis (a lamp's emission) points along ``direction``."""
    z = -np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def test_rotated_volume_is_refused_in_one_line_or_resampled(tmp_path, rng):
    """A volume turned 90 degrees about Z holds an affine field with its exact gradient; resampled onto its
    bounding box (which is its own box) every new probe gets the field's value there."""
    resolution = (3, 4, 2)
    turn = np.eye(4)
    turn[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    world = turn @ local_from_grid(resolution, 1.5)
    offset, slope = rng.normal(size=(9, 3)), rng.normal(size=(3, 9, 3))
    positions = ProbeVolume(resolution, world, 2, np.zeros(resolution + (9, 3))).probe_positions()
    field = offset + np.einsum("...a,akc->...kc", positions, slope)
    volume = ProbeVolume(resolution, world, 2, field, np.broadcast_to(slope, resolution + slope.shape))
    with pytest.raises(SHProbesError) as refused:
        export_three(volume, tmp_path / "refused", name="turned.exr")
    message = str(refused.value)
    assert "\n" not in message and message.startswith("turned.exr:") and "--resolution" in message
    assert not (tmp_path / "refused").exists()
    report = export_three(volume, tmp_path, resolution=(5, 4, 3))
    assert report["resampled"] and report["gradients"] == "used to resample"
    back = load_three(tmp_path / "probes.json").to_volume()
    assert back.resolution == (5, 4, 3)
    np.testing.assert_allclose(back.coefficients, offset + np.einsum("...a,akc->...kc", back.probe_positions(), slope),
                               atol=1e-4)
    assert report["irradiance_error_at_probes"]["max"] < 1e-4


# The command line ----------------------------------------------------------------------------------


def test_cli_exports_and_reports(tmp_path, rng, capsys):
    c = rng.normal(size=(16, 3))
    c[0] += 10.0
    uniform_volume(c, (2, 2, 2)).save(tmp_path / "vol.exr")
    assert cli.main(["export-three", str(tmp_path / "vol.exr"), "--out", str(tmp_path / "web")]) == 0
    out = capsys.readouterr().out
    assert "1 bands dropped" in out and "band truncation error" in out
    assert load_three(tmp_path / "web" / "probes.json").resolution == (2, 2, 2)


def test_cli_rotated_volume_is_one_error_line(tmp_path):
    turn = np.eye(4)
    turn[:3, :3] = [[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0], [0, 0, 1]]
    uniform_volume(np.ones((9, 3)), (2, 2, 2), turn @ local_from_grid((2, 2, 2))).save(tmp_path / "vol.exr")
    result = subprocess.run([sys.executable, "-m", "sh_probes_addon", "export-three", str(tmp_path / "vol.exr"),
                             "--out", str(tmp_path / "web")], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("sh_probes: error: ")
    assert "rotated or sheared" in result.stderr
