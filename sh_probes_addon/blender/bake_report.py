"""The report of a finished bake (``bake_report``): JSON-ready timings, probe counts, noise, settings,
renders, lamps, warnings and memory. docs/capture.md lists its keys."""

import sys
import time

import bpy
import numpy as np

from .. import capture, validity, visibility_grid
from . import osl_camera

__all__ = ["bake_report"]


def bake_report(bake, volume):
    """The report of ``bake`` (a finished ``bake.Bake``) whose result is ``volume``."""
    settings = bake.settings
    seconds = dict(bake.timer.seconds)
    seconds["total"] = time.perf_counter() - bake.started
    index, count = settings.part
    baked = int(sum(len(bake.render_batches[c]) for c in bake.todo))
    states = volume.probe_state
    noise = bake.noise[np.concatenate([bake.render_batches[c] for c in bake.todo])] if bake.todo else np.zeros(0)
    return {
        "timings": {key: round(value, 6) for key, value in seconds.items()},
        "probes": {
            "total": int(np.prod(settings.resolution)),
            "baked": baked,
            "invalid_found": bake.invalid_found,
            "relocated": bake.relocated,
            "dilated": int(np.count_nonzero(states == validity.DILATED)) if count == 1 else 0,
            "invalid": int(np.count_nonzero(states == validity.INVALID)) if count == 1 else
            bake.invalid_found - bake.relocated,
        },
        "invalid_probes": bake.invalid_found - bake.relocated,
        "noise": {
            "mean": float(np.mean(noise)) if noise.size else 0.0,
            "median": float(np.median(noise)) if noise.size else 0.0,
            "max": float(np.max(noise)) if noise.size else 0.0,
            "estimate": "relative standard error of L00 from two independent half-sample copies",
        },
        "settings": dict(volume.settings),  # what the volume holds (Auto's choices, not its working settings)
        "capture_path": bake.capture_path,
        "device": osl_camera.device_backend(bake.scene),
        "light_paths": bake.light_paths,
        "capture_light_paths": dict(bake.capture_light_paths[0], emission_only=bake.capture_light_paths[1]),
        "samples_per_direction": capture.COPIES * bake.samples_per_copy,
        "geometry_samples_per_direction": capture.COPIES * capture.GEOMETRY_SAMPLES,
        "chunks": {
            "probes_per_render": bake.probes_per_render,
            "render_chunks": len(bake.render_batches),
            "part": [index, count],
            "baked_render_chunks": list(bake.todo),
            "resumed_render_chunks": list(bake.resumed),  # read back from a checkpoint, not rendered by this run
        },
        "renders": bake.render_count,
        "rendered_rays": bake.rendered_rays,
        "lamps": _lamp_modes(bake),
        "visibility": _visibility(bake, seconds["visibility"]),
        "non_finite_pixels": bake.non_finite_pixels,
        "auto": bake.auto.report if bake.auto is not None else None,
        "warnings": list(bake.warnings),
        "memory": {"budget_mb": settings.memory_budget_mb, "peak_rss_mb": _peak_rss_mb(),
                   "estimate": bake.memory.to_dict()},
        "blender_version": bpy.app.version_string,
        "scene_hash": bake.scene_hash,
    }


def _lamp_modes(bake):
    """Each lamp's name, kind and storage: as collected, or as Auto chose it (its report's ``lamps``)."""
    chosen = {entry["name"]: entry["mode"] for entry in (bake.auto.report.get("lamps") or [])} if bake.auto else {}
    return [{"name": lamp.name, "kind": lamp.kind, "mode": chosen.get(lamp.name, lamp.mode)} for lamp in bake.lamps]


def _visibility(bake, node_seconds):
    """The on-the-fly lamps' visibility grid: its refinement, nodes per lamp, and the shadow rays this run
    cast from probes (check probes included) and from the grid's own nodes, with the nodes' seconds."""
    refinement = bake.stored_refinement
    return {"refinement": list(refinement), "on_the_fly_lamps": len(bake.on_the_fly),
            "nodes": int(np.prod(visibility_grid.fine_resolution(bake.settings.resolution, refinement))),
            "shadow_rays": dict(bake.shadow_rays_cast), "node_seconds": round(node_seconds, 6)}


def _peak_rss_mb():
    """This process's peak resident set size in MiB so far, or None where the OS does not say (Windows)."""
    try:
        import resource  # Unix only: imported here so that the report works on Windows
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (2**20 if sys.platform == "darwin" else 2**10), 1)  # bytes on macOS, KiB on Linux
