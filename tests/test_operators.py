"""Operators through bpy.ops in the wheel, and the modal bake driven tick by tick.

The wheel has no window, so ``bpy.ops.sh_probes.bake('INVOKE_DEFAULT')`` runs ``execute`` (Blender
skips ``invoke`` without a window). The modal path is driven by calling the operator's own
``invoke`` and ``modal`` on a plain copy of the class, with a recording window manager. A fake ``Bake``
and ``bake_volume`` that follow the contract, patched into ``blender.bake``, test the operator's logic;
the real bake checks that a modal bake cancelled after one chunk leaves the scene unchanged.
"""

import types

import numpy as np
import pytest

from sh_probes_addon.errors import BakeError, ProbeFileError
from sh_probes_addon.volume import ProbeVolume, local_from_grid


def synthetic_volume(resolution, world_from_grid, seed=0, invalid=0, noise=0.02):
    """A ProbeVolume with gradients and random coefficients; the first ``invalid`` probes are invalid."""
    rng = np.random.default_rng(seed)
    count = 9
    state = np.zeros(int(np.prod(resolution)), dtype=np.uint8)
    state[:invalid] = 3
    return ProbeVolume(
        resolution, world_from_grid, 2, rng.random(tuple(resolution) + (count, 3)),
        gradients=rng.standard_normal(tuple(resolution) + (3, count, 3)),
        probe_state=state.reshape(resolution), noise=np.full(resolution, noise),
        settings={"samples": 7}, metadata={"seed": seed},
    )


def volume_world_from_grid(obj):
    return np.array(obj.matrix_world, dtype=np.float64) @ local_from_grid(
        tuple(obj.sh_probes.resolution), obj.empty_display_size)


def add_volume(bpy, **kwargs):
    bpy.ops.sh_probes.add_volume(**kwargs)
    return bpy.context.active_object


# --- add volume


def test_add_volume_at_cursor(addon):
    bpy = addon
    bpy.context.scene.cursor.location = (1.0, 2.0, 3.0)
    obj = add_volume(bpy, size=0.5, resolution=(3, 1, 2))
    assert obj.type == 'EMPTY' and obj.empty_display_type == 'CUBE' and obj.sh_probes.is_volume
    assert tuple(obj.location) == pytest.approx((1.0, 2.0, 3.0))
    assert tuple(obj.scale) == pytest.approx((0.5, 0.5, 0.5))
    assert tuple(obj.sh_probes.resolution) == (3, 1, 2)
    assert obj.select_get() and bpy.context.view_layer.objects.active == obj


def test_add_volume_fits_evaluated_selection(addon):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=(0.0, 0.0, 1.0))  # [-1, 1]^2 x [0, 2]
    cube = bpy.context.active_object
    array = cube.modifiers.new("array", 'ARRAY')  # a second cube along +X: x in [-1, 3] once evaluated
    array.count = 2
    bpy.ops.object.light_add(type='POINT', location=(0.0, 0.0, 5.0))
    cube.select_set(True)
    obj = add_volume(bpy)
    margin = 0.05 * 5.0  # 5% of the largest extent (z: 0 to 5)
    lower = np.array([-1.0, -1.0, 0.0]) - margin
    upper = np.array([3.0, 1.0, 5.0]) + margin
    assert np.allclose(obj.location, (lower + upper) / 2, atol=1e-6)
    assert np.allclose(obj.scale, (upper - lower) / 2, atol=1e-6)
    assert [o.name for o in bpy.context.selected_objects] == [obj.name]


def test_find_volume_takes_the_named_then_the_active_then_the_only_volume(addon):
    bpy = addon
    from sh_probes_addon.blender import props

    scene = bpy.context.scene
    assert props.find_volume(scene) is None and props.scene_volumes(scene) == []
    first = add_volume(bpy)
    plain = bpy.data.objects.new("Plain Empty", None)
    scene.collection.objects.link(plain)
    assert props.find_volume(scene, active=plain) == first  # the only volume
    second = add_volume(bpy)
    assert props.scene_volumes(scene) == [first, second]
    assert props.find_volume(scene, active=plain) is None  # two volumes, none chosen
    assert props.find_volume(scene, active=first) == first
    assert props.find_volume(scene, second.name, active=first) == second
    assert props.find_volume(scene, plain.name, active=first) is None  # named, but not a volume


