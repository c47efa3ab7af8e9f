"""Capture maths, bpy-free: the equal-area tile mapping, image layout, render-batch size and seeds,
projection, the per-probe noise estimate and the geometry pass's decoding. docs/capture.md explains
every choice here; partition.py owns the render batches and their split into parts between machines.

A probe's capture is a tile of R x R pixels, rows top to bottom. Pixel (row a, column b) covers
u in [2b/R - 1, 2(b+1)/R - 1] (rightwards) and v in [1 - 2(a+1)/R, 1 - 2a/R] (upwards) of the square
[-1, 1]^2, which the octahedral equal-area map (Clarberg 2008) takes onto the sphere: +Z at the tile
centre, -Z at its four corners, the equator on the diamond |u| + |v| = 1. Every pixel subtends
exactly 4 pi / R^2 steradians, so a pixel's value (Cycles averages uniform positions inside the pixel
with a one-pixel box filter) is the mean radiance over its solid angle.

A render batch's image holds ``COPIES`` tiles per probe: copy c of probe t is tile c * n + t, tiles
laid out row-major on a near-square grid. The copies see the same directions with independent
samples; their mean is the radiance and their difference the noise estimate.
"""

import functools
import math

import numpy as np

from .sh import coeff_count, evaluate
from .sh.checks import band_limit, finite_array, unit_vectors

__all__ = [
    "COPIES",
    "GEOMETRY_SAMPLES",
    "MAX_PROBES_PER_RENDER",
    "BYTES_PER_CAPTURE_PIXEL",
    "GAUSS_ORDER",
    "LUMINANCE",
    "checked_capture_resolution",
    "square_to_sphere",
    "sphere_to_square",
    "tile_coordinates",
    "tile_directions",
    "pixel_solid_angle",
    "pixel_basis",
    "panorama_basis",
    "tile_grid",
    "image_size",
    "split_tiles",
    "project",
    "probes_per_render",
    "COST_LIMIT_RAYS",
    "COST_LIMIT_MB",
    "bake_cost",
    "cost_warning",
    "render_seed",
    "grid_indices",
    "grid_positions",
    "smallest_cell_size",
    "noise_estimate",
    "Survey",
    "survey_traced",
    "decode_survey",
    "radiance_light_paths",
    "lamp_capture_bounces",
]

COPIES = 2  # tiles per probe in a render: the noise estimate compares them
GEOMETRY_SAMPLES = 2  # samples per copy in the geometry pass: COPIES * 2 rays per direction
MAX_PROBES_PER_RENDER = 4096  # keeps images under ~2900 px a side and gives progress at least per 4096 probes
BYTES_PER_CAPTURE_PIXEL = 256  # Cycles buffers, Blender's render result, EXR write and read, float64 tiles
GAUSS_ORDER = 4  # Gauss-Legendre points per pixel axis when integrating the basis over a pixel
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709, Blender's default scene-linear primaries


# Tile mapping ------------------------------------------------------------------------------------


def square_to_sphere(u, v):
    """Octahedral equal-area map (Clarberg 2008) of square points u, v in [-1, 1] to unit vectors (..., 3).

    With r = 1 - |1 - |u| - |v||, the point lands at height z = +-(1 - r^2) (+ inside the diamond
    |u| + |v| < 1) and azimuth phi = pi/4 ((|v| - |u|) / r + 1) in the quadrant of (sign u, sign v).
    Area on the square times pi is solid angle. blender/osl_camera.py has the same formula in OSL.
    """
    u = finite_array("u", u)
    v = finite_array("v", v)
    if np.any(np.abs(u) > 1.0) or np.any(np.abs(v) > 1.0):
        raise ValueError("u and v must lie in [-1, 1]")
    abs_u, abs_v = np.abs(u), np.abs(v)
    signed_distance = 1.0 - (abs_u + abs_v)
    r = 1.0 - np.abs(signed_distance)
    safe_r = np.where(r > 0.0, r, 1.0)
    phi = np.where(r > 0.0, (abs_v - abs_u) / safe_r + 1.0, 1.0) * (np.pi / 4.0)
    z = np.where(signed_distance >= 0.0, 1.0, -1.0) * (1.0 - r * r)
    radial = r * np.sqrt(2.0 - r * r)
    x = np.where(u >= 0.0, 1.0, -1.0) * np.cos(phi) * radial
    y = np.where(v >= 0.0, 1.0, -1.0) * np.sin(phi) * radial
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def sphere_to_square(directions):
    """Inverse of ``square_to_sphere``: unit vectors (..., 3) (normalised here) to (u, v), each (...).

    r = sqrt(1 - |z|) is computed as sqrt(x^2 + y^2) / sqrt(1 + |z|), exact near the poles.
    """
    d = unit_vectors("directions", directions)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    r = np.hypot(x, y) / np.sqrt(1.0 + np.abs(z))
    t = np.arctan2(np.abs(y), np.abs(x)) * (4.0 / np.pi) - 1.0  # (|v| - |u|) / r, in [-1, 1]
    diamond = np.where(z >= 0.0, r, 2.0 - r)  # |u| + |v|
    abs_u = 0.5 * (diamond - t * r)
    abs_v = 0.5 * (diamond + t * r)
    return np.where(x >= 0.0, abs_u, -abs_u), np.where(y >= 0.0, abs_v, -abs_v)


