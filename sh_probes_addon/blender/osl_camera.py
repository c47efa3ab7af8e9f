"""The capture cameras: a Cycles custom (OSL) camera that renders every probe of a batch as a tile of
one image, and the built-in equirect panorama for the per-probe fallback.

The OSL source comes from one fixed template filled with numbers only (probe positions, tile sizes),
so no user text ever reaches the compiler. It is compiled here with Cycles' own compiler into
bytecode stored on the camera, which needs neither a text datablock nor the ``oslquery`` module
(without which the usual text-datablock route silently renders black). docs/capture.md describes
the layout; ``capture.square_to_sphere`` is the same mapping in numpy.
"""

import hashlib
import math
import os

import bpy
import numpy as np

from .. import capture
from ..errors import BakeError

CAPTURE_PATHS = ("TILED", "PANORAMA")
# Compute back ends whose Cycles kernels run OSL camera shaders.
OSL_CAMERA_BACKENDS = ("OPTIX",)

CAMERA_TEMPLATE = """\
// sh_probes capture camera, generated from a fixed template: numeric constants only.
// Tile t of a {width} x {height} image (tiles of {resolution} px, {columns} per row, row-major from
// the top left) is copy t / {probes} of probe t % {probes}; see sh_probes_addon/capture.py.

vector square_to_sphere(float su, float sv)
{{
    float au = fabs(su);
    float av = fabs(sv);
    float signed_distance = 1.0 - (au + av);
    float r = 1.0 - fabs(signed_distance);
    float phi = (r > 0.0) ? ((av - au) / r + 1.0) * M_PI_4 : M_PI_4;
    float z = (signed_distance >= 0.0) ? 1.0 - r * r : r * r - 1.0;
    float radial = r * sqrt(max(2.0 - r * r, 0.0));
    float x = (su >= 0.0) ? cos(phi) * radial : -cos(phi) * radial;
    float y = (sv >= 0.0) ? sin(phi) * radial : -sin(phi) * radial;
    return vector(x, y, z);
}}

shader sh_probes_capture(
    output point position = point(0, 0, 0),
    output vector direction = vector(0, 0, 1),
    output color throughput = color(0))
{{
    float origins[{origin_count}] = {{{origins}}};
    point raster = camera_shader_raster_position();
    float from_left = raster[0] * {width}.0;
    float from_top = (1.0 - raster[1]) * {height}.0;
    // Clamped: a sample on the image's right or bottom edge can round to one tile past it, and a
    // ray that returned no throughput there would read as a black (untraced) pixel.
    int column = clamp((int)floor(from_left / {resolution}.0), 0, {columns} - 1);
    int row = clamp((int)floor(from_top / {resolution}.0), 0, {rows} - 1);
    int tile = row * {columns} + column;
    if (tile < {tiles}) {{
        int probe = tile % {probes};
        float su = clamp(2.0 * (from_left - column * {resolution}) / {resolution}.0 - 1.0, -1.0, 1.0);
        float sv = clamp(1.0 - 2.0 * (from_top - row * {resolution}) / {resolution}.0, -1.0, 1.0);
        vector w = square_to_sphere(su, sv);
        // The camera object sits at the world origin unrotated; Cycles' camera space flips z.
        direction = vector(w[0], w[1], -w[2]);
        position = point(origins[3 * probe], origins[3 * probe + 1], -origins[3 * probe + 2]);
        throughput = color(1);
    }}
}}
"""