def test_add_volume_refused_outside_object_mode(addon):
    bpy = addon
    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.object.mode_set(mode='EDIT')
    with pytest.raises(RuntimeError, match="Switch to Object Mode"):
        bpy.ops.sh_probes.add_volume()
    bpy.ops.object.mode_set(mode='OBJECT')


def test_add_volume_is_undone(addon):
    bpy = addon
    bpy.ops.ed.undo_push(message="before")
    bpy.ops.sh_probes.add_volume('EXEC_DEFAULT', True)  # undo=True: pushed like a UI call
    assert "SH Probe Volume" in bpy.data.objects
    bpy.ops.ed.undo()
    assert "SH Probe Volume" not in bpy.data.objects


# --- stored bake, export, import, clear


def test_stored_volume_survives_save_and_reload(addon, tmp_path):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(16, 16, 8))
    volume = synthetic_volume((16, 16, 8), volume_world_from_grid(obj), invalid=5)
    props.store_volume(obj, volume, bake_time=2.5)
    name = obj.name
    path = str(tmp_path / "scène with spaces.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    reloaded = bpy.data.objects[name]
    assert props.stored_volume(reloaded) == volume
    stats = reloaded.sh_probes
    assert (stats.probe_count, stats.invalid_probes) == (2048, 5)
    assert stats.bake_time == pytest.approx(2.5)
    assert stats.mean_noise == pytest.approx(0.02)


def test_damaged_stored_data_raises_probe_file_error(addon):
    from sh_probes_addon.blender import props

    obj = add_volume(addon)
    obj.sh_probes.baked_data = "not base64!"
    with pytest.raises(ProbeFileError, match="SH Probe Volume"):
        props.stored_volume(obj)
    obj.sh_probes.baked_data = "AAAA"
    with pytest.raises(ProbeFileError):
        props.stored_volume(obj)


def test_export_then_import_recreates_volume_in_place(addon, tmp_path):
    from sh_probes_addon.blender import props

    bpy = addon
    bpy.context.scene.cursor.location = (0.5, -1.0, 2.0)
    obj = add_volume(bpy, resolution=(3, 2, 2))
    obj.rotation_euler = (0.3, -0.2, 1.1)
    obj.scale = (1.0, 2.0, 0.5)
    obj.empty_display_size = 1.5
    bpy.context.view_layer.update()
    volume = synthetic_volume((3, 2, 2), volume_world_from_grid(obj), invalid=1)
    props.store_volume(obj, volume)
    path = str(tmp_path / "probe vólume.exr")
    bpy.ops.sh_probes.export_volume(filepath=path)
    assert ProbeVolume.load(path) == volume

    bpy.ops.sh_probes.import_volume(filepath=path)
    imported = bpy.context.active_object
    assert imported.name == "probe vólume" and imported != obj
    assert props.stored_volume(imported) == volume
    # The Empty sits where the volume was baked: its probes land on the file's positions.
    assert np.allclose(volume_world_from_grid(imported), volume.world_from_grid, atol=1e-5)
    assert tuple(imported.sh_probes.resolution) == (3, 2, 2) and imported.sh_probes.samples == 7
    assert imported.sh_probes.invalid_probes == 1


def test_import_of_a_bad_file_reports_and_adds_nothing(addon, tmp_path):
    bpy = addon
    path = tmp_path / "garbage.exr"
    path.write_bytes(b"\x76\x2f\x31\x01 definitely not a probe file")
    before = set(bpy.data.objects.keys())
    with pytest.raises(RuntimeError, match="garbage.exr"):
        bpy.ops.sh_probes.import_volume(filepath=str(path))
    assert set(bpy.data.objects.keys()) == before


def test_export_to_unwritable_path_reports(addon, tmp_path):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(1, 1, 1))
    props.store_volume(obj, synthetic_volume((1, 1, 1), volume_world_from_grid(obj)))
    missing_directory = tmp_path / "no such directory" / "v.exr"
    with pytest.raises(RuntimeError, match="no such directory"):
        bpy.ops.sh_probes.export_volume(filepath=str(missing_directory))


