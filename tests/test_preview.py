"""The preview node group against ProbeVolume.irradiance, rendered; material slots restored exactly.

Truth is ``ProbeVolume.irradiance`` at the point and normal each pixel centre sees (found with
``scene.ray_cast``); the preview renders emission only, so one Cycles sample is noise-free.
"""

import math

import numpy as np
import pytest

from sh_probes_addon import preview_atlas, sh, visibility_grid
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.volume import ProbeVolume, local_from_grid

RESOLUTION = (3, 4, 2)
PIXELS = 24
ORTHO_SCALE = 3.2


def _volume_matrix():
    """A rotated, non-uniformly scaled and sheared volume around the origin (world_from_local)."""
    angle = math.radians(25.0)
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0.0],
                         [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    shear = np.array([[1.0, 0.15, 0.0], [0.0, 1.0, 0.0], [0.1, 0.0, 1.0]])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation @ shear @ np.diag([1.1, 0.9, 0.8])
    matrix[:3, 3] = (0.05, -0.1, 0.1)
    return matrix


def _field(points, lmax, rng_seed=7):
    """A smooth radiance field: ambient, an affine part and a modulated directional lobe, and its gradient.

    Returns (coefficients (N, K, 3), gradients (N, 3, K, 3)) with the exact derivative, so the Taylor
    expansion differs from the plain blend only by the field's curvature.
    """
    rng = np.random.default_rng(rng_seed)
    count = sh.coeff_count(lmax)
    base = np.zeros((count, 3))
    base[0] = math.sqrt(4.0 * math.pi) * np.array([1.0, 0.8, 0.6])
    slope = 0.25 * rng.standard_normal((3, count, 3))  # (axis, k, colour) per metre
    lobe = sh.directional([0.3, -0.5, 0.8], lmax)[:, None] * np.array([2.0, 2.4, 3.0])
    wave = np.array([1.7, -1.1, 2.3])
    phase = points @ wave
    modulation = 1.0 + 0.4 * np.sin(phase)
    coefficients = base + np.einsum("na,akc->nkc", points, slope) + modulation[:, None, None] * lobe
    gradients = slope[None] + (0.4 * np.cos(phase))[:, None, None, None] * wave[None, :, None, None] * lobe
    return coefficients, gradients


def _lamps():
    def placed(location, rotation=(0.0, 0.0, 0.0)):
        from mathutils import Euler, Matrix

        matrix = Matrix.Translation(location) @ Euler(rotation).to_matrix().to_4x4()
        return [list(row) for row in matrix]

    return [
        Lamp("POINT", "soft point", (1.0, 0.9, 0.7), 40.0, placed((0.9, -0.6, 1.0)), radius=0.15,
             mode="ON_THE_FLY"),
        Lamp("POINT", "sphere", (0.6, 0.8, 1.0), 25.0, placed((-0.8, 0.7, 0.9)), radius=0.2, soft_falloff=False,
             mode="ON_THE_FLY"),
        Lamp("SPOT", "spot", (1.0, 1.0, 1.0), 60.0, placed((0.2, 0.3, 1.6), (0.2, -0.1, 0.0)),
             spot_size=math.radians(70.0), spot_blend=0.4, mode="ON_THE_FLY"),
        Lamp("SUN", "sun", (1.0, 0.95, 0.9), 1.5, placed((0.0, 0.0, 3.0), (0.5, 0.3, 0.0)), angle=0.2,
             mode="ON_THE_FLY"),
        Lamp("AREA", "panel", (0.9, 1.0, 0.8), 30.0, placed((-0.3, -0.9, 1.3), (0.4, 0.0, 0.3)),
             shape="RECTANGLE", size=0.6, size_y=0.3, mode="ON_THE_FLY"),
    ]


def synthetic_volume(lmax=2, with_lamps=True, resolution=RESOLUTION, refinement=(1, 1, 1)):
    """The smooth field on a sheared grid with five on-the-fly lamps of random visibility; with a
    ``refinement``, on the finer visibility grid, each lamp's visibility also steps sharply between two
    probes (``stepped_visibility``)."""
    world_from_grid = _volume_matrix() @ local_from_grid(resolution, 1.0)
    indices = np.moveaxis(np.indices(resolution, dtype=np.float64), 0, -1).reshape(-1, 3)
    positions = indices @ world_from_grid[:3, :3].T + world_from_grid[:3, 3]
    coefficients, gradients = _field(positions, lmax)
    lamps = _lamps() if with_lamps else []
    rng = np.random.default_rng(3)
    fine = visibility_grid.fine_resolution(resolution, refinement)
    visibility = rng.uniform(0.3, 1.0, (len(lamps),) + fine)
    if tuple(refinement) != (1, 1, 1):
        visibility *= stepped_visibility(len(lamps), fine)
    return ProbeVolume(
        resolution, world_from_grid, lmax,
        coefficients.reshape(resolution + coefficients.shape[1:]),
        gradients.reshape(resolution + gradients.shape[1:]),
        lamps=lamps, lamp_visibility=visibility, visibility_refinement=refinement,
    )


def stepped_visibility(lamp_count, fine):
    """(lamp_count,) + fine factors: lamp n dark (0.1) on one side of a plane of fine nodes along axis
    n mod 2, the plane just past the middle of the lattice, so the step lies between two probes' nodes."""
    nodes = np.moveaxis(np.indices(fine), 0, -1)
    factors = np.ones((lamp_count,) + tuple(fine))
    for number in range(lamp_count):
        axis = number % 2
        dark = nodes[..., axis] >= fine[axis] // 2 + 1 if number % 4 < 2 else nodes[..., axis] < fine[axis] // 2
        factors[number][dark] = 0.1
    return factors


def _scene(bpy):
    """A tilted plane reaching beyond the volume's box (so clamping shows) and a flat-shaded sphere."""
    bpy.ops.mesh.primitive_plane_add(size=3.2, location=(0.0, 0.0, -0.6), rotation=(0.25, -0.15, 0.0))
    plane = bpy.context.object
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=0.55, location=(0.35, 0.15, 0.05))
    sphere = bpy.context.object
    sphere.data.polygons.foreach_set("use_smooth", [False] * len(sphere.data.polygons))
    scene = bpy.context.scene
    _top_camera(bpy, scene)
    return scene, [plane, sphere]


