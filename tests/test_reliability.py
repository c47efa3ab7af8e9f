"""Faults, cancels and bad scene data: the scene comes back exactly and no partial file is left.

Every test bakes a "user" scene whose settings are far from the defaults the bake uses (another engine, a
user camera, a material override, holdouts, hidden objects, a selection, a PNG output, ...), takes a full
``scene_state.snapshot`` before, injects a fault, and checks that the snapshot after is equal, that the
bake's temporary directory is gone and that no output file (or temporary file) exists. Faults are injected
in the render itself (``capture_render.CaptureRenderer.render``, after Cycles has rendered and written its
image), between steps (``Bake.cancel``), by SIGTERM on the CLI and in the output writer (a full disk).
"""

import argparse
import errno
import os
import signal
import tempfile

import pytest

pytestmark = pytest.mark.render


def user_scene(bpy):
    """A scene in a state a bake must not disturb; returns (scene, volume object)."""
    from tests import scenes

    scene = bpy.context.scene
    layer = bpy.context.view_layer
    scenes.world(scene, (0.1, 0.2, 0.3))
    scene.world.cycles_visibility.camera = False
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 1920, 1080, 50
    scene.render.filepath = "//renders/shot_"
    scene.render.image_settings.file_format = 'PNG'
    scene.render.use_persistent_data = False
    scene.cycles.samples = 77
    scene.cycles.use_denoising = True
    scene.cycles.max_bounces = 5
    scene.frame_set(7)
    camera = bpy.data.objects.new("user camera", bpy.data.cameras.new("user camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    floor = scenes.quad(scene, "floor", (0.0, 0.0, -1.0), (0.0, 0.0, 1.0), 4.0, scenes.material("grey"))
    floor.is_holdout = True
    card = scenes.quad(scene, "light card", (0.0, 0.0, 1.5), (0.0, 0.0, -1.0), 1.0,
                       scenes.material("card", emission=(2.0, 2.0, 2.0)))
    card.visible_camera = False
    hidden = scenes.box(scene, "hidden in viewport", (1.5, 0.0, 0.0), 0.2)
    hidden.hide_viewport = True
    scenes.box(scene, "hidden in view layer", (-1.5, 0.0, 0.0), 0.2).hide_set(True)
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", 'SUN'))
    scene.collection.objects.link(sun)
    layer.material_override = scenes.material("clay")
    layer.use_pass_normal = False
    layer.use_pass_z = True
    props = bpy.data.collections.new("props")
    scene.collection.children.link(props)
    layer.layer_collection.children["props"].indirect_only = True
    volume = scenes.volume(scene, scale=(0.5, 0.5, 0.5))
    card.select_set(True)
    layer.objects.active = camera
    layer.update()
    return scene, volume


def tiny_settings(**values):
    from sh_probes_addon.settings import BakeSettings

    base = dict(resolution=(2, 1, 1), probes_per_render=1, lmax=1, samples=2, capture_resolution=8,
                gradient_mode="ANALYTIC", shadow_rays=2)
    return BakeSettings(**(base | values))


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """The bake's temporary directories go here, so the tests can see that none is left."""
    directory = tmp_path / "scratch"
    directory.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(directory))
    return directory


@pytest.fixture
def renders(monkeypatch):
    """Counts the bake's renders; ``fail(at, error)`` makes render number ``at`` raise ``error`` after
    Cycles rendered and wrote its image."""
    from sh_probes_addon.blender import capture_render

    original = capture_render.CaptureRenderer.render
    state = {"count": 0, "at": None, "error": None}

    def render(self, *args, **kwargs):
        state["count"] += 1
        result = original(self, *args, **kwargs)
        if state["count"] == state["at"]:
            raise state["error"]
        return result

    def fail(at, error):
        state["at"], state["error"] = at, error

    monkeypatch.setattr(capture_render.CaptureRenderer, "render", render)
    state["fail"] = fail
    return state


def assert_untouched(scene, before, scratch):
    from sh_probes_addon.blender import scene_state

    assert scene_state.differences(before, scene_state.snapshot(scene)) == []
    assert os.listdir(scratch) == []


def assert_file_untouched(before, scratch):
    from sh_probes_addon.blender import scene_state

    assert scene_state.differences(before, current_snapshot()) == []
    assert os.listdir(scratch) == []


def test_a_finished_bake_leaves_the_user_scene_as_it_was(blender, scratch, renders):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume

    scene, volume = user_scene(blender)
    before = scene_state.snapshot(scene)
    result = bake_volume(scene, volume, tiny_settings())
    assert renders["count"] == 4 and result.report["renders"] == 4  # survey + radiance per chunk
    assert result.volume.coefficients.shape == (2, 1, 1, 4, 3)
    assert_untouched(scene, before, scratch)


FAULTS = [
    # render that fails (1: first survey, 2: first radiance, 3: second chunk's survey), error, reported as, words
    pytest.param(1, RuntimeError("engine crashed"), "BakeError", "bake failed: RuntimeError: engine crashed",
                 id="survey-RuntimeError"),
    pytest.param(2, RuntimeError("engine crashed"), "BakeError", "bake failed: RuntimeError",
                 id="radiance-RuntimeError"),
    pytest.param(3, MemoryError(), "BakeError", "bake failed: MemoryError", id="second-chunk-MemoryError"),
    pytest.param(2, OSError(errno.ENOSPC, "No space left on device"), "BakeError", "No space left on device",
                 id="radiance-ENOSPC"),
    pytest.param(2, KeyboardInterrupt(), "BakeCancelled", "cancelled", id="radiance-Ctrl-C"),
]


@pytest.mark.parametrize("at, error, reported, words", FAULTS)
def test_a_fault_in_render_restores_the_scene_and_leaves_no_file(blender, scratch, renders, at, error, reported,
                                                                 words):
    from sh_probes_addon import errors
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume

    scene, volume = user_scene(blender)
    before = scene_state.snapshot(scene)
    renders["fail"](at, error)
    with pytest.raises(getattr(errors, reported), match=words):
        bake_volume(scene, volume, tiny_settings())
    assert renders["count"] == at
    assert_untouched(scene, before, scratch)


def test_cancel_between_steps_restores_the_scene_and_ends_the_bake(blender, scratch, renders):
    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import Bake
    from sh_probes_addon.errors import BakeError

    scene, volume = user_scene(blender)
    before = scene_state.snapshot(scene)
    bake = Bake(scene, volume, tiny_settings())
    bake.start()
    assert_untouched(scene, before, scratch)
    assert bake.step() is False and renders["count"] == 2
    assert_untouched(scene, before, scratch)  # between steps the scene is the user's
    bake.cancel()
    bake.cancel()  # twice is harmless
    with pytest.raises(BakeError, match="cancelled"):
        bake.step()
    with pytest.raises(BakeError):
        bake.finish()
    assert renders["count"] == 2
    assert_untouched(scene, before, scratch)


def test_a_bake_without_cycles_is_refused_before_rendering(blender, scratch, renders):
    import addon_utils

    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.errors import BakeError

    scene, volume = user_scene(blender)
    addon_utils.disable("cycles")
    try:
        assert not hasattr(scene, "cycles")
        before = scene_state.snapshot(scene)
        with pytest.raises(BakeError, match="Cycles add-on is not enabled"):
            bake_volume(scene, volume, tiny_settings())
        assert renders["count"] == 0
        assert_untouched(scene, before, scratch)
    finally:
        addon_utils.enable("cycles", default_set=True)
    assert hasattr(scene, "cycles")


def test_a_cycles_without_osl_is_refused_before_rendering(blender, scratch, renders, monkeypatch):
    import _cycles

    from sh_probes_addon.blender import scene_state
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.errors import BakeError

    scene, volume = user_scene(blender)
    monkeypatch.delattr(_cycles, "osl_compile")
    before = scene_state.snapshot(scene)
    with pytest.raises(BakeError, match="built without OSL"):
        bake_volume(scene, volume, tiny_settings(), capture_path='TILED')
    assert renders["count"] == 0
    assert_untouched(scene, before, scratch)


# The command line: output paths, a full disk, SIGTERM ------------------------------------------------------


def cli_args(blend, out, *extra):
    from sh_probes_addon.commands import bake as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return parser.parse_args([str(blend), "--out", str(out), "--bounds", "-0.5", "-0.5", "-0.5", "0.5", "0.5", "0.5",
                              "--resolution", "2", "1", "1", "--probes-per-render", "1", "--order", "1",
                              "--samples", "2", "--capture-resolution", "8", "--gradients", "none", *extra])


@pytest.fixture
def saved_scene(blender, tmp_path):
    """The user scene saved and opened again: (path, its bytes). The snapshots compare the open file's scene
    before and after the command (which reopens the file only when it has unsaved changes)."""
    user_scene(blender)
    path = tmp_path / "shot.blend"
    blender.ops.wm.save_as_mainfile(filepath=str(path))
    blender.ops.wm.open_mainfile(filepath=str(path))
    return path, path.read_bytes()


def current_snapshot():
    import bpy

    from sh_probes_addon.blender import scene_state

    return scene_state.snapshot(bpy.context.scene)


def run_cli(args):
    from sh_probes_addon.commands import bake as command

    return command.run(args)


def test_cli_bake_writes_only_its_output(saved_scene, tmp_path, scratch, renders):
    from sh_probes_addon.volume import ProbeVolume

    blend, original = saved_scene
    before = current_snapshot()
    out = tmp_path / "out" / "volume.exr"
    out.parent.mkdir()
    assert run_cli(cli_args(blend, out)) == 0
    assert ProbeVolume.load(out).resolution == (2, 1, 1)
    assert os.listdir(out.parent) == ["volume.exr"]
    assert sorted(os.listdir(tmp_path)) == ["out", "scratch", "shot.blend"] and blend.read_bytes() == original
    assert_file_untouched(before, scratch)


@pytest.mark.parametrize("where", ["missing directory", "read-only directory", "a directory"])
def test_cli_refuses_an_unwritable_output_before_rendering(saved_scene, tmp_path, scratch, renders, monkeypatch,
                                                           where):
    from sh_probes_addon.errors import SHProbesError

    blend, original = saved_scene
    locked = tmp_path / "locked"
    locked.mkdir()
    out = {"missing directory": tmp_path / "nowhere" / "v.exr", "read-only directory": locked / "v.exr",
           "a directory": locked}[where]
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode, **kw: (
        False if os.path.abspath(path) == str(locked) and where == "read-only directory" and mode & os.W_OK
        else real_access(path, mode, **kw)))
    with pytest.raises(SHProbesError, match=f"{out}.*(does not exist|not writable|is a directory)"):
        run_cli(cli_args(blend, out))
    assert renders["count"] == 0
    assert os.listdir(locked) == [] and blend.read_bytes() == original


