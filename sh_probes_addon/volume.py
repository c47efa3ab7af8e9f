"""The result of a bake, bpy-free: a grid of SH radiance probes with gradients, its file format and queries.

Geometry (docs/conventions.md, contracts): a volume's box spans local [-s, s]^3; along an axis with n probes,
grid index i sits at local s * (-1 + (2i + 1) / n), a cell centre. ``world_from_grid`` maps homogeneous grid
indices (i, j, k, 1) to world positions and may rotate, scale non-uniformly and shear.

Interpolation is the trilinear blend of the 8 surrounding probes' first-order Taylor expansions (Annen et
al. 2004), each stepped HALF way to the point inside the lattice of probe centres: the blend of whole steps
errs by minus the trilinear blend's second-order error, half steps cancel it (docs/gradients.md). Outside
the lattice the blend weights clamp to the boundary probes, while the Taylor point clamps to the volume's
box: gradients extrapolate with whole steps over the half cell between the outer probes and the box faces,
and beyond the box every value is that of the nearest box point, so there are no black seams and no runaway
extrapolation far outside.

The file format (OpenEXR, float32) is documented in docs/file-format.md; loading checks every byte of the
structure itself before OpenEXR decodes anything, so malformed files raise ProbeFileError and never reach
the C++ library.
"""

import inspect
import io
import json
import math
import os
import secrets
import struct
from collections.abc import Mapping

import numpy as np
import OpenEXR

from . import sh
from .errors import ProbeFileError
from .validity import PROBE_STATES
from .sh.checks import band_limit, finite_array, unit_vectors

__all__ = [
    "ProbeVolume",
    "ProbeFileError",
    "local_from_grid",
    "write_atomic",
    "checked_grid_resolution",
    "query_slices",
    "FORMAT_NAME",
    "FORMAT_VERSION",
]

FORMAT_NAME = "sh_probes.volume"
FORMAT_VERSION = 1

# Caps on what a file may declare, checked against the header before anything large is allocated.
MAX_LMAX = 32
MAX_AXIS = 65536
MAX_PROBES = 1 << 24
MAX_LAMPS = 1024
MAX_HEADER_BYTES = 64 << 20
MAX_PAYLOAD_BYTES = 4 << 30
MAX_FILE_BYTES = MAX_HEADER_BYTES + MAX_PAYLOAD_BYTES

# Bounds the float64 working set of sample() and irradiance(), whatever the number of points.
QUERY_BYTES = 32 << 20

_COLORS = ("R", "G", "B")
_AXES = ("x", "y", "z")


