"""Cycles EXR capture I/O: render a scene to a float32 multilayer EXR, read its passes back, delete it.

Shared by the bake (``capture_render``) and the plane truth (``truth``): both render through
``render_capture`` after ``use_exr_output`` (or ``capture_render.use_capture_film``) set the format.
"""

import glob
import os

import bpy
import numpy as np
import OpenEXR

from ..errors import BakeError

__all__ = ["render_capture", "read_capture", "use_exr_output", "CAPTURE_LAYER_NAME_BYTES"]

# Blender 4.5 cuts multilayer EXR channel names ("<view layer>.Combined.R") at 63 bytes.
CAPTURE_LAYER_NAME_BYTES = 48
EXR_CODEC = 'NONE'  # capture images are read once and deleted: compression only costs time


def render_capture(scene, view_layer, stem, what):
    """Render ``scene`` through ``view_layer`` to the EXR at ``stem`` (the render filepath, set by the
    caller), read it and delete it: ``read_capture``'s (passes, sync seconds). BakeError when Cycles
    wrote no image; ``what`` names it in the message."""
    result = bpy.ops.render.render(write_still=True, scene=scene.name, layer=view_layer.name)
    files = glob.glob(glob.escape(stem) + "*.exr")
    if 'FINISHED' not in result or len(files) != 1:
        raise BakeError(f"Cycles did not write the {what} (render cancelled or failed)")
    passes_and_sync = read_capture(files[0])
    os.remove(files[0])
    return passes_and_sync


def use_exr_output(changes, image):
    """Make the render write float32 multilayer EXR, uncompressed and with no preview, through ``changes``."""
    changes.remember(image, "file_format", "color_depth", "exr_codec")
    if image.has_linear_colorspace:  # a format change resets the user's output colour space
        changes.remember(image.linear_colorspace_settings, "name")
    if hasattr(image, "media_type"):  # Blender 5.0 picks the media type before the format
        changes.set(image, "media_type", 'MULTI_LAYER_IMAGE')
    changes.set(image, "file_format", 'OPEN_EXR_MULTILAYER')
    changes.set(image, "color_depth", '32')
    changes.set(image, "exr_codec", EXR_CODEC)
    changes.set(image, "use_preview", False)


def read_capture(path):
    """Passes of a capture image ({'combined': (H, W, 4)} and, when written, 'normal', 'emission' and
    'environment', each (H, W, 3), and 'mist' (H, W, 1)) and the scene synchronisation time Cycles
    reports in its header, in seconds."""
    exr = OpenEXR.File(path)
    channels = {}
    sync = 0.0
    for part in exr.parts:
        channels.update(part.channels)
        for key, value in part.header.items():
            if key.endswith("synchronization_time") and isinstance(value, str):
                sync = max(sync, _seconds(value))
    passes = {}
    for name, channel in channels.items():
        if name.endswith(".Combined") or name in ("RGBA", "Combined"):
            passes["combined"] = np.asarray(channel.pixels, dtype=np.float32)
    # Blender 5.0 names the emission and environment passes in full; 4.5 writes them as Emit and Env.
    for key, suffixes, axes in (("normal", ("Normal",), "XYZ"), ("emission", ("Emission", "Emit"), "RGB"),
                                ("environment", ("Environment", "Env"), "RGB"), ("mist", ("Mist",), "Z")):
        found = next((found for found in (_pass(channels, suffix, axes) for suffix in suffixes)
                      if found is not None), None)
        if found is not None:
            passes[key] = found
    if "combined" not in passes:
        raise BakeError(f"the capture image {os.path.basename(path)} has no Combined pass")
    return passes, sync


def _pass(channels, suffix, axes):
    """The (H, W, 3) pixels of the pass named ``suffix``, stored as one channel group or one per axis."""
    grouped = [channel for name, channel in channels.items() if name.endswith("." + suffix)]
    if grouped:
        return np.asarray(grouped[0].pixels, dtype=np.float32)
    parts = [next((c for n, c in channels.items() if n.endswith(f".{suffix}.{axis}")), None) for axis in axes]
    if all(part is not None for part in parts):
        return np.stack([np.asarray(part.pixels, dtype=np.float32) for part in parts], axis=-1)
    return None


def _seconds(text):
    """Cycles' 'MM:SS.ss' or 'HH:MM:SS.ss' as seconds (0 when unreadable)."""
    try:
        total = 0.0
        for field in text.strip().split(":"):
            total = 60.0 * total + float(field)
        return total
    except ValueError:
        return 0.0
