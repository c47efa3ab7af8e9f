"""The bake's visibility grid (BakeSettings.visibility_refinement) against a sun's shadow edge in closed form.

A sun of angular diameter 2 degrees shines straight down past the edge x = 0 of a black roof 2 m above a
row of three probes (x = -1, 0, 1; the middle one in the penumbra, 3.5 cm either side of the edge). Off
the penumbra the sun's irradiance on an upward surface is its strength where x > 0 and 0 where x < 0,
and the world and the roof are black, so that is the whole irradiance. Interpolated between the probes
the edge is spread over 2 m; on a grid of 4 nodes per probe cell along x, over one fine cell (the y and z
refinements, 2 and 3, leave it as it is but lay the nodes out in three dimensions).
"""

import numpy as np
import pytest

pytestmark = pytest.mark.render

STRENGTH = 2.0
ANGLE_DEGREES = 2.0
SHADOW_RAYS = 16
# Points on the probes' plane at least one fine cell (0.25 m) from the edge, off the penumbra.
QUERY_X = np.array([-1.4, -1.0, -0.75, -0.5, -0.3, 0.3, 0.5, 0.75, 1.0, 1.4])


def _edge_scene(blender):
    import scenes

    scene = blender.context.scene
    scenes.world(scene)
    scenes.quad(scene, "roof", (-5.0, 0.0, 3.0), (0.0, 0.0, -1.0), 10.0, scenes.material("black", (0.0,) * 3))
    light = blender.data.lights.new("sun", 'SUN')  # shines along its -Z: straight down
    light.energy = STRENGTH
    light.angle = np.radians(ANGLE_DEGREES)
    scene.collection.objects.link(blender.data.objects.new("sun", light))
    return scene, scenes.volume(scene, (0.0, 0.0, 1.0), (1.5, 0.1, 0.1))


def _bake(scene, volume, refinement, messages):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    before = scene_state.snapshot(scene)
    settings = BakeSettings(
        resolution=(3, 1, 1), lmax=1, samples=4, capture_resolution=4, gradient_mode="NONE",
        lamp_mode="ON_THE_FLY", emissive_lamps=False, shadow_rays=SHADOW_RAYS, visibility_refinement=refinement)
    result = bake_volume(scene, volume, settings, progress=lambda fraction, message: messages.append(message))
    assert scene_state.snapshot(scene) == before
    return result


def _query():
    points = np.stack([QUERY_X, np.zeros_like(QUERY_X), np.ones_like(QUERY_X)], axis=-1)
    return points, np.broadcast_to([0.0, 0.0, 1.0], points.shape)


def _truth(points):
    """The sun's irradiance (N, 3) on upward surfaces off the penumbra: its strength where lit, 0 in the
    roof's shadow (the world and the roof are black)."""
    return np.where(points[:, :1] > 0.0, STRENGTH, 0.0) * np.ones(3)


