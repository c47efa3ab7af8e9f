"""``bake`` on the command line: real processes on a tiny saved .blend, and the ``blender -c`` handler.

The scene: a constant world of radiance 0.5 (so every probe's L00 is 0.5 sqrt(4 pi), whatever the
noise) and one probe volume of 2 x 1 x 1 probes. Its path has a space and non-ASCII characters.
"""

import hashlib
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORLD = 0.5
FAST = ["--samples", "4", "--capture-resolution", "4", "--order", "1"]


def _cli(*argv, env=None, timeout=180):
    return subprocess.run([sys.executable, "-m", "sh_probes_addon", *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=env)


def _digest(path):
    with open(path, "rb") as handle:
        return hashlib.sha256(handle.read()).hexdigest()


def _make_scene(bpy, path, world=WORLD):
    import scenes
    from sh_probes_addon.settings import BakeSettings

    def build(scene):
        scenes.world(scene, (world, world, world))
        scene.cycles.max_bounces = 5
        return (0.0, 0.0, 0.0), (1.0, 0.5, 0.5)

    scenes.save_volume_scene(path, build, BakeSettings(resolution=(2, 1, 1), lmax=1, samples=4, capture_resolution=4,
                                                       gradient_mode="NONE"))


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    bpy = pytest.importorskip("bpy")
    path = tmp_path_factory.mktemp("cli") / "scène à bake.blend"
    _make_scene(bpy, path)
    return path


@pytest.fixture
def scene_copy(scene_file, tmp_path):
    """A private copy of the scene (tests that save or interrupt must not touch the shared one)."""
    path = tmp_path / scene_file.name
    path.write_bytes(scene_file.read_bytes())
    return path


# End to end ---------------------------------------------------------------------------------------


@pytest.mark.render
def test_bake_writes_the_volume_and_the_report_and_leaves_the_blend_alone(scene_file, tmp_path):
    from sh_probes_addon.volume import ProbeVolume

    before = _digest(scene_file)
    out, report_path = tmp_path / "vol ü.exr", tmp_path / "report.json"
    result = _cli("bake", scene_file, "--out", out, "--report", report_path, "--probes-per-render", "1",
                  "--seed", "3")
    assert result.returncode == 0, result.stderr
    assert _digest(scene_file) == before and not os.path.exists(f"{scene_file}1")

    volume = ProbeVolume.load(out)
    assert volume.resolution == (2, 1, 1) and volume.lmax == 1
    np.testing.assert_allclose(volume.coefficients[..., 0, :], WORLD * math.sqrt(4.0 * math.pi), rtol=1e-5)

    report = json.loads(report_path.read_text())
    assert set(report["timings"]) >= {"sync", "render", "lamps", "projection", "total"}
    assert all(value >= 0.0 for value in report["timings"].values())
    assert report["timings"]["total"] >= report["timings"]["render"] > 0.0
    assert report["probes"]["total"] == report["probes"]["baked"] == 2
    assert report["invalid_probes"] == 0 and report["noise"]["max"] == 0.0  # a constant world has no noise
    assert report["settings"]["resolution"] == [2, 1, 1] and report["settings"]["seed"] == 3
    assert report["settings"]["probes_per_render"] == 1 and report["chunks"]["render_chunks"] == 2
    assert report["capture_path"] == "TILED" and report["device"] == "CPU"
    assert report["light_paths"]["max_bounces"] == 5  # the file's own light-path settings
    assert report["memory"]["peak_rss_mb"] > 50.0
    assert "sh_probes: wrote" in result.stderr.splitlines()[-1]


def test_every_setting_has_a_flag():
    """Each BakeSettings field a user sets is reachable from the command line, and reaches the bake."""
    pytest.importorskip("bpy")
    from sh_probes_addon import cli
    from sh_probes_addon.commands import bake
    from sh_probes_addon.settings import BakeSettings

    argv = ["bake", "s.blend", "--out", "v.exr", "--bounds", "0", "0", "0", "1", "1", "1",
            "--resolution", "3", "2", "1", "--order", "3", "--samples", "9", "--capture-resolution", "6",
            "--gradients", "finite-difference", "--fd-step", "0.2", "--indirect-only", "--lamp-mode", "on-the-fly",
            "--shadow-rays", "5", "--visibility-refinement", "2", "1", "3", "--emissive-meshes", "capture",
            "--window", "min-ringing", "--window-width", "2.5",
            "--validity-threshold", "0.4",
            "--dilation-radius", "3", "--seed", "11", "--memory-budget", "64", "--probes-per-render", "7",
            "--quality", "auto", "--tolerance", "0.05"]
    args = cli.build_parser().parse_args(argv)
    settings = bake.settings_from_args(None, args, bake.parse_part("1/4"))
    assert settings == BakeSettings(
        resolution=(3, 2, 1), lmax=3, samples=9, capture_resolution=6, gradient_mode="FINITE_DIFFERENCE",
        fd_step=0.2, include_lamps=False, lamp_mode="ON_THE_FLY", shadow_rays=5,
        visibility_refinement=(2, 1, 3), emissive_lamps=False,
        window="MIN_RINGING", window_width=2.5, validity_threshold=0.4, dilation_radius=3, seed=11,
        memory_budget_mb=64, probes_per_render=7, part=(1, 4), quality="AUTO", tolerance=0.05)
    covered = {field for field, _ in bake.SETTING_FLAGS.values()} | {
        "resolution", "visibility_refinement", "part", "include_lamps"}
    assert covered == set(BakeSettings().to_dict())


@pytest.mark.render
def test_parts_of_one_scene_merge_and_a_part_of_an_edited_scene_is_refused(scene_file, tmp_path, blender):
    """Parts are matched by the scene's content: the two parts of one file merge, and a part of the
    same file with only its world's colour changed (same objects, names and transforms) is refused."""
    from sh_probes_addon.volume import ProbeVolume

    edited = tmp_path / "edited.blend"
    _make_scene(blender, edited, world=2 * WORLD)
    paths = {}
    for blend, index in ((scene_file, 0), (scene_file, 1), (edited, 1)):
        paths[blend, index] = tmp_path / f"{blend.stem}_{index}.exr"
        result = _cli("bake", blend, "--out", paths[blend, index], "--part", f"{index}/2", *FAST)
        assert result.returncode == 0, result.stderr
    hashes = {key: ProbeVolume.load(path).metadata["scene_hash"] for key, path in paths.items()}
    assert hashes[scene_file, 0] == hashes[scene_file, 1] != hashes[edited, 1]

    merged = tmp_path / "merged.exr"
    result = _cli("merge", paths[scene_file, 0], paths[scene_file, 1], "--out", merged)
    assert result.returncode == 0, result.stderr
    # The constant world: every probe's L00 is WORLD sqrt(4 pi), from both parts.
    l00 = ProbeVolume.load(merged).coefficients[..., 0, :]
    np.testing.assert_allclose(l00, WORLD * math.sqrt(4.0 * math.pi), rtol=0.05)

    result = _cli("merge", paths[scene_file, 0], paths[edited, 1], "--out", tmp_path / "refused.exr")
    line = _one_error_line(result.returncode, result.stderr)
    assert "is not from the same bake as" in line and "scene hash" in line
    assert not (tmp_path / "refused.exr").exists()


# Bad input: one line, no traceback, nothing written -------------------------------------------------


def _one_error_line(returncode, stderr, stdout=""):
    lines = stderr.strip().splitlines()
    assert returncode != 0
    assert "Traceback" not in stderr + stdout
    assert len(lines) == 1 and lines[0].startswith("sh_probes: error: "), stderr
    return lines[0]


@pytest.mark.parametrize("argv,message", [
    (["bake", "missing.blend", "--out", "{out}"], "missing.blend: no such file"),
    (["bake", "{scene}", "--out", "{out}", "--part", "3/2"], "--part I/N needs 0 <= I < N"),
    (["bake", "{scene}", "--out", "{out}", "--part", "half"], "--part must look like I/N"),
    (["bake", "{scene}", "--out", "{out}", "--chunk", "3/2"], "--part I/N needs 0 <= I < N"),
    (["bake", "{scene}", "--out", "{out}", "--samples", "many"], "invalid int value: 'many'"),
    (["bake", "{scene}", "--out", "/no/such/dir/v.exr"], "the directory /no/such/dir does not exist"),
    (["bake", "{scene}", "--out", "{out}", "--save", "--part", "0/2"], "does not combine with --part"),
], ids=["missing-file", "part-range", "part-syntax", "old-chunk-flag", "argparse", "out-dir", "save-part"])
def test_bad_arguments_exit_with_one_line(scene_file, tmp_path, argv, message):
    """Real processes; these are refused before bpy is even imported."""
    out = tmp_path / "v.exr"
    result = _cli(*(arg.format(scene=scene_file, out=out) for arg in argv))
    assert message in _one_error_line(result.returncode, result.stderr, result.stdout)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("argv,message", [
    (["--samples", "0"], "samples must be >= 1, got 0"),
    (["--memory-budget", "0"], "memory budget (MB) must be >= 1, got 0"),
    (["--order", "40"], "SH order must be between 0 and 32, got 40"),
    (["--volume", "Nope"], "no probe volume (Empty) named 'Nope'"),
    (["--scene", "Nope"], "no scene named 'Nope'"),
    (["--bounds", "0", "0", "0", "1", "-1", "1"], "--bounds needs X0 < X1"),
    (["--resolution", "256", "256", "256", "--samples", "256"], "add --force"),
], ids=["samples", "memory", "order", "volume", "scene", "bounds", "cost"])
def test_bad_settings_exit_with_one_line(scene_file, tmp_path, blender, capsys, argv, message):
    """In this process (as ``blender -c`` runs it): refused after the file is open, before any render."""
    from sh_probes_addon import cli

    before = _digest(scene_file)
    returncode = cli.main(["bake", str(scene_file), "--out", str(tmp_path / "v.exr"), *argv])
    assert message in _one_error_line(returncode, capsys.readouterr().err)
    assert os.listdir(tmp_path) == [] and _digest(scene_file) == before
    assert not hasattr(blender.types.Object, "sh_probes")  # the CLI unregistered what it registered


def test_a_file_that_is_not_a_blend_is_one_line(tmp_path, blender, capsys):
    from sh_probes_addon import cli

    garbage = tmp_path / "garbage.blend"
    garbage.write_bytes(b"not a blend file" * 10)
    returncode = cli.main(["bake", str(garbage), "--out", str(tmp_path / "v.exr")])
    assert "cannot open" in _one_error_line(returncode, capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["garbage.blend"]


# --save -------------------------------------------------------------------------------------------


@pytest.mark.render
def test_save_stores_the_bake_and_keeps_a_backup(scene_copy, tmp_path, addon):
    from sh_probes_addon.blender import props

    before = _digest(scene_copy)
    result = _cli("bake", scene_copy, "--out", tmp_path / "v.exr", "--save", *FAST)
    assert result.returncode == 0, result.stderr
    assert _digest(f"{scene_copy}1") == before and _digest(scene_copy) != before
    addon.ops.wm.open_mainfile(filepath=str(scene_copy), load_ui=False)
    stored = props.stored_volume(addon.data.objects["Probes"])
    assert stored is not None and stored.resolution == (2, 1, 1)
    np.testing.assert_allclose(stored.coefficients[..., 0, :], WORLD * math.sqrt(4.0 * math.pi), rtol=1e-5)


# Cancel -------------------------------------------------------------------------------------------


@pytest.mark.render
def test_sigterm_mid_bake_writes_no_output_and_keeps_the_checkpoint(scene_copy, tmp_path):
    before = _digest(scene_copy)
    temporary = tmp_path / "tmp"
    temporary.mkdir()
    out, report_path = tmp_path / "v.exr", tmp_path / "r.json"
    env = dict(os.environ, TMPDIR=str(temporary))
    process = subprocess.Popen(
        [sys.executable, "-m", "sh_probes_addon", "bake", str(scene_copy), "--out", str(out), "--report",
         str(report_path), "--resolution", "4", "4", "4", "--probes-per-render", "1", *FAST],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = []
        for line in process.stderr:
            lines.append(line)
            if "rendered batch 2/64" in line:
                process.send_signal(signal.SIGTERM)
                break
        lines.extend(process.stderr)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert any("rendered batch 2/64" in line for line in lines), "".join(lines)
    assert process.returncode != 0
    assert lines[-1].startswith("sh_probes: error: bake cancelled"), "".join(lines[-3:])
    assert "Traceback" not in "".join(lines)
    assert sorted(os.listdir(tmp_path)) == [scene_copy.name, "tmp", "v.exr.partial"] and os.listdir(temporary) == []
    kept = sorted(os.listdir(tmp_path / "v.exr.partial"))  # the finished render chunks, for --resume
    assert kept[:2] == ["chunk_000000.bin", "chunk_000001.bin"] and kept[-1] == "manifest.json" and len(kept) <= 4
    assert any("kept in" in line and "--resume" in line for line in lines[-3:-1]), "".join(lines[-3:])
    assert _digest(scene_copy) == before


# blender -c sh_probes -----------------------------------------------------------------------------


@pytest.mark.render
def test_registered_cli_handler_bakes_the_open_file(scene_file, tmp_path, addon, capsys):
    """``blender -b SCENE.blend -c sh_probes bake --out ...``: the handler, called as Blender calls it,
    bakes the file Blender has open (SCENE.blend left out) and leaves it unsaved."""
    from sh_probes_addon.blender import registration
    from sh_probes_addon.volume import ProbeVolume

    before = _digest(scene_file)
    addon.ops.wm.open_mainfile(filepath=str(scene_file), load_ui=False)
    out = tmp_path / "v.exr"
    assert registration.cli_handler(["bake", "--out", str(out), *FAST]) == 0
    assert ProbeVolume.load(out).resolution == (2, 1, 1)
    assert addon.data.filepath == str(scene_file) and _digest(scene_file) == before
    assert registration.cli_handler(["bake", "--out", str(tmp_path / "w.exr"), "--samples", "0"]) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == "sh_probes: error: samples must be >= 1, got 0"
    assert registration.cli_handler(["bake", "--out", str(tmp_path / "w.exr"), "--samples", "x"]) == 2
    assert "invalid int value: 'x'" in capsys.readouterr().err  # argparse's error, not Blender exiting


@pytest.mark.render
def test_save_keeps_a_bounds_box_as_a_volume_of_the_scene(scene_copy, tmp_path, addon):
    from sh_probes_addon.blender import props, registration

    before = _digest(scene_copy)
    argv = ["bake", str(scene_copy), "--out", str(tmp_path / "v.exr"), "--bounds", "-1", "-2", "-1", "3", "2", "1",
            "--resolution", "1", "2", "1", "--save", *FAST]
    assert registration.cli_handler(argv) == 0
    assert _digest(f"{scene_copy}1") == before
    addon.ops.wm.open_mainfile(filepath=str(scene_copy), load_ui=False)
    box = addon.data.objects["sh_probes CLI volume"]
    assert props.is_volume_object(box) and box.name in addon.context.scene.objects
    assert tuple(box.matrix_world.to_translation()) == (1.0, 0.0, 0.0) and tuple(box.scale) == (2.0, 2.0, 1.0)
    assert props.stored_volume(box).resolution == (1, 2, 1)
    assert props.stored_volume(addon.data.objects["Probes"]) is None  # the file's own volume is untouched


def test_sigterm_inside_blenders_own_python_is_raised_at_the_next_progress_report(blender, capsys):
    """Raised inside a callback Blender runs (Cycles' render), the interrupt would be printed and lost
    (seen on 5.3: the bake went on and wrote its output), so there it waits for our own code."""
    from sh_probes_addon.commands import bake as command

    cancel = command.SigtermCancel(blender)
    callback = os.path.join(blender.utils.system_resource('SCRIPTS'), "addons_core", "cycles", "callback.py")
    exec(compile("cancel.handle(signal.SIGTERM, sys._getframe())", callback, "exec"),
         {"cancel": cancel, "signal": signal, "sys": sys})  # returns: no exception inside Blender's code
    assert cancel.requested
    with pytest.raises(KeyboardInterrupt):
        cancel.progress(0.5, "rendered batch 3/64")
    assert "rendered batch 3/64" not in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):  # anywhere outside Blender's own scripts: at once
        command.SigtermCancel(blender).handle(signal.SIGTERM, sys._getframe())
