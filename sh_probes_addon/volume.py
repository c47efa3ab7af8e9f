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
extrapolation far outside. A relocated probe (moved out of geometry before its capture) lights only the
side it was moved to: its blend weight is scaled by ``validity.side_factors`` and the weights renormalised.

The file format (OpenEXR, float32) is documented in docs/file-format.md and read and written by
``volume_file``; loading checks every byte of the structure itself before OpenEXR decodes anything, so
malformed files raise ProbeFileError and never reach the C++ library.
"""

import inspect
import json
import math
import os
import secrets
from collections.abc import Mapping

import numpy as np

from . import sh, validity, visibility_grid, volume_file
from .errors import ProbeFileError
from .sh.checks import band_limit, finite_array, unit_vectors

__all__ = [
    "ProbeVolume",
    "ProbeFileError",
    "local_from_grid",
    "write_atomic",
    "checked_grid_resolution",
    "query_slices",
]

# Bounds the float64 working set of sample() and irradiance(), whatever the number of points.
QUERY_BYTES = 32 << 20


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
    lamp_visibility   float32 (n_lamps, kx nx, ky ny, kz nz) in [0, 1], default 1: each on-the-fly lamp's
                      visibility on the grid of ``visibility_grid`` (the probes' own when the refinement is 1)
    visibility_refinement  (kx, ky, kz) ints in [1, visibility_grid.MAX_REFINEMENT], default (1, 1, 1)
    relocation        float32 (nx, ny, nz, 3) world move (metres) from each probe's grid position to where it
                      was captured, default 0 (not moved)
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
        visibility_refinement=(1, 1, 1),
        relocation=None,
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
        self.relocation = _float32_field("relocation", np.zeros(grid + (3,)) if relocation is None else relocation,
                                         grid + (3,))
        self.noise = _float32_field("noise", np.zeros(grid) if noise is None else noise, grid)
        if np.any(self.noise < 0.0):
            raise ValueError("noise must be >= 0")
        self.lamps = list(lamps)
        for number, lamp in enumerate(self.lamps):
            if not (callable(getattr(lamp, "direct_irradiance", None)) and callable(getattr(lamp, "to_dict", None))):
                raise ValueError(f"lamps[{number}] must provide direct_irradiance() and to_dict()")
        self.visibility_refinement = visibility_grid.checked_refinement(visibility_refinement)
        self.lamp_visibility = _fraction_field("lamp_visibility", lamp_visibility,
                                               (len(self.lamps),) + self.visibility_resolution, 1.0)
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

    @property
    def visibility_resolution(self):
        """Nodes (kx nx, ky ny, kz nz) of the lamps' visibility grid."""
        return visibility_grid.fine_resolution(self.resolution, self.visibility_refinement)

    def visibility_positions(self):
        """World positions of the visibility grid's nodes, (kx nx, ky ny, kz nz, 3) float64."""
        fine = np.moveaxis(np.indices(self.visibility_resolution, dtype=np.float64), 0, -1)
        grid = visibility_grid.grid_from_fine(fine, self.visibility_refinement)
        return grid @ self.world_from_grid[:3, :3].T + self.world_from_grid[:3, 3]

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
        its visibility, trilinearly interpolated on the visibility grid (a finer grid than the probes' read on
        the surface's open side, ``visibility_at``). Normals need not be unit length.
        """
        points = _points("points", points)
        normals = _normals_at(points, normals)
        flat_points, flat_normals = points.reshape(-1, 3), normals.reshape(-1, 3)
        result = np.empty((len(flat_points), 3))
        lamps = self.lamps if include_lamps else []
        for part in query_slices(len(flat_points), self.lmax):
            grid = self._grid(flat_points[part])
            result[part] = sh.irradiance(self._sample_grid(grid, use_gradients), flat_normals[part])
            if lamps:
                visibility = self._visibility_at_grid(grid, self._grid_directions(flat_normals[part]))
                for lamp, seen in zip(lamps, visibility):
                    lit = lamp.direct_irradiance(flat_points[part], flat_normals[part])
                    result[part] += seen[:, None] * np.asarray(lit, dtype=np.float64)
        return result.reshape(points.shape)

    def visibility_at(self, points, normals=None, open_side=None, lamp=None):
        """Each on-the-fly lamp's visibility (n_lamps, ...) float64 at world ``points`` (..., 3), trilinearly
        interpolated on the visibility grid and clamped to its outer nodes. With surface ``normals`` (..., 3)
        and ``open_side`` (default ``visibility_grid.reads_open_side`` of the refinement: a finer grid than
        the probes') the grid is read on the surface's open side (``visibility_grid.open_side_coordinates``),
        as ``irradiance`` reads it. ``lamp`` (an index into ``lamps``) reads that lamp's grid alone: (...)."""
        points = _points("points", points)
        flat = points.reshape(-1, 3)
        directions = None
        if normals is not None:
            directions = self._grid_directions(_normals_at(points, normals).reshape(-1, 3))
        if lamp is None:
            rows, lead = slice(None), (len(self.lamps),)
        else:
            lamp = range(len(self.lamps))[lamp]  # IndexError past the lamps; negative counts from the end
            rows, lead = slice(lamp, lamp + 1), ()
        visibility = self._visibility_at_grid(self._grid(flat), directions, open_side, rows)
        return visibility.reshape(lead + points.shape[:-1])

    def _visibility_at_grid(self, grid, directions=None, open_side=None, rows=slice(None)):
        """Visibility at probe grid coordinates ``grid``; ``directions`` the normals in grid coordinates;
        ``rows`` (a slice) the lamps read."""
        fine = visibility_grid.fine_from_grid(grid, self.visibility_refinement)
        if open_side is None:
            open_side = visibility_grid.reads_open_side(self.visibility_refinement)
        if directions is not None and open_side:
            fine = visibility_grid.open_side_coordinates(fine, directions * self.visibility_refinement)
        return visibility_grid.interpolate(self.lamp_visibility[rows], fine)

    def _grid_directions(self, vectors):
        """World directions (N, 3) in probe grid coordinates (no translation)."""
        return _transform(self.grid_from_world[:3, :3], vectors)

    def _grid(self, points):
        return _transform(self.grid_from_world[:3, :3], points) + self.grid_from_world[:3, 3]

    def _sample_grid(self, grid, use_gradients):
        result = np.zeros((len(grid), sh.coeff_count(self.lmax), 3))
        for _, weight, value in self.lattice_corner_values(grid, use_gradients):
            result += weight[:, None, None] * value
        return result

    @property
    def relocated(self):
        """Whether any probe was moved before its capture (then the blend weighs probes by side)."""
        return bool(np.any(self.relocation))

    def blended_plainly(self):
        """This volume with no probe's move kept: every corner weighed by its trilinear weight alone, as
        before relocated probes lit only their own side, and as the three.js export blends."""
        return self.replace(relocation=np.zeros_like(self.relocation))

    def corner_weights(self, grid):
        """The 8 corners of the blend at grid coordinates ``grid`` (n, 3): [(probe indices (n, 3), weight
        (n,))], the trilinear weights of ``visibility_grid.lattice_corners`` times each relocated probe's
        side factor (``validity.side_factors``), renormalised to sum to 1."""
        corners = list(visibility_grid.lattice_corners(grid, self.resolution))
        if not self.relocated:
            return corners
        covectors, offsets = validity.side_planes(self.relocation, self.world_from_grid)
        scaled = [(index, weight * validity.side_factors(grid, covectors[tuple(index.T)], offsets[tuple(index.T)]))
                  for index, weight in corners]
        total = sum(weight for _, weight in scaled)
        return [(index, weight / total) for index, weight in scaled]

    def lattice_corner_values(self, grid, use_gradients=True):
        """For each trilinear corner of the lattice around grid coordinates ``grid`` (n, 3): (its probe
        indices (n, 3), its weight (n,) from ``corner_weights``, its SH extrapolated to the point with its
        gradient (n, K, 3), float64). The weighted sum is what ``sample`` returns; a caller may weight the
        corners otherwise."""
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
        for index, weight in self.corner_weights(grid):
            probe = np.ravel_multi_index(index.T, self.resolution)
            value = coefficients[probe].astype(np.float64)
            if with_gradients:
                offset = _transform(world_from_grid_linear, step_base - 0.5 * index)  # world metres
                corner_gradients = gradients[probe]
                for axis in range(3):
                    value += offset[:, axis, None, None] * corner_gradients[:, axis]
            yield index, weight, value

    # Comparison ------------------------------------------------------------------------------------

    def differences(self, other, rtol=0.0, atol=0.0):
        """Names of the fields that differ from ``other``'s; float arrays compare with |a - b| <= atol + rtol |b|."""
        def close(a, b):
            if a is None or b is None:
                return a is None and b is None
            return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol))

        found = [name for name in ("resolution", "lmax", "settings", "metadata", "visibility_refinement")
                 if getattr(self, name) != getattr(other, name)]
        found += [name for name in ("world_from_grid", "coefficients", "gradients", "backface_fraction", "relocation",
                                    "noise", "lamp_visibility") if not close(getattr(self, name), getattr(other, name))]
        if not np.array_equal(self.probe_state, other.probe_state):
            found.append("probe_state")
        if volume_file.lamp_dicts(self.lamps) != volume_file.lamp_dicts(other.lamps):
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
        """The volume as an OpenEXR file (docs/file-format.md), bytes (``volume_file.to_bytes``)."""
        return volume_file.to_bytes(self)

    def save(self, path):
        """Write the volume to ``path`` atomically (see write_atomic); OS errors raise ProbeFileError."""
        write_atomic(path, self.to_bytes())

    @classmethod
    def load(cls, path):
        """Read a volume file; any problem with it raises ProbeFileError naming the file."""
        name = os.fspath(path)
        try:
            size = os.path.getsize(name)
            limit = volume_file.MAX_FILE_BYTES
            if size > limit:
                raise ProbeFileError(f"{name}: file of {size} bytes exceeds the {limit}-byte limit")
            with open(name, "rb") as stream:
                data = stream.read()
        except OSError as error:
            raise ProbeFileError(f"{name}: cannot read: {error.strerror or error}") from error
        return cls.from_bytes(data, name)

    @classmethod
    def from_bytes(cls, data, name="<bytes>"):
        """Parse the bytes of a volume file; ``name`` appears in every ProbeFileError message."""
        fields = volume_file.read_fields(bytes(data), str(name))
        try:
            return cls(**fields)
        except ValueError as error:
            raise ProbeFileError(f"{name}: {error}") from None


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
    if not (np.issubdtype(array.dtype, np.number) and np.all(np.isin(array, list(validity.PROBE_STATES)))):
        states = ", ".join(f"{code} ({name})" for code, name in validity.PROBE_STATES.items())
        raise ValueError(f"probe_state must hold the integers {states}")
    return np.ascontiguousarray(array, dtype=np.uint8)


def _json_object(name, value):
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a dict, got {type(value).__name__}")
    try:
        return json.loads(volume_file.json_text(dict(value)))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be JSON-serialisable without NaN or Inf: {error}") from None


def _transform(linear, vectors):
    """linear (3, 3) applied to vectors (..., 3) as elementwise products summed in a fixed order, so each
    result is bit-identical whatever the batch size (a BLAS product may round differently)."""
    return vectors[..., :1] * linear[:, 0] + vectors[..., 1:2] * linear[:, 1] + vectors[..., 2:] * linear[:, 2]


def _normals_at(points, normals):
    """Unit ``normals`` of the shape of ``points`` (..., 3)."""
    normals = unit_vectors("normals", normals)
    if normals.shape != points.shape:
        raise ValueError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
    return normals


def _points(name, points):
    array = finite_array(name, points)
    if array.ndim < 1 or array.shape[-1] != 3:
        raise ValueError(f"{name} must have a last axis of length 3, got shape {array.shape}")
    return array