def query_slices(total, lmax):
    """The slices of ``total`` points that ``sample`` and ``irradiance`` of an order-``lmax`` volume
    evaluate at a time: as many as keep one corner's float64 working set within ``QUERY_BYTES``."""
    # Gathered float32 gradients, corner value, products, weighted term and result.
    floats_per_point = 10 * sh.coeff_count(lmax) * 3
    rows = max(1, QUERY_BYTES // (8 * floats_per_point))
    return [slice(start, start + rows) for start in range(0, total, rows)]


def local_from_grid(resolution, size=1.0):
    """(4, 4) float64 matrix taking homogeneous grid indices (i, j, k, 1) to the box's local frame.

    ``resolution`` (nx, ny, nz) probes, ``size`` the half-width s of the box (``empty_display_size``):
    index i along an axis of n probes maps to s * (-1 + (2i + 1) / n).
    """
    counts = np.asarray(checked_grid_resolution(resolution), dtype=np.float64)
    size = float(size)
    if not (math.isfinite(size) and size > 0.0):
        raise ValueError(f"size must be a positive finite number, got {size!r}")
    matrix = np.eye(4)
    matrix[[0, 1, 2], [0, 1, 2]] = 2.0 * size / counts
    matrix[:3, 3] = size * (1.0 / counts - 1.0)
    return matrix


def write_atomic(path, data):
    """Write ``data`` (bytes) to ``path`` all or nothing.

    The bytes go to a temporary file in the same directory, which is flushed, fsynced and renamed over
    ``path``; on any failure the temporary file is removed and an existing file at ``path`` is untouched.
    OS errors (unwritable directory, full disk) raise ProbeFileError naming the path.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    temporary = os.path.join(directory, f".{os.path.basename(path)}.{secrets.token_hex(6)}.tmp")
    try:
        # os.open with mode 0o666 lets the umask decide the final permissions, as for any new file.
        descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as error:
        raise ProbeFileError(f"{path}: cannot write: {error.strerror or error}") from error
    try:
        with os.fdopen(descriptor, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException as error:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        if isinstance(error, OSError):
            raise ProbeFileError(f"{path}: cannot write: {error.strerror or error}") from error
        raise
    if os.name == "posix":
        _fsync_directory(directory)


def _fsync_directory(directory):
    """Make the rename itself durable; a file system that cannot fsync directories loses nothing else."""
    try:
        descriptor = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


class ProbeVolume:
    """A baked grid of nx x ny x nz SH radiance probes (K = (lmax + 1)^2 coefficients per colour).

    resolution        (nx, ny, nz) ints >= 1
    world_from_grid   (4, 4) float64 affine; ``grid_from_world`` is its inverse
    coefficients      float32 (nx, ny, nz, K, 3): RGB radiance SH of the baked part (world, emitters,
                      indirect light, baked lamps)
    gradients         float32 (nx, ny, nz, 3, K, 3) d coefficient / d world position (per metre), or None
    backface_fraction float32 (nx, ny, nz) in [0, 1], default 0
    probe_state       uint8 (nx, ny, nz): validity.VALID, RELOCATED, DILATED or INVALID, default valid
    noise             float32 (nx, ny, nz) >= 0, relative standard error of L00; default 0 (not estimated)
    lamps             on-the-fly lamps (objects with ``direct_irradiance(points, normals)`` and ``to_dict()``)
    lamp_visibility   float32 (n_lamps, nx, ny, nz) in [0, 1], default 1
    settings, metadata  JSON-able dicts (BakeSettings.to_dict(); Blender version, scene, timings, ...)

    Arrays are stored as given when they already have the stored dtype, otherwise converted; inconsistent
    shapes, NaN or Inf and out-of-range values raise ValueError naming the field. ``settings`` and
    ``metadata`` are kept in their JSON form (tuples become lists), so a volume equals itself after a
    save and load.
    """

    def __init__(
        self,
        resolution,
        world_from_grid,
        lmax,
        coefficients,
        gradients=None,
        backface_fraction=None,
        probe_state=None,
        noise=None,
        lamps=(),
        lamp_visibility=None,
        settings=None,
        metadata=None,
    ):
        self.resolution = checked_grid_resolution(resolution)
        self.lmax = band_limit("lmax", lmax)
        grid = self.resolution
        count = sh.coeff_count(self.lmax)
        self.world_from_grid, self.grid_from_world = _affine_pair(world_from_grid)
        self.coefficients = _float32_field("coefficients", coefficients, grid + (count, 3))
        self.gradients = None if gradients is None else _float32_field("gradients", gradients, grid + (3, count, 3))
        self.backface_fraction = _fraction_field("backface_fraction", backface_fraction, grid, 0.0)
        self.probe_state = _probe_state(probe_state, grid)
        self.noise = _float32_field("noise", np.zeros(grid) if noise is None else noise, grid)
        if np.any(self.noise < 0.0):
            raise ValueError("noise must be >= 0")
        self.lamps = list(lamps)
        for number, lamp in enumerate(self.lamps):
            if not (callable(getattr(lamp, "direct_irradiance", None)) and callable(getattr(lamp, "to_dict", None))):
                raise ValueError(f"lamps[{number}] must provide direct_irradiance() and to_dict()")
        self.lamp_visibility = _fraction_field("lamp_visibility", lamp_visibility, (len(self.lamps),) + grid, 1.0)
        self.settings = _json_object("settings", settings)
        self.metadata = _json_object("metadata", metadata)

    def replace(self, **changes):
        """A new ProbeVolume with this one's constructor fields, ``changes`` taking their place; it is
        checked as any new volume is."""
        names = list(inspect.signature(ProbeVolume.__init__).parameters)[1:]
        return ProbeVolume(**{name: getattr(self, name) for name in names} | changes)

    def __repr__(self):
        return (
            f"ProbeVolume(resolution={self.resolution}, lmax={self.lmax}, "
            f"gradients={self.gradients is not None}, lamps={len(self.lamps)})"
        )

    # Geometry --------------------------------------------------------------------------------------

    def probe_positions(self):
        """World positions of the probes, (nx, ny, nz, 3) float64."""
        indices = np.moveaxis(np.indices(self.resolution, dtype=np.float64), 0, -1)
        return indices @ self.world_from_grid[:3, :3].T + self.world_from_grid[:3, 3]

    def grid_coordinates(self, points):
        """Continuous grid coordinates (..., 3) of world points (..., 3): probe (i, j, k) sits at (i, j, k)."""
        return self._grid(_points("points", points))

    # Queries ---------------------------------------------------------------------------------------

    def sample(self, points, use_gradients=True):
        """SH of the baked radiance at world ``points`` (..., 3): float64 (..., K, 3).

        Trilinear blend of the 8 surrounding probes' half-step Taylor expansions
        sum_i w_i (c_i + g_i . (x - x_i) / 2) inside the lattice, whole steps beyond it (per grid axis the
        step from probe u_i is u_taylor - (u_weights + u_i) / 2, u_weights the point clamped to the lattice,
        u_taylor to the box), or of the coefficients alone when ``use_gradients`` is False or the volume has
        no gradients. Points outside clamp as the module docstring describes. Exact for any quadratic field
        inside the lattice and for any linear field inside the box.
        """
        points = _points("points", points)
        flat = points.reshape(-1, 3)
        count = sh.coeff_count(self.lmax)
        result = np.empty((len(flat), count, 3))
        for part in query_slices(len(flat), self.lmax):
            result[part] = self._sample_grid(self._grid(flat[part]), use_gradients)
        return result.reshape(points.shape[:-1] + (count, 3))

    def irradiance(self, points, normals, use_gradients=True, include_lamps=True):
        """Irradiance E (..., 3) float64 at world ``points`` (..., 3) on surfaces facing ``normals`` (..., 3).

        E is the integral of L cos over the hemisphere (a white Lambertian surface shows E / pi): the baked
        SH through ``sh.irradiance``, plus, when ``include_lamps``, every on-the-fly lamp's irradiance at the
        point itself (``Lamp.direct_irradiance``: in closed form, not truncated to the volume's order) times
        its trilinearly interpolated visibility. Normals need not be unit length.
        """
        points = _points("points", points)
        normals = unit_vectors("normals", normals)
        if normals.shape != points.shape:
            raise ValueError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
        flat_points, flat_normals = points.reshape(-1, 3), normals.reshape(-1, 3)
        result = np.empty((len(flat_points), 3))
        lamps = self.lamps if include_lamps else []
        for part in query_slices(len(flat_points), self.lmax):
            grid = self._grid(flat_points[part])
            result[part] = sh.irradiance(self._sample_grid(grid, use_gradients), flat_normals[part])
            if lamps:
                visibility = self._interpolate(self.lamp_visibility, grid)
                for lamp, seen in zip(lamps, visibility):
                    lit = lamp.direct_irradiance(flat_points[part], flat_normals[part])
                    result[part] += seen[:, None] * np.asarray(lit, dtype=np.float64)
        return result.reshape(points.shape)

    def _grid(self, points):
        return _transform(self.grid_from_world[:3, :3], points) + self.grid_from_world[:3, 3]

    def _corners(self, grid):
        """The 8 trilinear corners of grid coordinates (N, 3): yields (index (N, 3) int, weight (N,)).

        Along an axis of one probe both corners are probe 0 and the second has weight 0.
        """
        last = np.asarray(self.resolution) - 1
        clamped = np.clip(grid, 0.0, last)
        low = np.minimum(np.floor(clamped), np.maximum(last - 1, 0)).astype(np.int64)
        high = np.minimum(low + 1, last)
        fraction = clamped - low
        for corner in range(8):
            upper = np.array([(corner >> axis) & 1 for axis in range(3)], dtype=bool)
            index = np.where(upper, high, low)
            weight = np.prod(np.where(upper, fraction, 1.0 - fraction), axis=1)
            yield index, weight

    def _sample_grid(self, grid, use_gradients):
        count = sh.coeff_count(self.lmax)
        coefficients = self.coefficients.reshape(-1, count, 3)
        with_gradients = use_gradients and self.gradients is not None
        if with_gradients:
            gradients = self.gradients.reshape(-1, 3, count, 3)
            # Half steps inside the lattice cancel the blend's second-order error; beyond it (up to the box
            # faces, half a cell past the outer probes) the whole step remains: offset from corner u_i is
            # u_taylor - (u_weights + u_i) / 2, continuous where u leaves the lattice (docs/gradients.md).
            taylor_point = np.clip(grid, -0.5, np.asarray(self.resolution) - 0.5)
            weight_point = np.clip(grid, 0.0, np.asarray(self.resolution) - 1.0)
            step_base = taylor_point - 0.5 * weight_point
            world_from_grid_linear = self.world_from_grid[:3, :3]
        result = np.zeros((len(grid), count, 3))
        for index, weight in self._corners(grid):
            probe = np.ravel_multi_index(index.T, self.resolution)
            value = coefficients[probe].astype(np.float64)
            if with_gradients:
                offset = _transform(world_from_grid_linear, step_base - 0.5 * index)  # world metres
                corner_gradients = gradients[probe]
                for axis in range(3):
                    value += offset[:, axis, None, None] * corner_gradients[:, axis]
            result += weight[:, None, None] * value
        return result

    def _interpolate(self, field, grid):
        """Trilinear interpolation of per-probe scalars ``field`` (F, nx, ny, nz) at grid (N, 3): (F, N)."""
        flat = field.reshape(len(field), -1)
        result = np.zeros((len(field), len(grid)))
        for index, weight in self._corners(grid):
            result += weight * flat[:, np.ravel_multi_index(index.T, self.resolution)]
        return result

    # Comparison ------------------------------------------------------------------------------------

    def differences(self, other, rtol=0.0, atol=0.0):
        """Names of the fields that differ from ``other``'s; float arrays compare with |a - b| <= atol + rtol |b|."""
        def close(a, b):
            if a is None or b is None:
                return a is None and b is None
            return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol))

        found = [name for name in ("resolution", "lmax", "settings", "metadata")
                 if getattr(self, name) != getattr(other, name)]
        found += [name for name in ("world_from_grid", "coefficients", "gradients", "backface_fraction", "noise",
                                    "lamp_visibility") if not close(getattr(self, name), getattr(other, name))]
        if not np.array_equal(self.probe_state, other.probe_state):
            found.append("probe_state")
        if _lamp_dicts(self.lamps) != _lamp_dicts(other.lamps):
            found.append("lamps")
        return found

    def allclose(self, other, rtol=1e-6, atol=0.0, ignore=("metadata",)):
        """True when every field but those in ``ignore`` matches (rtol = atol = 0: bit for bit)."""
        return not [name for name in self.differences(other, rtol, atol) if name not in ignore]

    def __eq__(self, other):
        if not isinstance(other, ProbeVolume):
            return NotImplemented
        return not self.differences(other)

    __hash__ = None

    # Files -----------------------------------------------------------------------------------------

    def to_bytes(self):
        """The volume as an OpenEXR file (docs/file-format.md), bytes."""
        nx, ny, nz = self.resolution
        header = {
            "compression": OpenEXR.NO_COMPRESSION,
            "type": OpenEXR.scanlineimage,
            "shProbesFormat": FORMAT_NAME,
            "shProbesVersion": FORMAT_VERSION,
            "shProbesResolution": np.array(self.resolution, dtype=np.int32),
            "shProbesLmax": self.lmax,
            # Imath's M44d multiplies row vectors: store the transpose so Imath readers get p * M.
            "shProbesWorldFromGrid": np.ascontiguousarray(self.world_from_grid.T),
            "shProbesGradients": int(self.gradients is not None),
            "shProbesLampCount": len(self.lamps),
            "shProbesLamps": _json_text(_lamp_dicts(self.lamps)),
            "shProbesSettings": _json_text(self.settings),
            "shProbesMetadata": _json_text(self.metadata),
        }
        per_probe = self._per_probe_fields()
        channels = {
            name: np.ascontiguousarray(
                per_probe[field][(Ellipsis,) + index].astype(np.float32).transpose(2, 1, 0).reshape(nz * ny, nx)
            )
            for name, field, index in _channel_layout(self.lmax, self.gradients is not None, len(self.lamps))
        }
        stream = io.BytesIO()
        OpenEXR.File(header, channels).write(stream)
        return stream.getvalue()

    def save(self, path):
        """Write the volume to ``path`` atomically (see write_atomic); OS errors raise ProbeFileError."""
        write_atomic(path, self.to_bytes())

    @classmethod
    def load(cls, path):
        """Read a volume file; any problem with it raises ProbeFileError naming the file."""
        name = os.fspath(path)
        try:
            size = os.path.getsize(name)
            if size > MAX_FILE_BYTES:
                raise ProbeFileError(f"{name}: file of {size} bytes exceeds the {MAX_FILE_BYTES}-byte limit")
            with open(name, "rb") as stream:
                data = stream.read()
        except OSError as error:
            raise ProbeFileError(f"{name}: cannot read: {error.strerror or error}") from error
        return cls.from_bytes(data, name)

    @classmethod
    def from_bytes(cls, data, name="<bytes>"):
        """Parse the bytes of a volume file; ``name`` appears in every ProbeFileError message."""
        return _read_volume(bytes(data), str(name))

    def _per_probe_fields(self):
        """The stored arrays with the probe axes first, as views, keyed by field name."""
        fields = {
            "coefficients": self.coefficients,
            "backface_fraction": self.backface_fraction,
            "noise": self.noise,
            "probe_state": self.probe_state,
            "lamp_visibility": np.moveaxis(self.lamp_visibility, 0, -1),
        }
        if self.gradients is not None:
            fields["gradients"] = self.gradients
        return fields


