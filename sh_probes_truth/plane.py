"""Ground-truth irradiance from Cycles: ``plane_truth``.

The irradiance E at a point p for a normal n is defined by what a tiny white diffuse plane shows:
a square of ``size`` (1 cm) at p facing n, of albedo 1, renders radiance E / pi, so pi times its
pixel value is E. All points are rendered in ONE Cycles image by an OSL custom camera: point i owns
a block of ``pixels`` x ``pixels`` pixels (``capture.tile_grid`` layout, row-major from the top
left), and each of its rays starts a hair in front of its plane (p + 0.01 size n) and travels along
-n, spread orthographically over the plane's central half so no ray can slip past an edge.

Lamps stay as they are (visible to everything: truth includes all light), and so do the light
paths: the plane receives what any diffuse surface there receives in the user's render, which is what
a probe holds (docs/capture.md, "Light paths"). The render differs from the user's settings only
where the truth needs it:
- sample clamping is off (the truth is unbiased), as are denoising and adaptive sampling;
- a one-pixel box filter keeps the blocks apart, and a transparent film gives every pixel an alpha
  that proves its rays hit their plane (an OSL camera Cycles could not run renders nothing at all).

Points closer than 2 ``size`` to each other (say, several normals at one point) are split over a few
renders (``separated_layers``) so their planes never cut or shade each other; a point within ``size`` of
other geometry has its plane cut by it, and gets a biased value. Everything is undone by
``SceneChanges.restore``.
"""

import os
import shutil
import tempfile

import bpy
import numpy as np
from mathutils.kdtree import KDTree

from sh_probes_addon import capture
from sh_probes_addon.blender import osl_camera, scene_building
from sh_probes_addon.blender.capture_io import render_capture
from sh_probes_addon.blender.capture_render import render_view_layer, use_capture_film, use_capture_samples
from sh_probes_addon.blender.scene_state import SceneChanges
from sh_probes_addon.errors import BakeError

__all__ = ["plane_truth", "PLANE_SIZE"]

PLANE_SIZE = 0.01  # metres: the side of each truth plane
RAY_OFFSET = 0.01  # rays start this fraction of the plane's side in front of it
SPREAD = 0.25  # rays land within +- this fraction of the side about the plane's centre
MIN_ALPHA = 0.999  # below this a block's rays missed their plane
MIN_IMAGE_SIDE = 4  # Blender renders at least 4 x 4 pixels; blocks sit top left, the rest stays unused

_TEMPLATE = """\
// sh_probes plane truth camera, generated from a fixed template: numeric constants only.
// Block b (blocks of {pixels} px, {columns} per row, row-major from the top left) looks at plane b.

shader sh_probes_truth(
    output point position = point(0, 0, 0),
    output vector direction = vector(0, 0, 1),
    output color throughput = color(0))
{{
    float origins[{count}] = {{{origins}}};
    float across[{count}] = {{{across}}};
    float upward[{count}] = {{{upward}}};
    float towards[{count}] = {{{towards}}};
    point raster = camera_shader_raster_position();
    float from_left = raster[0] * {width}.0;
    float from_top = (1.0 - raster[1]) * {height}.0;
    int column = (int)floor(from_left / {pixels}.0);
    int row = (int)floor(from_top / {pixels}.0);
    int block = row * {columns} + column;
    if (column >= 0 && column < {columns} && row >= 0 && block < {blocks}) {{
        float su = clamp(2.0 * (from_left - column * {pixels}) / {pixels}.0 - 1.0, -1.0, 1.0);
        float sv = clamp(1.0 - 2.0 * (from_top - row * {pixels}) / {pixels}.0, -1.0, 1.0);
        int i = 3 * block;
        vector start = vector(origins[i], origins[i + 1], origins[i + 2])
            + su * vector(across[i], across[i + 1], across[i + 2])
            + sv * vector(upward[i], upward[i + 1], upward[i + 2]);
        // The camera object sits at the world origin unrotated; Cycles' camera space flips z.
        position = point(start[0], start[1], -start[2]);
        direction = vector(towards[i], towards[i + 1], -towards[i + 2]);
        throughput = color(1);
    }}
}}
"""