def tile_coordinates(resolution):
    """Pixel-centre square coordinates (u, v), each (R, R) indexed [row, column], rows top to bottom."""
    resolution = checked_capture_resolution(resolution)
    centres = (2.0 * np.arange(resolution) + 1.0) / resolution - 1.0
    u, v = np.meshgrid(centres, -centres)
    return u, v


def tile_directions(resolution):
    """Pixel-centre directions (R*R, 3) of a tile, row-major with rows top to bottom."""
    u, v = tile_coordinates(resolution)
    return square_to_sphere(u, v).reshape(-1, 3)


def pixel_solid_angle(resolution):
    """Solid angle of every tile pixel, 4 pi / R^2 steradians."""
    return 4.0 * np.pi / checked_capture_resolution(resolution) ** 2


def _gauss_nodes():
    """Gauss-Legendre nodes and weights on [0, 1] (GAUSS_ORDER of them; the weights sum to 1)."""
    nodes, weights = np.polynomial.legendre.leggauss(GAUSS_ORDER)
    return 0.5 * (nodes + 1.0), 0.5 * weights


@functools.lru_cache(maxsize=16)
def _pixel_basis(resolution, lmax):
    # Each pixel is cut into four triangles by its diagonals: for even R the diamond's kink runs along a
    # pixel diagonal, so every triangle is smooth and Gauss-Legendre converges fast. A triangle
    # (centre, corner_i, corner_i+1) is the square (s, t) collapsed at s = 0, with Jacobian s.
    offsets, weights = _gauss_nodes()
    s, t = np.meshgrid(offsets, offsets, indexing="ij")
    node_weight = (weights[:, None] * weights[None, :] * s).ravel()  # sums to 1/2 per triangle
    s, t = s.ravel(), t.ravel()
    side = 2.0 / resolution
    corners = np.array([[0.0, 0.0], [side, 0.0], [side, -side], [0.0, -side]])  # from the top left, clockwise
    centre = np.array([side / 2.0, -side / 2.0])
    triangle_nodes = np.concatenate([
        centre + s[:, None] * (corners[i] - centre) + (s * t)[:, None] * (corners[(i + 1) % 4] - corners[i])
        for i in range(4)
    ])  # (4 G^2, 2) offsets from the pixel's top-left corner
    # |det| of each triangle's edge vectors is side^2 / 2, and u, v area times pi is solid angle.
    weight = np.tile(node_weight, 4) * (side * side / 2.0) * np.pi
    basis = np.zeros((resolution * resolution, coeff_count(lmax)))
    left = -1.0 + side * np.arange(resolution)
    for row in range(resolution):  # one row of pixels at a time bounds the float64 working set
        u = left[:, None] + triangle_nodes[None, :, 0]
        v = (1.0 - side * row) + triangle_nodes[None, :, 1] + np.zeros_like(u)
        values = evaluate(square_to_sphere(np.clip(u, -1.0, 1.0), np.clip(v, -1.0, 1.0)), lmax)  # (R, N, K)
        basis[row * resolution : (row + 1) * resolution] = np.einsum("bnk,n->bk", values, weight)
    basis.flags.writeable = False
    return basis


def pixel_basis(resolution, lmax):
    """Integral of every basis function over every tile pixel, (R*R, K) float64, read-only and cached.

    Coefficients are then ``basis.T @ pixel_values``: the exact projection of the piecewise constant
    function the tile holds. Each pixel is integrated as four triangles (its diagonals), GAUSS_ORDER^2
    Gauss-Legendre nodes each; for even R the map is smooth on every triangle, so a constant tile
    projects to c_00 = sqrt(4 pi) L and the other coefficients vanish to rounding.
    """
    return _pixel_basis(checked_capture_resolution(resolution), band_limit("lmax", lmax))


