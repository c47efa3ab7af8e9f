"""Export a ProbeVolume for three.js's light-probe grid (bpy-free; docs/three.md).

three.js 0.187 (``LightProbeGridWebGL``, and ``LightProbeGrid`` for WebGPU) holds an axis-aligned grid of
L2 SH irradiance probes at cell centres, in its own world frame (Y up), with no gradients and no lamps
evaluated per point. What this module does to fit a volume into that:

- Frame: Blender (x, y, z) is three.js (x, z, -y), a proper rotation; the coefficients are carried with
  ``sh.rotate``. The two bases are then the same real SH without Condon-Shortley phase, so nothing else
  changes: three.js evaluates E = sum A_l c_lm Y_lm(n) and a white Lambert material shows E / pi, as Cycles.
- On-the-fly lamps are baked into the probes (their SH at each probe times its visibility there, and
  their SH gradient where the volume has gradients), as the bake's "baked" lamp mode would. A refined
  visibility grid is read at the probes only, as a surface there facing the lamp reads it
  (``visibility_towards_lamps``): three.js has no visibility channel.
- Bands above 2 are dropped; the irradiance they carried is reported (``truncation``).
- Gradients are dropped, unless the volume is resampled (``resolution``): then ``ProbeVolume.sample``,
  which uses them, gives the new probes, and the lamps are baked at the new probes.
- Rotated, sheared or permuted volumes are refused with one line unless resampled onto their world
  bounding box; mirrored axes (negative scale) are flipped back, which changes nothing.

Files: ``probes.json`` (described in docs/three.md) and ``probes.bin``, float32 little-endian
coefficients ordered [z][y][x][9][rgb] in three.js's axes and SH9 order.
"""

import json
import math
import os

import numpy as np

from . import sh
from .errors import SHProbesError
from .lamps import add_shadowed_lamps
from .validity import INVALID
from .volume import ProbeVolume, write_atomic

__all__ = [
    "THREE_FROM_BLENDER",
    "THREE_LMAX",
    "ThreeGrid",
    "prepare_volume",
    "to_three",
    "export_three",
    "export_error",
    "write_grid",
    "load_three",
    "truncation_error",
    "visibility_towards_lamps",
]

FORMAT_NAME = "sh_probes.three"
FORMAT_VERSION = 1
THREE_LMAX = 2
THREE_COEFFICIENTS = sh.coeff_count(THREE_LMAX)

# Blender world (Z up) to three.js world (Y up): (x, y, z) -> (x, z, -y); det +1.
THREE_FROM_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Off-diagonal terms of the grid's linear map, relative to its largest scale, that still count as axis-aligned.
AXIS_TOLERANCE = 1e-6
# Probes on which the export error is measured (an even stride through larger grids).
ERROR_PROBES = 4096
# Normals of the export error: the 26 directions to a cube's faces, edges and corners.
ERROR_NORMALS = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                          if (x, y, z) != (0, 0, 0)], dtype=np.float64)


class ThreeGrid:
    """An L2 probe grid in three.js's frame, as ``probes.json`` describes it.

    resolution    (nx, ny, nz) probes along three.js's X, Y, Z
    bounds_min, bounds_max  (3,) float64: the grid's box in three.js world units (metres); probes at cell centres
    coefficients  float32 (nx, ny, nz, 9, 3): radiance SH in three.js's SH9 order and axes
    info          JSON-able dict written beside the data (source, what was dropped, errors)
    """

    def __init__(self, resolution, bounds_min, bounds_max, coefficients, info=None):
        self.resolution = tuple(int(n) for n in resolution)
        self.bounds_min = np.asarray(bounds_min, dtype=np.float64)
        self.bounds_max = np.asarray(bounds_max, dtype=np.float64)
        self.coefficients = np.ascontiguousarray(coefficients, dtype=np.float32)
        self.info = dict(info or {})
        if self.coefficients.shape != self.resolution + (THREE_COEFFICIENTS, 3):
            raise ValueError(f"coefficients must have shape {self.resolution + (THREE_COEFFICIENTS, 3)}, "
                             f"got {self.coefficients.shape}")

    def to_volume(self):
        """The same grid as a ProbeVolume in Blender's frame (lmax 2, no gradients, no lamps)."""
        blender_from_three = THREE_FROM_BLENDER.T
        cell = (self.bounds_max - self.bounds_min) / self.resolution
        lower = blender_from_three @ self.bounds_min
        upper = blender_from_three @ self.bounds_max
        coefficients = sh.rotate(self.coefficients.astype(np.float64), blender_from_three)
        # three.js (a, b, c) is Blender (i, j, k) = (a, ny - 1 - c, b).
        coefficients = coefficients[:, :, ::-1].transpose(0, 2, 1, 3, 4)
        spacing = np.abs(blender_from_three @ cell)
        world_from_grid = np.eye(4)
        world_from_grid[[0, 1, 2], [0, 1, 2]] = spacing
        world_from_grid[:3, 3] = np.minimum(lower, upper) + 0.5 * spacing
        return ProbeVolume(coefficients.shape[:3], world_from_grid, THREE_LMAX, coefficients)