# Constructor checks --------------------------------------------------------------------------------


def checked_grid_resolution(resolution):
    """``resolution`` as a tuple of three ints >= 1 (a probe grid); ValueError otherwise."""
    try:
        values = tuple(resolution)
        valid = len(values) == 3 and not any(isinstance(n, bool) or int(n) != n or n < 1 for n in values)
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"resolution must be three integers >= 1, got {resolution!r}")
    return tuple(int(n) for n in values)


def _affine_pair(world_from_grid):
    matrix = finite_array("world_from_grid", world_from_grid)
    if matrix.shape != (4, 4):
        raise ValueError(f"world_from_grid must have shape (4, 4), got {matrix.shape}")
    if not np.array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"world_from_grid must be affine (last row 0 0 0 1), got last row {matrix[3]}")
    if np.linalg.cond(matrix[:3, :3]) > 1e12:
        raise ValueError("world_from_grid is singular: the volume has zero scale along some axis")
    inverse = np.eye(4)
    inverse[:3, :3] = np.linalg.inv(matrix[:3, :3])
    inverse[:3, 3] = -inverse[:3, :3] @ matrix[:3, 3]
    return matrix.copy(), inverse


def _float32_field(name, value, shape):
    with np.errstate(over="ignore"):
        array = np.ascontiguousarray(value, dtype=np.float32)
    if array.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or Inf values (or values too large for float32)")
    return array


