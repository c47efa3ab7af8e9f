"""Panels drawn against a recording layout, and the probe display's colours and draw calls.

The recorder accepts only UILayout functions and keyword arguments that exist in the running Blender
(so a call that 4.5 or 5.0 lacks fails here), checks every ``prop`` against the data's RNA and every
icon against Blender's icon list, and records what was drawn.
"""

import types

import numpy as np
import pytest

from sh_probes_addon.volume import ProbeVolume, local_from_grid

SUBLAYOUTS = ("row", "column", "box", "split", "grid_flow", "column_flow")


class OperatorProperties:
    """What UILayout.operator returns: operator properties may be set on it."""


class Recorder:
    """A fake UILayout: records prop/operator/label/progress calls, returns itself for sub-layouts."""

    def __init__(self, bpy, log=None):
        self._bpy = bpy
        self.log = [] if log is None else log

    def __getattr__(self, name):
        functions = self._bpy.types.UILayout.bl_rna.functions
        if name not in functions:
            raise AttributeError(f"UILayout has no function {name!r} in Blender {self._bpy.app.version_string}")
        parameters = functions[name].parameters

        def call(*args, **kwargs):
            unknown = set(kwargs) - set(parameters.keys())
            assert not unknown, f"UILayout.{name} has no parameter {unknown}"
            if "icon" in kwargs:
                assert kwargs["icon"] in parameters["icon"].enum_items.keys(), f"unknown icon {kwargs['icon']}"
            if name == "prop":
                data, prop_name = args[:2]
                assert prop_name in data.bl_rna.properties, f"{type(data).__name__} has no property {prop_name}"
            if name == "operator":
                assert hasattr(self._bpy.types, _operator_class_name(args[0])), f"operator {args[0]} not registered"
            self.log.append((name, args, kwargs))
            if name in SUBLAYOUTS:
                return Recorder(self._bpy, self.log)
            if name == "operator":
                return OperatorProperties()
            return None

        return call

    def __setattr__(self, name, value):
        if not name.startswith("_") and name != "log":
            assert name in self._bpy.types.UILayout.bl_rna.properties, f"UILayout has no attribute {name!r}"
        object.__setattr__(self, name, value)

    def props(self):
        return [args[1] for name, args, _ in self.log if name == "prop"]

    def operators(self):
        return [args[0] for name, args, _ in self.log if name == "operator"]

    def calls(self, function):
        return [(args, kwargs) for name, args, kwargs in self.log if name == function]


def _operator_class_name(idname):
    module, name = idname.split(".")
    return f"{module.upper()}_OT_{name}"


def draw(bpy, panel, obj, method="draw"):
    recorder = Recorder(bpy)
    context = types.SimpleNamespace(scene=bpy.context.scene, active_object=obj, object=obj)
    getattr(panel, method)(types.SimpleNamespace(layout=recorder), context)
    return recorder


@pytest.fixture
def volume_object(addon):
    addon.ops.sh_probes.add_volume(resolution=(2, 2, 2))
    return addon.context.active_object


def small_volume(obj, coefficients, probe_state=None):
    resolution = coefficients.shape[:3]
    world_from_grid = np.array(obj.matrix_world, dtype=np.float64) @ local_from_grid(resolution, 1.0)
    return ProbeVolume(resolution, world_from_grid, 2, coefficients, probe_state=probe_state)


def test_sidebar_without_volume_offers_add_and_import(addon):
    from sh_probes_addon.blender import panels

    recorder = draw(addon, panels.VIEW3D_PT_sh_probes, None)
    assert recorder.operators() == ["sh_probes.add_volume", "sh_probes.import_volume", "sh_probes.project_world"]
    assert recorder.props() == ["show_probes", "display_mode"]


def test_sidebar_with_volume_reaches_every_operator(addon, volume_object):
    from sh_probes_addon.blender import panels, props

    bpy = addon
    props.store_volume(volume_object, small_volume(volume_object, np.ones((2, 2, 2, 9, 3))))
    recorder = draw(bpy, panels.VIEW3D_PT_sh_probes, volume_object)
    registered = {
        f"sh_probes.{name[len('SH_PROBES_OT_'):]}" for name in dir(bpy.types) if name.startswith("SH_PROBES_OT_")
    }
    assert "sh_probes.apply_preview" in registered  # the preview module is registered with the add-on
    assert set(recorder.operators()) == registered
    labels = " ".join(args[0] if args else kwargs.get("text", "") for args, kwargs in recorder.calls("label"))
    assert "Probes: 8" in labels and "Invalid probes: 0" in labels