def _blender_box(volume):
    """(lower, upper) world corners of an axis-aligned volume's box (half a cell past the outer probes)."""
    linear = volume.world_from_grid[:3, :3]
    origin = volume.world_from_grid[:3, 3]
    corners = np.stack([linear @ np.full(3, -0.5), linear @ (np.asarray(volume.resolution) - 0.5)]) + origin
    return corners.min(axis=0), corners.max(axis=0)


def _with_lamps_baked(volume, source=None):
    """``volume`` with the on-the-fly lamps of ``source`` (by default its own) added to its probes: each
    lamp's SH at the probe times ``source``'s visibility there, interpolated on its visibility grid
    (gradients likewise); no on-the-fly lamps left."""
    source = volume if source is None else source
    if not source.lamps:
        return volume
    positions = volume.probe_positions().reshape(-1, 3)
    count = sh.coeff_count(volume.lmax)
    coefficients = volume.coefficients.reshape(-1, count, 3).astype(np.float64)
    gradients = None if volume.gradients is None else volume.gradients.reshape(-1, 3, count, 3).astype(np.float64)
    coefficients, gradients = add_shadowed_lamps(coefficients, gradients, source.lamps,
                                                 visibility_towards_lamps(source, positions), positions, volume.lmax)
    shape = volume.resolution
    return volume.replace(coefficients=coefficients.reshape(shape + (count, 3)),
                          gradients=None if gradients is None else gradients.reshape(shape + (3, count, 3)),
                          lamps=(), lamp_visibility=None, visibility_refinement=(1, 1, 1))


