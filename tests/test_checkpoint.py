"""The bpy-free checkpoint (``checkpoint``) and memory estimate (``memory``): manifests, batch files,
integrity, and the estimate's arithmetic against hand-computed sizes and the process's own memory."""

import hashlib
import io
import json
import os

import numpy as np
import pytest

from sh_probes_addon import capture, checkpoint, memory
from sh_probes_addon.errors import BakeError
from sh_probes_addon.settings import BakeSettings


def _manifest(**changes):
    values = dict(
        scene_hash="blend:abc", world_from_grid=np.eye(4) * 0.1 + np.diag([0, 0, 0, 0.9]),
        settings=BakeSettings(resolution=(3, 2, 1)).to_dict(), blender_version="5.0.1", capture_path="TILED",
        probes_per_render=2, render_batch_count=3, light_paths={"max_bounces": 4, "use_fast_gi": False},
        lamps=[{"name": "Sun", "kind": "SUN"}])
    values.update(changes)
    return checkpoint.bake_manifest(**values)


def _arrays(rng, n=2):
    return {"coefficients": rng.standard_normal((n, 4, 3)).astype(np.float32),
            "probe_state": np.arange(n, dtype=np.uint8)}


def _shapes(arrays):
    return {name: (value.shape, value.dtype) for name, value in arrays.items()}


# Manifests ---------------------------------------------------------------------------------------


def test_identical_manifests_agree_after_a_json_round_trip():
    manifest = _manifest()
    assert checkpoint.manifest_difference(json.loads(json.dumps(manifest)), _manifest()) is None


@pytest.mark.parametrize("change, named", [
    ({"scene_hash": "blend:abd"}, "scene"),
    ({"blender_version": "4.5.3"}, "Blender version '4.5.3' differs from this bake's '5.0.1'"),
    ({"world_from_grid": np.eye(4) * 0.1 + np.diag([0, 0, 0, 0.9]) + np.nextafter(0, 1)}, "volume transform"),
    ({"settings": BakeSettings(resolution=(3, 2, 1), samples=65).to_dict()},
     "setting samples 65 differs from this bake's 64"),
    ({"settings": BakeSettings(resolution=(3, 2, 1), seed=7).to_dict()}, "setting seed 7"),
    ({"light_paths": {"max_bounces": 5, "use_fast_gi": False}}, "Cycles light path setting max_bounces 5"),
    ({"lamps": [{"name": "Sun", "kind": "POINT"}]}, "lamps differ"),
    ({"capture_path": "PANORAMA"}, "capture path 'PANORAMA'"),
    ({"probes_per_render": 3}, "probes per render 3"),
    ({"settings": BakeSettings(resolution=(3, 2, 1), visibility_refinement=(2, 1, 3)).to_dict()},
     "setting visibility_refinement [2, 1, 3] differs from this bake's [4, 4, 4]"),  # the default
])
def test_every_input_that_changes_the_result_is_named(change, named):
    assert named in checkpoint.manifest_difference(_manifest(**change), _manifest())


# Batch files --------------------------------------------------------------------------------------


def test_a_batch_reads_back_bit_for_bit_with_its_notes(tmp_path, rng):
    ours = checkpoint.Checkpoint.open(tmp_path / "ck", _manifest())
    arrays = _arrays(rng)
    ours.write_batch(1, arrays, {"invalid_found": np.int64(2), "warnings": ["w"], "auto": {"x": np.float64(0.1)}})
    found, notes = ours.read_batch(1, _shapes(arrays))
    for name, value in arrays.items():
        assert found[name].tobytes() == value.tobytes() and found[name].dtype == value.dtype
    assert notes == {"invalid_found": 2, "warnings": ["w"], "auto": {"x": 0.1}, "batch": 1}
    assert ours.read_batch(0, _shapes(arrays)) is None and ours.rejected == []