def _top_camera(bpy, scene):
    """An orthographic camera looking down, PIXELS x PIXELS, rendering into 32-bit EXR."""
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = ORTHO_SCALE
    camera.location = (0.0, 0.0, 10.0)
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.resolution_x = scene.render.resolution_y = PIXELS
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"


def _render(bpy, scene, path, engine="CYCLES"):
    import OpenEXR

    scene.render.engine = engine
    if engine == "CYCLES":
        scene.cycles.samples = 1
        scene.cycles.use_denoising = False
        scene.cycles.filter_width = 0.01  # the one sample sits at the pixel centre
    else:
        scene.eevee.taa_render_samples = 1
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    rgba = OpenEXR.File(str(path)).channels()["RGBA"].pixels
    return np.asarray(rgba, dtype=np.float64)[::-1, :, :3]  # rows bottom to top, like pixel centres below


def _pixel_hits(bpy, scene):
    """Mask (H, W), world points and normals (N, 3) the camera sees at pixel centres, rows bottom to top.

    Pixels whose neighbourhood (±0.05 px) hits another face are left out: their one sample may land there.
    """
    depsgraph = bpy.context.evaluated_depsgraph_get()
    camera = scene.camera
    direction = -np.array(camera.matrix_world.col[2][:3])
    mask = np.zeros((PIXELS, PIXELS), dtype=bool)
    points, normals = [], []
    for row in range(PIXELS):
        for column in range(PIXELS):
            hits = []
            for dx, dy in ((0.0, 0.0), (0.05, 0.05), (-0.05, 0.05), (0.05, -0.05), (-0.05, -0.05)):
                x = ((column + 0.5 + dx) / PIXELS - 0.5) * ORTHO_SCALE
                y = ((row + 0.5 + dy) / PIXELS - 0.5) * ORTHO_SCALE
                origin = camera.matrix_world @ __import__("mathutils").Vector((x, y, 0.0))
                hit, location, normal, face, obj, _ = scene.ray_cast(depsgraph, origin, direction.tolist())
                hits.append((hit, obj.name if hit else None, face, location, normal))
            if hits[0][0] and all(h[:3] == hits[0][:3] for h in hits):
                mask[row, column] = True
                normal = np.array(hits[0][4])
                points.append(np.array(hits[0][3]))
                normals.append(-normal if normal @ direction > 0.0 else normal)
    return mask, np.array(points), np.array(normals)