def test_export_and_clear_need_a_bake(addon):
    bpy = addon
    add_volume(bpy)
    with pytest.raises(RuntimeError, match="no bake yet"):
        bpy.ops.sh_probes.export_volume(filepath="/tmp/never written.exr")
    with pytest.raises(RuntimeError, match="no bake yet"):
        bpy.ops.sh_probes.clear_bake()
    bpy.ops.object.select_all(action='DESELECT')
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="Make an SH probe volume active"):
        bpy.ops.sh_probes.clear_bake()


def test_clear_bake_and_undo_brings_it_back(addon):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 2, 2))
    volume = synthetic_volume((2, 2, 2), volume_world_from_grid(obj), invalid=2)
    props.store_volume(obj, volume)
    bpy.ops.ed.undo_push(message="baked")
    bpy.ops.sh_probes.clear_bake('EXEC_DEFAULT', True)
    assert not props.has_stored_volume(obj) and obj.sh_probes.invalid_probes == 0
    bpy.ops.ed.undo()
    restored = bpy.data.objects["SH Probe Volume"]
    assert props.stored_volume(restored) == volume and restored.sh_probes.invalid_probes == 2


def test_bake_settings_from_object_round_trip_and_errors(addon):
    from sh_probes_addon.blender import props
    from sh_probes_addon.settings import BakeSettings

    obj = add_volume(addon)
    settings = obj.sh_probes
    settings.resolution = (5, 1, 3)
    settings.gradient_mode = 'FINITE_DIFFERENCE'
    settings.fd_step = 0.1
    result = props.bake_settings_from_object(obj)
    assert isinstance(result, BakeSettings)
    assert result.resolution == (5, 1, 3) and result.gradient_mode == "FINITE_DIFFERENCE"
    assert result.fd_step == 0.1  # float32 property, read back as the decimal the user typed
    assert set(props.ui_setting_names()) | {"part"} == set(BakeSettings().to_dict())
    settings.capture_resolution = 2
    props.apply_settings_to_object(obj, BakeSettings(lmax=12, samples=3))
    assert (settings.lmax, settings.samples) == (props.UI_MAX_LMAX, 3)


# --- bake operator with a fake Bake that follows the contract


class FakeBake:
    """Records what the operator calls; ``chunks`` steps, then a synthetic volume."""

    instances = []
    chunks = 3
    fail_start = False
    fail_step = None  # step number that raises BakeError

    def __init__(self, scene, volume_object, settings=None, progress=None, **options):
        self.scene, self.volume_object, self.settings, self.progress = scene, volume_object, settings, progress
        self.options = options  # the checkpoint keywords
        self.calls, self.steps, self.fraction = [], 0, 0.0
        self.checkpoint_removed = False
        FakeBake.instances.append(self)

    def start(self):
        self.calls.append("start")
        if self.fail_start:
            raise BakeError("the volume has zero size")

    def step(self):
        self.calls.append("step")
        self.steps += 1
        if self.steps == self.fail_step:
            raise BakeError("render failed in chunk 2")
        self.fraction = self.steps / self.chunks
        self.progress(self.fraction, f"rendered batch {self.steps}/{self.chunks}")
        return self.steps == self.chunks

    def finish(self):
        self.calls.append("finish")
        obj = self.volume_object
        volume = synthetic_volume(self.settings.resolution, volume_world_from_grid(obj), seed=len(FakeBake.instances),
                                  invalid=1, noise=0.03)
        return types.SimpleNamespace(volume=volume, report={"timings": {"total": 4.25}},
                                     remove_checkpoint=lambda: setattr(self, "checkpoint_removed", True))

    def cancel(self):
        self.calls.append("cancel")