@functools.lru_cache(maxsize=16)
def _panorama_basis(height, width, lmax):
    offsets, weights = _gauss_nodes()
    theta = np.pi * (np.arange(height)[:, None] + offsets[None, :]) / height  # (H, G)
    phi = np.pi * (1.0 - 2.0 * (np.arange(width)[:, None] + offsets[None, :]) / width)  # (W, G)
    node_weights = weights[:, None] * weights[None, :] * (np.pi / height) * (2.0 * np.pi / width)
    basis = np.zeros((height * width, coeff_count(lmax)))
    for row in range(height):
        sin_theta = np.sin(theta[row])[:, None, None]  # (G_theta, 1, 1)
        directions = np.stack(np.broadcast_arrays(
            sin_theta * np.cos(phi)[None], sin_theta * np.sin(phi)[None], np.cos(theta[row])[:, None, None]), axis=-1)
        values = evaluate(directions, lmax)  # (G_theta, W, G_phi, K)
        area = node_weights * np.sin(theta[row])[:, None]  # d omega = sin(theta) d theta d phi
        basis[row * width : (row + 1) * width] = np.einsum("twsk,ts->wk", values, area)
    basis.flags.writeable = False
    return basis


def panorama_basis(height, width, lmax):
    """Integral of every basis function over every pixel of Blender's equirect panorama (H, W), rows
    top to bottom, as ``sh.equirect_directions`` lays them out: (H*W, K) float64, read-only, cached.
    Cycles averages a pixel over its raster area, uniform in (theta, phi), which this treats as the
    pixel's radiance; a constant panorama projects exactly."""
    return _panorama_basis(int(height), int(width), band_limit("lmax", lmax))


# Image layout ------------------------------------------------------------------------------------