def plane_frames(normals):
    """Unit tangents (u, v) with u x v = n for unit ``normals`` (N, 3): each plane's own axes."""
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(helper, normals)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def truth_source(points, normals, pixels, size=PLANE_SIZE):
    """OSL source of the truth camera for unit ``normals``: numbers only."""
    u, v = plane_frames(normals)
    blocks = len(points)
    columns, _rows = capture.tile_grid(blocks)
    width, height = _render_size(blocks, pixels)
    return _TEMPLATE.format(
        pixels=int(pixels), columns=columns, blocks=blocks, width=width, height=height, count=3 * blocks,
        origins=osl_camera.osl_floats(points + RAY_OFFSET * size * normals),
        across=osl_camera.osl_floats(SPREAD * size * u), upward=osl_camera.osl_floats(SPREAD * size * v),
        towards=osl_camera.osl_floats(-normals),
    )


def plane_truth(scene, points, normals, samples=1024, pixels=2, size=PLANE_SIZE, seed=0,
                view_layer=None, with_error=False):
    """Ground-truth irradiance (N, 3) float64 at ``points`` (N, 3) for ``normals`` (N, 3), in one render
    (one per ``separated_layers`` layer when points lie within 2 ``size`` of each other).

    ``samples`` per pixel, ``pixels`` x ``pixels`` pixels per point (so ``samples * pixels**2`` paths
    per point), planes of side ``size`` metres. ``with_error`` also returns the standard error (N, 3)
    of each value from the spread of its block's pixels (needs ``pixels`` >= 2). The scene is
    restored exactly, on success and failure alike; raises BakeError when the inputs are invalid,
    Cycles fails, or a block's rays did not hit its plane (geometry within ``size`` of the point, or
    an OSL camera this Cycles cannot run).
    """
    points, normals = _checked(points, normals)
    pixels, samples = int(pixels), int(samples)
    if pixels < 1 or samples < 1 or not size > 0.0:
        raise BakeError(f"pixels and samples must be >= 1 and size > 0, got {pixels}, {samples}, {size}")
    if with_error and pixels < 2:
        raise BakeError("a standard error needs at least 2 x 2 pixels per point")
    if not hasattr(scene, "cycles"):
        raise BakeError("the Cycles add-on is not enabled, and the plane truth renders with Cycles")
    view_layer = view_layer or render_view_layer(scene)
    if view_layer.material_override is not None:
        raise BakeError("the plane truth needs the view layer's material override off (it would repaint the planes)")
    if len(points) == 0:
        empty = np.zeros((0, 3))
        return (empty, empty.copy()) if with_error else empty

    layers = separated_layers(points, 2.0 * size)
    blocks = np.empty((len(points), pixels * pixels, 4))
    changes = SceneChanges()
    directory = tempfile.mkdtemp(prefix="sh_probes_truth_")
    try:
        material = _white_material(changes)
        members = [np.flatnonzero(layers == layer) for layer in range(layers.max() + 1)]
        planes = [_add_planes(scene, changes, points[chosen], normals[chosen], size, material) for chosen in members]
        camera_data = changes.adopt("cameras", bpy.data.cameras.new("sh_probes truth"))
        camera = changes.adopt("objects", bpy.data.objects.new("sh_probes truth", camera_data))
        changes.set(scene, "camera", camera)
        _configure(scene, changes, samples, seed)
        for layer, chosen in enumerate(members):
            for other, plane in enumerate(planes):
                plane.hide_render = other != layer  # the truth's own objects: removed by restore
            bytecode = osl_camera.compile_source(truth_source(points[chosen], normals[chosen], pixels, size), directory)
            osl_camera.configure_custom(camera_data, bytecode)
            render_size = _render_size(len(chosen), pixels)
            changes.set(scene.render, "resolution_x", render_size[0])
            changes.set(scene.render, "resolution_y", render_size[1])
            stem = os.path.join(directory, f"truth_{layer:04d}")
            changes.set(scene.render, "filepath", stem)
            image = _render(scene, view_layer, stem)
            width, height = capture.image_size(len(chosen), pixels)
            blocks[chosen] = capture.split_tiles(image[:height, :width], pixels, len(chosen))
    except (RuntimeError, ValueError, TypeError, OSError) as error:
        raise BakeError(f"the plane truth render failed: {type(error).__name__}: {error}") from error
    finally:
        problems = changes.restore()
        shutil.rmtree(directory, ignore_errors=True)
    if problems:
        raise BakeError("the plane truth could not restore the scene: " + "; ".join(problems))

    missed = np.flatnonzero(blocks[..., 3].min(axis=1) < MIN_ALPHA)
    if len(missed):
        raise BakeError(
            f"the truth rays of {len(missed)} point(s) (first: index {missed[0]}) did not hit their plane: "
            "geometry within the plane's size, or an OSL camera this Cycles cannot run")
    if not np.all(np.isfinite(blocks[..., :3])):
        raise BakeError("the plane truth render holds NaN or Inf pixels")
    irradiance = np.pi * blocks[..., :3].mean(axis=1)
    if not with_error:
        return irradiance
    spread = np.pi * blocks[..., :3].std(axis=1, ddof=1) / np.sqrt(pixels * pixels)
    return irradiance, spread


