"""Fixed partition of the probes, and merging parts back into the single-machine volume (bpy-free)."""

import io
import json

import numpy as np
import OpenEXR
import pytest

from sh_probes_addon import partition, validity
from sh_probes_addon.errors import BakeError, SHProbesError
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.volume import ProbeVolume
from volumes import full_volume, split_into_parts

RESOLUTIONS = [(1, 1, 1), (3, 1, 1), (2, 3, 5), (7, 1, 2), (64, 64, 16)]
RENDER_SIZES = [1, 2, 3, 7, 256, 10**6]
COUNTS = [1, 2, 3, 5, 8, 1000]


# Partition ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("resolution", RESOLUTIONS)
@pytest.mark.parametrize("size", RENDER_SIZES)
def test_every_probe_is_in_exactly_one_part_for_any_count(resolution, size):
    total = int(np.prod(resolution))
    for count in COUNTS:
        covered = np.concatenate([partition.part_probes(resolution, size, index, count) for index in range(count)])
        assert covered.dtype == np.int64
        assert np.array_equal(np.bincount(covered, minlength=total), np.ones(total, dtype=np.int64)), count


@pytest.mark.parametrize("resolution", RESOLUTIONS)
@pytest.mark.parametrize("size", RENDER_SIZES)
def test_render_batches_are_consecutive_runs_independent_of_the_split(resolution, size):
    total = int(np.prod(resolution))
    render = partition.render_batches(resolution, size)
    # Closed form: render batch r holds probes [r * P, min((r + 1) * P, total)), i.e. it starts at r * P,
    # has that many probes, and the batches laid end to end count 0, 1, ..., total - 1.
    starts = range(0, total, size)
    assert [int(probes[0]) for probes in render] == list(starts)
    assert [len(probes) for probes in render] == [min(size, total - start) for start in starts]
    assert np.array_equal(np.concatenate(render), np.arange(total))
    flat = np.arange(total)
    for count in COUNTS:
        for index in range(min(count, 12)):
            selected = partition.part_render_batches(resolution, size, index, count)
            assert selected == np.flatnonzero(np.arange(len(render)) % count == index).tolist()
            # The probes whose render batch p // P falls to this index.
            expected = flat[(flat // size) % count == index]
            assert np.array_equal(partition.part_probes(resolution, size, index, count), expected)


def test_round_robin_balances_the_parts():
    resolution, size = (64, 64, 16), 100  # 655 full render batches and one of 36 probes
    for count in (2, 3, 7, 64):
        sizes = [partition.part_probes(resolution, size, index, count).size for index in range(count)]
        assert sum(sizes) == 64 * 64 * 16
        assert max(sizes) - min(sizes) <= size


def test_part_metadata_is_compact_and_describes_the_part():
    meta = partition.part_metadata((64, 64, 16), 256, 3, 8)
    assert meta == {
        "part": {"index": 3, "count": 8},
        "probes": {"partition": partition.PARTITION, "probes_per_render": 256, "render_batches": 256, "count": 8192},
    }
    assert len(json.dumps(partition.part_metadata((64, 64, 16), 1, 999, 1000))) < 200
    assert partition.part_file_name(3, 8) == "chunk_0003_of_0008.exr"


@pytest.mark.parametrize(
    "call, argument",
    [
        (lambda: partition.render_batches((4, 0, 1), 2), "resolution"),
        (lambda: partition.render_batches((4, 1), 2), "resolution"),
        (lambda: partition.render_batches((4, 1, 1), 0), "probes_per_render"),
        (lambda: partition.part_probes((4, 1, 1), 1, 3, 3), "index"),
        (lambda: partition.part_probes((4, 1, 1), 1, -1, 3), "index"),
        (lambda: partition.part_probes((4, 1, 1), 1, 0, 0), "count"),
        (lambda: partition.part_file_name(1.5, 3), "index"),
    ],
)
def test_bad_partition_arguments_name_the_argument(call, argument):
    with pytest.raises(ValueError, match=argument):
        call()


@pytest.mark.parametrize("count", [1, 2, 3, 9])
def test_merge_equals_the_single_machine_bake_bit_for_bit(rng, count):
    full = full_volume(rng)
    parts = split_into_parts(full, 7, count, outside=123.0)  # whatever lies outside a part is ignored
    order = rng.permutation(count)
    merged = partition.merge([parts[i] for i in order], names=[f"p{i}.exr" for i in order])
    single = partition.apply_neighbour_steps(full)
    assert merged.allclose(single, rtol=0.0, atol=0.0, ignore=("metadata",)), merged.differences(single)
    assert merged.settings["part"] == [0, 1] and "chunk" not in merged.settings
    assert merged.metadata["merged_from"] == {"part_count": count, "partition": partition.PARTITION,
                                              "probes_per_render": 7}
    assert "part" not in merged.metadata and "probes" not in merged.metadata
    assert merged.metadata["scene_hash"] == "5ca1ab1e"
    # Independently of the dilation code: valid probes keep their baked values exactly.
    valid = np.isin(full.probe_state, (validity.VALID, validity.RELOCATED))
    assert np.array_equal(merged.coefficients[valid], full.coefficients[valid])
    # Gradients are slope-limited (tests/test_gradients.py); only VALID probes keep one at all.
    assert not np.any(merged.gradients[merged.probe_state != validity.VALID])
    assert np.array_equal(merged.lamp_visibility, full.lamp_visibility)
    assert np.array_equal(merged.noise, full.noise)
    assert np.array_equal(merged.probe_state[valid], full.probe_state[valid])
    assert set(np.unique(merged.probe_state[~valid])) <= {validity.DILATED, validity.INVALID}
    assert np.any(merged.probe_state == validity.DILATED)


def test_merge_of_refined_parts_equals_the_whole_bit_for_bit(rng, tmp_path):
    """Each part carries its probes' blocks of visibility nodes, through its file (format version 2)."""
    full = full_volume(rng, refinement=(2, 1, 3))
    parts = split_into_parts(full, 7, 3, outside=123.0)
    for index, part in enumerate(parts):
        part.save(tmp_path / f"part{index}.exr")
    loaded = [ProbeVolume.load(tmp_path / f"part{index}.exr") for index in (2, 0, 1)]
    assert all(part.visibility_refinement == (2, 1, 3) for part in loaded)
    merged = partition.merge(loaded)
    assert merged.visibility_refinement == (2, 1, 3) and merged.lamp_visibility.shape == (2, 8, 3, 15)
    assert np.array_equal(merged.lamp_visibility, full.lamp_visibility)
    single = partition.apply_neighbour_steps(full)
    assert merged.allclose(single, rtol=0.0, atol=0.0, ignore=("metadata",)), merged.differences(single)
    # Each part holds the nodes of its own probes only: no part alone has the whole grid.
    assert all(not np.array_equal(part.lamp_visibility, full.lamp_visibility) for part in parts)


def test_parts_of_different_visibility_refinement_are_refused(rng):
    refined = split_into_parts(full_volume(rng, refinement=(2, 1, 3)), 7, 3)
    plain = split_into_parts(full_volume(rng), 7, 3)
    message = _refusal([refined[0], plain[1], refined[2]], ["a.exr", "b.exr", "c.exr"])
    assert "b.exr is not from the same bake as a.exr: visibility refinement (1, 1, 1) differs from (2, 1, 3)" in message


def test_parts_from_before_the_visibility_grid_still_merge(rng):
    """Part files written before the refinement existed: format version 1, no visibility_refinement setting
    (and no relocation: version 3)."""
    full = full_volume(rng)
    full = full.blended_plainly()
    parts = split_into_parts(full, 7, 3)

    def older(part):
        settings = {key: value for key, value in part.settings.items() if key != "visibility_refinement"}
        data = part.replace(settings=settings).to_bytes()
        assert OpenEXR.File(io.BytesIO(data), header_only=True).header()["shProbesVersion"] == 1
        return ProbeVolume.from_bytes(data)

    merged = partition.merge([older(part) for part in parts])
    assert merged.visibility_refinement == (1, 1, 1)
    assert np.array_equal(merged.lamp_visibility, full.lamp_visibility)
    assert merged.allclose(partition.merge(parts), rtol=0.0, atol=0.0, ignore=("settings",))


def test_merge_without_gradients(rng):
    full = full_volume(rng, resolution=(5, 2, 2), lmax=1, gradients=False)
    merged = partition.merge(split_into_parts(full, 3, 4))
    assert merged.gradients is None
    assert merged.allclose(partition.apply_neighbour_steps(full), rtol=0.0, atol=0.0)


def test_dilation_runs_after_the_merge_across_parts():
    # 3 x 1 x 1 probes, one per render batch, three parts: the middle probe is invalid and its only
    # neighbours live in the other two parts, so only a post-merge dilation can fill it: the mean of
    # the two (both at distance 1, weight 1).
    coefficients = np.zeros((3, 1, 1, 1, 3))
    coefficients[0, 0, 0, 0] = [1.0, 2.0, 3.0]
    coefficients[1, 0, 0, 0] = [-50.0, -50.0, -50.0]  # junk from inside geometry
    coefficients[2, 0, 0, 0] = [3.0, 6.0, 0.5]
    full = ProbeVolume(
        resolution=(3, 1, 1), world_from_grid=np.diag([2.0, 1.0, 1.0, 1.0]), lmax=0,
        coefficients=coefficients, probe_state=[[[0]], [[3]], [[0]]],
        settings=BakeSettings(resolution=(3, 1, 1), lmax=0, dilation_radius=1, probes_per_render=1).to_dict(),
        metadata={"scene_hash": "abc"},
    )
    merged = partition.merge(split_into_parts(full, 1, 3))
    assert np.array_equal(merged.coefficients[1, 0, 0, 0], np.float32([2.0, 4.0, 1.75]))
    assert merged.probe_state.ravel().tolist() == [validity.VALID, validity.DILATED, validity.VALID]
    assert np.array_equal(merged.coefficients[[0, 2]], coefficients[[0, 2]].astype(np.float32))


def test_merge_is_idempotent_and_order_free(rng):
    full = full_volume(rng)
    parts = split_into_parts(full, 7, 3)
    once = partition.merge(parts).to_bytes()
    assert partition.merge(parts).to_bytes() == once
    assert partition.merge(parts[::-1]).to_bytes() == once
    # A part baked again (here: the same file written anew) changes nothing.
    rerun = ProbeVolume.from_bytes(parts[1].to_bytes(), "chunk_0001_of_0003.exr")
    assert partition.merge([parts[0], rerun, parts[2]]).to_bytes() == once
    # The neighbour steps are idempotent too: a second pass finds nothing new to fill.
    merged = ProbeVolume.from_bytes(once)
    assert partition.apply_neighbour_steps(merged).to_bytes() == once


def _with(volume, **changes):
    return volume.replace(**changes)


def _refusal(parts, names):
    with pytest.raises(BakeError) as caught:
        partition.merge(parts, names=names)
    assert isinstance(caught.value, SHProbesError)
    return str(caught.value)


def test_missing_parts_are_named(rng):
    parts = split_into_parts(full_volume(rng), 7, 4)
    message = _refusal([parts[0], parts[2]], ["a.exr", "c.exr"])
    assert "missing parts 1/4, 3/4" in message and "2 of 4" in message


def test_repeated_part_is_named(rng):
    parts = split_into_parts(full_volume(rng), 7, 3)
    message = _refusal(parts + [parts[1]], ["p0.exr", "p1.exr", "p2.exr", "p1-again.exr"])
    assert "part 1/3 is given twice" in message and "p1.exr" in message and "p1-again.exr" in message


@pytest.mark.parametrize(
    "change, expected",
    [
        (lambda p: _with(p, metadata=dict(p.metadata, scene_hash="0ther")), "scene hash"),
        (lambda p: _with(p, metadata=dict(p.metadata, blender_version="4.5.3")), "Blender version"),
        (lambda p: _with(p, settings=dict(p.settings, samples=p.settings["samples"] + 1)), "setting samples"),
        (lambda p: _with(p, lamps=p.lamps[:1], lamp_visibility=p.lamp_visibility[:1]), "lamps"),
        (lambda p: _with(p, world_from_grid=p.world_from_grid + np.diag([0.0, 0.0, 1e-6, 0.0])), "transform"),
        (lambda p: _with(p, lmax=1, coefficients=p.coefficients[..., :4, :], gradients=p.gradients[..., :4, :]),
         "SH order"),
        (lambda p: _with(p, gradients=None), "gradients"),
    ],
)
def test_parts_of_different_bakes_are_refused(rng, change, expected):
    parts = split_into_parts(full_volume(rng), 7, 3)
    message = _refusal([parts[0], change(parts[1]), parts[2]], ["a.exr", "b.exr", "c.exr"])
    assert "b.exr is not from the same bake as a.exr" in message and expected in message


def test_parts_of_different_splits_are_refused(rng):
    full = full_volume(rng)
    message = _refusal([split_into_parts(full, 7, 3)[0], split_into_parts(full, 7, 4)[1]], ["a.exr", "b.exr"])
    assert "b.exr is not from the same bake as a.exr: part count 4 differs from 3" in message
    message = _refusal([split_into_parts(full, 7, 2)[0], split_into_parts(full, 5, 2)[1]], ["a.exr", "b.exr"])
    assert "probes per render 5 differs from 7" in message


def test_other_grid_is_refused(rng):
    a = split_into_parts(full_volume(rng, resolution=(4, 3, 5)), 7, 2)[0]
    b = split_into_parts(full_volume(rng, resolution=(4, 3, 6)), 7, 2)[1]
    b = _with(b, settings=dict(a.settings, part=[1, 2]))
    assert "grid resolution (4, 3, 6) differs from (4, 3, 5)" in _refusal([a, b], ["a.exr", "b.exr"])


def test_finished_and_merged_volumes_are_not_parts(rng):
    full = full_volume(rng)
    parts = split_into_parts(full, 7, 2)
    assert "full.exr is a finished volume, not a part" in _refusal([parts[0], full], ["p0.exr", "full.exr"])
    merged = partition.merge(parts)
    assert "m.exr is already a merged volume" in _refusal([merged], ["m.exr"])
    assert not partition.is_part(merged) and all(partition.is_part(p) for p in parts)


def test_parts_with_broken_part_metadata_are_refused(rng):
    parts = split_into_parts(full_volume(rng), 7, 2)
    no_hash = _with(parts[1], metadata={k: v for k, v in parts[1].metadata.items() if k != "scene_hash"})
    assert "b.exr has no scene hash" in _refusal([parts[0], no_hash], ["a.exr", "b.exr"])
    other_rule = _with(parts[1], metadata=dict(parts[1].metadata, probes=dict(parts[1].metadata["probes"],
                                                                             partition="contiguous-v0")))
    assert "b.exr was split by partition 'contiguous-v0'" in _refusal([parts[0], other_rule], ["a.exr", "b.exr"])
    wrong_count = _with(parts[1], metadata=dict(parts[1].metadata, probes=dict(parts[1].metadata["probes"], count=1)))
    assert "b.exr describes its probes as" in _refusal([parts[0], wrong_count], ["a.exr", "b.exr"])
    bad_index = _with(parts[1], metadata=dict(parts[1].metadata, part={"index": 5, "count": 2}))
    assert "b.exr has unreadable part metadata" in _refusal([parts[0], bad_index], ["a.exr", "b.exr"])
    assert "no parts" in _refusal([], [])


def test_parts_written_before_the_rename_still_merge(rng):
    """Part files of earlier versions say ``chunk`` (metadata and settings) and ``render_chunks``."""
    full = full_volume(rng)
    parts = split_into_parts(full, 7, 3)

    def legacy(part):
        metadata = {("chunk" if key == "part" else key): value for key, value in part.metadata.items()}
        metadata["probes"] = {("render_chunks" if key == "render_batches" else key): value
                              for key, value in metadata["probes"].items()}
        settings = {("chunk" if key == "part" else key): value for key, value in part.settings.items()}
        return ProbeVolume.from_bytes(_with(part, metadata=metadata, settings=settings).to_bytes())

    old = [legacy(part) for part in parts]
    assert all(partition.is_part(part) for part in old)
    expected = partition.merge(parts)
    for merged in (partition.merge(old), partition.merge([old[0], parts[1], old[2]])):
        assert merged.allclose(expected, rtol=0.0, atol=0.0), merged.differences(expected)
        assert merged.settings == expected.settings and merged.metadata == expected.metadata
    assert BakeSettings.from_dict(old[1].settings).part == (1, 3)