def fake_bake_volume(scene, volume_object, settings=None, progress=None, **options):
    bake = FakeBake(scene, volume_object, settings, progress, **options)
    bake.start()
    while not bake.step():
        pass
    return bake.finish()


@pytest.fixture
def fake_bake(addon, monkeypatch):
    from sh_probes_addon.blender import bake

    monkeypatch.setattr(bake, "Bake", FakeBake)
    monkeypatch.setattr(bake, "bake_volume", fake_bake_volume)
    monkeypatch.setattr(FakeBake, "instances", [])
    return FakeBake


def test_scripted_bake_runs_to_the_end_and_stores(addon, fake_bake):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 3, 1))
    assert bpy.ops.sh_probes.bake() == {'FINISHED'}
    (bake,) = fake_bake.instances
    assert bake.calls == ["start", "step", "step", "step", "finish"]
    assert bake.settings.resolution == (2, 3, 1)
    stats = obj.sh_probes
    assert (stats.probe_count, stats.invalid_probes) == (6, 1)
    assert stats.bake_time == pytest.approx(4.25) and stats.mean_noise == pytest.approx(0.03)
    assert props.stored_volume(obj).resolution == (2, 3, 1)
    scene_settings = bpy.context.scene.sh_probes
    assert not scene_settings.bake_running and scene_settings.bake_progress == 0.0
    assert bake.options == {"checkpoint_folder": None, "resume": False}  # an unsaved file keeps no checkpoint
    assert bake.checkpoint_removed  # once the result is stored


def test_a_saved_file_bakes_with_its_checkpoint_beside_it(addon, fake_bake, tmp_path):
    from sh_probes_addon import checkpoint

    bpy = addon
    add_volume(bpy, resolution=(2, 1, 1))
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "s.blend"))
    name = bpy.context.active_object.name
    assert bpy.ops.sh_probes.bake(resume=True) == {'FINISHED'}
    (bake,) = fake_bake.instances
    assert bake.options == {"checkpoint_folder": checkpoint.volume_checkpoint_folder(str(tmp_path / "s.blend"), name),
                            "resume": True}


def test_invoke_without_a_window_runs_synchronously(addon, fake_bake):
    bpy = addon
    obj = add_volume(bpy, resolution=(1, 1, 1))
    assert bpy.ops.sh_probes.bake('INVOKE_DEFAULT') == {'FINISHED'}
    assert fake_bake.instances[0].calls[-1] == "finish" and obj.sh_probes.probe_count == 1


def test_scripted_bake_error_is_reported_and_stores_nothing(addon, fake_bake, monkeypatch):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy)
    monkeypatch.setattr(FakeBake, "fail_step", 2)
    with pytest.raises(RuntimeError, match="render failed in chunk 2"):
        bpy.ops.sh_probes.bake()
    assert not props.has_stored_volume(obj) and not bpy.context.scene.sh_probes.bake_running


def test_invalid_settings_are_refused_before_baking(addon, fake_bake):
    bpy = addon
    obj = add_volume(bpy)
    obj.sh_probes.window = 'HANNING'
    obj.sh_probes["capture_resolution"] = 1  # below the property's minimum, as an old file might hold
    with pytest.raises(RuntimeError, match="capture resolution must be >= 2"):
        bpy.ops.sh_probes.bake()
    assert fake_bake.instances == []


def test_second_bake_is_refused_while_one_runs(addon, fake_bake):
    bpy = addon
    add_volume(bpy)
    bpy.context.scene.sh_probes.bake_running = True
    with pytest.raises(RuntimeError, match="already running"):
        bpy.ops.sh_probes.bake()
    assert fake_bake.instances == []


def test_undo_after_bake_restores_previous_bake(addon, fake_bake):
    from sh_probes_addon.blender import props

    bpy = addon
    add_volume(bpy, resolution=(2, 2, 1))
    bpy.ops.ed.undo_push(message="volume added")
    bpy.ops.sh_probes.bake('EXEC_DEFAULT', True)
    first = props.stored_volume(bpy.data.objects["SH Probe Volume"])
    bpy.ops.sh_probes.bake('EXEC_DEFAULT', True)
    second = props.stored_volume(bpy.data.objects["SH Probe Volume"])
    assert first != second
    bpy.ops.ed.undo()
    assert props.stored_volume(bpy.data.objects["SH Probe Volume"]) == first


