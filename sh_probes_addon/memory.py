"""The peak memory of a bake, estimated before its first render, bpy-free.

The peak is the process's resident memory when the bake starts (Blender, the open file, Python)
plus what the bake adds: Cycles' render session and scene (kernels, OSL, geometry and BVH, and the
world's importance map, which for a world that is not constant is the largest part), the
whole volume's arrays (held through the bake, copied a few times by dilation, the gradient limiter and
the EXR write), and one render batch's working set (the Cycles buffers, Blender's render result, the
EXR written and read back, the float64 tiles, projection and gradient temporaries: a fixed cost per
capture pixel, ``capture.BYTES_PER_CAPTURE_PIXEL``, and the shadow rays of the lamps: every lamp's from
each probe, and, with a visibility refinement (kx, ky, kz) above 1, each on-the-fly lamp's from the
kx ky kz nodes of each probe's block, ``visibility_grid``; the volume stores that many visibilities per
probe and on-the-fly lamp too). Render batches
run one after another, so one batch counts. benchmarks/bake_memory.py measures the estimate against
the measured peak; docs/reliability.md has the numbers.
"""

import os
import sys

from . import capture

__all__ = ["MemoryEstimate", "estimate_bake_memory", "shadow_ray_points", "world_map_pixels", "resident_mb"]

MB = 2**20
# Measured by benchmarks/bake_memory.py (Blender 5.0, CPU): a 100-probe bake of sphere_light (constant
# world) grows by 31 MB: Cycles' render session with the OSL camera. A world that varies with direction
# adds its importance map: 40 bytes a pixel (84 MB at 2048 x 1024, 18 MB at 1024 x 512), and its
# Automatic resolution is 4096 x 2048 (the room's and outdoor's 350 MB).
CYCLES_SESSION_MB = 32.0
BYTES_PER_WORLD_MAP_PIXEL = 40
AUTOMATIC_WORLD_MAP_RESOLUTION = 4096
BYTES_PER_TRIANGLE = 300  # Cycles' mesh arrays and BVH, plus the shadow rays' BVH of the scene
VOLUME_COPIES = 8  # the stored arrays, and the copies made while the volume is assembled and written
BYTES_PER_SHADOW_RAY = 64  # origins, directions and hits of one shadow ray, float64


class MemoryEstimate:
    """A bake's estimated peak memory: ``components`` {label: MB} adding up to ``peak_mb``, and
    ``batch_mb``, one render batch's working set (what the memory budget bounds). ``to_dict`` keeps the
    report's key names (``render_chunk_mb``, ``parts_mb``: docs/capture.md)."""

    def __init__(self, components, batch_mb, probes_per_render):
        self.components = dict(components)
        self.batch_mb = float(batch_mb)
        self.probes_per_render = int(probes_per_render)
        self.peak_mb = float(sum(self.components.values()))

    def describe(self):
        """One line: 'estimated peak memory 612 MB (process at start 250 MB, ...)'."""
        components = ", ".join(f"{label} {value:.0f} MB" for label, value in self.components.items())
        return f"estimated peak memory {self.peak_mb:.0f} MB ({components})"

    def budget_refusal(self, budget_mb):
        """The sentence refusing a bake whose one render batch cannot fit ``budget_mb``, else None."""
        if self.batch_mb <= budget_mb:
            return None
        return (f"one render batch of {self.probes_per_render} probe(s) needs about {self.batch_mb:.0f} MB, over the "
                f"memory budget of {budget_mb} MB; lower the capture resolution or the probes per render, "
                "or raise the budget")

    def to_dict(self):
        return {"peak_mb": round(self.peak_mb, 1), "render_chunk_mb": round(self.batch_mb, 1),
                "parts_mb": {label: round(value, 1) for label, value in self.components.items()}}


def world_map_pixels(sampling_method, resolution, varies):
    """Pixels of Cycles' world importance map: none for a constant world (``varies`` False) or
    sampling 'NONE'; ``resolution`` x ``resolution`` / 2 for 'MANUAL'; the Automatic size otherwise."""
    if not varies or sampling_method == 'NONE':
        return 0
    side = int(resolution) if sampling_method == 'MANUAL' else AUTOMATIC_WORLD_MAP_RESOLUTION
    return side * (side // 2)


def estimate_bake_memory(resident_at_start_mb, triangles, world_pixels, probes, coefficient_count, has_gradients,
                         lamp_count, on_the_fly_lamps, shadow_rays, probes_per_render, pixels_per_probe,
                         visibility_nodes=1):
    """The MemoryEstimate of a bake of ``probes`` probes (``coefficient_count`` SH coefficients each,
    gradients when ``has_gradients``), ``probes_per_render`` per render batch of ``pixels_per_probe``
    capture pixels per copy, in a scene of ``triangles`` triangles, a world importance map of
    ``world_pixels`` (``world_map_pixels``) and ``lamp_count`` lamps (``on_the_fly_lamps`` of them
    stored with their visibility, ``shadow_rays`` each), in a process holding ``resident_at_start_mb``
    when the bake starts. ``visibility_nodes`` is kx ky kz of the visibility refinement: the on-the-fly
    lamps' visibility nodes per probe, each stored and, above 1, cast on top of the probe's own rays."""
    nodes = int(visibility_nodes)
    per_probe = 4 * (3 * coefficient_count * (4 if has_gradients else 1) + 3 + on_the_fly_lamps * nodes)
    per_render = min(int(probes), int(probes_per_render))
    ray_points = shadow_ray_points(lamp_count, on_the_fly_lamps, nodes)
    batch = per_render * (capture.COPIES * pixels_per_probe * capture.BYTES_PER_CAPTURE_PIXEL
                          + ray_points * shadow_rays * BYTES_PER_SHADOW_RAY) / MB
    components = {
        "process at start": float(resident_at_start_mb),
        "Cycles session and scene": CYCLES_SESSION_MB + (triangles * BYTES_PER_TRIANGLE
                                                         + world_pixels * BYTES_PER_WORLD_MAP_PIXEL) / MB,
        "volume": VOLUME_COPIES * probes * per_probe / MB,
        "one render batch": batch,
    }
    return MemoryEstimate(components, batch, per_render)


def shadow_ray_points(lamp_count, on_the_fly_lamps, visibility_nodes):
    """(Lamp, point) pairs a probe casts shadow rays for: every lamp from the probe itself, plus each
    on-the-fly lamp from its ``visibility_nodes`` block nodes when there are more than one (at one, the
    probe's own rays are the node's)."""
    return int(lamp_count) + (int(on_the_fly_lamps) * int(visibility_nodes) if visibility_nodes > 1 else 0)


def resident_mb():
    """This process's resident memory now, in MiB: /proc/self/statm on Linux, else the peak so far
    (``getrusage``), which is never lower; 0 where neither is available."""
    try:
        with open("/proc/self/statm") as handle:
            pages = int(handle.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / MB
    except (OSError, ValueError, IndexError, AttributeError):
        pass
    try:
        import resource  # Unix only
    except ImportError:
        return 0.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (MB if sys.platform == "darwin" else 1024)