def visibility_towards_lamps(source, positions):
    """Each on-the-fly lamp's visibility (lamps, n) at ``positions`` (n, 3) as ``source.irradiance`` reads it
    for a surface there facing the lamp: the normals its light reaches most. A refined visibility grid is
    read on the surface's open side, so a probe between node layers reads the layer towards the lamp; the
    probes' own grid reads the same at any normal."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rows = []
    for row, lamp in enumerate(source.lamps):
        towards = -lamp.emission_direction if lamp.kind == "SUN" else lamp.position - positions
        towards = np.broadcast_to(towards, positions.shape)
        facing = np.linalg.norm(towards, axis=-1, keepdims=True) > 0.0  # a lamp at a probe: read at the point
        rows.append(source.visibility_at(positions, np.where(facing, towards, (0.0, 0.0, 1.0)), lamp=row))
    return np.array(rows).reshape(len(source.lamps), len(positions))


def _axis_aligned(volume, name):
    """``volume`` with every axis of positive spacing (mirrored axes flipped); rotated or sheared grids raise."""
    linear = volume.world_from_grid[:3, :3]
    diagonal = np.diag(linear)
    off_diagonal = np.abs(linear - np.diag(diagonal)).max()
    if off_diagonal > AXIS_TOLERANCE * np.abs(diagonal).max() or np.any(diagonal == 0.0):
        raise SHProbesError(
            f"{name}: the volume is rotated or sheared, and three.js light-probe grids are axis-aligned; "
            "resample it onto its bounding box (export-three --resolution NX NY NZ, or Resample in Blender)")
    mirrored = tuple(axis for axis in range(3) if diagonal[axis] < 0.0)
    if not mirrored:
        return volume
    world_from_grid = volume.world_from_grid.copy()
    for axis in mirrored:
        world_from_grid[:3, 3] += linear[:, axis] * (volume.resolution[axis] - 1)
        world_from_grid[:3, axis] = -linear[:, axis]
    fields = {"coefficients": volume.coefficients, "backface_fraction": volume.backface_fraction,
              "probe_state": volume.probe_state, "noise": volume.noise}
    if volume.gradients is not None:
        fields["gradients"] = volume.gradients
    return volume.replace(world_from_grid=world_from_grid,
                          **{key: np.flip(value, axis=mirrored) for key, value in fields.items()})


def _resampled(volume, resolution):
    """``volume``'s SH sampled (with its gradients) at the cell centres of ``resolution`` cells over its
    world bounding box: an axis-aligned volume with every probe valid and no lamps."""
    linear = volume.world_from_grid[:3, :3]
    grid_corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.float64)
    corners = (grid_corners * np.asarray(volume.resolution) - 0.5) @ linear.T + volume.world_from_grid[:3, 3]
    lower, upper = corners.min(axis=0), corners.max(axis=0)
    spacing = (upper - lower) / np.asarray(resolution)
    world_from_grid = np.eye(4)
    world_from_grid[[0, 1, 2], [0, 1, 2]] = spacing
    world_from_grid[:3, 3] = lower + 0.5 * spacing
    indices = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1)
    coefficients = volume.sample(indices * spacing + world_from_grid[:3, 3])
    return ProbeVolume(resolution, world_from_grid, volume.lmax, coefficients,
                       settings=volume.settings, metadata=volume.metadata)


def _checked_resolution(resolution):
    try:
        values = tuple(int(n) for n in resolution)
    except (TypeError, ValueError):
        values = ()
    if len(values) != 3 or min(values) < 1 or math.prod(values) > 1 << 24:
        raise SHProbesError(f"resolution must be three integers >= 1 (at most 2^24 probes), got {resolution!r}")
    return values


def prepare_volume(volume, resolution=None, name="volume"):
    """The volume three.js will show, still in Blender's frame at the source order: on-the-fly lamps baked in,
    axis-aligned (resampled onto ``resolution`` (NX, NY, NZ) probes when given, the lamps then baked at the
    new probes, so a finer grid keeps what a refined visibility grid knew). Raises SHProbesError when the
    grid is rotated or sheared and no ``resolution`` is given."""
    if resolution is not None:
        return _with_lamps_baked(_resampled(volume, _checked_resolution(resolution)), volume)
    return _axis_aligned(_with_lamps_baked(volume), name)


def to_three(volume, info=None):
    """ThreeGrid of an axis-aligned volume (``prepare_volume``'s result): bands 0-2 rotated into three.js's
    frame, grid axes permuted to three.js's X, Y, Z. Lamps and gradients are ignored; higher bands dropped."""
    count = min(sh.coeff_count(volume.lmax), THREE_COEFFICIENTS)
    coefficients = np.zeros(volume.resolution + (THREE_COEFFICIENTS, 3))
    coefficients[..., :count, :] = volume.coefficients[..., :count, :]
    coefficients = sh.rotate(coefficients, THREE_FROM_BLENDER)
    # Blender (i, j, k) is three.js (a, b, c) = (i, k, ny - 1 - j).
    coefficients = coefficients.transpose(0, 2, 1, 3, 4)[:, :, ::-1]
    lower, upper = _blender_box(volume)
    ends = np.stack([THREE_FROM_BLENDER @ lower, THREE_FROM_BLENDER @ upper])
    resolution = (volume.resolution[0], volume.resolution[2], volume.resolution[1])
    return ThreeGrid(resolution, ends.min(axis=0), ends.max(axis=0), coefficients, info)


def truncation_error(volume):
    """Per probe, the RMS over all normals of the irradiance lost by dropping bands above 2, relative to
    the RMS of the whole irradiance (Parseval, channels together): (nx, ny, nz) float64, 0 for lmax <= 2."""
    count = sh.coeff_count(volume.lmax)
    convolved = sh.cosine_convolve(volume.coefficients.reshape(-1, count, 3).astype(np.float64))
    total = np.sum(convolved**2, axis=(1, 2))
    dropped = np.sum(convolved[:, THREE_COEFFICIENTS:] ** 2, axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = np.where(total > 0.0, np.sqrt(dropped / total), 0.0)
    return relative.reshape(volume.resolution)


def _statistics(values):
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        return {"median": 0.0, "p90": 0.0, "max": 0.0}
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)), "max": float(values.max())}


def export_error(source, grid):
    """Relative irradiance error of ``grid`` against ``source.irradiance`` (every band, lamps on the fly,
    gradients) at the grid's probes (at most ERROR_PROBES of them) and the 26 ERROR_NORMALS: per probe the
    RMS difference over normals and channels over the RMS of the source's. Returns median/p90/max."""
    exported = grid.to_volume()
    positions = exported.probe_positions().reshape(-1, 3)
    coefficients = exported.coefficients.reshape(-1, THREE_COEFFICIENTS, 3).astype(np.float64)
    chosen = np.unique(np.linspace(0, len(positions) - 1, min(len(positions), ERROR_PROBES)).astype(np.int64))
    points = np.repeat(positions[chosen], len(ERROR_NORMALS), axis=0)
    normals = np.tile(ERROR_NORMALS, (len(chosen), 1))
    truth = source.irradiance(points, normals).reshape(len(chosen), len(ERROR_NORMALS), 3)
    shown = sh.irradiance(coefficients[chosen][:, None], ERROR_NORMALS[None]).reshape(truth.shape)
    scale = np.sqrt(np.mean(truth**2, axis=(1, 2)))
    difference = np.sqrt(np.mean((shown - truth) ** 2, axis=(1, 2)))
    lit = scale > 1e-12 * max(scale.max(), 1e-300)
    return _statistics(difference[lit] / scale[lit])


