"""A bake killed mid-way resumes from its checkpoint and gives the uninterrupted bake's bits.

The scene (saved .blend): a world whose radiance varies with direction, a diffuse floor and a point
lamp (stored on the fly, so its visibility is kept too), and a volume of 4 x 1 x 1 probes baked one
probe per render chunk: 4 chunks of 2 renders each (geometry pass and radiance), each with its own
seed, so chunks that were mixed up, re-seeded or rendered twice change the bits. The truth is an
uninterrupted bake of the same file in a separate process (for the CLI) or in this one.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = ["--samples", "4", "--capture-resolution", "4", "--order", "1", "--probes-per-render", "1"]
CHUNKS = 4
VOLUME_FIELDS = ("coefficients", "gradients", "backface_fraction", "probe_state", "noise", "lamp_visibility",
                 "world_from_grid")


def _make_scene(bpy, path, world_strength=1.0):
    import scenes
    from sh_probes_addon.settings import BakeSettings

    def build(scene):
        scenes.direction_world(scene).node_tree.nodes["Background"].inputs["Strength"].default_value = world_strength
        scenes.quad(scene, "floor", (0.0, 0.0, -0.6), (0.0, 0.0, 1.0), 4.0, scenes.material("grey", (0.5, 0.5, 0.5)))
        lamp = bpy.data.objects.new("lamp", bpy.data.lights.new("lamp", 'POINT'))
        lamp.data.energy = 50.0
        lamp.location = (0.3, 0.2, 0.8)
        scene.collection.objects.link(lamp)
        return (0.0, 0.0, 0.0), (1.0, 0.25, 0.25)

    scenes.save_volume_scene(path, build, BakeSettings(
        resolution=(CHUNKS, 1, 1), lmax=1, samples=4, capture_resolution=4, gradient_mode="ANALYTIC",
        probes_per_render=1, shadow_rays=4))


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    bpy = pytest.importorskip("bpy")
    path = tmp_path_factory.mktemp("resume") / "resume scène.blend"
    _make_scene(bpy, path)
    return path


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "sh_probes_addon", *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def _assert_same_volume(found, truth):
    """Every stored array bit for bit, the settings, lamps and metadata (but the run's own timings)."""
    from sh_probes_addon.volume import ProbeVolume

    found, truth = (ProbeVolume.load(path) if isinstance(path, (str, os.PathLike)) else path for path in (found, truth))
    for name in VOLUME_FIELDS:
        ours, theirs = getattr(found, name), getattr(truth, name)
        if ours is None or theirs is None:  # Auto may keep no gradients
            assert ours is None and theirs is None, name
            continue
        assert ours.dtype == theirs.dtype and ours.shape == theirs.shape and ours.tobytes() == theirs.tobytes(), name
    assert found.settings == truth.settings
    assert [lamp.to_dict() for lamp in found.lamps] == [lamp.to_dict() for lamp in truth.lamps]
    drop = lambda metadata: {key: value for key, value in metadata.items() if key != "timings"}  # noqa: E731
    assert drop(found.metadata) == drop(truth.metadata)


def _kill_after(argv, chunk, what="rendered batch"):
    """Run the CLI ``argv``, SIGKILL it once it reports render batch ``chunk`` done; its stderr lines."""
    process = subprocess.Popen([sys.executable, "-m", "sh_probes_addon", *map(str, argv)], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in process.stderr:
            lines.append(line)
            if f"{what} {chunk}/{CHUNKS}" in line:
                process.send_signal(signal.SIGKILL)
                break
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == -signal.SIGKILL, "".join(lines)
    return lines


@pytest.fixture(scope="module")
def uninterrupted(scene_file, tmp_path_factory):
    """The truth: one uninterrupted CLI bake (volume path, report)."""
    directory = tmp_path_factory.mktemp("uninterrupted")
    out, report = directory / "v.exr", directory / "r.json"
    result = _cli("bake", scene_file, "--out", out, "--report", report, *FAST)
    assert result.returncode == 0, result.stderr
    assert sorted(os.listdir(directory)) == ["r.json", "v.exr"]  # the checkpoint went with the success
    return out, json.loads(report.read_text())


def _chunk_files(folder):
    return sorted(name for name in os.listdir(folder) if name.startswith("chunk_"))


@pytest.mark.render
def test_a_cli_bake_killed_after_its_second_chunk_resumes_to_the_same_bits(scene_file, uninterrupted, tmp_path):
    truth, truth_report = uninterrupted
    assert truth_report["chunks"]["render_chunks"] == CHUNKS and truth_report["chunks"]["resumed_render_chunks"] == []
    renders_per_chunk = truth_report["renders"] // CHUNKS
    out, report = tmp_path / "v.exr", tmp_path / "r.json"
    folder = tmp_path / "v.exr.partial"
    _kill_after(["bake", scene_file, "--out", out, *FAST], 2)
    assert not out.exists()
    on_disk = _chunk_files(folder)
    assert on_disk[:2] == ["chunk_000000.bin", "chunk_000001.bin"], on_disk

    # Without --resume the checkpoint is neither used nor lost.
    refused = _cli("bake", scene_file, "--out", out, *FAST)
    assert refused.returncode == 1 and "add --resume to continue it or --force to discard it" in refused.stderr
    assert _chunk_files(folder) == on_disk

    # An edited scene (another world strength) is refused in one line naming the scene, and changes nothing.
    edited = tmp_path / "edited.blend"
    subprocess.run([sys.executable, "-c", f"import sys; sys.path[:0] = [{ROOT!r}, {os.path.join(ROOT, 'tests')!r}]\n"
                    "import bpy, test_resume\n"
                    f"test_resume._make_scene(bpy, {str(edited)!r}, world_strength=1.5)"], check=True, timeout=120,
                   capture_output=True)
    refused = _cli("bake", edited, "--out", out, "--resume", *FAST)
    lines = refused.stderr.strip().splitlines()
    assert refused.returncode == 1 and "Traceback" not in refused.stderr, refused.stderr
    assert "is not from this bake: the scene (edited or another file) differs" in lines[-1]
    assert _chunk_files(folder) == on_disk and not out.exists()

    resumed = _cli("bake", scene_file, "--out", out, "--report", report, "--resume", *FAST)
    assert resumed.returncode == 0, resumed.stderr
    data = json.loads(report.read_text())
    assert data["chunks"]["resumed_render_chunks"] == list(range(len(on_disk)))
    assert data["renders"] == renders_per_chunk * (CHUNKS - len(on_disk))  # only the missing chunks rendered
    assert data["probes"] == truth_report["probes"] and data["noise"] == truth_report["noise"]
    _assert_same_volume(out, truth)
    assert sorted(os.listdir(tmp_path)) == ["edited.blend", "r.json", "v.exr"]  # the checkpoint is gone


@pytest.mark.render
@pytest.mark.parametrize("killed_after", [1, 3])
def test_a_cli_bake_killed_after_any_chunk_resumes_to_the_same_bits(scene_file, uninterrupted, killed_after,
                                                                    tmp_path):
    truth, truth_report = uninterrupted
    out, report = tmp_path / "v.exr", tmp_path / "r.json"
    _kill_after(["bake", scene_file, "--out", out, *FAST], killed_after)
    on_disk = _chunk_files(tmp_path / "v.exr.partial")
    assert len(on_disk) >= killed_after
    resumed = _cli("bake", scene_file, "--out", out, "--report", report, "--resume", *FAST)
    assert resumed.returncode == 0, resumed.stderr
    data = json.loads(report.read_text())
    assert data["chunks"]["resumed_render_chunks"] == list(range(len(on_disk)))
    assert data["renders"] == truth_report["renders"] // CHUNKS * (CHUNKS - len(on_disk))
    _assert_same_volume(out, truth)
    assert sorted(os.listdir(tmp_path)) == ["r.json", "v.exr"]


def test_a_bake_whose_one_chunk_cannot_fit_the_memory_budget_is_refused_before_rendering(scene_file, tmp_path):
    """One probe at 64 px: 2 copies x 64^2 px x 256 bytes = 2 MiB, over a 1 MB budget."""
    pytest.importorskip("bpy")
    out = tmp_path / "v.exr"
    result = _cli("bake", scene_file, "--out", out, "--capture-resolution", "64", "--memory-budget", "1",
                  "--samples", "4", "--order", "1")
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1, result.stderr
    assert lines[-1] == ("sh_probes: error: one render batch of 1 probe(s) needs about 2 MB, over the memory budget "
                         "of 1 MB; lower the capture resolution or the probes per render, or raise the budget")
    assert "rendered batch" not in result.stderr and os.listdir(tmp_path) == []


@pytest.mark.render
def test_the_estimate_is_printed_before_the_first_render(uninterrupted):
    _, report = uninterrupted
    estimate = report["memory"]["estimate"]
    assert estimate["peak_mb"] == pytest.approx(sum(estimate["parts_mb"].values()), abs=0.5)
    assert estimate["parts_mb"]["process at start"] > 50.0  # Blender itself is resident by then


# In one process: damaged checkpoint files ---------------------------------------------------------


@pytest.mark.render
def test_truncated_and_missing_chunk_files_are_rendered_again(scene_file, addon, tmp_path):
    from sh_probes_addon.blender.bake import bake_volume

    bpy = addon
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    scene, volume = bpy.context.scene, bpy.data.objects["Probes"]
    folder = tmp_path / "ck"
    truth = bake_volume(scene, volume, checkpoint_folder=str(folder))  # leaves its checkpoint: never removed
    assert _chunk_files(folder) == [f"chunk_{n:06d}.bin" for n in range(CHUNKS)]
    with open(folder / "chunk_000001.bin", "r+b") as handle:
        handle.truncate(os.path.getsize(folder / "chunk_000001.bin") - 100)  # a torn write
    os.remove(folder / "chunk_000002.bin")

    resumed = bake_volume(scene, volume, checkpoint_folder=str(folder), resume=True)
    chunks = resumed.report["chunks"]
    assert chunks["resumed_render_chunks"] == [0, 3]
    assert resumed.report["renders"] == 2 * truth.report["renders"] // CHUNKS
    assert any("render batch 1 was not used (checksum mismatch" in warning for warning in resumed.report["warnings"])
    _assert_same_volume(resumed.volume, truth.volume)
    resumed.remove_checkpoint()
    assert not folder.exists()


@pytest.mark.render
def test_a_refined_visibility_grid_resumes_to_the_same_bits(scene_file, addon, tmp_path):
    """Batches of refinement (2, 1, 2) carry 4 nodes per probe and lamp; another refinement is refused."""
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.blender.props import bake_settings_from_object
    from sh_probes_addon.errors import BakeError
    from sh_probes_addon.settings import BakeSettings

    bpy = addon
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    scene, volume = bpy.context.scene, bpy.data.objects["Probes"]
    own = bake_settings_from_object(volume).to_dict()
    unrefined = BakeSettings.from_dict(dict(own, visibility_refinement=[1, 1, 1]))
    settings = BakeSettings.from_dict(dict(own, visibility_refinement=[2, 1, 2]))
    folder = tmp_path / "ck"
    truth = bake_volume(scene, volume, settings, checkpoint_folder=str(folder))
    assert truth.volume.visibility_refinement == (2, 1, 2) and truth.volume.lamp_visibility.shape == (1, 8, 1, 2)
    os.remove(folder / "chunk_000002.bin")
    refused = r"setting visibility_refinement \[2, 1, 2\] differs from this bake's \[1, 1, 1\]"
    with pytest.raises(BakeError, match=refused):
        bake_volume(scene, volume, unrefined, checkpoint_folder=str(folder), resume=True)
    resumed = bake_volume(scene, volume, settings, checkpoint_folder=str(folder), resume=True)
    assert resumed.report["chunks"]["resumed_render_chunks"] == [0, 1, 3]
    assert not any("was not used" in warning for warning in resumed.report["warnings"])
    _assert_same_volume(resumed.volume, truth.volume)
    resumed.remove_checkpoint()


# Through the operator: a killed background bake is offered for resume ------------------------------


OPERATOR_BAKE = """
import sys
sys.path.insert(0, {root!r})
import bpy
import sh_probes_addon
bpy.ops.wm.open_mainfile(filepath={blend!r})
sh_probes_addon.register()
bpy.context.view_layer.objects.active = bpy.data.objects["Probes"]
bpy.ops.sh_probes.bake()
"""


@pytest.mark.render
def test_the_operator_resumes_a_killed_background_bake(scene_file, addon, tmp_path):
    from sh_probes_addon import checkpoint
    from sh_probes_addon.blender import bake_operator, props
    from sh_probes_addon.blender.bake import bake_volume

    bpy = addon
    blend = tmp_path / scene_file.name
    blend.write_bytes(scene_file.read_bytes())
    folder = checkpoint.volume_checkpoint_folder(str(blend), "Probes")
    process = subprocess.Popen([sys.executable, "-c", OPERATOR_BAKE.format(root=ROOT, blend=str(blend))], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not os.path.exists(os.path.join(folder, "chunk_000001.bin")):  # its progress: the chunk files
            assert process.poll() is None and time.monotonic() < deadline, "the background bake ended early"
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    on_disk = _chunk_files(folder)
    assert 2 <= len(on_disk) < CHUNKS

    bpy.ops.wm.open_mainfile(filepath=str(blend))
    volume = bpy.data.objects["Probes"]
    bpy.context.view_layer.objects.active = volume
    assert bake_operator.resumable_checkpoint(volume)
    assert not bake_operator.resumable_checkpoint(bpy.data.objects["floor"])
    truth = bake_volume(bpy.context.scene, volume)  # no checkpoint: the uninterrupted bake of this file

    assert bpy.ops.sh_probes.bake(resume=True) == {'FINISHED'}
    _assert_same_volume(props.stored_volume(volume), truth.volume)
    assert not os.path.exists(folder) and not bake_operator.resumable_checkpoint(volume)


@pytest.mark.blender
def test_the_panel_offers_resume_only_for_a_matching_volume(addon, tmp_path, monkeypatch):
    """Resume Bake is drawn when the volume's checkpoint folder has this Blender's manifest for the volume's
    transform; moving the volume hides it."""
    import scenes
    from sh_probes_addon import checkpoint
    from sh_probes_addon.blender import bake_operator, panels
    from sh_probes_addon.blender.bake import volume_transform
    from sh_probes_addon.blender.props import bake_settings_from_object

    bpy = addon
    blend = tmp_path / "s.blend"
    volume = scenes.volume(bpy.context.scene, name="Probes")
    volume.sh_probes.is_volume = True
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    volume = bpy.data.objects["Probes"]
    settings = bake_settings_from_object(volume)
    assert not bake_operator.resumable_checkpoint(volume)
    manifest = checkpoint.bake_manifest("x", volume_transform(volume, settings.resolution), settings.to_dict(),
                                        bpy.app.version_string, "TILED", 1, 64, {}, [])
    checkpoint.Checkpoint.open(checkpoint.volume_checkpoint_folder(str(blend), "Probes"), manifest)
    assert bake_operator.resumable_checkpoint(volume)

    drawn = []

    class Row:
        def operator(self, idname, text=None, icon=None):
            drawn.append(text or idname)
            return type("Properties", (), {})()

    class Layout:
        def row(self, align=False):
            return Row()

    panels.draw_bake(Layout(), bpy.context.scene.sh_probes, volume)
    assert drawn == ["sh_probes.bake", "Resume Bake"]
    volume.location.x += 0.5
    bpy.context.view_layer.update()
    assert not bake_operator.resumable_checkpoint(volume)


@pytest.mark.render
def test_auto_quality_resumes_the_chunks_before_the_first_missing_one(scene_file, addon, tmp_path):
    """Auto's first render chunk shares out the error budget for the others: with chunk 1 missing, only
    chunk 0 is taken up (with Auto's state after it) and chunks 1 to 3 are rendered again."""
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.blender.props import bake_settings_from_object
    from sh_probes_addon.settings import BakeSettings

    bpy = addon
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    scene, volume = bpy.context.scene, bpy.data.objects["Probes"]
    settings = BakeSettings.from_dict(dict(bake_settings_from_object(volume).to_dict(), quality="AUTO", tolerance=0.2))
    folder = tmp_path / "ck"
    truth = bake_volume(scene, volume, settings, checkpoint_folder=str(folder))
    os.remove(folder / "chunk_000001.bin")
    resumed = bake_volume(scene, volume, settings, checkpoint_folder=str(folder), resume=True)
    assert resumed.report["chunks"]["resumed_render_chunks"] == [0]
    _assert_same_volume(resumed.volume, truth.volume)
    assert resumed.report["auto"] == truth.report["auto"]
