"""ProbeVolume: geometry, Taylor-blend interpolation, irradiance, validation, the EXR file and atomic writes."""

import hashlib
import io
import json
import os
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from sh_probes_addon import cli, visibility_grid, volume, volume_file
from sh_probes_addon.errors import ProbeFileError
from sh_probes_addon.volume import ProbeVolume, local_from_grid

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SQRT_4PI = np.sqrt(4.0 * np.pi)


# Helpers ----------------------------------------------------------------------------------------


def skewed_world_from_grid(resolution, size=1.5):
    """A rotated, non-uniformly scaled, sheared and translated volume."""
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.3), -np.sin(0.3)], [0.0, np.sin(0.3), np.cos(0.3)]])
    shear = np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.25], [0.0, 0.0, 1.0]])
    object_matrix = np.eye(4)
    object_matrix[:3, :3] = rotation @ tilt @ shear @ np.diag([2.0, 0.5, 1.25])
    object_matrix[:3, 3] = [3.0, -1.0, 0.5]
    return object_matrix @ local_from_grid(resolution, size)


def affine_volume(resolution, world_from_grid, lmax=1, rng=None, gradients=True, **fields):
    """Coefficients c(x) = a + B x sampled at the probes, with the exact gradient B; returns (volume, a, B)."""
    rng = rng or np.random.default_rng(7)
    count = (lmax + 1) ** 2
    offset = rng.normal(size=(count, 3))
    slope = rng.normal(size=(3, count, 3)) / np.linalg.norm(world_from_grid[:3, :3], axis=0).max()
    positions = ProbeVolume(resolution, world_from_grid, lmax, np.zeros(resolution + (count, 3))).probe_positions()
    coefficients = offset + np.einsum("...a,akc->...kc", positions, slope)
    gradient_field = np.broadcast_to(slope, resolution + slope.shape) if gradients else None
    return ProbeVolume(resolution, world_from_grid, lmax, coefficients, gradient_field, **fields), offset, slope


def affine_truth(offset, slope, points):
    return offset + np.einsum("na,akc->nkc", points, slope)


def points_in_grid_box(vol, rng, count, low, high):
    """World points whose grid coordinates are uniform in [low, high] per axis (arrays or scalars)."""
    grid = rng.uniform(low, high, size=(count, 3))
    return grid @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]


def reference_sample(vol, point, use_gradients):
    """The Taylor blend written out corner by corner for one point (independent of the vectorised code):
    inside the lattice half the step from the corner to the point, beyond it the whole rest to the box face."""
    grid = vol.grid_from_world[:3, :3] @ point + vol.grid_from_world[:3, 3]
    total = 0.0
    for corner in np.ndindex(2, 2, 2):
        weight, index, step = 1.0, [], []
        for axis in range(3):
            n = vol.resolution[axis]
            u = min(max(grid[axis], 0.0), n - 1.0)
            i0 = min(int(np.floor(u)), max(n - 2, 0))
            t = u - i0
            index.append(min(i0 + corner[axis], n - 1))
            weight *= t if corner[axis] else 1.0 - t
            taylor = min(max(grid[axis], -0.5), n - 0.5)
            step.append((u - index[-1]) / 2.0 + (taylor - u))
        value = vol.coefficients[tuple(index)].astype(np.float64)
        if use_gradients:
            offset = vol.world_from_grid[:3, :3] @ np.array(step)
            value = value + np.einsum("a,akc->kc", offset, vol.gradients[tuple(index)].astype(np.float64))
        total = total + weight * value
    return total


class FakeLamp:
    """Stands in for lamps.Lamp: irradiance 2 + x in every colour, scaled per channel."""

    kind = "POINT"

    def __init__(self, name="lamp", scale=(1.0, 2.0, 3.0)):
        self.name, self.scale = name, tuple(scale)
        self.calls = []

    def direct_irradiance(self, points, normals):
        self.calls.append(np.array(points))
        return (2.0 + points[:, :1]) * np.asarray(self.scale)

    def to_dict(self):
        return {"kind": self.kind, "name": self.name, "scale": list(self.scale)}

    @classmethod
    def from_dict(cls, data):
        return cls(data["name"], data["scale"])


@pytest.fixture
def fake_lamps_module(monkeypatch):
    """Loading builds lamps with volume_file.Lamp; point it at FakeLamp."""
    monkeypatch.setattr(volume_file, "Lamp", FakeLamp)


def full_volume(rng, resolution=(3, 2, 4), lmax=2, lamps=2):
    count = (lmax + 1) ** 2
    return ProbeVolume(
        resolution,
        skewed_world_from_grid(resolution),
        lmax,
        rng.normal(size=resolution + (count, 3)),
        rng.normal(size=resolution + (3, count, 3)),
        backface_fraction=rng.uniform(size=resolution),
        probe_state=rng.integers(0, 4, size=resolution),
        noise=rng.uniform(0.0, 0.1, size=resolution),
        lamps=[FakeLamp(f"lamp {n}") for n in range(lamps)],
        lamp_visibility=rng.uniform(size=(lamps,) + resolution),
        settings={"resolution": resolution, "lmax": lmax, "samples": 16},
        metadata={"blender_version": "5.0.1", "scene": "Scène", "timings": {"total": 1.5}},
    )


def rewrite(data, header_changes=None, drop=(), add=None):
    """Re-encode a file through OpenEXR with header attributes and channels changed."""
    image = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    header = {key: value for key, value in image.header().items() if key not in ("channels", "dataWindow",
                                                                                  "displayWindow", "type")}
    header.update(header_changes or {})
    channels = {name: channel.pixels for name, channel in image.channels().items() if name not in drop}
    channels.update(add or {})
    stream = io.BytesIO()
    OpenEXR.File(header, channels).write(stream)
    return stream.getvalue()


def patch_int_attribute(data, attribute, value):
    """Overwrite the value of an int header attribute in place."""
    key = attribute.encode() + b"\0int\0\x04\0\0\0"
    start = data.index(key) + len(key)
    return data[:start] + int(value).to_bytes(4, "little", signed=True) + data[start + 4:]


def patch_v3i_attribute(data, attribute, values):
    """Overwrite the value of a v3i header attribute in place."""
    key = attribute.encode() + b"\0v3i\0\x0c\0\0\0"
    start = data.index(key) + len(key)
    return data[:start] + np.asarray(values, dtype="<i4").tobytes() + data[start + 12:]


def refined_volume(rng, refinement=(2, 3, 1), resolution=(3, 2, 4), lmax=2, lamps=2):
    """full_volume with its lamps' visibility on a grid refined by ``refinement``, random at every node."""
    fine = visibility_grid.fine_resolution(resolution, refinement)
    return full_volume(rng, resolution, lmax, lamps).replace(
        visibility_refinement=refinement, lamp_visibility=rng.uniform(size=(lamps,) + fine))


# Geometry ---------------------------------------------------------------------------------------


def test_local_from_grid_puts_probes_at_cell_centres():
    matrix = local_from_grid((4, 1, 2), size=2.0)
    indices = np.array([[0, 0, 0, 1], [3, 0, 1, 1], [1, 0, 0, 1]], dtype=float)
    local = indices @ matrix.T
    np.testing.assert_allclose(local[:, :3], [[-1.5, 0.0, -1.0], [1.5, 0.0, 1.0], [-0.5, 0.0, -1.0]], atol=1e-15)
    np.testing.assert_array_equal(matrix[3], [0, 0, 0, 1])
    with pytest.raises(ValueError, match="size"):
        local_from_grid((2, 2, 2), 0.0)
    with pytest.raises(ValueError, match="resolution"):
        local_from_grid((2, 0, 2))