def _relative_error(image, mask, truth):
    return np.abs(image[mask] - truth) / np.abs(truth)


@pytest.mark.render
@pytest.mark.parametrize("lmax", [4, 2, 1])
def test_cycles_preview_matches_irradiance(blender, tmp_path, lmax):
    from sh_probes_addon.blender import preview

    scene, objects = _scene(blender)
    volume = synthetic_volume(lmax)
    mask, points, normals = _pixel_hits(blender, scene)
    assert mask.sum() > 0.6 * PIXELS**2

    errors = {}
    for use_gradients in (True, False):
        preview.apply_preview(objects, volume, "Volume", use_gradients=use_gradients)
        image = _render(blender, scene, tmp_path / f"preview_{use_gradients}.exr")
        truth = volume.irradiance(points, normals, use_gradients=use_gradients) / math.pi
        assert truth.min() > 0.05
        errors[use_gradients] = _relative_error(image, mask, truth)
        _print_summary(f"Cycles vs irradiance, order {lmax}, gradients {use_gradients}",
                       _pixel_difference(image[mask], truth))
        # Measured max 1.2e-6; the area lamp's cap instead of its clipped rectangle would show as 1.7e-3.
        assert errors[use_gradients].max() < 1e-4, (use_gradients, errors[use_gradients].max())
    # The gradients change the picture, so the comparison above can tell them apart.
    with_gradients = volume.irradiance(points, normals, use_gradients=True)
    without = volume.irradiance(points, normals, use_gradients=False)
    assert np.max(np.abs(with_gradients - without) / without) > 0.05
    if lmax == 4:  # band 4 changes the picture by far more than the tolerance
        share = _band_4_share(volume, points, normals)
        print(f"band 4's share of E: median {np.median(share):.2e}, max {share.max():.2e}")
        assert share.max() > 1e-2


def _band_4_share(volume, points, normals):
    """|band 4's irradiance| / |E| per pixel: what a preview of bands 0-2 alone would miss."""
    band = sh.degree_order(4)[0] == 4
    part = sh.irradiance(np.where(band[:, None], volume.sample(points), 0.0), normals)
    return np.max(np.abs(part), axis=1) / np.max(np.abs(volume.irradiance(points, normals)), axis=1)


def _pixel_difference(image, reference):
    """Per pixel (rows of RGB): the largest channel's |image - reference| over the reference's largest channel."""
    return np.max(np.abs(image - reference), axis=1) / np.maximum(np.max(reference, axis=1), 1e-6)


def _print_summary(label, values, extra=""):
    """The measured figures docs/preview.md quotes (shown with pytest -s)."""
    print(f"{label}: {values.size} pixels, median {np.median(values):.2e}, p90 {np.percentile(values, 90):.2e}, "
          f"p99 {np.percentile(values, 99):.2e}, max {values.max():.2e} {extra}")


def _eevee(bpy):
    from sh_probes_addon.blender.compat import eevee_engine

    engine = eevee_engine()
    assert engine == ("BLENDER_EEVEE_NEXT" if bpy.app.version < (5, 0, 0) else "BLENDER_EEVEE")
    return engine