EXPENSIVE_SAMPLES = 10**8  # 8 probes x 16^2 px x 1e8 samples: about 2e11 rays, over capture.COST_LIMIT_RAYS


def test_expensive_bake_from_a_script_needs_force(addon, fake_bake):
    from sh_probes_addon import capture
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 2, 2))
    obj.sh_probes.capture_resolution = 16
    assert capture.cost_warning(props.bake_settings_from_object(obj)) is None
    obj.sh_probes.samples = EXPENSIVE_SAMPLES
    warning = capture.cost_warning(props.bake_settings_from_object(obj))
    # 8 probes x 256 px x 2 copies x (5e7 + 2 geometry) samples; one chunk of 8 x 2 x 256 px x 256 bytes.
    assert warning == "this bake would trace about 2e+11 rays with 1 MB per render for 8 probes"
    with pytest.raises(RuntimeError, match="force=True"):
        bpy.ops.sh_probes.bake()
    assert fake_bake.instances == [] and not props.has_stored_volume(obj)
    assert bpy.ops.sh_probes.bake(force=True) == {'FINISHED'} and obj.sh_probes.probe_count == 8


def test_expensive_bake_in_the_ui_asks_then_runs_modally(addon, fake_bake):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 2, 2))
    obj.sh_probes.samples = EXPENSIVE_SAMPLES
    operator, context = plain_operator(bpy), modal_context(bpy)
    assert operator.invoke(context, event('LEFTMOUSE', 'RELEASE')) == {'RUNNING_MODAL'}
    (confirmation,) = context.window_manager.confirmations
    assert confirmation["message"].startswith("This bake would trace about") and confirmation["icon"] == 'WARNING'
    assert fake_bake.instances == [] and context.window_manager.timers == []  # nothing runs before the answer
    assert operator.execute(context) == {'RUNNING_MODAL'}  # confirmed: modal, not a blocking bake
    assert len(context.window_manager.timers) == 1 and fake_bake.instances[0].calls == ["start"]
    results = [operator.modal(context, event('TIMER')) for _ in range(3)]
    assert results[-1] == {'FINISHED'} and props.stored_volume(obj).resolution == (2, 2, 2)


def test_zero_scale_or_resolution_is_refused_with_the_reason(addon):
    """The real bake module: both are refused before anything renders."""
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 2, 2))
    obj.scale = (1.0, 0.0, 1.0)
    with pytest.raises(RuntimeError, match="zero size or scale"):
        bpy.ops.sh_probes.bake()
    obj.scale = (1.0, 1.0, 1.0)
    obj.sh_probes["resolution"] = (2, 0, 2)  # below the property's minimum, as an old file might hold
    with pytest.raises(RuntimeError, match="resolution"):
        bpy.ops.sh_probes.bake()
    assert not props.has_stored_volume(obj) and not bpy.context.scene.sh_probes.bake_running