def test_preview_buttons_follow_operator_registration(addon):
    from sh_probes_addon.blender import panels

    assert panels.operator_available("sh_probes.apply_preview")
    assert panels.operator_available("sh_probes.bake")
    assert not panels.operator_available("sh_probes.no_such_operator")


def test_sidebar_shows_progress_while_baking(addon, volume_object):
    from sh_probes_addon.blender import panels

    bpy = addon
    scene_settings = bpy.context.scene.sh_probes
    scene_settings.bake_running, scene_settings.bake_progress, scene_settings.bake_status = True, 0.25, "chunk 1/4"
    recorder = draw(bpy, panels.VIEW3D_PT_sh_probes, volume_object)
    ((_, progress),) = recorder.calls("progress")
    assert progress["factor"] == pytest.approx(0.25) and progress["text"] == "chunk 1/4"
    assert "sh_probes.bake" not in recorder.operators()
    scene_settings.bake_running = False


def test_settings_panels_reach_every_setting_once(addon, volume_object):
    from sh_probes_addon.blender import panels, props

    bpy = addon
    expected = props.ui_setting_names()
    sidebar = draw(bpy, panels.VIEW3D_PT_sh_probes_settings, volume_object)
    assert sorted(sidebar.props()) == sorted(expected)
    properties = draw(bpy, panels.OBJECT_PT_sh_probes, volume_object)
    assert sorted(properties.props()) == sorted(expected)
    assert properties.operators() == ["sh_probes.bake"]
    header = draw(bpy, panels.OBJECT_PT_sh_probes, volume_object, method="draw_header")
    assert header.props() == ["is_volume"]


COST_WORDS = ("time", "memory", "cost", "free", "cheap", "data")


def test_every_setting_has_a_tooltip_with_cost_and_effect(addon):
    from sh_probes_addon.blender import props

    rna = addon.types.Object.bl_rna.properties["sh_probes"].fixed_type.bl_rna.properties
    for name in props.ui_setting_names():
        description = rna[name].description
        assert len(description) > 60, f"{name}: tooltip too short to state cost and effect: {description!r}"
        named_cost = any(word in description.lower() for word in COST_WORDS)
        assert named_cost, f"{name}: tooltip names no cost: {description!r}"


def test_inactive_settings_are_greyed_out(addon, volume_object):
    from sh_probes_addon.blender import panels

    settings = volume_object.sh_probes
    settings.gradient_mode, settings.include_lamps, settings.window = 'ANALYTIC', False, 'NONE'
    assert not panels.setting_is_active(settings, "fd_step")
    assert not panels.setting_is_active(settings, "shadow_rays")
    assert not panels.setting_is_active(settings, "window_width")
    settings.gradient_mode, settings.include_lamps, settings.window = 'FINITE_DIFFERENCE', True, 'LANCZOS'
    assert all(panels.setting_is_active(settings, name) for name in ("fd_step", "shadow_rays", "window_width"))
    settings.quality = 'FIXED'
    assert panels.setting_is_active(settings, "visibility_refinement")
    settings.quality = 'AUTO'  # Auto chooses the refinement itself
    assert not panels.setting_is_active(settings, "visibility_refinement")


def test_object_panel_on_a_plain_empty_offers_the_checkbox_only(addon):
    from sh_probes_addon.blender import panels

    bpy = addon
    bpy.ops.object.empty_add()
    empty = bpy.context.active_object
    context = types.SimpleNamespace(object=empty)
    assert panels.OBJECT_PT_sh_probes.poll(context)
    recorder = draw(bpy, panels.OBJECT_PT_sh_probes, empty)
    assert recorder.props() == [] and recorder.operators() == []
    bpy.ops.mesh.primitive_cube_add()
    assert not panels.OBJECT_PT_sh_probes.poll(types.SimpleNamespace(object=bpy.context.active_object))


def test_irradiance_colours_average_every_normal(addon, volume_object):
    """Bands 1 and 2 average to zero over the six axis normals: the colour follows L00 alone."""
    from sh_probes_addon.blender import probe_display

    rng = np.random.default_rng(3)
    coefficients = np.zeros((4, 1, 1, 9, 3))
    coefficients[..., 1:, :] = rng.uniform(-0.2, 0.2, (4, 1, 1, 8, 3))
    l00 = np.array([0.5, 1.0, 2.0, 4.0])
    coefficients[:, 0, 0, 0, :] = l00[:, None] * np.array([1.0, 0.5, 0.25])
    colours = probe_display.display_colours(small_volume(volume_object, coefficients), 'IRRADIANCE')
    # Mean irradiance over all normals is pi times the mean radiance, L00 / sqrt(4 pi).
    mean_irradiance = np.sqrt(np.pi) / 2.0 * coefficients[:, 0, 0, 0, :]
    reference = np.percentile(mean_irradiance.max(axis=1), 95)
    expected = np.clip(mean_irradiance / reference, 0.0, 1.0) ** (1.0 / 2.2)
    assert colours.shape == (4, 4) and colours.dtype == np.float32
    assert np.allclose(colours[:, :3], expected, atol=1e-5)
    assert np.all(colours[:, 3] == 1.0)


