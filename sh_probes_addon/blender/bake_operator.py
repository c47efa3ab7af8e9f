"""``sh_probes.bake``: bake the active volume.

From a script, or without a window (``bpy.ops.sh_probes.bake()``, background mode), the bake runs
synchronously through ``bake.bake_volume``. Invoked from the UI it is modal: one ``Bake.step()``
(one render batch) per timer tick, progress in the status bar and the panel, Esc cancels. Either
way the result and its statistics go into the volume through ``props.store_volume``, and the
scene's ``bake_running`` flag refuses a second bake meanwhile. An undo, redo or file load during a
modal bake cancels it first, so the bake never works on datablocks that undo has replaced.

A bake whose estimated cost is over ``capture``'s limits asks for confirmation in the UI (then
runs modally) and is refused from a script unless ``force=True``, as the CLI needs ``--force``.

In a saved file every finished render batch is kept in a checkpoint folder beside the .blend
(``checkpoint.volume_checkpoint_folder``) until the result is stored, so a bake killed with Blender
(crash, kill, power loss) continues with *Resume Bake* (``resume=True``), which the panel offers
when a checkpoint there matches the volume (``resumable_checkpoint``). A plain bake discards it.
"""

import os

import bpy
from bpy.props import BoolProperty

from .. import capture, checkpoint
from ..errors import SHProbesError
from . import bake, props
from .operators import poll_active_volume

TICK_SECONDS = 0.01  # a batch renders for much longer; the tick only hands control back to the UI

_running_operator = None  # the modal bake in progress, for the undo/load handlers


def poll_can_bake(cls, context):
    if not poll_active_volume(cls, context):
        return False
    if context.scene.sh_probes.bake_running:
        cls.poll_message_set("A bake is already running")
        return False
    return True


def checkpoint_folder_of(obj):
    """Where the bake of ``obj`` keeps its checkpoint: beside the saved .blend; None when the file is
    unsaved or its folder is not writable (the bake then runs without one)."""
    if not bpy.data.filepath or not os.access(os.path.dirname(os.path.abspath(bpy.data.filepath)), os.W_OK):
        return None
    return checkpoint.volume_checkpoint_folder(bpy.data.filepath, obj.name)


_manifests = {}  # folder -> (manifest file's mtime, manifest): the panel asks on every redraw


def resumable_checkpoint(obj):
    """True when ``obj``'s checkpoint folder holds a checkpoint of this Blender for the volume where it
    is now (its settings and scene are checked in full when the bake resumes)."""
    if not props.is_volume_object(obj):
        return False
    folder = checkpoint_folder_of(obj)
    if folder is None:
        return False
    try:
        mtime = os.stat(os.path.join(folder, checkpoint.MANIFEST_NAME)).st_mtime_ns
    except OSError:
        return False
    if _manifests.get(folder, (None,))[0] != mtime:
        _manifests[folder] = (mtime, checkpoint.read_manifest(folder))
    manifest = _manifests[folder][1]
    if manifest is None or manifest.get("blender_version") != bpy.app.version_string:
        return False
    try:
        settings = props.bake_settings_from_object(obj)
    except SHProbesError:
        return False
    return manifest.get("world_from_grid") == bake.volume_transform(obj, settings.resolution).tolist()


def result_bake_time(result):
    """The bake's total wall time from its report, or None to let store_volume use the volume's metadata."""
    return result.report.get("timings", {}).get("total")