def test_saved_bake_flag_is_reset_on_load(addon, tmp_path):
    bpy = addon
    bpy.context.scene.sh_probes.bake_running = True
    path = str(tmp_path / "crashed.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    assert not bpy.context.scene.sh_probes.bake_running


# --- the modal path, tick by tick


class RecordingWindowManager:
    def __init__(self):
        self.timers, self.handlers, self.progress, self.confirmations = [], [], [], []

    def event_timer_add(self, time_step, window=None):
        assert window is not None and time_step > 0
        timer = object()
        self.timers.append(timer)
        return timer

    def event_timer_remove(self, timer):
        self.timers.remove(timer)

    def modal_handler_add(self, operator):
        self.handlers.append(operator)
        return True

    def invoke_confirm(self, operator, event, **kwargs):
        self.confirmations.append(kwargs)
        return {'RUNNING_MODAL'}  # Blender calls operator.execute once the user confirms

    def progress_begin(self, low, high):
        self.progress.append(("begin", low, high))

    def progress_update(self, value):
        self.progress.append(("update", value))

    def progress_end(self):
        self.progress.append(("end",))


class RecordingWorkspace:
    def __init__(self):
        self.status = []

    def status_text_set(self, text):
        self.status.append(text)


def plain_operator(bpy):
    """The bake operator's methods on a plain class, so invoke/modal can be called without a window."""
    from sh_probes_addon.blender.bake_operator import SH_PROBES_OT_bake

    namespace = {name: value for name, value in vars(SH_PROBES_OT_bake).items()
                 if name not in ("__dict__", "__weakref__")}

    def report(self, level, message):
        self.reports.append((next(iter(level)), message))

    namespace["report"] = report
    operator = type("PlainBakeOperator", (), namespace)()
    operator.reports, operator.force, operator.resume = [], False, False  # the operator properties' defaults
    return operator


def modal_context(bpy):
    return types.SimpleNamespace(
        scene=bpy.context.scene, active_object=bpy.context.active_object, mode='OBJECT', window=object(),
        window_manager=RecordingWindowManager(), workspace=RecordingWorkspace(),
    )


def event(kind, value='NOTHING'):
    return types.SimpleNamespace(type=kind, value=value)


def test_modal_bake_steps_once_per_tick_then_stores(addon, fake_bake):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy, resolution=(2, 2, 2))
    operator, context = plain_operator(bpy), modal_context(bpy)
    assert operator.invoke(context, event('LEFTMOUSE', 'RELEASE')) == {'RUNNING_MODAL'}
    assert context.window_manager.handlers == [operator] and len(context.window_manager.timers) == 1
    assert bpy.context.scene.sh_probes.bake_running
    (bake,) = fake_bake.instances
    assert operator.modal(context, event('MOUSEMOVE')) == {'PASS_THROUGH'}
    assert bake.calls == ["start"]
    results = [operator.modal(context, event('TIMER')) for _ in range(3)]
    assert results == [{'RUNNING_MODAL'}, {'RUNNING_MODAL'}, {'FINISHED'}]
    assert bake.calls == ["start", "step", "step", "step", "finish"]
    updates = [entry[1] for entry in context.window_manager.progress if entry[0] == "update"]
    assert updates == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert context.window_manager.progress[0][0] == "begin" and context.window_manager.progress[-1] == ("end",)
    assert "rendered batch 1/3" in context.workspace.status[0] and context.workspace.status[-1] is None
    assert context.window_manager.timers == [] and not bpy.context.scene.sh_probes.bake_running
    assert props.stored_volume(obj).resolution == (2, 2, 2) and obj.sh_probes.bake_time == pytest.approx(4.25)
    assert operator.reports[-1][0] == 'INFO' and "8 probes" in operator.reports[-1][1]


def test_modal_bake_cancelled_with_esc_stores_nothing(addon, fake_bake):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = add_volume(bpy)
    operator, context = plain_operator(bpy), modal_context(bpy)
    operator.invoke(context, event('LEFTMOUSE'))
    operator.modal(context, event('TIMER'))
    assert operator.modal(context, event('ESC', 'PRESS')) == {'CANCELLED'}
    assert fake_bake.instances[0].calls == ["start", "step", "cancel"]
    assert operator.reports == [('INFO', "Bake cancelled")]
    assert not props.has_stored_volume(obj) and not bpy.context.scene.sh_probes.bake_running
    assert context.window_manager.timers == [] and context.window_manager.progress[-1] == ("end",)


def test_modal_bake_error_cancels_and_reports(addon, fake_bake, monkeypatch):
    bpy = addon
    add_volume(bpy)
    monkeypatch.setattr(FakeBake, "fail_step", 2)
    operator, context = plain_operator(bpy), modal_context(bpy)
    operator.invoke(context, event('LEFTMOUSE'))
    assert operator.modal(context, event('TIMER')) == {'RUNNING_MODAL'}
    assert operator.modal(context, event('TIMER')) == {'CANCELLED'}
    assert fake_bake.instances[0].calls[-1] == "cancel"
    assert operator.reports == [('ERROR', "render failed in chunk 2")]
    assert not bpy.context.scene.sh_probes.bake_running and context.window_manager.timers == []