def test_positions_and_inverse_follow_world_from_grid():
    resolution = (3, 2, 5)
    world_from_grid = skewed_world_from_grid(resolution)
    vol = ProbeVolume(resolution, world_from_grid, 0, np.ones(resolution + (1, 3)))
    positions = vol.probe_positions()
    assert positions.shape == resolution + (3,)
    np.testing.assert_allclose(positions[2, 1, 4], (world_from_grid @ [2, 1, 4, 1])[:3], atol=1e-13)
    np.testing.assert_allclose(vol.grid_from_world @ world_from_grid, np.eye(4), atol=1e-13)
    np.testing.assert_allclose(vol.grid_coordinates(positions)[1, 0, 3], [1, 0, 3], atol=1e-12)


# Interpolation ----------------------------------------------------------------------------------


def test_affine_field_is_exact_with_gradients_anywhere_inside_the_box(rng):
    resolution = (4, 3, 5)
    vol, offset, slope = affine_volume(resolution, skewed_world_from_grid(resolution), lmax=2, rng=rng)
    # The box spans grid coordinates [-0.5, n - 0.5]: this includes the half cell beyond the outer probes.
    points = points_in_grid_box(vol, rng, 500, -0.5, np.asarray(resolution) - 0.5)
    truth = affine_truth(offset, slope, points)
    np.testing.assert_allclose(vol.sample(points), truth, rtol=0, atol=1e-6 * np.abs(truth).max())


def test_affine_field_is_exact_trilinearly_inside_the_lattice_and_clamped_beyond(rng):
    resolution = (4, 3, 5)
    vol, offset, slope = affine_volume(resolution, skewed_world_from_grid(resolution), lmax=1, rng=rng)
    last = np.asarray(resolution) - 1.0
    inside = points_in_grid_box(vol, rng, 300, 0.0, last)
    truth = affine_truth(offset, slope, inside)
    np.testing.assert_allclose(vol.sample(inside, use_gradients=False), truth, atol=1e-6 * np.abs(truth).max())
    # In the margin between the outer probes and the box face, without gradients: the nearest lattice value.
    grid = rng.uniform(-0.5, 0.0, size=(100, 3)) + np.where(rng.uniform(size=(100, 3)) < 0.5, 0.0, last + 0.5)
    margin = grid @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]
    lattice = np.clip(grid, 0.0, last) @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]
    truth = affine_truth(offset, slope, lattice)
    np.testing.assert_allclose(vol.sample(margin, use_gradients=False), truth, atol=1e-6 * np.abs(truth).max())


def test_quadratic_field_errors_have_the_closed_form_of_each_blend():
    # f(x) = x^2 along a 2-probe axis of spacing h. At x = t h the coefficient blend overshoots by t(1-t) h^2
    # (a blend of whole Taylor steps would undershoot by as much); the half-step blend is exact. Beyond the
    # last probe, at x = h + e, the whole step h^2 + 2 h e undershoots by e^2 (the first-order Taylor error).
    h = 0.8
    world_from_grid = np.diag([h, 1.0, 1.0, 1.0])
    coefficients = np.zeros((2, 1, 1, 1, 3))
    coefficients[1, ..., :] = h * h
    gradients = np.zeros((2, 1, 1, 3, 1, 3))
    gradients[1, :, :, 0] = 2.0 * h
    vol = ProbeVolume((2, 1, 1), world_from_grid, 0, coefficients, gradients)
    t = np.linspace(0.0, 1.0, 11)
    points = np.stack([t * h, np.zeros_like(t), np.zeros_like(t)], axis=1)
    excess = t * (1.0 - t) * h * h
    np.testing.assert_allclose(vol.sample(points, use_gradients=False)[:, 0, 0], (t * h) ** 2 + excess, atol=1e-7)
    np.testing.assert_allclose(vol.sample(points)[:, 0, 0], (t * h) ** 2, atol=1e-7)
    e = np.linspace(0.0, 0.5 * h, 6)  # up to the box face, half a cell out
    beyond = np.stack([h + e, np.zeros_like(e), np.zeros_like(e)], axis=1)
    np.testing.assert_allclose(vol.sample(beyond)[:, 0, 0], (h + e) ** 2 - e**2, atol=1e-7)


def test_any_quadratic_field_is_exact_inside_the_lattice_of_a_sheared_grid(rng):
    # sum_i w_i (c_i + g_i . (x - x_i) / 2) reproduces a + b . x + x^T Q x exactly (each x_a x_b term, mixed ones
    # included, by the trilinear weights' exactness for functions linear per axis); a world quadratic stays
    # one in grid coordinates under any affine map.
    resolution = (4, 3, 5)
    count = 4
    base = ProbeVolume(resolution, skewed_world_from_grid(resolution), 1, np.zeros(resolution + (count, 3)))
    constant = rng.normal(size=(count, 3))
    linear = rng.normal(size=(3, count, 3))
    quadratic = rng.normal(size=(3, 3, count, 3))
    centre = base.probe_positions().mean(axis=(0, 1, 2))

    def field(points):
        d = points - centre
        value = constant + np.einsum("...a,akc->...kc", d, linear) + np.einsum("...a,...b,abkc->...kc", d, d, quadratic)
        slope = linear + np.einsum("...b,abkc->...akc", d, quadratic + quadratic.transpose(1, 0, 2, 3))
        return value, slope

    vol = ProbeVolume(resolution, base.world_from_grid, 1, *field(base.probe_positions()))
    inside = points_in_grid_box(vol, rng, 400, 0.0, np.asarray(resolution) - 1.0)
    truth = field(inside)[0]
    np.testing.assert_allclose(vol.sample(inside), truth, atol=2e-6 * np.abs(truth).max())
    plain_error = np.abs(vol.sample(inside, use_gradients=False) - truth).max()
    assert plain_error > 0.05 * np.abs(truth).max()  # the coefficients alone are far from it


def test_blend_is_continuous_where_a_point_leaves_the_lattice(rng):
    # Along one axis at a time, across the outer probes' plane (the step turns from half to whole), the other
    # axes anywhere in the box: the values on both sides agree to the size of the move.
    resolution = (3, 4, 2)
    vol = full_volume(rng, resolution, lmax=1, lamps=0)
    last = np.asarray(resolution) - 1.0
    for axis in range(3):
        for plane in (0.0, last[axis]):
            grid = rng.uniform(-0.5, last + 0.5, size=(50, 3))
            sides = []
            for shift in (-1e-9, 1e-9):
                grid[:, axis] = plane + shift
                sides.append(vol.sample(grid @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]))
            np.testing.assert_allclose(sides[0], sides[1], rtol=0, atol=1e-7)


def test_vectorised_sample_matches_corner_by_corner_reference(rng):
    resolution = (3, 4, 2)
    vol = full_volume(rng, resolution, lmax=1, lamps=0)
    points = points_in_grid_box(vol, rng, 40, -3.0, np.asarray(resolution) + 2.0)  # inside and outside
    for use_gradients in (True, False):
        expected = np.array([reference_sample(vol, point, use_gradients) for point in points])
        np.testing.assert_allclose(vol.sample(points, use_gradients), expected, rtol=1e-12, atol=1e-12)