def test_a_refined_grid_puts_the_shadow_edge_where_it_is(blender, monkeypatch):
    from sh_probes_addon.blender import bake
    from sh_probes_addon.blender.lamps import lamp_visibility

    scene, volume = _edge_scene(blender)
    points, normals = _query()
    monkeypatch.setattr(bake, "NODE_RAYS_WORTH_A_LINE", 72 * SHADOW_RAYS)  # this tiny bake's node rays get a line
    coarse_messages, fine_messages = [], []
    coarse = _bake(scene, volume, 1, coarse_messages)
    fine = _bake(scene, volume, (4, 2, 3), fine_messages)  # 4 nodes along x per probe cell, 2 along y, 3 along z
    assert "batch 1/1: casting 1,152 shadow rays at 72 visibility nodes" in fine_messages
    assert not any("visibility nodes" in message for message in coarse_messages)

    # Refinement 1 is the probes' own shadow rays, bit for bit (the volume's visibility grid is the probes').
    probes = coarse.volume.probe_positions().reshape(-1, 3)
    depsgraph = blender.context.evaluated_depsgraph_get()
    own = lamp_visibility(scene, depsgraph, coarse.volume.lamps, probes, SHADOW_RAYS, 0, probe_ids=np.arange(3))
    assert np.array_equal(coarse.volume.lamp_visibility.reshape(1, 3), own)
    assert own[0, 0] == 0.0 and 0.2 < own[0, 1] < 0.8 and own[0, 2] == 1.0  # the middle probe is in the penumbra

    truth = _truth(points)
    coarse_error = np.abs(coarse.volume.irradiance(points, normals) - truth)
    fine_error = np.abs(fine.volume.irradiance(points, normals) - truth)
    assert np.max(coarse_error) > 0.2 * STRENGTH  # visibility interpolated across the probes' 1 m cells
    np.testing.assert_allclose(fine_error, 0.0, atol=1e-6 * STRENGTH)
    # Every node, where the volume says it is, holds its own side of the edge (all off the penumbra).
    nodes = fine.volume.visibility_positions()
    assert nodes.shape == (12, 2, 3, 3) and np.min(np.abs(nodes[..., 0])) == pytest.approx(0.125)
    np.testing.assert_array_equal(fine.volume.lamp_visibility[0], nodes[..., 0] > 0.0)

    # The on-the-fly part is the lamp's closed form times the interpolated visibility, nothing else.
    for result in (coarse, fine):
        lamp_part = result.volume.irradiance(points, normals) - result.volume.irradiance(
            points, normals, include_lamps=False)
        expected = result.volume.visibility_at(points, normals)[0][:, None] * result.volume.lamps[0].direct_irradiance(
            points, normals)
        np.testing.assert_allclose(lamp_part, expected, rtol=1e-12, atol=1e-12)

    # The report counts what was cast: the 16-ray sun from 3 probes, and from 3 x 24 nodes.
    assert coarse.report["visibility"] == {"refinement": [1, 1, 1], "on_the_fly_lamps": 1, "nodes": 3,
                                           "shadow_rays": {"probes": 3 * SHADOW_RAYS, "nodes": 0, "node_survey": 0,
                                                           "points": 0, "point_survey": 0},
                                           "node_seconds": 0.0}
    refined = fine.report["visibility"]
    assert refined["refinement"] == [4, 2, 3] and refined["nodes"] == 72
    # No node surveys its 16 directions: the 36 in the roof's shadow (x < 0) hit its front face, so none
    # can be inside anything (a ray from inside a solid first hits a back face), and none casts again.
    assert refined["shadow_rays"] == {"probes": 3 * SHADOW_RAYS, "nodes": 72 * SHADOW_RAYS, "node_survey": 0,
                                      "points": 0, "point_survey": 0}
    assert 0.0 < refined["node_seconds"] == fine.report["timings"]["visibility"] < fine.report["timings"]["total"]


def test_a_default_fixed_bake_refines_by_4_and_writes_what_the_file_format_says(blender):
    """The default refinement is 4 on every axis: the edge sits where it is, and the file is version 2 with
    4 x 4 x 4 visibility channels per lamp; without an on-the-fly lamp there is nothing to refine, so the
    bake stores refinement 1 and the file stays version 1 (docs/file-format.md, "Versioning")."""
    import io

    import OpenEXR

    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene, volume = _edge_scene(blender)
    tiny = dict(resolution=(3, 1, 1), lmax=1, samples=4, capture_resolution=4, gradient_mode="NONE",
                emissive_lamps=False, shadow_rays=SHADOW_RAYS)
    lit = bake_volume(scene, volume, BakeSettings(**tiny)).volume
    assert BakeSettings().visibility_refinement == lit.visibility_refinement == (4, 4, 4)
    points, normals = _query()
    np.testing.assert_allclose(lit.irradiance(points, normals), _truth(points), atol=1e-6 * STRENGTH)
    header = OpenEXR.File(io.BytesIO(lit.to_bytes()), header_only=True).header()
    assert header["shProbesVersion"] == 2 and header["shProbesLampCount"] == 1
    np.testing.assert_array_equal(header["shProbesVisibilityRefinement"], [4, 4, 4])
    channels = OpenEXR.File(io.BytesIO(lit.to_bytes()), separate_channels=True).channels()
    assert {name for name in channels if name.startswith("lamp.")} == {
        f"lamp.0.visibility.{a}.{b}.{c}" for a in range(4) for b in range(4) for c in range(4)}

    unlit = bake_volume(scene, volume, BakeSettings(**tiny, include_lamps=False)).volume
    assert unlit.settings["visibility_refinement"] == [4, 4, 4] and unlit.visibility_refinement == (1, 1, 1)
    header = OpenEXR.File(io.BytesIO(unlit.to_bytes()), header_only=True).header()
    assert header["shProbesVersion"] == 1 and "shProbesVisibilityRefinement" not in header