@pytest.mark.parametrize("existing", [False, True], ids=["new file", "over an old file"])
def test_cli_on_a_full_disk_fails_cleanly_and_keeps_the_old_file(saved_scene, tmp_path, scratch, renders,
                                                                  monkeypatch, existing):
    from sh_probes_addon.errors import SHProbesError

    blend, original = saved_scene
    out = tmp_path / "out" / "volume.exr"
    out.parent.mkdir()
    if existing:
        out.write_bytes(b"last week's bake")
    before = current_snapshot()

    fsync = os.fsync

    def full(descriptor):  # the disk fills up after the checkpoint's last render chunk
        if ".partial" in os.readlink(f"/proc/self/fd/{descriptor}"):
            return fsync(descriptor)
        raise OSError(errno.ENOSPC, "No space left on device")

    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to tell the checkpoint's files from the output")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(SHProbesError, match="volume.exr: cannot write: No space left on device"):
        run_cli(cli_args(blend, out))
    assert renders["count"] == 4
    assert sorted(os.listdir(out.parent)) == (["volume.exr"] if existing else []) + ["volume.exr.partial"]
    assert not existing or out.read_bytes() == b"last week's bake"
    assert blend.read_bytes() == original
    assert_file_untouched(before, scratch)


def test_cli_on_a_full_disk_from_the_start_fails_before_rendering(saved_scene, tmp_path, scratch, renders,
                                                                  monkeypatch):
    from sh_probes_addon.errors import SHProbesError

    blend, original = saved_scene
    out = tmp_path / "out" / "volume.exr"
    out.parent.mkdir()

    def full(descriptor):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(SHProbesError, match="volume.exr.partial/manifest.json: cannot write: No space left"):
        run_cli(cli_args(blend, out))
    assert renders["count"] == 0
    assert os.listdir(out.parent) == []
    assert blend.read_bytes() == original


def test_cli_sigterm_mid_bake_cancels_restores_and_writes_nothing(saved_scene, tmp_path, scratch, renders,
                                                                   monkeypatch):
    from sh_probes_addon.blender import capture_render
    from sh_probes_addon.errors import BakeCancelled

    blend, original = saved_scene
    out = tmp_path / "volume.exr"
    before = current_snapshot()
    counted = capture_render.CaptureRenderer.render

    def terminated(self, *args, **kwargs):
        result = counted(self, *args, **kwargs)
        if renders["count"] == 3:
            os.kill(os.getpid(), signal.SIGTERM)  # the CLI's handler raises at the next bytecode
        return result

    monkeypatch.setattr(capture_render.CaptureRenderer, "render", terminated)
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(BakeCancelled):
        run_cli(cli_args(blend, out))
    assert renders["count"] == 3
    assert signal.getsignal(signal.SIGTERM) == previous  # the CLI's handler is gone again
    assert not out.exists() and blend.read_bytes() == original
    assert_file_untouched(before, scratch)
