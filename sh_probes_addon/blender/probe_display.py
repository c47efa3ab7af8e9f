"""The viewport probe display: each stored bake's probes as points, coloured by irradiance or validity.

A ``POST_VIEW`` draw handler in the 3D view, added only when Blender has a GPU context (not in
background mode, where the gpu module cannot draw). ``Scene.sh_probes.show_probes`` and
``display_mode`` switch it; batches are cached per volume until its baked data or the mode changes.
"""

import bpy
import gpu
import numpy as np
from gpu_extras.batch import batch_for_shader

from ..errors import SHProbesError
from . import props

PROBE_POINT_SIZE = 8.0
VALIDITY_COLOURS = np.array(  # by ProbeVolume.probe_state: valid, relocated, dilated, invalid
    [(0.15, 0.85, 0.25, 1.0), (0.95, 0.85, 0.15, 1.0), (1.0, 0.5, 0.1, 1.0), (0.9, 0.1, 0.1, 1.0)], dtype=np.float32
)
DISPLAY_GAMMA = 1.0 / 2.2
AXIS_NORMALS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], dtype=np.float64)


def display_colours(volume, display_mode):
    """(N, 4) float32 RGBA per probe, in ``probe_positions()`` order (C order over nx, ny, nz).

    IRRADIANCE: irradiance averaged over the six axis normals (exact for bands 0-2, which average to
    the mean over all normals), scaled so the 95th percentile is white, display-gamma encoded.
    VALIDITY: VALIDITY_COLOURS by probe state.
    """
    if display_mode == 'VALIDITY':
        return VALIDITY_COLOURS[np.asarray(volume.probe_state).reshape(-1)]
    positions = volume.probe_positions().reshape(-1, 3)
    count = len(positions)
    irradiance = volume.irradiance(
        np.repeat(positions, len(AXIS_NORMALS), axis=0), np.tile(AXIS_NORMALS, (count, 1))
    ).reshape(count, len(AXIS_NORMALS), 3).mean(axis=1)
    reference = np.percentile(irradiance.max(axis=1), 95)
    scaled = np.clip(irradiance / reference, 0.0, 1.0) if reference > 0 else np.zeros_like(irradiance)
    colours = np.ones((count, 4), dtype=np.float32)
    colours[:, :3] = scaled ** DISPLAY_GAMMA
    return colours


class ProbeDisplay:
    """Caches one GPU batch per volume, rebuilt when its baked data or the display mode changes."""

    def __init__(self):
        self._cache = {}  # object name -> (baked_data, display_mode, batch or None)
        self.handle = None

    def add_handler(self):
        if bpy.app.background:  # no GPU context to draw with
            return
        self.handle = bpy.types.SpaceView3D.draw_handler_add(self.draw, (), 'WINDOW', 'POST_VIEW')

    def remove_handler(self):
        if self.handle is not None:
            bpy.types.SpaceView3D.draw_handler_remove(self.handle, 'WINDOW')
            self.handle = None
        self._cache.clear()

    def draw(self):
        context = bpy.context
        scene_settings = context.scene.sh_probes
        if not scene_settings.show_probes:
            return
        shader = gpu.shader.from_builtin('POINT_FLAT_COLOR')
        shader.uniform_float("size", PROBE_POINT_SIZE)
        gpu.state.depth_test_set('LESS_EQUAL')
        for obj in context.visible_objects:
            batch = self._batch(shader, obj, scene_settings.display_mode) if props.is_volume_object(obj) else None
            if batch is not None:
                batch.draw(shader)
        gpu.state.depth_test_set('NONE')

    def _batch(self, shader, obj, display_mode):
        data = obj.sh_probes.baked_data
        cached = self._cache.get(obj.name)
        if cached is not None and cached[0] == data and cached[1] == display_mode:
            return cached[2]
        batch = None
        try:
            volume = props.stored_volume(obj)
        except SHProbesError:
            volume = None  # a damaged bake shows no probes; exporting or baking reports the error
        if volume is not None:
            positions = volume.probe_positions().reshape(-1, 3).astype(np.float32)
            batch = batch_for_shader(shader, 'POINTS',
                                     {"pos": positions, "color": display_colours(volume, display_mode)})
        self._cache[obj.name] = (data, display_mode, batch)
        return batch


probe_display = ProbeDisplay()

classes = ()


def register_extras():
    probe_display.add_handler()


def unregister_extras():
    probe_display.remove_handler()