def tile_grid(tile_count):
    """(columns, rows) of the near-square grid holding ``tile_count`` tiles row-major."""
    if tile_count < 1:
        raise ValueError(f"tile_count must be >= 1, got {tile_count}")
    columns = math.isqrt(tile_count - 1) + 1
    return columns, -(-tile_count // columns)


def image_size(tile_count, resolution):
    """(width, height) in pixels of the image holding ``tile_count`` tiles of R x R."""
    columns, rows = tile_grid(tile_count)
    return columns * resolution, rows * resolution


def split_tiles(image, resolution, tile_count):
    """Cut a capture image (H, W, C), rows top to bottom, into tiles (tile_count, R*R, C), row-major pixels."""
    image = np.asarray(image)
    columns, rows = tile_grid(tile_count)
    if image.ndim != 3 or image.shape[:2] != (rows * resolution, columns * resolution):
        raise ValueError(
            f"image must be ({rows * resolution}, {columns * resolution}, C) for {tile_count} tiles of "
            f"{resolution} px, got shape {image.shape}"
        )
    blocks = image.reshape(rows, resolution, columns, resolution, image.shape[2]).swapaxes(1, 2)
    return blocks.reshape(rows * columns, resolution * resolution, image.shape[2])[:tile_count]


def project(radiance, basis):
    """SH coefficients (n, K, C) float64 of captures (n, P, C) through a projection basis (P, K),
    e.g. ``pixel_basis`` for tiles: coefficients[k] = sum_p basis[p, k] * radiance[p]."""
    radiance = finite_array("radiance", radiance)
    return np.einsum("pk,npc->nkc", basis, radiance, optimize=True)


# Render batches ----------------------------------------------------------------------------------


def probes_per_render(capture_resolution, probes_per_render=0, memory_budget_mb=1024):
    """Probes in one render batch: ``probes_per_render`` when > 0, else as many as the memory budget
    allows at BYTES_PER_CAPTURE_PIXEL per pixel (COPIES tiles of R^2 pixels each), capped at
    MAX_PROBES_PER_RENDER. Depends on nothing else, so every machine cuts a bake the same way."""
    if probes_per_render > 0:
        return int(probes_per_render)
    pixels = max(1, int(memory_budget_mb)) * 2**20 // BYTES_PER_CAPTURE_PIXEL
    return max(1, min(MAX_PROBES_PER_RENDER, pixels // (COPIES * checked_capture_resolution(capture_resolution) ** 2)))


# A bake past either limit needs confirmation (--force on the CLI): hours of Cycles time or more
# memory than most machines have.
COST_LIMIT_RAYS = 2e10
COST_LIMIT_MB = 8192


def bake_cost(resolution, capture_resolution, samples, finite_difference, per_render):
    """Rough cost of a bake: {'probes', 'rays' (camera rays rendered), 'peak_mb' (one batch's images)}.

    Rays count the radiance capture (samples rounded up to COPIES), the geometry pass and, for
    finite-difference gradients, the six shifted captures. A 64-sample probe at 16 px is ~16k rays."""
    probes = int(np.prod(resolution))
    pixels = checked_capture_resolution(capture_resolution) ** 2
    radiance_renders = 7 if finite_difference else 1
    rays = probes * pixels * COPIES * (-(-int(samples) // COPIES) * radiance_renders + GEOMETRY_SAMPLES)
    peak = min(probes, per_render) * COPIES * pixels * BYTES_PER_CAPTURE_PIXEL / 2**20
    return {"probes": probes, "rays": float(rays), "peak_mb": float(peak)}


def cost_warning(settings):
    """For a BakeSettings past COST_LIMIT_RAYS or COST_LIMIT_MB, a sentence stating its cost; else None."""
    per_render = probes_per_render(settings.capture_resolution, settings.probes_per_render, settings.memory_budget_mb)
    cost = bake_cost(settings.resolution, settings.capture_resolution, settings.samples,
                     settings.gradient_mode == "FINITE_DIFFERENCE", per_render)
    if cost["rays"] <= COST_LIMIT_RAYS and cost["peak_mb"] <= COST_LIMIT_MB:
        return None
    return (f"this bake would trace about {cost['rays']:.2g} rays with {cost['peak_mb']:.0f} MB per render "
            f"for {cost['probes']} probes")


def render_seed(seed, number):
    """Cycles seed of render ``number``, from the bake seed and that number only (never the part): a
    render batch's index, or a number derived from it for the renders a batch adds."""
    return (int(seed) + 1_000_003 * int(number)) % 2**31


# Grid geometry -----------------------------------------------------------------------------------


def grid_indices(resolution, flat):
    """Grid indices (n, 3) of flat probe indices (n,) in C order, flat = (i * ny + j) * nz + k."""
    return np.stack(np.unravel_index(np.asarray(flat), tuple(resolution)), axis=-1)


def grid_positions(world_from_grid, indices):
    """World positions (n, 3) of grid indices (n, 3) through the (4, 4) ``world_from_grid``."""
    matrix = finite_array("world_from_grid", world_from_grid)
    return np.asarray(indices, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def smallest_cell_size(world_from_grid):
    """Shortest world distance between neighbouring probes: the smallest column norm of the linear part."""
    return float(np.min(np.linalg.norm(finite_array("world_from_grid", world_from_grid)[:3, :3], axis=0)))


# Per-probe statistics ----------------------------------------------------------------------------


def noise_estimate(copy_a, copy_b, weights):
    """Relative standard error (n,) of each probe's L00 estimate from two independent copies.

    copy_a, copy_b (n, P, 3): the same directions rendered with independent samples; weights (P,):
    the pixels' solid angles. With luminances a, b the estimate is m = sum w (a + b) / 2, and since
    E[(a - b)^2] = 2 sigma^2 per pixel, Var(m) = sum w^2 (a - b)^2 / 4 is unbiased. Returns
    sqrt(Var(m)) / |m|, 0 where the probe saw nothing at all.
    """
    a = finite_array("copy_a", copy_a) @ LUMINANCE
    b = finite_array("copy_b", copy_b) @ LUMINANCE
    weights = finite_array("weights", weights)
    mean = np.abs((a + b) @ weights) / 2.0
    error = np.sqrt(((a - b) ** 2) @ (weights**2)) / 2.0
    return np.divide(error, mean, out=np.zeros_like(mean), where=mean > 0.0)


# The geometry pass: surfaces emit (hit distance, back-facing, 1) and misses are transparent (0), so blue
# is the fraction of a pixel's samples that hit; the Mist pass is 1 wherever rays miss and at least 0
# where they hit, so blue + mist >= 1 in every traced pixel, whatever the scene: a capture image below
# that was not traced (a camera that failed), which the bake refuses. The scene's own world stays in
# place, so the radiance pass after it does not synchronise the world again (a sky texture costs ~1 s).


class Survey:
    """What a probe's rays hit, from the geometry pass, over (n probes, P pixels).

    distances (n, P): mean hit distance in metres, inf where fewer than half the pixel's samples hit;
    normals (n, P, 3): unit normals of the hits, facing the probe (-direction where nothing was hit);
    backfacing (n, P): fraction of the pixel's samples whose first hit is a back face;
    backface_fraction (n,): fraction of all the probe's rays whose first hit is a back face.
    """

    def __init__(self, distances, normals, backfacing):
        self.distances = distances
        self.normals = normals
        self.backfacing = backfacing
        self.backface_fraction = backfacing.mean(axis=1)

    def subset(self, mask):
        """The Survey of the probes where ``mask`` (n,) is set."""
        return Survey(self.distances[mask], self.normals[mask], self.backfacing[mask])

    def take(self, mask, other):
        """A Survey with the probes where ``mask`` (n,) is set taken from ``other`` (mask.sum() probes)."""
        merged = []
        for ours, theirs in ((self.distances, other.distances), (self.normals, other.normals),
                             (self.backfacing, other.backfacing)):
            combined = ours.copy()
            combined[mask] = theirs
            merged.append(combined)
        return Survey(*merged)


def survey_traced(color, mist):
    """True when every pixel of the geometry pass's tiles was traced: ``color`` (n, P, 3) and ``mist``
    (n, P) give blue + mist >= 1 (see above)."""
    return bool(np.all(np.asarray(color)[..., 2] + np.asarray(mist) >= 1.0 - 1e-4))


def decode_survey(color, normal, directions):
    """Survey from the geometry pass's tiles: ``color`` (n, P, 3) is the Combined pass (see
    survey_traced), ``normal`` (n, P, 3) the Normal pass (Cycles turns it towards the ray; zero on
    misses), ``directions`` (P, 3) the pixels' ray directions."""
    color = finite_array("color", color)
    normal = finite_array("normal", normal)
    directions = unit_vectors("directions", directions)
    hit = np.clip(color[..., 2], 0.0, 1.0)
    covered = hit >= 0.5
    distances = np.full(hit.shape, np.inf)
    distances[covered] = np.maximum(color[..., 0][covered] / hit[covered], 1e-9)
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    usable = (length > 0.0) & covered[..., None]
    normals = np.where(usable, normal / np.where(usable, length, 1.0), -directions)
    return Survey(distances, normals, np.clip(color[..., 1], 0.0, 1.0))



# Light paths -------------------------------------------------------------------------------------
# A probe holds what a diffuse surface at its position receives in a render with the scene's own
# settings. That surface is the path's first vertex and its scatter spends one bounce (total and
# diffuse); a capture ray starts at the probe and its first hit is the capture's first vertex, so the
# capture needs one bounce fewer of those two kinds. docs/capture.md derives it.


def radiance_light_paths(scene_paths):
    """The radiance pass's Cycles settings from the scene's ``scene_paths`` (name -> value: at least
    max_bounces, diffuse_bounces, use_fast_gi, ao_bounces_render): (changed settings, emission_only).

    With no bounce left for the surface's own scatter (max or diffuse bounces 0) the surface receives
    only what it sees emitted, so the capture renders with no bounces and keeps only its Emission and
    Environment passes (``emission_only`` True): the lights' direct light at its hits is not added.
    Glossy, transmission, volume and transparent bounces and the clamps are the scene's.
    """
    total, diffuse = int(scene_paths["max_bounces"]), int(scene_paths["diffuse_bounces"])
    if total <= 0 or diffuse <= 0:
        return {"max_bounces": 0}, True
    paths = {"max_bounces": total - 1, "diffuse_bounces": diffuse - 1}
    ao_bounces = int(scene_paths.get("ao_bounces_render", 0))
    if scene_paths.get("use_fast_gi") and ao_bounces > 1:  # 1 cannot move: 0 turns the approximation off
        paths["ao_bounces_render"] = ao_bounces - 1
    return paths, False


def lamp_capture_bounces(max_bounces):
    """A lamp's Cycles ``max_bounces`` (the bounces its light still reaches) for the capture: one fewer,
    or None when the lamp lights only the surface itself (0), so it must light nothing the capture sees."""
    max_bounces = int(max_bounces)
    return max_bounces - 1 if max_bounces > 0 else None

def checked_capture_resolution(resolution):
    """A capture tile's side in pixels as an int >= 2; ValueError otherwise."""
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    return int(resolution)