class SH_PROBES_OT_bake(bpy.types.Operator):
    """Bake the active SH probe volume (Esc cancels and restores the scene)"""

    bl_idname = "sh_probes.bake"
    bl_label = "Bake Probes"
    bl_options = {'REGISTER', 'UNDO'}

    force: BoolProperty(
        name="Force",
        description="Bake even when the estimated cost is over the limit (the UI asks instead)",
        default=False, options={'SKIP_SAVE'},
    )
    resume: BoolProperty(
        name="Resume",
        description="Continue an interrupted bake from its checkpoint beside the .blend (refused when the "
                    "scene or settings changed)",
        default=False, options={'SKIP_SAVE'},
    )

    # Modal state (instance attributes once invoked).
    _bake = None
    _timer = None
    _abort_reason = None
    _modal_once_confirmed = False

    @classmethod
    def poll(cls, context):
        return poll_can_bake(cls, context)

    def _checked_settings(self, context):
        """The volume's BakeSettings and, when its cost is over the limit, the warning; reports bad settings."""
        try:
            settings = props.bake_settings_from_object(context.active_object)
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return None, None
        return settings, capture.cost_warning(settings)

    # --- synchronous: scripts and background mode
    def execute(self, context):
        if self._modal_once_confirmed:  # the UI's confirmation of an expensive bake ends here
            return self._start_modal(context)
        scene, obj = context.scene, context.active_object
        window_manager = context.window_manager
        settings, warning = self._checked_settings(context)
        if settings is None:
            return {'CANCELLED'}
        if warning and not self.force:
            self.report({'ERROR'}, f"{warning}; lower the resolution or samples, or bake with force=True")
            return {'CANCELLED'}
        self._begin(context)
        try:
            result = bake.bake_volume(scene, obj, settings, progress=self._progress_callback(context),
                                      **self._checkpoint_options(obj))
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        finally:
            self._end(scene, window_manager, context.workspace)
        self._store(obj, result)
        return {'FINISHED'}

    # --- modal: the UI
    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        settings, warning = self._checked_settings(context)
        if settings is None:
            return {'CANCELLED'}
        if warning and not self.force:
            self.force, self._modal_once_confirmed = True, True
            return context.window_manager.invoke_confirm(
                self, event, title="Expensive Bake", message=f"{warning[0].upper()}{warning[1:]}. Bake anyway?",
                confirm_text="Bake", icon='WARNING',
            )
        return self._start_modal(context, settings)

    def _start_modal(self, context, settings=None):
        scene, obj = context.scene, context.active_object
        try:
            if settings is None:
                settings = props.bake_settings_from_object(obj)
            running = bake.Bake(scene, obj, settings, progress=self._progress_callback(context),
                                **self._checkpoint_options(obj))
            running.start()
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        global _running_operator
        self._bake = running
        self._scene_name, self._object_name = scene.name, obj.name
        self._begin(context)
        self._timer = context.window_manager.event_timer_add(TICK_SECONDS, window=context.window)
        context.window_manager.modal_handler_add(self)
        _running_operator = self
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if self._abort_reason is not None:
            return self._stop(context, self._abort_reason, cancel=False, level='WARNING')
        if event.type == 'ESC' and event.value == 'PRESS':
            return self._stop(context, "Bake cancelled", cancel=True)
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        try:
            if not self._bake.step():
                return {'RUNNING_MODAL'}
            result = self._bake.finish()
        except SHProbesError as error:
            return self._stop(context, str(error), cancel=True, level='ERROR')
        except Exception:
            self._stop(context, "Bake failed", cancel=True, level='ERROR')
            raise
        self._finish_modal(context)
        obj = bpy.data.objects.get(self._object_name)
        if obj is None:
            self.report({'ERROR'}, f"The volume {self._object_name!r} was deleted during the bake")
            return {'CANCELLED'}
        self._store(obj, result)
        return {'FINISHED'}

    def cancel(self, context):
        """Blender ends the modal without an event (window closed, file loaded): restore the scene."""
        if self._bake is not None:
            self._bake.cancel()
        self._finish_modal(context)

    def abort(self, reason):
        """Cancel the bake now (from an undo or load handler); the next event ends the modal."""
        if self._bake is not None:
            self._bake.cancel()
            self._bake = None
            self._abort_reason = reason

    # --- shared
    def _checkpoint_options(self, obj):
        return {"checkpoint_folder": checkpoint_folder_of(obj), "resume": self.resume}

    def _begin(self, context):
        context.scene.sh_probes.bake_running = True
        context.window_manager.progress_begin(0.0, 1.0)

    @staticmethod
    def _end(scene, window_manager, workspace):
        settings = scene.sh_probes
        settings.bake_running = False
        settings.bake_progress = 0.0
        settings.bake_status = ""
        window_manager.progress_end()
        if workspace is not None:
            workspace.status_text_set(None)
        props.tag_view3d_redraw(context=None)

    def _finish_modal(self, context):
        """Undo everything invoke set up; safe to call twice."""
        global _running_operator
        if _running_operator is self:
            _running_operator = None
        self._bake = None
        if self._timer is None:
            return
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        scene = bpy.data.scenes.get(self._scene_name) or context.scene
        self._end(scene, context.window_manager, context.workspace)

    def _stop(self, context, message, cancel, level='INFO'):
        if cancel and self._bake is not None:
            self._bake.cancel()
        self._finish_modal(context)
        self.report({level}, message)
        return {'CANCELLED'}

    @staticmethod
    def _progress_callback(context):
        scene_settings = context.scene.sh_probes
        window_manager, workspace = context.window_manager, context.workspace

        def progress(fraction, message):
            scene_settings.bake_progress = fraction
            scene_settings.bake_status = message
            window_manager.progress_update(fraction)
            if workspace is not None:
                workspace.status_text_set(f"SH Probes: {message} ({fraction:.0%}), Esc to cancel")
            props.tag_view3d_redraw(context=None)

        return progress

    def _store(self, obj, result):
        props.store_volume(obj, result.volume, bake_time=result_bake_time(result))
        result.remove_checkpoint()
        stats = obj.sh_probes
        self.report({'INFO'}, f"Baked {stats.probe_count} probes in {stats.bake_time:.1f} s "
                              f"({stats.invalid_probes} invalid)")


@bpy.app.handlers.persistent
def abort_running_bake(*_args):
    if _running_operator is not None:
        _running_operator.abort("Bake cancelled: undo, redo or file load during the bake")


_ABORT_HANDLERS = ("undo_pre", "redo_pre", "load_pre")

classes = (SH_PROBES_OT_bake,)


def register_extras():
    for name in _ABORT_HANDLERS:
        getattr(bpy.app.handlers, name).append(abort_running_bake)


def unregister_extras():
    for name in _ABORT_HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        if abort_running_bake in handlers:
            handlers.remove(abort_running_bake)
