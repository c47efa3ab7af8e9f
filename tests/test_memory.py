"""The bake's memory estimate (``memory``) with a visibility grid finer than the probes: its shadow rays
and its stored visibility, counted by hand."""

import pytest

from sh_probes_addon import memory


def _estimate(nodes, lamps=3, on_the_fly=2):
    # 1000 probes of 9 coefficients with gradients, 10 per render batch of 64 pixels, 16 shadow rays.
    return memory.estimate_bake_memory(100.0, 0, 0, 1000, 9, True, lamps, on_the_fly, 16, 10, 64,
                                       visibility_nodes=nodes)


def test_refinement_one_is_the_estimate_without_a_visibility_grid():
    plain = memory.estimate_bake_memory(100.0, 0, 0, 1000, 9, True, 3, 2, 16, 10, 64)
    assert _estimate(1).to_dict() == plain.to_dict()
    # Per probe 3 lamps x 16 rays at 64 bytes, and 2 stored visibilities of 4 bytes in 8 copies.
    assert plain.batch_mb == pytest.approx(10 * (2 * 64 * 256 + 3 * 16 * 64) / 2**20, rel=1e-12)
    assert plain.components["volume"] == pytest.approx(8 * 1000 * 4 * (3 * 9 * 4 + 3 + 2) / 2**20, rel=1e-12)


def test_a_refined_grid_adds_its_nodes_rays_and_visibilities():
    """4 x 4 x 4 nodes per probe: each of the 2 on-the-fly lamps casts 16 rays from 64 nodes on top of the
    probe's own 3 x 16, and stores 64 visibilities per probe instead of 1."""
    plain, refined = _estimate(1), _estimate(64)
    assert refined.batch_mb - plain.batch_mb == pytest.approx(10 * 2 * 64 * 16 * 64 / 2**20, rel=1e-12)
    assert refined.components["volume"] - plain.components["volume"] == pytest.approx(
        8 * 1000 * 4 * 2 * 63 / 2**20, rel=1e-12)
    assert refined.peak_mb == pytest.approx(sum(refined.components.values()))
    assert _estimate(64, lamps=1, on_the_fly=0).to_dict() == _estimate(1, lamps=1, on_the_fly=0).to_dict()


def test_shadow_ray_points_per_probe():
    assert memory.shadow_ray_points(3, 2, 1) == 3  # the probe's own rays are the on-the-fly lamps' nodes
    assert memory.shadow_ray_points(3, 2, 8) == 3 + 2 * 8
    assert memory.shadow_ray_points(3, 0, 8) == 3