def _fraction_field(name, value, shape, default):
    array = _float32_field(name, np.full(shape, default) if value is None else value, shape)
    if np.any((array < 0.0) | (array > 1.0)):
        raise ValueError(f"{name} must lie in [0, 1]")
    return array


def _probe_state(value, shape):
    if value is None:
        return np.zeros(shape, dtype=np.uint8)
    array = np.asarray(value)
    if array.shape != tuple(shape):
        raise ValueError(f"probe_state must have shape {tuple(shape)}, got {array.shape}")
    if not (np.issubdtype(array.dtype, np.number) and np.all(np.isin(array, list(PROBE_STATES)))):
        states = ", ".join(f"{code} ({name})" for code, name in PROBE_STATES.items())
        raise ValueError(f"probe_state must hold the integers {states}")
    return np.ascontiguousarray(array, dtype=np.uint8)


def _json_object(name, value):
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a dict, got {type(value).__name__}")
    try:
        return json.loads(_json_text(dict(value)))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be JSON-serialisable without NaN or Inf: {error}") from None


def _json_text(value):
    return json.dumps(value, allow_nan=False, ensure_ascii=True, separators=(",", ":"), default=_numpy_to_python)


def _numpy_to_python(value):
    """Lets metadata hold numpy scalars and arrays (timings, counts), stored as plain JSON numbers and lists."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _lamp_dicts(lamps):
    return [json.loads(_json_text(lamp.to_dict())) for lamp in lamps]


def _transform(linear, vectors):
    """linear (3, 3) applied to vectors (..., 3) as elementwise products summed in a fixed order, so each
    result is bit-identical whatever the batch size (a BLAS product may round differently)."""
    return vectors[..., :1] * linear[:, 0] + vectors[..., 1:2] * linear[:, 1] + vectors[..., 2:] * linear[:, 2]


def _points(name, points):
    array = finite_array(name, points)
    if array.ndim < 1 or array.shape[-1] != 3:
        raise ValueError(f"{name} must have a last axis of length 3, got shape {array.shape}")
    return array


# File layout ---------------------------------------------------------------------------------------


def _channel_layout(lmax, has_gradients, lamp_count):
    """[(channel name, field, index into the field's per-probe trailing axes)], the one source of names."""
    count = sh.coeff_count(lmax)
    layout = [(f"sh.{k}.{color}", "coefficients", (k, c)) for k in range(count) for c, color in enumerate(_COLORS)]
    if has_gradients:
        layout += [
            (f"dsh_d{axis}.{k}.{color}", "gradients", (a, k, c))
            for a, axis in enumerate(_AXES)
            for k in range(count)
            for c, color in enumerate(_COLORS)
        ]
    layout += [
        ("probe.backface", "backface_fraction", ()),
        ("probe.noise", "noise", ()),
        ("probe.state", "probe_state", ()),
    ]
    layout += [(f"lamp.{n}.visibility", "lamp_visibility", (n,)) for n in range(lamp_count)]
    return layout


_MAGIC = b"\x76\x2f\x31\x01"
_LONG_NAMES_FLAG = 0x400
_PIXEL_TYPE_FLOAT = 2
_FIXED_ATTRIBUTE_FORMATS = {
    "int": "<i", "float": "<f", "double": "<d", "v2i": "<2i", "v2f": "<2f", "v2d": "<2d", "v3i": "<3i",
    "v3f": "<3f", "v3d": "<3d", "m33f": "<9f", "m33d": "<9d", "m44f": "<16f", "m44d": "<16d", "box2i": "<4i",
    "box2f": "<4f", "compression": "<B", "lineOrder": "<B", "envmap": "<B", "rational": "<iI",
    "timecode": "<2I", "keycode": "<7i", "chromaticities": "<8f",
}
_STANDARD_ATTRIBUTE_TYPES = {
    "channels": "chlist", "compression": "compression", "dataWindow": "box2i", "displayWindow": "box2i",
    "lineOrder": "lineOrder", "pixelAspectRatio": "float", "screenWindowCenter": "v2f",
    "screenWindowWidth": "float", "type": "string",
}
_OUR_ATTRIBUTE_TYPES = {
    "shProbesFormat": "string", "shProbesVersion": "int", "shProbesResolution": "v3i", "shProbesLmax": "int",
    "shProbesWorldFromGrid": "m44d", "shProbesGradients": "int", "shProbesLampCount": "int",
    "shProbesLamps": "string", "shProbesSettings": "string", "shProbesMetadata": "string",
}
_KNOWN_ATTRIBUTE_TYPES = {**_STANDARD_ATTRIBUTE_TYPES, **_OUR_ATTRIBUTE_TYPES}
# Names OpenEXR reads as structure (tiling, multi-part, deep data): a scanline probe file never has them.
_FORBIDDEN_ATTRIBUTES = {"tiles", "chunkCount", "name", "version", "maxSamplesPerPixel", "view", "multiView"}


class _Failure(Exception):
    """Internal: a problem found while reading, turned into ProbeFileError with the file name."""


def _read_volume(data, name):
    try:
        return _parse_volume(data)
    except _Failure as failure:
        raise ProbeFileError(f"{name}: {failure}") from None


def _parse_volume(data):
    attributes, header_end = _parse_header(data)
    version = _attribute(attributes, "shProbesVersion", required=False)
    if _attribute(attributes, "shProbesFormat", required=False) != FORMAT_NAME or version is None:
        raise _Failure("not a sh_probes volume file (no shProbesFormat/shProbesVersion header)")
    if version > FORMAT_VERSION or version < 1:
        raise _Failure(
            f"unsupported format version {version} (this add-on reads versions 1 to {FORMAT_VERSION}; "
            "a newer sh_probes wrote it)" if version > FORMAT_VERSION else f"invalid format version {version}"
        )
    for attribute in _KNOWN_ATTRIBUTE_TYPES:
        _attribute(attributes, attribute, required=attribute != "type")
    resolution, lmax, has_gradients, lamp_count = _declared_dimensions(attributes)
    nx, ny, nz = resolution
    width, height = nx, ny * nz
    _check_image_attributes(attributes, width, height)

    layout = _channel_layout(lmax, has_gradients, lamp_count)
    declared = [channel for channel, _ in attributes["channels"][1]]
    expected = sorted(channel for channel, _, _ in layout)
    if declared != expected:
        missing = sorted(set(expected) - set(declared))
        extra = sorted(set(declared) - set(expected))
        if not missing and not extra:
            raise _Failure("channel list is not sorted or has duplicates")
        problems = ([f"missing channels {_few(missing)}"] if missing else []) + (
            [f"unexpected channels {_few(extra)}"] if extra else [])
        raise _Failure(" and ".join(problems) + f" for lmax {lmax}, gradients {bool(has_gradients)}, "
                       f"{lamp_count} lamps")
    for channel, (pixel_type, x_sampling, y_sampling) in attributes["channels"][1]:
        if pixel_type != _PIXEL_TYPE_FLOAT or (x_sampling, y_sampling) != (1, 1):
            raise _Failure(f"channel {channel} must be unsampled 32-bit float")
    _check_scanlines(data, header_end, width, height, len(layout))

    lamp_dicts = _json_attribute(attributes, "shProbesLamps", list)
    if len(lamp_dicts) != lamp_count:
        raise _Failure(f"header declares {lamp_count} lamps but describes {len(lamp_dicts)}")
    settings = _json_attribute(attributes, "shProbesSettings", dict)
    metadata = _json_attribute(attributes, "shProbesMetadata", dict)
    lamps = _lamps_from_dicts(lamp_dicts)

    planes = _decode_pixels(data, width, height)
    count = sh.coeff_count(lmax)
    arrays = {
        "coefficients": np.empty(resolution + (count, 3), dtype=np.float32),
        "backface_fraction": np.empty(resolution, dtype=np.float32),
        "noise": np.empty(resolution, dtype=np.float32),
        "probe_state": np.empty(resolution, dtype=np.float32),
        "lamp_visibility": np.empty((lamp_count,) + resolution, dtype=np.float32),
    }
    if has_gradients:
        arrays["gradients"] = np.empty(resolution + (3, count, 3), dtype=np.float32)
    per_probe = dict(arrays, lamp_visibility=np.moveaxis(arrays["lamp_visibility"], 0, -1))
    for channel, field, index in layout:
        per_probe[field][(Ellipsis,) + index] = planes.pop(channel).reshape(nz, ny, nx).transpose(2, 1, 0)
    world_from_grid = np.asarray(attributes["shProbesWorldFromGrid"][1], dtype=np.float64).reshape(4, 4).T
    try:
        return ProbeVolume(resolution, world_from_grid, lmax, lamps=lamps, settings=settings, metadata=metadata,
                           **arrays)
    except ValueError as error:
        raise _Failure(str(error)) from None


def _few(names):
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _parse_header(data):
    """Attributes {name: (type, value)} and the offset just past the header; strict, bounded, no OpenEXR."""
    if len(data) < 8 and _MAGIC.startswith(data[:4]):
        raise _Failure("file is empty or truncated")
    if data[:4] != _MAGIC:
        raise _Failure("not an OpenEXR file (bad magic number)")
    version_field = struct.unpack_from("<I", data, 4)[0]
    if version_field & 0xFF != 2:
        raise _Failure(f"unsupported OpenEXR version {version_field & 0xFF}")
    if version_field & ~0xFF & ~_LONG_NAMES_FLAG:
        raise _Failure("tiled, deep or multi-part OpenEXR files are not probe volumes")
    name_limit = 255 if version_field & _LONG_NAMES_FLAG else 31
    limit = min(len(data), MAX_HEADER_BYTES)
    overrun = "header is truncated" if limit == len(data) else f"header exceeds the {MAX_HEADER_BYTES}-byte limit"
    position, attributes = 8, {}
    while True:
        if position >= limit:
            raise _Failure(overrun)
        if data[position] == 0:
            return attributes, position + 1
        attribute, position = _read_name(data, position, limit, name_limit, "attribute name")
        kind, position = _read_name(data, position, limit, name_limit, f"type of attribute {attribute}")
        if position + 4 > limit:
            raise _Failure(overrun)
        size = struct.unpack_from("<i", data, position)[0]
        position += 4
        if size < 0:
            raise _Failure(f"attribute {attribute} has a negative size")
        if position + size > limit:
            raise _Failure(overrun)
        raw = data[position:position + size]
        position += size
        if attribute in attributes:
            raise _Failure(f"attribute {attribute} appears twice")
        if attribute in _FORBIDDEN_ATTRIBUTES:
            raise _Failure(f"unexpected structural attribute {attribute}")
        attributes[attribute] = (kind, _decode_attribute(attribute, kind, raw, name_limit))


def _read_name(data, position, limit, name_limit, what):
    end = data.find(b"\0", position, min(limit, position + name_limit + 1))
    if end <= position:
        raise _Failure(f"{what} is empty, too long or truncated")
    try:
        return data[position:end].decode("ascii"), end + 1
    except UnicodeDecodeError:
        raise _Failure(f"{what} is not ASCII") from None


def _decode_attribute(attribute, kind, raw, name_limit):
    if kind in _FIXED_ATTRIBUTE_FORMATS:
        layout = _FIXED_ATTRIBUTE_FORMATS[kind]
        if len(raw) != struct.calcsize(layout):
            raise _Failure(f"attribute {attribute} of type {kind} has size {len(raw)}")
        values = struct.unpack(layout, raw)
        return values[0] if len(values) == 1 else values
    if kind == "string":
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _Failure(f"attribute {attribute} is not valid UTF-8") from None
    if kind == "chlist":
        return _decode_channel_list(raw, name_limit)
    raise _Failure(f"attribute {attribute} has unsupported type {kind}")


def _decode_channel_list(raw, name_limit):
    """[(name, (pixel type, x sampling, y sampling))] from a chlist attribute, which must end exactly."""
    channels, position = [], 0
    while True:
        if position >= len(raw):
            raise _Failure("channel list is truncated")
        if raw[position] == 0:
            if position + 1 != len(raw):
                raise _Failure("channel list has trailing bytes")
            return channels
        channel, position = _read_name(raw, position, len(raw), name_limit, "channel name")
        if position + 16 > len(raw):
            raise _Failure("channel list is truncated")
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iIii", raw, position)
        position += 16
        channels.append((channel, (pixel_type, x_sampling, y_sampling)))


def _attribute(attributes, attribute, required=True):
    """Value of a header attribute, checking its type; None when absent and not required."""
    expected = _KNOWN_ATTRIBUTE_TYPES[attribute]
    if attribute not in attributes:
        if required:
            raise _Failure(f"header attribute {attribute} is missing")
        return None
    kind, value = attributes[attribute]
    if kind != expected:
        raise _Failure(f"header attribute {attribute} has type {kind}, expected {expected}")
    return value


def _declared_dimensions(attributes):
    """Resolution, lmax, gradients flag and lamp count from the header, each checked against its cap."""
    resolution = tuple(_attribute(attributes, "shProbesResolution"))
    if any(not 1 <= n <= MAX_AXIS for n in resolution) or math.prod(resolution) > MAX_PROBES:
        raise _Failure(f"absurd resolution {resolution} (limits: 1 to {MAX_AXIS} per axis, {MAX_PROBES} probes)")
    lmax = _attribute(attributes, "shProbesLmax")
    if not 0 <= lmax <= MAX_LMAX:
        raise _Failure(f"SH order {lmax} outside 0 to {MAX_LMAX}")
    has_gradients = _attribute(attributes, "shProbesGradients")
    if has_gradients not in (0, 1):
        raise _Failure(f"shProbesGradients must be 0 or 1, got {has_gradients}")
    lamp_count = _attribute(attributes, "shProbesLampCount")
    if not 0 <= lamp_count <= MAX_LAMPS:
        raise _Failure(f"lamp count {lamp_count} outside 0 to {MAX_LAMPS}")
    return resolution, lmax, has_gradients, lamp_count


def _check_image_attributes(attributes, width, height):
    """The standard attributes hold what this format writes, so OpenEXR never sees a header it rejects."""
    window = (0, 0, width - 1, height - 1)
    if _attribute(attributes, "dataWindow") != window:
        raise _Failure(f"data window {_attribute(attributes, 'dataWindow')} disagrees with the resolution "
                       f"(expected {window})")
    if _attribute(attributes, "displayWindow") != window:
        raise _Failure("display window differs from the data window")
    if _attribute(attributes, "compression") != 0:
        raise _Failure("compressed files are not supported (sh_probes writes uncompressed scanlines)")
    if _attribute(attributes, "lineOrder") != 0:
        raise _Failure("line order must be increasing y")
    aspect = _attribute(attributes, "pixelAspectRatio")
    if not (math.isfinite(aspect) and 1e-6 <= aspect <= 1e6):
        raise _Failure(f"invalid pixel aspect ratio {aspect}")
    screen_width = _attribute(attributes, "screenWindowWidth")
    if not (math.isfinite(screen_width) and screen_width >= 0.0):
        raise _Failure(f"invalid screen window width {screen_width}")
    if not all(math.isfinite(value) for value in _attribute(attributes, "screenWindowCenter")):
        raise _Failure("invalid screen window centre")
    storage = _attribute(attributes, "type", required=False)
    if storage not in (None, "scanlineimage"):
        raise _Failure(f"image type {storage!r} is not a scanline image")


def _check_scanlines(data, header_end, width, height, channel_count):
    """Offset table and every scanline's leader must be exactly those of an uncompressed image."""
    row_bytes = width * channel_count * 4
    payload = height * (8 + 8 + row_bytes)
    if payload > MAX_PAYLOAD_BYTES:
        raise _Failure(f"pixel data of {payload} bytes exceeds the {MAX_PAYLOAD_BYTES}-byte limit")
    expected_size = header_end + payload
    if len(data) < expected_size:
        raise _Failure(f"file is truncated ({len(data)} bytes, the header implies {expected_size})")
    if len(data) > expected_size:
        raise _Failure(f"file has {len(data) - expected_size} unexpected bytes after the pixel data")
    table_end = header_end + 8 * height
    offsets = np.frombuffer(data, dtype="<u8", count=height, offset=header_end)
    expected = table_end + np.arange(height, dtype=np.uint64) * np.uint64(8 + row_bytes)
    if not np.array_equal(offsets, expected):
        raise _Failure("scanline offset table is corrupt")
    leaders = np.ndarray((height, 2), dtype="<i4", buffer=data, offset=table_end, strides=(8 + row_bytes, 4))
    if not (np.array_equal(leaders[:, 0], np.arange(height)) and np.all(leaders[:, 1] == row_bytes)):
        raise _Failure("scanline headers are corrupt")


def _decode_pixels(data, width, height):
    """{channel: (height, width) float32} decoded by OpenEXR from bytes whose structure is already checked."""
    try:
        image = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        planes = {channel: value.pixels for channel, value in image.channels().items()}
    except Exception as error:  # the library's own errors; the structure was checked, so this is unexpected
        raise _Failure(f"OpenEXR could not decode the pixels: {error}") from None
    for channel, pixels in planes.items():
        if pixels.dtype != np.float32 or pixels.shape != (height, width):
            raise _Failure(f"channel {channel} decoded with shape {pixels.shape} and type {pixels.dtype}")
    return planes


def _json_attribute(attributes, attribute, kind):
    def refuse_constant(constant):
        raise ValueError(f"{constant} is not allowed")

    try:
        value = json.loads(_attribute(attributes, attribute), parse_constant=refuse_constant)
    except (ValueError, RecursionError) as error:
        raise _Failure(f"header attribute {attribute} is not valid JSON: {error}") from None
    if not isinstance(value, kind):
        raise _Failure(f"header attribute {attribute} must hold a JSON {'object' if kind is dict else 'array'}")
    return value


def _lamps_from_dicts(lamp_dicts):
    if not lamp_dicts:
        return []
    from .lamps import Lamp  # lazily: lamps.py is optional for volumes without on-the-fly lamps

    lamps = []
    for number, description in enumerate(lamp_dicts):
        if not isinstance(description, dict):
            raise _Failure(f"lamp {number} is not a JSON object")
        try:
            lamps.append(Lamp.from_dict(description))
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise _Failure(f"lamp {number} is invalid: {error}") from None
    return lamps