def _black_slab_under_a_hard_sun(blender, bottom, top):
    """A black slab from z = ``bottom`` to ``top`` over the whole volume, under a hard sun straight down, in a
    volume of two probes at z = 0.5 and 1.5, baked at refinement 4 along z (nodes z = 0.125, 0.375, ...)."""
    import scenes
    from sh_probes_addon.blender import scene_building
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings

    scene = blender.context.scene
    scenes.world(scene)
    scene_building.slab(scene.collection, "slab", (-3.0, -3.0, bottom), (3.0, 3.0, top),
                        scenes.material("black", (0.0,) * 3))
    light = blender.data.lights.new("sun", 'SUN')
    light.energy, light.angle = STRENGTH, 0.0
    scene.collection.objects.link(blender.data.objects.new("sun", light))
    volume = scenes.volume(scene, (0.0, 0.0, 1.0), (1.0, 1.0, 1.0))
    settings = BakeSettings(resolution=(1, 1, 2), lmax=1, samples=4, capture_resolution=4, gradient_mode="NONE",
                            lamp_mode="ON_THE_FLY", emissive_lamps=False, visibility_refinement=(1, 1, 4))
    return bake_volume(scene, volume, settings)


def test_nodes_inside_a_solid_move_out_so_its_lit_top_stays_lit(blender):
    """A thick black floor (top at z = 0.9) under a hard sun, two probes at z = 0.5 (inside it) and 1.5: at
    refinement 4 along z the nodes sit at z = 0.125, 0.375, ..., one of them 2.5 cm under the top, which
    would read 0 and take the floor's lit top down to 0.14 of the sun. Moved out, the top reads the sun."""
    result = _black_slab_under_a_hard_sun(blender, -1.0, 0.9)
    points = np.array([[0.0, 0.0, 0.91], [0.5, -0.3, 0.92], [-0.7, 0.6, 0.95]])
    normals = np.broadcast_to([0.0, 0.0, 1.0], points.shape)
    np.testing.assert_allclose(result.volume.irradiance(points, normals), STRENGTH, rtol=1e-6)
    nodes_z = result.volume.visibility_positions()[0, 0, :, 2]
    assert nodes_z[3] == pytest.approx(0.875)  # the grid keeps its positions; only the rays start elsewhere
    assert result.volume.lamp_visibility[0, 0, 0].tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # The 4 nodes inside the floor are surveyed (their rays leave it through its top's back face), not the 4
    # lit ones; the one that moves casts its ray again.
    assert result.report["visibility"]["shadow_rays"]["node_survey"] == 4 * 16
    assert result.report["visibility"]["shadow_rays"]["nodes"] == 8 + 1


def test_the_lit_top_of_a_thin_shelf_reads_the_sun_not_its_shadow_below(blender):
    """A black shelf 3 cm thick (z = 0.92 to 0.95) under a hard sun, two probes at z = 0.5 and 1.5: at
    refinement 4 along z the node layers z = 0.875 (under the shelf, in its shadow) and 1.125 (lit) hold
    its top between them, at the point a blend that reads 0.3 of the sun. Read on the open side, the top
    reads the sun exactly, and a point under the shelf still reads its shadow."""
    baked = _black_slab_under_a_hard_sun(blender, 0.92, 0.95).volume
    assert baked.lamp_visibility[0, 0, 0].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
    top = np.array([[0.0, 0.0, 0.951], [0.5, -0.3, 0.951], [-0.7, 0.6, 0.96]])
    up = np.broadcast_to([0.0, 0.0, 1.0], top.shape)
    np.testing.assert_allclose(baked.irradiance(top, up), STRENGTH, rtol=1e-6)
    at_point = baked.visibility_at(top, up, open_side=False)[0]
    np.testing.assert_allclose(at_point, (top[:, 2] - 0.875) / 0.25, rtol=1e-6)  # 0.30 to 0.34 of the sun
    under = np.array([[0.2, 0.1, 0.5]])
    np.testing.assert_allclose(baked.irradiance(under, up[:1]), 0.0, atol=1e-9)