@pytest.mark.render
@pytest.mark.slow
@pytest.mark.parametrize("lmax", [2, 4])
def test_eevee_preview_matches_irradiance(blender, tmp_path, lmax):
    """EEVEE shows ProbeVolume.irradiance as closely as Cycles does, up to its half-float film (2^-11),
    at order 2 and at order 4 (bands 0-2 and 4)."""
    from sh_probes_addon.blender import preview

    scene, objects = _scene(blender)
    volume = synthetic_volume(lmax)
    mask, points, normals = _pixel_hits(blender, scene)
    preview.apply_preview(objects, volume, "Volume")
    image = _render(blender, scene, tmp_path / "eevee.exr", _eevee(blender))
    truth = volume.irradiance(points, normals) / math.pi
    error = _pixel_difference(image[mask], truth)
    _print_summary(f"EEVEE vs irradiance, order {lmax}", error, f"mean ratio {np.mean(image[mask] / truth):.5f}")
    assert np.percentile(error, 99) < 0.005, np.percentile(error, 99)
    assert error.max() < 0.01, error.max()


@pytest.mark.render
@pytest.mark.parametrize("engine", ["CYCLES", pytest.param("EEVEE", marks=pytest.mark.slow)])
def test_preview_reads_a_visibility_grid_finer_than_the_probes(blender, tmp_path, engine):
    """Refinement (3, 2, 1): each lamp's visibility steps sharply between two probes on the 9 x 8 x 2 grid.
    Both engines show ProbeVolume.irradiance per pixel; the same lamps with their visibility at the probes
    alone (refinement 1) differ by far more, so a wrong mapping onto the fine grid fails."""
    from sh_probes_addon.blender import preview

    scene, objects = _scene(blender)
    volume = synthetic_volume(2, refinement=(3, 2, 1))
    mask, points, normals = _pixel_hits(blender, scene)
    preview.apply_preview(objects, volume, "Volume")
    # Two tiles (five lamps, three a tile) of 9 x 8 nodes and their borders, two slices.
    assert blender.data.images["SH Probes Visibility: Volume"].size[:] == (2 * (9 + 2), (8 + 2) * 2)
    engine = _eevee(blender) if engine == "EEVEE" else engine
    image = _render(blender, scene, tmp_path / "refined.exr", engine)
    truth = volume.irradiance(points, normals) / math.pi
    error = _pixel_difference(image[mask], truth)
    coarse = ProbeVolume(volume.resolution, volume.world_from_grid, volume.lmax, volume.coefficients,
                         volume.gradients, lamps=volume.lamps,
                         lamp_visibility=volume.visibility_at(volume.probe_positions()))
    coarse_error = _pixel_difference(coarse.irradiance(points, normals) / math.pi, truth)
    unshifted_error = _pixel_difference(_irradiance_looked_up_at_the_point(volume, points, normals) / math.pi, truth)
    _print_summary(f"{engine} vs irradiance, visibility refinement (3, 2, 1)", error,
                   f"(visibility at the probes alone: p90 {np.percentile(coarse_error, 90):.2e}, "
                   f"max {coarse_error.max():.2e}; read at the point itself, not on the open side: "
                   f"p90 {np.percentile(unshifted_error, 90):.2e}, max {unshifted_error.max():.2e})")
    assert np.percentile(coarse_error, 90) > 0.05
    assert unshifted_error.max() > 0.05  # reading on the open side changes the picture: leaving it out fails
    if engine == "CYCLES":
        assert error.max() < 1e-4, error.max()
    else:
        assert np.percentile(error, 99) < 0.005, np.percentile(error, 99)
        assert error.max() < 0.01, error.max()


RELOCATED = {(1, 1, 0): (0.25, -0.1, 0.15), (1, 2, 1): (-0.2, 0.2, -0.3), (2, 0, 1): (0.0, 0.3, 0.1)}