def separated_layers(points, distance):
    """Layer index (N,) int per point such that two points of one layer are at least ``distance``
    apart: each layer is one render, so planes never cut or shade each other. Greedy, in input order."""
    tree = KDTree(len(points))
    for index, point in enumerate(points):
        tree.insert(point, index)
    tree.balance()
    layers = np.full(len(points), -1)
    for index, point in enumerate(points):
        taken = {layers[other] for _co, other, _distance in tree.find_range(point, distance) if layers[other] >= 0}
        layers[index] = next(layer for layer in range(len(taken) + 1) if layer not in taken)
    return layers


def _render_size(blocks, pixels):
    width, height = capture.image_size(blocks, pixels)
    return max(width, MIN_IMAGE_SIDE), max(height, MIN_IMAGE_SIDE)


def _checked(points, normals):
    try:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as error:
        raise BakeError(f"points and normals must be (N, 3) arrays: {error}") from error
    if points.shape != normals.shape:
        raise BakeError(f"points {points.shape} and normals {normals.shape} differ in shape")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
        raise BakeError("points or normals contain NaN or Inf")
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    if np.any(length < 1e-12):
        raise BakeError("every normal must have a non-zero length")
    return points, normals / length


def _white_material(changes):
    """Albedo 1 Lambertian (a Diffuse BSDF at its default roughness 0)."""
    return changes.adopt("materials", scene_building.diffuse_material("sh_probes truth white", (1.0, 1.0, 1.0)))


def _add_planes(scene, changes, points, normals, size, material):
    """One mesh object of squares of side ``size`` at ``points``, face normal ``normals``, linked to the scene."""
    u, v = plane_frames(normals)
    half_u, half_v = 0.5 * size * u, 0.5 * size * v
    corners = np.stack([points - half_u - half_v, points + half_u - half_v,
                        points + half_u + half_v, points - half_u + half_v], axis=1)
    faces = np.arange(4 * len(points)).reshape(-1, 4)
    mesh = changes.adopt("meshes", bpy.data.meshes.new("sh_probes truth planes"))
    mesh.from_pydata(corners.reshape(-1, 3).tolist(), [], faces.tolist())
    mesh.materials.append(material)
    mesh.update()
    obj = changes.adopt("objects", bpy.data.objects.new("sh_probes truth planes", mesh))
    scene.collection.objects.link(obj)
    return obj


def _configure(scene, changes, samples, seed):
    cycles = scene.cycles
    use_capture_film(changes, scene)
    if osl_camera.choose_capture_path(scene) != 'TILED':
        changes.set(cycles, "device", 'CPU')  # this GPU back end cannot run OSL cameras
    changes.set(scene.render, "film_transparent", True)  # alpha 1 proves a ray hit its plane
    changes.set(cycles, "sample_clamp_direct", 0.0)
    changes.set(cycles, "sample_clamp_indirect", 0.0)
    use_capture_samples(changes, cycles, samples)
    changes.set(cycles, "seed", int(seed))


def _render(scene, view_layer, stem):
    image = render_capture(scene, view_layer, stem, "plane truth image")[0]["combined"]
    if image.ndim != 3 or image.shape[2] != 4:
        raise BakeError(f"the plane truth image has shape {image.shape}, expected RGBA")
    return image