def test_modal_bake_start_failure_leaves_nothing_running(addon, fake_bake, monkeypatch):
    bpy = addon
    add_volume(bpy)
    monkeypatch.setattr(FakeBake, "fail_start", True)
    operator, context = plain_operator(bpy), modal_context(bpy)
    assert operator.invoke(context, event('LEFTMOUSE')) == {'CANCELLED'}
    assert operator.reports == [('ERROR', "the volume has zero size")]
    assert context.window_manager.timers == [] and context.window_manager.handlers == []
    assert not bpy.context.scene.sh_probes.bake_running


def test_undo_during_modal_bake_cancels_it(addon, fake_bake):
    from sh_probes_addon.blender import bake_operator

    bpy = addon
    add_volume(bpy)
    operator, context = plain_operator(bpy), modal_context(bpy)
    operator.invoke(context, event('LEFTMOUSE'))
    for handler in bpy.app.handlers.undo_pre:
        if handler is bake_operator.abort_running_bake:
            handler(bpy.context.scene)
    assert fake_bake.instances[0].calls == ["start", "cancel"]
    assert operator.modal(context, event('TIMER')) == {'CANCELLED'}
    assert fake_bake.instances[0].calls == ["start", "cancel"]  # no step after the abort
    assert operator.reports[0][0] == 'WARNING' and "undo" in operator.reports[0][1]
    assert not bpy.context.scene.sh_probes.bake_running and context.window_manager.timers == []


# --- the real bake


def tiny_bake_scene(bpy):
    import scenes

    scene = bpy.context.scene
    scenes.world(scene, color=(0.5, 0.5, 0.5))
    scene.render.engine = 'BLENDER_WORKBENCH'  # the bake switches to Cycles and must switch back
    bpy.ops.mesh.primitive_plane_add(size=4.0, location=(0.0, 0.0, -1.0))
    obj = add_volume(bpy, size=0.5, resolution=(2, 1, 1), fit_selection=False)
    settings = obj.sh_probes
    settings.samples, settings.capture_resolution, settings.gradient_mode = 4, 8, 'NONE'
    settings.probes_per_render = 1  # two render chunks
    return obj


@pytest.mark.render
def test_real_modal_bake_cancelled_after_one_chunk_leaves_scene_unchanged(addon):
    from sh_probes_addon.blender import props, scene_state

    bpy = addon
    obj = tiny_bake_scene(bpy)
    scene = bpy.context.scene
    before = scene_state.snapshot(scene)
    operator, context = plain_operator(bpy), modal_context(bpy)
    assert operator.invoke(context, event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    assert operator.modal(context, event('TIMER')) == {'RUNNING_MODAL'}
    assert 0.0 < scene.sh_probes.bake_progress < 1.0
    assert operator.modal(context, event('ESC', 'PRESS')) == {'CANCELLED'}
    assert scene_state.snapshot(scene) == before
    assert not props.has_stored_volume(obj) and not scene.sh_probes.bake_running


@pytest.mark.render
def test_real_scripted_bake_stores_the_volume(addon):
    from sh_probes_addon.blender import props

    bpy = addon
    obj = tiny_bake_scene(bpy)
    assert bpy.ops.sh_probes.bake() == {'FINISHED'}
    volume = props.stored_volume(obj)
    assert volume.resolution == (2, 1, 1) and volume.gradients is None
    assert np.allclose(volume.world_from_grid, volume_world_from_grid(obj), atol=1e-6)
    assert obj.sh_probes.probe_count == 2 and obj.sh_probes.bake_time > 0.0
    # Upward normals see the grey world (radiance 0.5), downward ones the lit plane: the world term
    # alone gives pi * 0.5 for a normal facing +Z.
    up = volume.irradiance(volume.probe_positions().reshape(-1, 3), np.tile((0.0, 0.0, 1.0), (2, 1)))
    assert np.allclose(up, np.pi * 0.5, rtol=0.15)