def relocated_volume(refinement):
    """synthetic_volume with three probes moved before their capture (RELOCATED: world moves) and
    holding three times the field there, so weighing them by side changes the picture."""
    volume = synthetic_volume(2, refinement=refinement)
    coefficients, relocation = volume.coefficients.copy(), np.zeros(volume.resolution + (3,))
    for probe, move in RELOCATED.items():
        coefficients[probe] *= 3.0
        relocation[probe] = move
    return volume.replace(coefficients=coefficients, relocation=relocation)


@pytest.mark.render
@pytest.mark.parametrize("refinement", [(1, 1, 1), (3, 2, 1)])
@pytest.mark.parametrize("engine", ["CYCLES", pytest.param("EEVEE", marks=pytest.mark.slow)])
def test_preview_weighs_relocated_probes_by_their_side(blender, tmp_path, engine, refinement):
    """Both engines show ProbeVolume.irradiance per pixel where relocated probes light only their own side,
    with the lamps' visibility in the main atlas (refinement 1, trilinear weights) or in its own; the same
    volume blended plainly differs by far more, so a preview that ignores the sides fails."""
    from sh_probes_addon.blender import preview

    scene, objects = _scene(blender)
    volume = relocated_volume(refinement)
    mask, points, normals = _pixel_hits(blender, scene)
    preview.apply_preview(objects, volume, "Volume")
    engine = _eevee(blender) if engine == "EEVEE" else engine
    image = _render(blender, scene, tmp_path / "relocated.exr", engine)
    truth = volume.irradiance(points, normals) / math.pi
    error = _pixel_difference(image[mask], truth)
    plain = volume.blended_plainly()
    plain_error = _pixel_difference(plain.irradiance(points, normals) / math.pi, truth)
    _print_summary(f"{engine} vs irradiance, relocated probes, refinement {refinement}", error,
                   f"(blended plainly: p90 {np.percentile(plain_error, 90):.2e}, max {plain_error.max():.2e})")
    assert plain_error.max() > 0.1
    if engine == "CYCLES":
        assert error.max() < 1e-4, error.max()
    else:
        assert np.percentile(error, 99) < 0.005, np.percentile(error, 99)
        assert error.max() < 0.01, error.max()


def _irradiance_looked_up_at_the_point(volume, points, normals):
    """``volume.irradiance`` with the lamps' visibility read at the points themselves (no normal offset)."""
    lit = np.stack([lamp.direct_irradiance(points, normals) for lamp in volume.lamps])
    return (volume.irradiance(points, normals, include_lamps=False)
            + np.einsum("ln,lnc->nc", volume.visibility_at(points), lit))


def _shadow_scene(bpy):
    """A point lamp 15 cm above a small box on a floor, and a tilted plane, in a 4 x 4 x 3 volume baked
    for real (few samples): the floor lies exactly on the probe layer z = 0.75 (a cell boundary), the
    tilted plane crosses cell boundaries along all three axes, and the box's shadow falls between probes.
    Seen from above by an orthographic camera. Returns (scene, previewed objects, volume)."""
    import scenes
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene = bpy.context.scene
    scenes.world(scene, (0.2, 0.25, 0.3))
    white = scenes.material("white", (0.8, 0.8, 0.8))
    floor = scenes.quad(scene, "floor", (0.0, 0.0, 0.75), (0.0, 0.0, 1.0), 3.6, white)
    tilted = scenes.quad(scene, "tilted", (0.55, -0.5, 1.0), (0.35, -0.4, 0.85), 1.1, white)
    occluder = scenes.box(scene, "occluder", (0.0, 0.0, 0.9), 0.15, white)
    lamp = bpy.data.objects.new("lamp", bpy.data.lights.new("lamp", "POINT"))
    lamp.data.energy = 40.0
    lamp.data.shadow_soft_size = 0.05
    lamp.location = (0.12, 0.1, 1.2)
    scene.collection.objects.link(lamp)
    volume_object = scenes.volume(scene, (0.0, 0.0, 0.75), (1.5, 1.5, 0.75))
    settings = BakeSettings(resolution=(4, 4, 3), samples=4, capture_resolution=4)
    volume = bake_volume(scene, volume_object, settings).volume
    assert [lamp.mode for lamp in volume.lamps] == ["ON_THE_FLY"]
    visibility = volume.lamp_visibility[0]
    assert visibility.min() < 0.5 < visibility.max()  # the box shadows some probes from the lamp
    _top_camera(bpy, scene)
    return scene, [floor, tilted, occluder], volume