def export_three(volume, out_dir, resolution=None, name="volume"):
    """Write ``out_dir``/probes.json and probes.bin for three.js; returns the report dict (also stored in the
    JSON under "export"). ``resolution`` (NX, NY, NZ, Blender axes) resamples onto the world bounding box.
    Problems the user can act on (rotated volume, unwritable directory) raise SHProbesError."""
    prepared = prepare_volume(volume, resolution, name)
    truncation = truncation_error(prepared)
    valid = prepared.probe_state != INVALID
    report = {
        "source": name,
        "source_resolution": list(volume.resolution),
        "source_lmax": volume.lmax,
        "resampled": resolution is not None,
        "lamps_baked": len(volume.lamps),
        "gradients": ("used to resample" if resolution is not None else "dropped")
        if volume.gradients is not None else "none",
        "bands_dropped": max(volume.lmax - THREE_LMAX, 0),
        "truncation_error": _statistics(truncation[valid]),
        "invalid_probes": int(np.count_nonzero(~valid)),
    }
    grid = to_three(prepared)
    report["irradiance_error_at_probes"] = export_error(volume, grid)
    grid.info["export"] = report
    write_grid(grid, out_dir)
    return report


def write_grid(grid, out_dir):
    """Write ``grid`` as ``out_dir``/probes.json and probes.bin (the directory is created if needed)."""
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as error:
        raise SHProbesError(f"{out_dir}: cannot create the directory: {error.strerror or error}") from None
    # [z][y][x][9][rgb]: x varies fastest, the order of a 3D texture's texels.
    payload = np.ascontiguousarray(grid.coefficients.transpose(2, 1, 0, 3, 4), dtype="<f4").tobytes()
    description = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "frame": "three.js world, Y up, metres; Blender (x, y, z) is (x, z, -y)",
        "resolution": list(grid.resolution),
        "boundsMin": grid.bounds_min.tolist(),
        "boundsMax": grid.bounds_max.tolist(),
        "coefficients": {
            "uri": "probes.bin",
            "byteLength": len(payload),
            "componentType": "float32",
            "layout": "little-endian [z][y][x][sh][rgb]; sh in three.js SH9 order 1, y, z, x, xy, yz, "
                      "3z^2-1, xz, x^2-y^2 (real orthonormal, no Condon-Shortley phase)",
            "units": "incident radiance in Blender's scene-linear units; a white Lambert surface shows "
                     "E / pi as in Cycles",
        },
    } | grid.info
    write_atomic(os.path.join(out_dir, "probes.bin"), payload)
    write_atomic(os.path.join(out_dir, "probes.json"),
                 (json.dumps(description, indent=1, ensure_ascii=True, allow_nan=False) + "\n").encode("ascii"))


def load_three(path):
    """ThreeGrid from a ``probes.json`` written by ``export_three`` (and its probes.bin beside it)."""
    try:
        with open(path, "rb") as stream:
            description = json.loads(stream.read().decode("utf-8"))
        resolution = tuple(int(n) for n in description["resolution"])
        if description.get("format") != FORMAT_NAME or description.get("version") != FORMAT_VERSION:
            raise ValueError(f"not a {FORMAT_NAME} version {FORMAT_VERSION} file")
        binary = os.path.join(os.path.dirname(os.path.abspath(path)), description["coefficients"]["uri"])
        with open(binary, "rb") as stream:
            payload = stream.read()
        expected = math.prod(resolution) * THREE_COEFFICIENTS * 3 * 4
        if len(payload) != expected:
            raise ValueError(f"probes.bin holds {len(payload)} bytes, expected {expected}")
        coefficients = np.frombuffer(payload, dtype="<f4").reshape(resolution[::-1] + (THREE_COEFFICIENTS, 3))
        info = {key: value for key, value in description.items()
                if key not in ("format", "version", "frame", "resolution", "boundsMin", "boundsMax", "coefficients")}
        return ThreeGrid(resolution, description["boundsMin"], description["boundsMax"],
                         coefficients.transpose(2, 1, 0, 3, 4), info)
    except OSError as error:
        raise SHProbesError(f"{path}: cannot read: {error.strerror or error}") from None
    except (ValueError, KeyError, TypeError) as error:
        raise SHProbesError(f"{path}: not a three.js probe export: {error}") from None