def test_outside_points_take_the_value_at_the_nearest_box_point(rng):
    resolution = (3, 3, 3)
    vol = full_volume(rng, resolution, lmax=1, lamps=0)
    last = np.asarray(resolution) - 1.0
    grid = rng.uniform(-0.5, last + 0.5, size=(60, 3))
    axis = rng.integers(0, 3, size=60)
    face = np.where(rng.uniform(size=60) < 0.5, -0.5, last[axis] + 0.5)
    grid[np.arange(60), axis] = face
    on_face = grid @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]
    outward = grid.copy()
    outward[np.arange(60), axis] += np.sign(face - 1.0) * rng.uniform(0.01, 50.0, size=60)
    far = outward @ vol.world_from_grid[:3, :3].T + vol.world_from_grid[:3, 3]
    for use_gradients in (True, False):
        np.testing.assert_allclose(vol.sample(far, use_gradients), vol.sample(on_face, use_gradients), atol=1e-12)


def test_positive_field_stays_lit_far_outside(rng):
    resolution = (2, 2, 2)
    coefficients = np.zeros(resolution + (4, 3))
    coefficients[..., 0, :] = rng.uniform(1.0, 2.0, size=resolution + (3,))
    vol = ProbeVolume(resolution, local_from_grid(resolution), 1, coefficients)
    far = rng.normal(size=(100, 3)) * 1e3
    sampled = vol.sample(far)[:, 0]
    assert np.all(sampled >= 1.0 - 1e-6) and np.all(sampled <= 2.0 + 1e-6)


def test_single_probe_volume_is_its_taylor_expansion_inside_and_clamped_outside():
    world_from_grid = np.eye(4)
    world_from_grid[:3, :3] = np.diag([2.0, 3.0, 4.0])
    world_from_grid[:3, 3] = [1.0, 2.0, 3.0]
    coefficients = np.full((1, 1, 1, 1, 3), 5.0)
    gradients = np.zeros((1, 1, 1, 3, 1, 3))
    gradients[0, 0, 0, :, 0, 0] = [1.0, -2.0, 0.5]
    vol = ProbeVolume((1, 1, 1), world_from_grid, 0, coefficients, gradients)
    inside = np.array([[1.0, 2.0, 3.0], [1.9, 2.0, 3.0], [0.2, 3.4, 1.1]])  # half-extents 1, 1.5, 2
    expected = 5.0 + (inside - [1.0, 2.0, 3.0]) @ [1.0, -2.0, 0.5]
    np.testing.assert_allclose(vol.sample(inside)[:, 0, 0], expected, atol=1e-12)
    np.testing.assert_allclose(vol.sample(inside)[:, 0, 1:], 5.0, atol=1e-12)
    np.testing.assert_allclose(vol.sample(inside, use_gradients=False)[:, 0, 0], 5.0, atol=1e-12)
    # Beyond the box (x = 2 is the +x face) the value stops changing.
    np.testing.assert_allclose(vol.sample([[50.0, 2.0, 3.0]])[0, 0, 0], 5.0 + 1.0, atol=1e-12)


def test_flat_volume_interpolates_in_plane_and_extrapolates_across(rng):
    resolution = (8, 8, 1)
    world_from_grid = np.array([[0.0, 0.25, 0.0, 0.0], [0.25, 0.0, 0.0, 0.0], [0.0, 0.0, 0.5, 0.0],
                                [0.0, 0.0, 0.0, 1.0]])  # a swap of axes, a mirror
    vol, offset, slope = affine_volume(resolution, world_from_grid, lmax=1, rng=rng)
    points = points_in_grid_box(vol, rng, 300, -0.5, np.asarray(resolution) - 0.5)
    truth = affine_truth(offset, slope, points)
    np.testing.assert_allclose(vol.sample(points), truth, atol=1e-6 * np.abs(truth).max())
    plain, _, _ = affine_volume(resolution, world_from_grid, lmax=1, rng=np.random.default_rng(7), gradients=False)
    in_plane = points_in_grid_box(vol, rng, 100, [0, 0, 0], [7, 7, 0])
    lifted = in_plane + [0.0, 0.0, 0.2]  # off the probe plane: no z variation without gradients
    np.testing.assert_allclose(plain.sample(lifted), plain.sample(in_plane), atol=1e-12)


@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_extreme_scales_stay_exact(rng, scale):
    resolution = (3, 3, 2)
    world_from_grid = skewed_world_from_grid(resolution)
    world_from_grid[:3] *= scale
    vol, offset, slope = affine_volume(resolution, world_from_grid, lmax=1, rng=rng)
    points = points_in_grid_box(vol, rng, 200, -0.5, np.asarray(resolution) - 0.5)
    truth = affine_truth(offset, slope, points)
    np.testing.assert_allclose(vol.sample(points), truth, atol=1e-6 * np.abs(truth).max())


def test_evaluation_in_slices_is_bit_identical(rng, monkeypatch):
    vol = full_volume(rng, lamps=1)
    points = rng.normal(size=(50, 3)) * 3.0
    normals = rng.normal(size=(50, 3))
    whole = vol.sample(points), vol.irradiance(points, normals)
    monkeypatch.setattr(volume, "QUERY_BYTES", 1)  # one point per slice
    assert len(volume.query_slices(50, vol.lmax)) == 50
    np.testing.assert_array_equal(vol.sample(points), whole[0])
    np.testing.assert_array_equal(vol.irradiance(points, normals), whole[1])


def test_memory_stays_bounded_for_many_points(rng):
    import tracemalloc

    resolution, lmax = (4, 4, 4), 6
    count = (lmax + 1) ** 2
    vol = ProbeVolume(resolution, local_from_grid(resolution), lmax, rng.normal(size=resolution + (count, 3)),
                      rng.normal(size=resolution + (3, count, 3)))
    points, normals = rng.uniform(-1.0, 1.0, size=(50000, 3)), rng.normal(size=(50000, 3))
    tracemalloc.start()
    try:
        vol.irradiance(points, normals)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    unsliced = 50000 * count * 3 * 8 * 4  # just four (N, K, 3) float64 temporaries
    assert peak < unsliced / 2, (peak, unsliced)