@pytest.mark.render
@pytest.mark.slow
def test_eevee_preview_matches_cycles_across_cells_and_near_a_lamp_shadow(blender, tmp_path):
    """The same preview in EEVEE and Cycles, per pixel: continuous across cell boundaries (the floor on a
    probe layer, a plane crossing cells) and near an on-the-fly lamp's shadow."""
    from sh_probes_addon.blender import preview

    scene, objects, volume = _shadow_scene(blender)
    mask, points, normals = _pixel_hits(blender, scene)
    assert mask.sum() > 0.5 * PIXELS**2
    preview.apply_preview(objects, volume, "Volume")
    cycles = _render(blender, scene, tmp_path / "cycles.exr")
    truth = np.maximum(volume.irradiance(points, normals), 0.0) / math.pi  # Diffuse shows no negative ringing
    _print_summary("Cycles vs irradiance, baked scene", _pixel_difference(cycles[mask], truth))
    assert np.max(_pixel_difference(cycles[mask], truth)) < 1e-3  # Cycles evaluates the node group exactly
    shadowed = volume.irradiance(points, normals, include_lamps=False) / math.pi
    # The lamp lights some pixels, not others.
    assert np.ptp(truth.max(axis=1) / np.maximum(shadowed.max(axis=1), 1e-3)) > 0.5
    eevee = _render(blender, scene, tmp_path / "eevee.exr", _eevee(blender))
    difference = _pixel_difference(eevee[mask], cycles[mask])
    _print_summary("EEVEE vs Cycles, baked scene", difference)
    assert np.percentile(difference, 99) < 0.01, np.percentile(difference, 99)
    assert difference.max() < 0.02, difference.max()


def _slots(obj):
    return [(slot.link, slot.material.name if slot.material else None) for slot in obj.material_slots]