def capture_source(positions, resolution, copies=capture.COPIES):
    """OSL source of the tiled camera for probes at world ``positions`` (n, 3): numbers only."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) < 1:
        raise ValueError(f"positions must be (n, 3) with n >= 1, got shape {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions contain NaN or Inf")
    resolution = int(resolution)
    probes = len(positions)
    tiles = probes * int(copies)
    columns, rows = capture.tile_grid(tiles)
    width, height = capture.image_size(tiles, resolution)
    return CAMERA_TEMPLATE.format(
        width=width,
        height=height,
        resolution=resolution,
        columns=columns,
        rows=rows,
        probes=probes,
        tiles=tiles,
        origin_count=3 * probes,
        origins=osl_floats(positions),
    )


def osl_floats(values):
    """``values`` (any shape) as the items of an OSL float array literal: numbers only, 9 significant
    digits (enough to round-trip the float32 OSL computes in)."""
    return ", ".join(f"{value:.9g}" for value in np.asarray(values, dtype=np.float64).ravel())


def compile_source(source, directory):
    """Compile OSL ``source`` with Cycles' compiler in ``directory``; return the bytecode text.
    Raises BakeError when this Blender has no OSL or the compiler refuses the source."""
    try:
        import _cycles  # Blender's own module, absent from a build without Cycles: the error below says so
    except ImportError as error:
        raise BakeError("Cycles is not available in this Blender, so the capture camera cannot compile") from error
    if not hasattr(_cycles, "osl_compile"):
        raise BakeError("this Blender's Cycles was built without OSL, so the capture camera cannot compile")
    source_path = os.path.join(directory, "capture.osl")
    bytecode_path = os.path.join(directory, "capture.oso")
    with open(source_path, "w", encoding="ascii") as handle:
        handle.write(source)
    if not _cycles.osl_compile(source_path, bytecode_path) or not os.path.isfile(bytecode_path):
        raise BakeError("the OSL capture camera failed to compile (see the console for the compiler's message)")
    with open(bytecode_path, encoding="utf-8") as handle:  # its options line names the (user's) paths
        return handle.read()


def configure_custom(camera_data, bytecode):
    """Turn ``camera_data`` into the custom camera running ``bytecode`` (as compiled by compile_source)."""
    camera_data.type = 'CUSTOM'
    camera_data.custom_mode = 'INTERNAL'
    camera_data.custom_bytecode = bytecode
    camera_data.custom_bytecode_hash = hashlib.md5(bytecode.encode("utf-8"), usedforsecurity=False).hexdigest()
    _open_clipping(camera_data)


def configure_panorama(camera_data):
    """Turn ``camera_data`` into a full-sphere equirect panorama (Blender's layout; see sh.equirect_directions)."""
    camera_data.type = 'PANO'
    camera_data.panorama_type = 'EQUIRECTANGULAR'
    camera_data.latitude_min, camera_data.latitude_max = -math.pi / 2.0, math.pi / 2.0
    camera_data.longitude_min, camera_data.longitude_max = -math.pi, math.pi
    _open_clipping(camera_data)


# Rotation that points a Blender camera along +X with +Z up (camera looks along its local -Z).
PANORAMA_ROTATION = (math.pi / 2.0, 0.0, -math.pi / 2.0)

# Cycles starts camera rays at clip_start and ends them at clip_end: a probe must see everything.
CLIP_START = 1e-6
CLIP_END = 1e12


def _open_clipping(camera_data):
    camera_data.clip_start = CLIP_START
    camera_data.clip_end = CLIP_END


def device_backend(scene):
    """'CPU' or the compute back end ('OPTIX', 'CUDA', 'HIP', 'METAL', 'ONEAPI') the scene renders on."""
    if scene.cycles.device != 'GPU':
        return 'CPU'
    addon = bpy.context.preferences.addons.get("cycles")
    backend = getattr(addon.preferences, "compute_device_type", 'NONE') if addon else 'NONE'
    return 'CPU' if backend in ('NONE', '') else backend


def choose_capture_path(scene, requested=None):
    """'TILED' where Cycles runs OSL cameras (CPU, OptiX), else 'PANORAMA'; ``requested`` forces one."""
    if requested is not None:
        if requested not in CAPTURE_PATHS:
            raise BakeError(f"capture path must be one of {', '.join(CAPTURE_PATHS)}, got {requested!r}")
        return requested
    backend = device_backend(scene)
    return 'TILED' if backend == 'CPU' or backend in OSL_CAMERA_BACKENDS else 'PANORAMA'