def test_validity_colours_follow_probe_state(addon, volume_object):
    from sh_probes_addon.blender import probe_display

    state = np.array([0, 1, 2, 3], dtype=np.uint8).reshape(4, 1, 1)
    volume = small_volume(volume_object, np.ones((4, 1, 1, 9, 3)), probe_state=state)
    colours = probe_display.display_colours(volume, 'VALIDITY')
    assert np.array_equal(colours, probe_display.VALIDITY_COLOURS[[0, 1, 2, 3]])
    assert colours[0, 1] > colours[0, 0] and colours[3, 0] > colours[3, 1]  # valid green, invalid red


def test_no_draw_handler_in_background_mode(addon):
    from sh_probes_addon.blender import probe_display

    assert addon.app.background and probe_display.probe_display.handle is None


class RecordingGPU:
    """Stands in for ``gpu`` and ``gpu_extras.batch``, which cannot draw in background mode."""

    def __init__(self):
        self.calls, self.batches = [], []
        self.shader = types.SimpleNamespace(
            uniform_float=lambda name, value: self.calls.append(("uniform", name, value)))
        self.module = types.SimpleNamespace(
            shader=types.SimpleNamespace(from_builtin=self._from_builtin),
            state=types.SimpleNamespace(depth_test_set=lambda mode: self.calls.append(("depth_test", mode))),
        )

    def _from_builtin(self, name):
        self.calls.append(("shader", name))
        return self.shader

    def batch_for_shader(self, shader, kind, content):
        assert shader is self.shader and kind == 'POINTS' and set(content) == {"pos", "color"}
        batch = types.SimpleNamespace(content=content, draw=lambda used: self.calls.append(("draw", id(batch))))
        self.batches.append(batch)
        return batch


def test_probe_display_draws_each_baked_volume_and_caches_its_batch(addon, monkeypatch):
    from sh_probes_addon.blender import probe_display, props

    bpy = addon
    recording = RecordingGPU()
    monkeypatch.setattr(probe_display, "gpu", recording.module)
    monkeypatch.setattr(probe_display, "batch_for_shader", recording.batch_for_shader)
    bpy.ops.sh_probes.add_volume(resolution=(2, 1, 1))
    baked = bpy.context.active_object
    state = np.array([0, 3], dtype=np.uint8).reshape(2, 1, 1)
    volume = small_volume(baked, np.ones((2, 1, 1, 9, 3)), probe_state=state)
    props.store_volume(baked, volume)
    bpy.ops.sh_probes.add_volume(resolution=(3, 3, 3))  # not baked: nothing to draw
    bpy.ops.sh_probes.add_volume(resolution=(1, 1, 1))
    damaged = bpy.context.active_object
    damaged.sh_probes.baked_data = "not base64 !"  # drawn as nothing, never an exception in the viewport
    display = probe_display.ProbeDisplay()
    scene_settings = bpy.context.scene.sh_probes

    display.draw()
    assert recording.calls == []  # show_probes is off
    scene_settings.show_probes, scene_settings.display_mode = True, 'VALIDITY'
    display.draw()
    (batch,) = recording.batches
    assert np.allclose(batch.content["pos"], volume.probe_positions().reshape(-1, 3))
    assert np.array_equal(batch.content["color"], probe_display.VALIDITY_COLOURS[[0, 3]])
    assert recording.calls == [
        ("shader", 'POINT_FLAT_COLOR'), ("uniform", "size", probe_display.PROBE_POINT_SIZE),
        ("depth_test", 'LESS_EQUAL'), ("draw", id(batch)), ("depth_test", 'NONE'),
    ]
    display.draw()
    assert len(recording.batches) == 1 and recording.calls[-2] == ("draw", id(batch))  # cached
    scene_settings.display_mode = 'IRRADIANCE'
    display.draw()
    assert len(recording.batches) == 2
    assert np.allclose(recording.batches[-1].content["color"], probe_display.display_colours(volume, 'IRRADIANCE'))
    props.store_volume(baked, small_volume(baked, np.full((2, 1, 1, 9, 3), 2.0)))
    display.draw()
    assert len(recording.batches) == 3  # a new bake rebuilds the batch
