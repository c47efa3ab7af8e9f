"""Registration in the wheel: register, unregister and register again; enabling through addon_utils."""

import pytest

MODULE = "sh_probes_addon"


def registered_state(bpy):
    """What registration adds: the operators, panels, the two PointerProperties and our handlers."""
    from sh_probes_addon.blender import bake_operator, props

    prefixes = ("SH_PROBES_OT_", "VIEW3D_PT_sh_probes", "OBJECT_PT_sh_probes")
    names = [name for name in dir(bpy.types) if name.startswith(prefixes)]
    handlers = {
        "load_post": list(bpy.app.handlers.load_post).count(props.reset_bake_flags),
        "undo_pre": list(bpy.app.handlers.undo_pre).count(bake_operator.abort_running_bake),
    }
    return {
        "classes": sorted(names),
        "object_property": hasattr(bpy.types.Object, "sh_probes"),
        "scene_property": hasattr(bpy.types.Scene, "sh_probes"),
        "handlers": handlers,
    }


EXPECTED_CLASSES = sorted([
    "SH_PROBES_OT_add_volume", "SH_PROBES_OT_apply_preview", "SH_PROBES_OT_bake", "SH_PROBES_OT_clear_bake",
    "SH_PROBES_OT_export_three", "SH_PROBES_OT_export_volume", "SH_PROBES_OT_import_volume",
    "SH_PROBES_OT_project_world",
    "SH_PROBES_OT_remove_preview", "VIEW3D_PT_sh_probes", "VIEW3D_PT_sh_probes_settings", "OBJECT_PT_sh_probes",
])
UNREGISTERED = {"classes": [], "object_property": False, "scene_property": False,
                "handlers": {"load_post": 0, "undo_pre": 0}}
REGISTERED = {"classes": EXPECTED_CLASSES, "object_property": True, "scene_property": True,
              "handlers": {"load_post": 1, "undo_pre": 1}}


def test_register_unregister_register(blender):
    import sh_probes_addon

    bpy = blender
    assert registered_state(bpy) == UNREGISTERED
    sh_probes_addon.register()
    assert registered_state(bpy) == REGISTERED
    sh_probes_addon.unregister()
    assert registered_state(bpy) == UNREGISTERED
    sh_probes_addon.register()
    try:
        assert registered_state(bpy) == REGISTERED  # nothing doubled by the second round
        assert bpy.ops.sh_probes.add_volume() == {'FINISHED'}
        assert bpy.context.active_object.sh_probes.is_volume
    finally:
        sh_probes_addon.unregister()
    assert registered_state(bpy) == UNREGISTERED


def test_oslquery_is_importable_after_register(blender):
    import sh_probes_addon

    sh_probes_addon.register()
    try:
        import oslquery  # noqa: F401  (the OSL custom camera of the bake compiles through it)
    finally:
        sh_probes_addon.unregister()


def test_enable_and_disable_through_addon_utils(blender):
    import addon_utils

    bpy = blender
    module = addon_utils.enable(MODULE, default_set=True, handle_error=None)
    try:
        assert module is not None and module.__name__ == MODULE
        assert addon_utils.check(MODULE) == (True, True)
        assert MODULE in bpy.context.preferences.addons
        assert registered_state(bpy) == REGISTERED
    finally:
        addon_utils.disable(MODULE, default_set=True, handle_error=None)
    assert addon_utils.check(MODULE)[1] is False and MODULE not in bpy.context.preferences.addons
    assert registered_state(bpy) == UNREGISTERED


@pytest.fixture(autouse=True)
def _nothing_left_registered():
    yield
    bpy = pytest.importorskip("bpy")
    if hasattr(bpy.types.Object, "sh_probes"):  # a failed test must not leak registration into the next file
        import sh_probes_addon

        sh_probes_addon.unregister()