def test_group_is_rebuilt_in_place_and_materials_come_back(blender):
    bpy = blender
    from sh_probes_addon.blender import preview, preview_graph

    red, blue = bpy.data.materials.new("red"), bpy.data.materials.new("blue")
    bpy.ops.mesh.primitive_cube_add()
    two_slots = bpy.context.object
    two_slots.data.materials.append(red)
    two_slots.data.materials.append(blue)
    two_slots.material_slots[1].link = "OBJECT"
    two_slots.material_slots[1].material = red
    bpy.ops.mesh.primitive_plane_add()
    bare = bpy.context.object
    shared = bpy.data.objects.new("shared", two_slots.data)  # same mesh: its data must stay untouched
    bpy.context.scene.collection.objects.link(shared)
    objects = [two_slots, bare, shared]
    before = {obj.name: _slots(obj) for obj in objects}

    material = preview.apply_preview(objects, synthetic_volume(2, refinement=(3, 2, 1)), "Volume")
    tree = bpy.data.node_groups[preview_graph.preview_name("Volume")]
    assert "SH Probes Visibility: Volume" in bpy.data.images  # the finer visibility grid's own atlas
    assert "SH Probes Visibility Lookup: Volume" in bpy.data.node_groups
    assert tree.name == "SH Probes Preview: Volume"
    inputs = [(item.name, item.socket_type) for item in tree.interface.items_tree if item.in_out == "INPUT"]
    outputs = [item.name for item in tree.interface.items_tree if item.in_out == "OUTPUT"]
    assert inputs == [("Normal", "NodeSocketVector"), ("Position", "NodeSocketVector"), ("Albedo", "NodeSocketColor"),
                      ("Use Gradients", "NodeSocketBool"), ("Exposure", "NodeSocketFloat")]
    assert outputs == ["Irradiance", "Diffuse"]
    image = bpy.data.images["SH Probes Atlas: Volume"]
    assert image.packed_file is not None and image.is_float and image.colorspace_settings.name == "Non-Color"
    assert all(slot.material == material for obj in objects for slot in obj.material_slots)
    assert [m.name for m in two_slots.data.materials] == ["red", "blue"]

    # A re-bake of another size and order: the same group datablock, an atlas of the new size, still linked.
    pointer, old_size = tree.as_pointer(), tuple(image.size)
    higher = synthetic_volume(3, with_lamps=False, resolution=(2, 2, 3))
    preview.apply_preview(objects, higher, "Volume")
    tree = bpy.data.node_groups[preview_graph.preview_name("Volume")]
    assert tree.as_pointer() == pointer
    image = bpy.data.images["SH Probes Atlas: Volume"]
    assert tuple(image.size) != old_size
    assert tuple(image.size) == (preview_atlas.atlas_layout(higher).width, preview_atlas.atlas_layout(higher).height)
    assert preview_atlas.atlas_layout(higher).coefficient_count == 9  # order 3: bands 0-2, band 3 adds nothing
    assert "bands 0, 1, 2 of a volume of order 3 (bands above 2 add no irradiance)" in tree.description
    # Refinement 1: the visibility is back in the main atlas, the finer grid's datablocks are gone.
    assert "SH Probes Visibility: Volume" not in bpy.data.images
    assert "SH Probes Visibility Lookup: Volume" not in bpy.data.node_groups
    group_nodes = [node for node in material.node_tree.nodes if node.type == "GROUP"]
    assert [node.node_tree for node in group_nodes] == [tree]

    assert preview.remove_preview(objects) == 3
    assert {obj.name: _slots(obj) for obj in objects} == before
    assert not any(preview.has_preview(obj) for obj in objects)
    assert preview.remove_preview(objects) == 0


def test_operators_apply_and_remove_the_preview_of_the_active_volume(addon):
    bpy = addon
    from sh_probes_addon.blender import preview_graph, props

    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.object
    own = bpy.data.materials.new("own")
    cube.data.materials.append(own)
    volume_object = bpy.data.objects.new("Probes", None)
    bpy.context.scene.collection.objects.link(volume_object)
    volume_object.sh_probes.is_volume = True
    assert not bpy.ops.sh_probes.apply_preview.poll()  # no bake yet
    props.store_volume(volume_object, synthetic_volume(6, with_lamps=False, resolution=(2, 2, 2)))
    cube.select_set(True)
    bpy.context.view_layer.objects.active = volume_object
    assert bpy.ops.sh_probes.apply_preview.poll()
    assert bpy.ops.sh_probes.apply_preview() == {"FINISHED"}
    assert cube.material_slots[0].material.name == preview_graph.preview_name("Probes")
    assert "bands not previewed: 6" in bpy.data.node_groups[preview_graph.preview_name("Probes")].description
    assert bpy.ops.sh_probes.apply_preview(band_4=False) == {"FINISHED"}  # the faster bands 0-2 preview
    assert "bands not previewed: 4, 6" in bpy.data.node_groups[preview_graph.preview_name("Probes")].description
    assert bpy.data.images[preview_graph.ATLAS_PREFIX + "Probes"].size[0] == 9 * 5 * (2 + 2)  # 9 coefficients
    bpy.context.view_layer.objects.active = cube
    assert bpy.ops.sh_probes.remove_preview() == {"FINISHED"}
    assert [slot.material for slot in cube.material_slots] == [own]
    assert not bpy.ops.sh_probes.remove_preview.poll()