def test_query_shapes(rng):
    vol = full_volume(rng, lamps=0)
    assert vol.sample(np.zeros((2, 5, 3))).shape == (2, 5, 9, 3)
    assert vol.sample(np.zeros((0, 3))).shape == (0, 9, 3)
    assert vol.irradiance(np.zeros((0, 3)), np.ones((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="points"):
        vol.sample([[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="normals"):
        vol.irradiance(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="normals"):
        vol.irradiance(np.zeros((1, 3)), np.zeros((1, 3)))


# Irradiance -------------------------------------------------------------------------------------


def relocated_volume(move, value=10.0, resolution=(3, 3, 3)):
    """Order 0 on the skewed grid, every probe 1 but probe (1, 1, 1), which holds ``value`` and was moved by
    ``move`` (world) before its capture; no gradients."""
    world_from_grid = skewed_world_from_grid(resolution)
    coefficients = np.ones(resolution + (1, 3))
    coefficients[1, 1, 1] = value
    relocation = np.zeros(resolution + (3,))
    relocation[1, 1, 1] = move
    return ProbeVolume(resolution, world_from_grid, 0, coefficients, relocation=relocation)


def trilinear_weight_of_centre(vol, points):
    """Probe (1, 1, 1)'s trilinear weight at ``points``, written out: prod over axes of 1 - |u - 1|."""
    grid = vol.grid_coordinates(points)
    return np.prod(np.clip(1.0 - np.abs(grid - 1.0), 0.0, 1.0), axis=1)


def test_a_relocated_probe_lights_only_the_side_it_was_moved_to(rng):
    """Probe (1, 1, 1) holds 10, the others 1. With weight w it adds 9 w f / (1 - w + w f): f = 1 beyond
    its capture position's plane (the plain blend 1 + 9 w), SIDE_FACTOR_FLOOR behind its grid position's
    plane, (x - x_i) . d / |d|^2 between."""
    from sh_probes_addon.validity import SIDE_FACTOR_FLOOR

    move = 0.3 * skewed_world_from_grid((3, 3, 3))[:3, 0] + 0.1 * skewed_world_from_grid((3, 3, 3))[:3, 2]
    vol = relocated_volume(move)
    move = vol.relocation[1, 1, 1].astype(np.float64)  # as stored, in float32
    centre = vol.probe_positions()[1, 1, 1]
    points = points_in_grid_box(vol, rng, 4000, 0.0, 2.0)
    along = (points - centre) @ move / (move @ move)
    factor = np.maximum(SIDE_FACTOR_FLOOR, np.clip(along, 0.0, 1.0))
    weight = trilinear_weight_of_centre(vol, points)
    expected = 1.0 + 9.0 * weight * factor / (1.0 - weight + weight * factor)
    np.testing.assert_allclose(vol.sample(points)[:, 0, 0], expected, rtol=1e-12, atol=0.0)
    plain = vol.blended_plainly().sample(points)[:, 0, 0]
    np.testing.assert_allclose(plain, 1.0 + 9.0 * weight, rtol=1e-12)
    behind = (along < 0.0) & (weight < 0.5)  # nearer its grid position the floor's share grows
    assert behind.sum() > 1000 and np.all(np.abs(vol.sample(points[behind])[:, 0, 0] - 1.0) < 0.1)
    assert np.max(plain[behind] - 1.0) > 4.0  # the plain blend carries the probe's light through
    beyond = along >= 1.0
    np.testing.assert_allclose(vol.sample(points[beyond])[:, 0, 0], plain[beyond], rtol=1e-14)


def test_side_weights_keep_a_constant_field_exact_and_the_blend_continuous(rng):
    """Renormalised weights sum to 1, so a constant field stays exact with gradients and lamps' visibility;
    the side factor is continuous, so is the blend across both planes."""
    move = np.array([0.0, 0.0, -0.2])
    vol = relocated_volume(move, value=1.0)
    points = points_in_grid_box(vol, rng, 500, -0.5, 2.5)
    np.testing.assert_allclose(vol.sample(points)[..., 0, :], 1.0, rtol=1e-14)
    assert np.allclose(sum(weight for _, weight in vol.corner_weights(vol.grid_coordinates(points))), 1.0,
                       rtol=1e-14)
    bright = relocated_volume(move)
    centre = bright.probe_positions()[1, 1, 1]
    for plane in (centre, centre + move):
        across = plane + rng.uniform(-0.3, 0.3, (200, 3)) * [1.0, 1.0, 0.0]
        step = 1e-7 * move / np.linalg.norm(move)
        jump = bright.sample(across + step)[:, 0, 0] - bright.sample(across - step)[:, 0, 0]
        assert np.max(np.abs(jump)) < 1e-4


def test_furnace_volume_gives_pi_times_radiance_everywhere(rng):
    resolution = (3, 2, 2)
    radiance = np.array([0.5, 1.0, 2.0])
    coefficients = np.zeros(resolution + (9, 3))
    coefficients[..., 0, :] = radiance * SQRT_4PI
    vol = ProbeVolume(resolution, skewed_world_from_grid(resolution), 2, coefficients, np.zeros(resolution + (3, 9, 3)))
    points = rng.normal(size=(200, 3)) * 4.0
    normals = rng.normal(size=(200, 3))
    np.testing.assert_allclose(vol.irradiance(points, normals), np.broadcast_to(np.pi * radiance, (200, 3)),
                               rtol=1e-6)


def test_irradiance_applies_the_cosine_lobe_per_band(rng):
    # L(w) = a + b . w + c20 Y20(w)  =>  E(n) = pi a + (2 pi / 3) b . n + (pi / 4) c20 Y20(n).
    a, b, c20 = 1.5, np.array([0.3, -0.2, 0.4]), 0.25
    coefficients = np.zeros((1, 1, 1, 9, 3))
    coefficients[..., 0, :] = a * SQRT_4PI
    coefficients[..., 1:4, :] = (b[[1, 2, 0]] / np.sqrt(3.0 / (4.0 * np.pi)))[:, None]  # band 1 ~ (y, z, x)
    coefficients[..., 6, :] = c20
    vol = ProbeVolume((1, 1, 1), np.eye(4), 2, coefficients)
    normals = rng.normal(size=(100, 3))
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    y20 = np.sqrt(5.0 / (16.0 * np.pi)) * (3.0 * n[:, 2] ** 2 - 1.0)
    expected = np.pi * a + 2.0 * np.pi / 3.0 * n @ b + np.pi / 4.0 * c20 * y20
    result = vol.irradiance(rng.normal(size=(100, 3)), normals)
    np.testing.assert_allclose(result, np.repeat(expected[:, None], 3, axis=1), rtol=1e-6)


def test_on_the_fly_lamps_add_visibility_weighted_irradiance(rng):
    resolution = (2, 1, 1)
    coefficients = np.zeros(resolution + (4, 3))
    coefficients[..., 0, :] = SQRT_4PI  # furnace of radiance 1: baked E = pi
    lamp = FakeLamp()
    visibility = np.array([[[[0.0]], [[1.0]]]])  # lamp hidden from probe 0, seen from probe 1
    vol = ProbeVolume(resolution, np.eye(4), 1, coefficients, lamps=[lamp], lamp_visibility=visibility)
    x = np.array([-1.0, 0.0, 0.25, 0.5, 1.0, 3.0])
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    seen = np.clip(x, 0.0, 1.0)
    expected = np.pi + seen[:, None] * (2.0 + x[:, None]) * [1.0, 2.0, 3.0]
    np.testing.assert_allclose(vol.irradiance(points, normals), expected, rtol=1e-6)
    np.testing.assert_array_equal(lamp.calls[-1], points)  # the lamp sees the query points, unclamped
    np.testing.assert_allclose(vol.irradiance(points, normals, include_lamps=False), np.pi, rtol=1e-6)


def test_real_lamp_survives_the_file_and_adds_its_irradiance(rng, tmp_path):
    lamps = pytest.importorskip("sh_probes_addon.lamps")
    matrix = np.eye(4)
    matrix[:3, 3] = [0.3, 0.2, 3.0]
    lamp = lamps.Lamp("POINT", "bulb", color=(1.0, 0.8, 0.6), power=200.0, matrix_world=matrix, radius=0.1,
                      mode="ON_THE_FLY")
    resolution = (2, 2, 2)
    visibility = np.full((1,) + resolution, 0.25)
    visibility[0, 1] = 0.75  # brighter on the +x side
    vol = ProbeVolume(resolution, local_from_grid(resolution), 2, rng.uniform(size=resolution + (9, 3)),
                      lamps=[lamp], lamp_visibility=visibility)
    vol.save(tmp_path / "lamp.exr")
    loaded = ProbeVolume.load(tmp_path / "lamp.exr")
    assert loaded == vol and loaded.lamps[0].to_dict() == lamp.to_dict()
    points = np.array([[-0.5, 0.0, 0.0], [0.0, 0.1, 0.2], [0.5, -0.3, 0.4]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    direct = loaded.irradiance(points, normals) - loaded.irradiance(points, normals, include_lamps=False)
    expected = np.array([0.25, 0.5, 0.75])[:, None] * lamp.exact_irradiance(points, normals)
    np.testing.assert_allclose(direct, expected, rtol=1e-9)
    assert np.all(expected > 0.0)


# Validation -------------------------------------------------------------------------------------


def test_constructor_stores_float32_and_defaults():
    vol = ProbeVolume((2, 1, 1), np.eye(4), 0, np.ones((2, 1, 1, 1, 3)))
    assert vol.coefficients.dtype == np.float32 and vol.gradients is None
    assert vol.backface_fraction.dtype == np.float32 and not vol.backface_fraction.any()
    assert vol.probe_state.dtype == np.uint8 and not vol.probe_state.any()
    assert vol.noise.dtype == np.float32 and vol.lamp_visibility.shape == (0, 2, 1, 1)
    assert vol.settings == {} and vol.metadata == {}
    counted = ProbeVolume((1, 1, 1), np.eye(4), 0, np.ones((1, 1, 1, 1, 3)),
                          metadata={"probes": np.int64(1), "timings": np.array([0.5, 1.5])})
    assert counted.metadata == {"probes": 1, "timings": [0.5, 1.5]}
    assert type(counted.metadata["probes"]) is int


@pytest.mark.parametrize(
    "change, message",
    [
        ({"resolution": (2, 0, 1)}, "resolution"),
        ({"resolution": ("a", 1, 1)}, "resolution"),
        ({"resolution": 4}, "resolution"),
        ({"lmax": -1}, "lmax"),
        ({"coefficients": np.ones((2, 1, 1, 4, 3))}, "coefficients must have shape"),
        ({"coefficients": np.full((2, 1, 1, 1, 3), np.nan)}, "coefficients contains NaN"),
        ({"coefficients": np.full((2, 1, 1, 1, 3), 1e39)}, "coefficients contains NaN or Inf"),
        ({"gradients": np.full((2, 1, 1, 3, 1, 3), np.inf)}, "gradients contains NaN"),
        ({"gradients": np.ones((2, 1, 1, 1, 3))}, "gradients must have shape"),
        ({"world_from_grid": np.diag([1.0, 0.0, 1.0, 1.0])}, "singular"),
        ({"world_from_grid": np.ones((4, 4))}, "affine"),
        ({"world_from_grid": np.full((4, 4), np.nan)}, "world_from_grid contains NaN"),
        ({"backface_fraction": np.full((2, 1, 1), 1.5)}, "backface_fraction"),
        ({"probe_state": np.full((2, 1, 1), 4)}, "probe_state"),
        ({"probe_state": np.full((2, 1, 1), 0.5)}, "probe_state"),
        ({"noise": np.full((2, 1, 1), -1.0)}, "noise"),
        ({"lamp_visibility": np.ones((1, 2, 1, 1))}, "lamp_visibility must have shape"),
        ({"lamps": [object()]}, "lamps"),
        ({"settings": {"x": float("nan")}}, "settings"),
        ({"metadata": {"x": object()}}, "metadata"),
        ({"metadata": [1, 2]}, "metadata must be a dict"),
    ],
)
def test_constructor_rejects_inconsistent_input(change, message):
    arguments = {"resolution": (2, 1, 1), "world_from_grid": np.eye(4), "lmax": 0,
                 "coefficients": np.ones((2, 1, 1, 1, 3))}
    arguments.update(change)
    with pytest.raises(ValueError, match=message):
        ProbeVolume(**arguments)


def test_equality_and_allclose(rng, fake_lamps_module):
    vol = full_volume(rng, lamps=1)
    same = ProbeVolume.from_bytes(vol.to_bytes())
    assert vol == same and vol.allclose(same, rtol=0.0)
    nudged = ProbeVolume.from_bytes(vol.to_bytes())
    nudged.coefficients[1, 1, 1, 3, 2] = np.nextafter(nudged.coefficients[1, 1, 1, 3, 2], np.float32(np.inf))
    assert nudged != vol and nudged.differences(vol) == ["coefficients"]
    assert nudged.allclose(vol) and not nudged.allclose(vol, rtol=0.0)
    nudged.metadata["timings"] = {"total": 2.0}
    assert nudged.differences(vol) == ["metadata", "coefficients"]
    assert not nudged.allclose(vol, ignore=())
    assert vol != ProbeVolume(vol.resolution, vol.world_from_grid, vol.lmax, vol.coefficients)


# File format ------------------------------------------------------------------------------------


def test_round_trip_is_exact(rng, tmp_path, fake_lamps_module):
    vol = full_volume(rng)
    path = tmp_path / "dir with spaces é" / "volume ø.exr"
    path.parent.mkdir()
    vol.save(path)
    loaded = ProbeVolume.load(path)
    assert loaded == vol
    assert [lamp.name for lamp in loaded.lamps] == ["lamp 0", "lamp 1"]
    assert loaded.settings["resolution"] == [3, 2, 4]  # JSON form, as in the original
    assert os.listdir(path.parent) == ["volume ø.exr"]


def test_file_is_a_plain_exr_with_documented_channels_and_header(rng):
    vol = full_volume(rng, resolution=(3, 2, 4), lmax=1, lamps=1)
    image = OpenEXR.File(io.BytesIO(vol.to_bytes()), separate_channels=True)
    header = image.header()
    assert header["shProbesFormat"] == "sh_probes.volume" and header["shProbesVersion"] == 1
    np.testing.assert_array_equal(header["shProbesResolution"], [3, 2, 4])
    np.testing.assert_array_equal(header["shProbesWorldFromGrid"], vol.world_from_grid.T)  # Imath row vectors
    assert json.loads(header["shProbesSettings"]) == vol.settings
    assert header["compression"] == OpenEXR.NO_COMPRESSION
    channels = image.channels()
    expected = {f"sh.{k}.{c}" for k in range(4) for c in "RGB"}
    expected |= {f"dsh_d{a}.{k}.{c}" for a in "xyz" for k in range(4) for c in "RGB"}
    expected |= {"probe.backface", "probe.noise", "probe.state", "lamp.0.visibility"}
    assert set(channels) == expected
    # Probe (i, j, k) is the pixel in column i of row k * ny + j.
    i, j, k = 2, 1, 3
    assert channels["sh.3.G"].pixels.shape == (8, 3)
    assert channels["sh.3.G"].pixels[k * 2 + j, i] == vol.coefficients[i, j, k, 3, 1]
    assert channels["dsh_dz.1.B"].pixels[k * 2 + j, i] == vol.gradients[i, j, k, 2, 1, 2]
    assert channels["probe.state"].pixels[k * 2 + j, i] == vol.probe_state[i, j, k]
    assert channels["lamp.0.visibility"].pixels[k * 2 + j, i] == vol.lamp_visibility[0, i, j, k]


def version_1_reference():
    """A 2 x 1 x 3 volume with every kind of channel and two lamps, all values exact in float32."""
    resolution = (2, 1, 3)
    return ProbeVolume(
        resolution, local_from_grid(resolution, 1.5), 1,
        np.arange(2 * 1 * 3 * 4 * 3).reshape(resolution + (4, 3)) / 8.0,
        np.arange(2 * 1 * 3 * 3 * 4 * 3).reshape(resolution + (3, 4, 3)) / 64.0,
        backface_fraction=np.full(resolution, 0.25), probe_state=np.array([0, 1, 2, 3, 0, 1]).reshape(resolution),
        noise=np.full(resolution, 0.125), lamps=[FakeLamp("bulb"), FakeLamp("sun", (3.0, 2.0, 1.0))],
        lamp_visibility=(np.arange(12).reshape((2,) + resolution) + 0.5) / 12.0,
        settings={"lmax": 1}, metadata={"scene": "Scene"})


# SHA-256 of version_1_reference().to_bytes() from the writer before the visibility grid (b21ba73, format
# version 1) and from main at 2d8edcf: a volume at refinement 1 must go on writing exactly these bytes.
VERSION_1_BYTES = (3578, "41d38e4d229bfe708df011e93136eafaa308ad22a14812819d96af464c1a056a")


def test_unrefined_volume_writes_the_bytes_of_format_version_1(fake_lamps_module):
    data = version_1_reference().to_bytes()
    assert (len(data), hashlib.sha256(data).hexdigest()) == VERSION_1_BYTES
    header = OpenEXR.File(io.BytesIO(data)).header()
    assert header["shProbesVersion"] == 1 and "shProbesVisibilityRefinement" not in header
    loaded = ProbeVolume.from_bytes(data)
    assert loaded.visibility_refinement == (1, 1, 1) and loaded.lamp_visibility.shape == (2, 2, 1, 3)
    assert loaded == version_1_reference()


def test_refined_volume_round_trips_bit_for_bit_as_version_2(rng, tmp_path, fake_lamps_module):
    vol = refined_volume(rng, refinement=(2, 3, 1))
    vol.save(tmp_path / "refined.exr")
    loaded = ProbeVolume.load(tmp_path / "refined.exr")
    assert loaded == vol and loaded.visibility_refinement == (2, 3, 1)
    assert np.array_equal(loaded.lamp_visibility, vol.lamp_visibility) and loaded.lamp_visibility.shape == (2, 6, 6, 4)
    assert loaded.to_bytes() == vol.to_bytes()
    image = OpenEXR.File(io.BytesIO(vol.to_bytes()), separate_channels=True)
    assert image.header()["shProbesVersion"] == 2
    assert len(image.channels()) == 9 * 3 * 4 + 3 + 2 * 6 == volume_file.channel_count(2, True, 2, (2, 3, 1))
    np.testing.assert_array_equal(image.header()["shProbesVisibilityRefinement"], [2, 3, 1])
    channels = image.channels()
    lamp_channels = {name for name in channels if name.startswith("lamp.")}
    assert lamp_channels == {f"lamp.{n}.visibility.{a}.{b}.0" for n in range(2) for a in range(2) for b in range(3)}
    # Node (2 i + a, 3 j + b, l) of probe (i, j, l) is that probe's pixel (column i, row l * ny + j) of a.b.c.
    for n, i, j, l, a, b in np.ndindex(2, 3, 2, 4, 2, 3):
        assert channels[f"lamp.{n}.visibility.{a}.{b}.0"].pixels[l * 2 + j, i] == \
            vol.lamp_visibility[n, 2 * i + a, 3 * j + b, l]


def test_relocated_volume_round_trips_bit_for_bit_as_version_3(rng, tmp_path, fake_lamps_module):
    """A volume with a relocated probe stores every probe's move as probe.relocation.{x,y,z} (format version
    3, the visibility channels named per node as in version 2); without one it writes version 1 or 2."""
    vol = full_volume(rng)
    relocation = np.zeros(vol.resolution + (3,))
    relocation[2, 1, 3] = (0.125, -0.25, 0.5)
    vol = vol.replace(relocation=relocation)
    vol.save(tmp_path / "relocated.exr")
    loaded = ProbeVolume.load(tmp_path / "relocated.exr")
    assert loaded == vol and loaded.relocated and loaded.to_bytes() == vol.to_bytes()
    image = OpenEXR.File(io.BytesIO(vol.to_bytes()), separate_channels=True)
    assert image.header()["shProbesVersion"] == 3
    np.testing.assert_array_equal(image.header()["shProbesVisibilityRefinement"], [1, 1, 1])
    channels = image.channels()
    assert len(channels) == volume_file.channel_count(2, True, 2, (1, 1, 1), relocated=True) == 9 * 3 * 4 + 3 + 2 + 3
    assert {"lamp.0.visibility.0.0.0", "probe.relocation.x"} <= set(channels)
    assert [channels[f"probe.relocation.{axis}"].pixels[3 * 2 + 1, 2] for axis in "xyz"] == [0.125, -0.25, 0.5]
    assert channels["probe.relocation.y"].pixels.sum() == -0.25  # every other probe stays put
    unmoved = vol.blended_plainly()
    assert OpenEXR.File(io.BytesIO(unmoved.to_bytes())).header()["shProbesVersion"] == 1
    assert not ProbeVolume.from_bytes(unmoved.to_bytes()).relocated


def test_a_version_2_file_may_declare_refinement_1(fake_lamps_module):
    """What the writer stores as version 1 reads the same from version 2's names (another writer's choice)."""
    vol = version_1_reference()
    data = vol.to_bytes()
    channels = OpenEXR.File(io.BytesIO(data), separate_channels=True).channels()
    renamed = {f"lamp.{n}.visibility.0.0.0": channels[f"lamp.{n}.visibility"].pixels for n in range(2)}
    version_2 = rewrite(data, {"shProbesVersion": 2, "shProbesVisibilityRefinement": np.array([1, 1, 1], np.int32)},
                        drop=["lamp.0.visibility", "lamp.1.visibility"], add=renamed)
    assert ProbeVolume.from_bytes(version_2) == vol


def test_a_volume_of_more_channels_than_openexr_opens_is_refused_when_writing(fake_lamps_module):
    """64 lamps at refinement 8 need 6 + 64 x 512 = 32774 channels."""
    def volume_of(lamps):
        return ProbeVolume((1, 1, 1), np.eye(4), 0, np.ones((1, 1, 1, 1, 3)), lamps=[FakeLamp()] * lamps,
                           lamp_visibility=np.full((lamps, 8, 8, 8), 0.5), visibility_refinement=8)
    with pytest.raises(ProbeFileError, match="32774 channels, more than the 32767"):
        volume_of(64).to_bytes()
    assert len(volume_of(2).to_bytes()) > 2 * 512 * 4


@pytest.mark.slow
def test_openexr_opens_no_more_channels_than_the_format_allows():
    """volume_file.MAX_CHANNELS is OpenEXR's own limit (3.5.3): a file of one channel more is unreadable."""
    def file_of(count):
        stream = io.BytesIO()
        channels = {f"c{n:05d}": np.zeros((1, 1), np.float32) for n in range(count)}
        OpenEXR.File({"compression": OpenEXR.NO_COMPRESSION}, channels).write(stream)
        return io.BytesIO(stream.getvalue())

    assert len(OpenEXR.File(file_of(volume_file.MAX_CHANNELS), header_only=True).header()["channels"]) > 0
    with pytest.raises(Exception, match="Unable to open"):
        OpenEXR.File(file_of(volume_file.MAX_CHANNELS + 1), header_only=True)


def test_float32_storage_error_is_bounded(rng):
    resolution = (3, 3, 3)
    exact = rng.normal(size=resolution + (9, 3)) * 10.0 ** rng.uniform(-3, 3, size=resolution + (9, 3))
    gradients = rng.normal(size=resolution + (3, 9, 3))
    vol = ProbeVolume.from_bytes(ProbeVolume(resolution, np.eye(4), 2, exact, gradients).to_bytes())
    relative = np.abs(vol.coefficients - exact) / np.abs(exact)
    assert relative.max() <= 2.0 ** -24  # float32 rounding to nearest
    points = rng.uniform(0.0, 2.0, size=(100, 3))
    float64_volume = _float64_reference(resolution, exact, gradients)
    difference = np.abs(vol.sample(points) - float64_volume.sample(points))
    scale = np.abs(exact).max() + 2.0 * np.abs(gradients).max()
    assert difference.max() <= 8 * 2.0 ** -24 * scale


def _float64_reference(resolution, coefficients, gradients):
    """The same volume with float64 storage, for measuring the float32 storage error."""
    reference = ProbeVolume(resolution, np.eye(4), 2, coefficients, gradients)
    reference.coefficients, reference.gradients = coefficients, gradients
    return reference


def test_loading_never_evaluates_header_strings(rng, tmp_path):
    marker = tmp_path / "evaluated"
    data = rewrite(full_volume(rng, lamps=0).to_bytes(),
                   {"shProbesSettings": f"__import__('pathlib').Path({str(marker)!r}).touch()"})
    with pytest.raises(ProbeFileError, match="shProbesSettings is not valid JSON"):
        ProbeVolume.from_bytes(data, "evil.exr")
    assert not marker.exists()


def _plain_exr():
    stream = io.BytesIO()
    OpenEXR.File({"compression": OpenEXR.NO_COMPRESSION}, {"R": np.zeros((2, 2), np.float32)}).write(stream)
    return stream.getvalue()


BAD_FILES = [
    (lambda data: b"", "empty or truncated"),
    (lambda data: data[:6], "empty or truncated"),
    (lambda data: b"\x89PNG\r\n\x1a\n" + bytes(100), "not an OpenEXR file"),
    (lambda data: os.urandom(2000), "not an OpenEXR file"),
    (lambda data: data[: len(data) // 2], "truncated"),
    (lambda data: data[:300], "truncated"),
    (lambda data: data + b"junk", "unexpected bytes after"),
    (lambda data: _plain_exr(), "not a sh_probes volume"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 4), "unsupported format version 4"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 2), "shProbesVisibilityRefinement is missing"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 3), "shProbesVisibilityRefinement is missing"),
    (lambda data: rewrite(data, {"shProbesVisibilityRefinement": np.array([1, 1, 1], np.int32)}),
     "shProbesVisibilityRefinement is not part of format version 1"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 0), "invalid format version 0"),
    (lambda data: patch_int_attribute(data, "shProbesLmax", 2), "missing channels dsh_dx.4.B"),
    (lambda data: patch_int_attribute(data, "shProbesLmax", 99), "SH order 99"),
    (lambda data: patch_int_attribute(data, "shProbesGradients", 0), "unexpected channels dsh_dx.0.B"),
    (lambda data: patch_int_attribute(data, "shProbesLampCount", 3), "missing channels lamp.1.visibility, lamp.2"),
    (lambda data: rewrite(data, drop=["sh.3.G"]), "missing channels sh.3.G for lmax 1"),
    (lambda data: rewrite(data, add={"extra.R": np.zeros((8, 3), np.float32)}), "unexpected channels extra.R"),
    (lambda data: rewrite(data, {"shProbesResolution": np.array([2, 4, 3], np.int32)}), "data window"),
    (lambda data: rewrite(data, {"shProbesResolution": np.array([65536, 65536, 65536], np.int32)}), "absurd"),
    (lambda data: rewrite(data, {"shProbesResolution": np.array([0, 2, 4], np.int32)}), "absurd"),
    (lambda data: rewrite(data, {"shProbesLampCount": 10**6}), "lamp count"),
    (lambda data: rewrite(data, add={"sh.0.R": np.full((8, 3), np.nan, np.float32)}), "coefficients contains NaN"),
    (lambda data: rewrite(data, add={"dsh_dy.2.G": np.full((8, 3), np.inf, np.float32)}), "gradients contains"),
    (lambda data: rewrite(data, add={"probe.state": np.full((8, 3), 7.0, np.float32)}), "probe_state"),
    (lambda data: rewrite(data, {"shProbesSettings": "{not json"}), "shProbesSettings is not valid JSON"),
    (lambda data: rewrite(data, {"shProbesMetadata": '{"x": NaN}'}), "NaN is not allowed"),
    (lambda data: rewrite(data, {"shProbesMetadata": "[1, 2]"}), "must hold a JSON object"),
    (lambda data: rewrite(data, {"shProbesMetadata": "[" * 100000 + "]" * 100000}), "not valid JSON"),
    (lambda data: rewrite(data, {"shProbesLamps": "[]"}), "declares 1 lamps but describes 0"),
    (lambda data: rewrite(data, {"shProbesLamps": '[{"kind": "POINT"}]'}), "lamp 0 is invalid"),
    (lambda data: rewrite(data, {"shProbesVersion": "1"}), "has type string, expected int"),
    (lambda data: rewrite(data, {"shProbesWorldFromGrid": np.zeros((4, 4))}), "affine"),
    (lambda data: rewrite(data, {"shProbesWorldFromGrid": np.full((4, 4), np.nan)}), "NaN"),
    (lambda data: rewrite(data, {"compression": OpenEXR.ZIP_COMPRESSION}), "compressed"),
    (lambda data: rewrite(data, {"tiles": OpenEXR.TileDescription()}), "structural attribute tiles"),
]


@pytest.mark.parametrize("corrupt, message", BAD_FILES)
def test_bad_files_raise_probe_file_error_naming_file_and_problem(rng, corrupt, message, fake_lamps_module):
    good = full_volume(rng, resolution=(3, 2, 4), lmax=1, lamps=1).to_bytes()
    with pytest.raises(ProbeFileError, match=message) as caught:
        ProbeVolume.from_bytes(corrupt(good), "scene/bad.exr")
    assert str(caught.value).startswith("scene/bad.exr: ")


REFINED_BAD_FILES = [
    (lambda data: patch_v3i_attribute(data, "shProbesVisibilityRefinement", (2, 9, 1)),
     r"visibility refinement \(2, 9, 1\) outside 1 to 8"),
    (lambda data: patch_v3i_attribute(data, "shProbesVisibilityRefinement", (0, 3, 1)),
     r"visibility refinement \(0, 3, 1\) outside 1 to 8"),
    (lambda data: patch_v3i_attribute(data, "shProbesVisibilityRefinement", (3, 2, 1)),
     r"missing channels lamp.0.visibility.2.0.0.* and unexpected channels lamp.0.visibility.0.2.0"),
    (lambda data: rewrite(data, {"shProbesVisibilityRefinement": np.array([2.0, 3.0, 1.0], np.float32)}),
     "shProbesVisibilityRefinement has type v3f, expected v3i"),
    (lambda data: rewrite(data, drop=["lamp.1.visibility.1.2.0"]),
     r"missing channels lamp.1.visibility.1.2.0 for lmax 1, gradients True, 2 lamps, visibility refinement \(2, 3"),
    (lambda data: rewrite(data, add={"lamp.0.visibility": np.ones((8, 3), np.float32)}),
     "unexpected channels lamp.0.visibility for"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 1),
     "shProbesVisibilityRefinement is not part of format version 1"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 4), "unsupported format version 4"),
    (lambda data: patch_int_attribute(data, "shProbesVersion", 3),
     "missing channels probe.relocation.x, probe.relocation.y, probe.relocation.z for lmax 1"),
    (lambda data: patch_int_attribute(patch_v3i_attribute(data, "shProbesVisibilityRefinement", (8, 8, 8)),
                                      "shProbesLampCount", 64), "need 32819 channels, more than OpenEXR's 32767"),
    (lambda data: rewrite(data, add={"lamp.0.visibility.1.0.0": np.full((8, 3), 1.5, np.float32)}),
     r"lamp_visibility must lie in \[0, 1\]"),
    (lambda data: rewrite(data, add={"lamp.1.visibility.0.2.0": np.full((8, 3), np.nan, np.float32)}),
     "lamp_visibility contains NaN"),
]


@pytest.mark.parametrize("corrupt, message", REFINED_BAD_FILES)
def test_bad_refined_files_raise_probe_file_error(rng, corrupt, message, fake_lamps_module):
    good = refined_volume(rng, refinement=(2, 3, 1), lmax=1).to_bytes()
    with pytest.raises(ProbeFileError, match=message) as caught:
        ProbeVolume.from_bytes(corrupt(good), "scene/refined.exr")
    assert str(caught.value).startswith("scene/refined.exr: ")


def test_absurd_dimensions_are_refused_before_reading_pixels(rng, monkeypatch):
    data = rewrite(full_volume(rng, lamps=0).to_bytes(),
                   {"shProbesResolution": np.array([4096, 4096, 1], np.int32)})
    monkeypatch.setattr(OpenEXR, "File", lambda *args, **kwargs: pytest.fail("pixels decoded"))
    with pytest.raises(ProbeFileError, match="exceeds|data window"):
        ProbeVolume.from_bytes(data, "big.exr")


def test_load_reports_missing_and_unreadable_paths(tmp_path):
    with pytest.raises(ProbeFileError, match="missing.exr: cannot read"):
        ProbeVolume.load(tmp_path / "missing.exr")
    with pytest.raises(ProbeFileError, match="cannot read"):
        ProbeVolume.load(tmp_path)


# Atomic writes ----------------------------------------------------------------------------------


def _fail(*args):
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize("broken", ["fsync", "replace"])
def test_failed_save_leaves_no_file_and_keeps_the_old_one(rng, tmp_path, monkeypatch, broken):
    vol = full_volume(rng, lamps=0)
    fresh, existing = tmp_path / "fresh.exr", tmp_path / "existing.exr"
    existing.write_bytes(b"previous bake")
    monkeypatch.setattr(os, broken, _fail)
    for path in (fresh, existing):
        with pytest.raises(ProbeFileError, match="No space left on device"):
            vol.save(path)
    assert sorted(os.listdir(tmp_path)) == ["existing.exr"]
    assert existing.read_bytes() == b"previous bake"


def test_interrupted_save_cleans_up(rng, tmp_path, monkeypatch):
    def interrupt(descriptor):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupt)
    with pytest.raises(KeyboardInterrupt):
        full_volume(rng, lamps=0).save(tmp_path / "volume.exr")
    assert os.listdir(tmp_path) == []


def test_save_into_missing_directory_is_a_probe_file_error(rng, tmp_path):
    with pytest.raises(ProbeFileError, match="cannot write"):
        full_volume(rng, lamps=0).save(tmp_path / "no such dir" / "v.exr")


def test_saved_file_gets_ordinary_permissions(rng, tmp_path):
    path = tmp_path / "v.exr"
    full_volume(rng, lamps=0).save(path)
    umask = os.umask(0)
    os.umask(umask)
    if os.name == "posix":
        assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask


# CLI: query -------------------------------------------------------------------------------------


@pytest.fixture
def query_files(tmp_path, rng):
    resolution = (3, 3, 3)
    vol, _, _ = affine_volume(resolution, local_from_grid(resolution, 2.0), lmax=2, rng=rng)
    coefficients = vol.coefficients.copy()
    coefficients[..., 0, :] += 10.0  # keep the field bright
    vol = ProbeVolume(resolution, vol.world_from_grid, 2, coefficients, vol.gradients)
    vol.save(tmp_path / "volume.exr")
    points, normals = rng.uniform(-2.0, 2.0, size=(20, 3)), rng.normal(size=(20, 3))
    np.save(tmp_path / "points.npy", points)
    np.save(tmp_path / "normals.npy", normals)
    return tmp_path, vol, points, normals


def test_query_command_writes_irradiance(query_files, capsys):
    folder, vol, points, normals = query_files
    arguments = ["query", str(folder / "volume.exr"), "--points", str(folder / "points.npy"),
                 "--normals", str(folder / "normals.npy"), "--out", str(folder / "E.npy")]
    assert cli.main(arguments) == 0
    written = np.load(folder / "E.npy")
    assert written.shape == (20, 3) and written.dtype == np.float64
    np.testing.assert_array_equal(written, vol.irradiance(points, normals))
    assert cli.main(arguments + ["--no-gradients"]) == 0
    plain = np.load(folder / "E.npy")
    np.testing.assert_array_equal(plain, vol.irradiance(points, normals, use_gradients=False))
    assert np.abs(plain - written).max() > 1e-3  # the flag changes the answer
    assert "20 points" in capsys.readouterr().out


@pytest.mark.parametrize(
    "case, message",
    [
        ("garbage volume", "garbage.exr: not an OpenEXR file"),
        ("missing points", "missing.npy: cannot read"),
        ("mismatched normals", "normals"),
        ("wrong shape", "(N, 3)"),
        ("not npy", "not a .npy"),
        ("nan points", "NaN"),
    ],
)
def test_query_command_bad_input_is_one_line(query_files, capsys, case, message):
    folder, _, _, _ = query_files
    (folder / "garbage.exr").write_bytes(b"garbage" * 50)
    (folder / "text.npy").write_text("hello")
    np.save(folder / "short.npy", np.zeros((3, 3)))
    np.save(folder / "flat.npy", np.zeros(6))
    np.save(folder / "nan.npy", np.full((20, 3), np.nan))
    volume_path, points, normals = "volume.exr", "points.npy", "normals.npy"
    if case == "garbage volume":
        volume_path = "garbage.exr"
    points = {"missing points": "missing.npy", "wrong shape": "flat.npy", "not npy": "text.npy",
              "nan points": "nan.npy"}.get(case, points)
    if case == "mismatched normals":
        normals = "short.npy"
    capsys.readouterr()
    status = cli.main(["query", str(folder / volume_path), "--points", str(folder / points),
                       "--normals", str(folder / normals), "--out", str(folder / "E.npy")])
    error = capsys.readouterr().err
    assert status == 1
    assert error.count("\n") == 1 and error.startswith("sh_probes: error: ") and message in error
    assert not (folder / "E.npy").exists()


def test_query_command_from_a_shell_has_no_traceback(tmp_path):
    (tmp_path / "bad.exr").write_bytes(b"v/1\x01\x02\x00\x00\x00" + b"\xff" * 64)
    np.save(tmp_path / "p.npy", np.zeros((1, 3)))
    completed = subprocess.run(
        [sys.executable, "-m", "sh_probes_addon", "query", str(tmp_path / "bad.exr"), "--points",
         str(tmp_path / "p.npy"), "--normals", str(tmp_path / "p.npy"), "--out", str(tmp_path / "E.npy")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 1
    assert completed.stderr.count("\n") == 1 and "bad.exr" in completed.stderr
    assert "Traceback" not in completed.stderr


def test_worked_example_of_the_file_format_doc():
    resolution = (2, 1, 3)
    empty = np.eye(4)
    empty[:3, 3] = [0.0, 0.0, 1.0]
    world_from_grid = empty @ local_from_grid(resolution, 1.5)
    coefficients = np.arange(2 * 1 * 3 * 4 * 3, dtype=float).reshape(resolution + (4, 3))
    vol = ProbeVolume(resolution, world_from_grid, 1, coefficients, np.zeros(resolution + (3, 4, 3)),
                      settings={"lmax": 1}, metadata={"scene": "Scene"})
    np.testing.assert_allclose(vol.probe_positions()[[0, 1], 0, [0, 2]], [[-0.75, 0, 0], [0.75, 0, 2]], atol=1e-15)
    data = vol.to_bytes()
    assert len(data) == 3358
    channels = OpenEXR.File(io.BytesIO(data), separate_channels=True).channels()
    assert len(channels) == 51
    assert channels["sh.0.R"].pixels[2, 1] == coefficients[1, 0, 2, 0, 0]
    l00_red = channels["sh.0.R"].pixels.reshape(3, 1, 2).transpose(2, 1, 0)
    np.testing.assert_array_equal(l00_red, coefficients[..., 0, 0])