def test_a_refined_batch_reads_back_and_another_refinement_is_refused(tmp_path, rng):
    """The Bake stores lamp_visibility as (lamps, probes, kx ky kz)."""
    settings = BakeSettings(resolution=(3, 2, 1), visibility_refinement=(2, 1, 3)).to_dict()
    ours = checkpoint.Checkpoint.open(tmp_path / "ck", _manifest(settings=settings))
    arrays = dict(_arrays(rng), lamp_visibility=rng.uniform(size=(2, 2, 6)).astype(np.float32))
    ours.write_batch(0, arrays, {})
    found, _ = ours.read_batch(0, _shapes(arrays))
    assert found["lamp_visibility"].tobytes() == arrays["lamp_visibility"].tobytes()
    ours.write_batch(1, arrays, {})
    unrefined = dict(_shapes(arrays), lamp_visibility=((2, 2, 1), np.float32))
    assert ours.read_batch(1, unrefined) is None and "lamp_visibility is float32(2, 2, 6)" in ours.rejected[-1][1]


def _damage_truncate(data):
    return data[: len(data) // 2]


def _damage_flip(data):
    return data[:-7] + bytes([data[-7] ^ 0x10]) + data[-6:]


def _damage_empty(_data):
    return b""


@pytest.mark.parametrize("damage", [_damage_truncate, _damage_flip, _damage_empty])
def test_a_damaged_batch_file_is_refused_and_deleted(tmp_path, rng, damage):
    ours = checkpoint.Checkpoint.open(tmp_path / "ck", _manifest())
    arrays = _arrays(rng)
    ours.write_batch(0, arrays, {})
    path = ours.batch_path(0)
    with open(path, "rb") as handle:
        data = handle.read()
    with open(path, "wb") as handle:
        handle.write(damage(data))
    assert ours.read_batch(0, _shapes(arrays)) is None
    assert len(ours.rejected) == 1 and ours.rejected[0][0] == 0
    assert not os.path.exists(path)


def test_a_batch_file_of_another_manifest_or_batch_or_shape_is_refused(tmp_path, rng):
    folder = tmp_path / "ck"
    arrays = _arrays(rng)
    theirs = checkpoint.Checkpoint.open(folder, _manifest(scene_hash="blend:other"))
    theirs.write_batch(0, arrays, {})
    ours = checkpoint.Checkpoint(folder, _manifest())
    assert ours.read_batch(0, _shapes(arrays)) is None and "another manifest" in ours.rejected[-1][1]

    ours = checkpoint.Checkpoint.open(folder, _manifest())
    ours.write_batch(0, arrays, {})
    os.replace(ours.batch_path(0), ours.batch_path(2))  # a file under another batch's name
    assert ours.read_batch(2, _shapes(arrays)) is None and "another render batch" in ours.rejected[-1][1]

    ours.write_batch(1, arrays, {})
    wrong = dict(_shapes(arrays), coefficients=((2, 9, 3), np.float32))
    assert ours.read_batch(1, wrong) is None and "coefficients" in ours.rejected[-1][1]


# Opening a folder ---------------------------------------------------------------------------------


def test_resume_keeps_a_matching_checkpoint_and_drops_half_written_files(tmp_path, rng):
    folder = tmp_path / "ck"
    checkpoint.Checkpoint.open(folder, _manifest()).write_batch(0, _arrays(rng), {})
    (folder / ".chunk_000001.bin.1234.tmp").write_bytes(b"half")
    ours = checkpoint.Checkpoint.open(folder, _manifest(), resume=True)
    assert sorted(os.listdir(folder)) == ["chunk_000000.bin", "manifest.json"]
    assert ours.read_batch(0, _shapes(_arrays(rng))) is not None


def _old_batch_file(path, manifest, arrays, batch):
    """A batch file as versions before the rename wrote it: its notes say ``chunk``."""
    buffer = io.BytesIO()
    notes = np.frombuffer(json.dumps({"chunk": batch}).encode("utf-8"), dtype=np.uint8)
    np.savez(buffer, **arrays, notes_json=notes)
    payload = buffer.getvalue()
    digest = hashlib.sha256(json.dumps(manifest, sort_keys=True, separators=(",", ":")).encode("utf-8")).digest()
    path.write_bytes(checkpoint.MAGIC + digest + hashlib.sha256(payload).digest() + payload)


def test_a_checkpoint_written_before_the_rename_resumes(tmp_path, rng):
    """Older versions wrote ``render_chunks`` and setting ``chunk`` in the manifest and ``chunk`` in a
    batch file's notes: such a checkpoint still matches this bake, and its batch files read back."""
    folder = tmp_path / "ck"
    manifest = _manifest()
    old = {("render_chunks" if key == "render_batches" else key): value for key, value in manifest.items()}
    old["settings"] = {("chunk" if key == "part" else key): value for key, value in manifest["settings"].items()}
    checkpoint.Checkpoint.open(folder, old)
    arrays = _arrays(rng)
    _old_batch_file(folder / "chunk_000000.bin", old, arrays, 0)
    _old_batch_file(folder / "chunk_000001.bin", old, arrays, 2)  # a file under another batch's name
    assert checkpoint.manifest_difference(old, manifest) is None
    ours = checkpoint.Checkpoint.open(folder, manifest, resume=True)
    found, notes = ours.read_batch(0, _shapes(arrays))
    assert found["coefficients"].tobytes() == arrays["coefficients"].tobytes() and notes == {"chunk": 0}
    assert ours.read_batch(1, _shapes(arrays)) is None and "another render batch" in ours.rejected[-1][1]
    ours.write_batch(1, arrays, {})  # a batch rendered after the resume belongs to the same checkpoint
    assert checkpoint.Checkpoint.open(folder, manifest, resume=True).read_batch(1, _shapes(arrays)) is not None


def test_a_checkpoint_from_before_the_visibility_grid_resumes_at_refinement_1(tmp_path, rng):
    """Older manifests have no visibility_refinement setting and older batches a (lamps, probes) visibility:
    they resume a bake at refinement 1 with the same values, and a refined bake refuses them."""
    folder = tmp_path / "ck"
    manifest = _manifest(settings=BakeSettings(resolution=(3, 2, 1), visibility_refinement=1).to_dict())
    old = dict(manifest, settings={key: value for key, value in manifest["settings"].items()
                                   if key != "visibility_refinement"})
    checkpoint.Checkpoint.open(folder, old)
    visibility = rng.uniform(size=(2, 2)).astype(np.float32)
    _old_batch_file(folder / "chunk_000000.bin", old, dict(_arrays(rng), lamp_visibility=visibility), 0)
    assert checkpoint.manifest_difference(old, manifest) is None
    ours = checkpoint.Checkpoint.open(folder, manifest, resume=True)
    assert ours.manifest == old  # its own manifest, so its batch files' digests match
    shapes = dict(_shapes(_arrays(rng)), lamp_visibility=((2, 2, 1), np.float32))
    found, _ = ours.read_batch(0, shapes)
    assert found["lamp_visibility"].shape == (2, 2, 1) and np.array_equal(found["lamp_visibility"][..., 0], visibility)
    refined = _manifest(settings=BakeSettings(resolution=(3, 2, 1), visibility_refinement=2).to_dict())
    refused = r"setting visibility_refinement \[1, 1, 1\] differs from this bake's \[2, 2, 2\]"
    with pytest.raises(BakeError, match=refused):
        checkpoint.Checkpoint.open(folder, refined, resume=True)
    assert sorted(os.listdir(folder)) == ["chunk_000000.bin", "manifest.json"]


def test_a_mismatched_checkpoint_is_refused_in_one_line_and_kept(tmp_path, rng):
    folder = tmp_path / "ck"
    checkpoint.Checkpoint.open(folder, _manifest()).write_batch(0, _arrays(rng), {})
    before = sorted(os.listdir(folder))
    changed = _manifest(settings=BakeSettings(resolution=(3, 2, 1), samples=16).to_dict())
    with pytest.raises(BakeError) as error:
        checkpoint.Checkpoint.open(folder, changed, resume=True)
    message = str(error.value)
    assert "\n" not in message and "setting samples 64 differs from this bake's 16" in message
    assert sorted(os.listdir(folder)) == before
    checkpoint.Checkpoint.open(folder, changed, resume=True, discard_mismatch=True)
    assert os.listdir(folder) == ["manifest.json"]
    assert checkpoint.read_manifest(folder)["settings"]["samples"] == 16


def test_a_fresh_bake_discards_an_old_checkpoint_but_never_a_folder_that_is_not_one(tmp_path, rng):
    folder = tmp_path / "ck"
    checkpoint.Checkpoint.open(folder, _manifest()).write_batch(0, _arrays(rng), {})
    checkpoint.Checkpoint.open(folder, _manifest())
    assert os.listdir(folder) == ["manifest.json"]
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(BakeError, match="is not one"):
        checkpoint.Checkpoint.open(other, _manifest())
    assert os.listdir(other) == ["keep.txt"]


def test_a_corrupt_manifest_is_named_when_resuming(tmp_path):
    folder = tmp_path / "ck"
    checkpoint.Checkpoint.open(folder, _manifest())
    (folder / "manifest.json").write_bytes(b"{trunc")
    assert checkpoint.read_manifest(folder) is None
    with pytest.raises(BakeError, match="manifest is unreadable"):
        checkpoint.Checkpoint.open(folder, _manifest(), resume=True)


def test_folder_names():
    assert checkpoint.checkpoint_folder("/a/v.exr") == "/a/v.exr.partial"
    first = checkpoint.volume_checkpoint_folder("/a/s.blend", "Probes/1")
    second = checkpoint.volume_checkpoint_folder("/a/s.blend", "Probes:1")
    assert first != second and os.path.dirname(first) == "/a" and "/" not in os.path.basename(first)


# Memory estimate ----------------------------------------------------------------------------------


def test_one_render_chunk_is_its_capture_pixels_and_shadow_rays():
    """A render chunk of 3 probes at 8 x 8 px: COPIES x 64 pixels at BYTES_PER_CAPTURE_PIXEL each, plus
    2 lamps x 5 shadow rays at BYTES_PER_SHADOW_RAY, per probe."""
    estimate = memory.estimate_bake_memory(200.0, 0, 0, 10, 9, True, 2, 1, 5, 3, 64)
    expected = 3 * (2 * 64 * 256 + 2 * 5 * 64) / 2**20
    assert capture.COPIES == 2 and capture.BYTES_PER_CAPTURE_PIXEL == 256 and memory.BYTES_PER_SHADOW_RAY == 64
    assert estimate.batch_mb == pytest.approx(expected, rel=1e-12)
    assert estimate.peak_mb == pytest.approx(sum(estimate.components.values()))
    assert estimate.budget_refusal(1) is None
    tight = memory.estimate_bake_memory(200.0, 0, 0, 10, 9, True, 0, 0, 5, 1, 2048 * 2048)  # one probe, 2 x 2048^2 px
    assert tight.batch_mb == pytest.approx(2048.0)
    assert "2048 MB, over the memory budget of 1024 MB" in tight.budget_refusal(1024)
    assert tight.budget_refusal(2048) is None


def test_the_world_map_is_counted_only_for_a_world_that_varies():
    assert memory.world_map_pixels('MANUAL', 1024, True) == 1024 * 512
    assert memory.world_map_pixels('AUTOMATIC', 1024, True) == 4096 * 2048
    assert memory.world_map_pixels('AUTOMATIC', 1024, False) == memory.world_map_pixels('NONE', 1024, True) == 0
    with_map = memory.estimate_bake_memory(0.0, 0, 1024 * 512, 1, 1, False, 0, 0, 1, 1, 4)
    without = memory.estimate_bake_memory(0.0, 0, 0, 1, 1, False, 0, 0, 1, 1, 4)
    assert with_map.peak_mb - without.peak_mb == pytest.approx(20.0)  # 40 bytes x 2^19 pixels


def test_resident_memory_grows_with_an_allocation():
    before = memory.resident_mb()
    block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    grown = memory.resident_mb() - before
    assert block[-1] == 1.0
    if os.path.exists("/proc/self/statm"):
        assert 60.0 < grown < 70.0
