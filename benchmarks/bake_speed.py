"""Bake speed on the demo room (sh_probes_addon.blender.demo_scene), 4 x 4 x 4 = 64 probes, in one run:

1. the one-pass bake (``bake_volume``, TILED: every probe a tile of one OSL-camera image) against the
   per-probe render loop (the bake's PANORAMA path: one built-in equirect render per probe and pass) at
   equal samples and capture resolution; target >= 5x faster;
2. the share of the bake's wall time spent projecting captures to SH (report timings 'projection':
   projection, gradients, windowing); target < 5 %;
3. the bake's wall time over one plain Cycles render of the scene's own camera tracing the same number
   of camera rays (pixels x samples, the bake's report 'rendered_rays') at the bake's samples per pass,
   written to EXR and read back as the bake does; target <= 1.15.

Every time is the median of a few repeats, wall clock and CPU (all threads of this process: the
steadier figure on a shared machine). One warm-up render loads Cycles' kernels first.

Run: nice .venv/bin/python benchmarks/bake_speed.py [--quick]
"""

import argparse
import math
import os
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402

from sh_probes_addon import capture  # noqa: E402
from sh_probes_addon.blender import demo_scene  # noqa: E402
from sh_probes_addon.blender.bake import (  # noqa: E402
    _CYCLES_CAPTURE, _RENDER_CAPTURE, _read_capture, bake_volume, use_exr_output,
)
from sh_probes_addon.blender.scene_state import SceneChanges  # noqa: E402

GRID = (4, 4, 4)
TARGET_SPEEDUP = 5.0
TARGET_PROJECTION_SHARE = 0.05
TARGET_OVER_SINGLE = 1.15


def single_render(scene, rays, samples):
    """One render of the scene's camera with ``rays`` / ``samples`` pixels (square) at ``samples``,
    with the capture's film settings, written to EXR and read back; the scene is restored."""
    side = math.ceil(math.sqrt(rays / samples))
    changes = SceneChanges()
    directory = tempfile.mkdtemp(prefix="sh_probes_speed_")
    try:
        changes.set(scene.render, "engine", 'CYCLES')
        for name, value in _RENDER_CAPTURE.items():
            changes.set(scene.render, name, value)
        for name, value in _CYCLES_CAPTURE.items():
            changes.set(scene.cycles, name, value)
        use_exr_output(changes, scene.render.image_settings)
        changes.set(scene.render, "resolution_x", side)
        changes.set(scene.render, "resolution_y", side)
        changes.set(scene.cycles, "samples", samples)
        changes.set(scene.render, "filepath", os.path.join(directory, "single"))
        bpy.ops.render.render(write_still=True, scene=scene.name)
        files = [name for name in os.listdir(directory) if name.endswith(".exr")]
        if len(files) != 1:
            raise RuntimeError("the single render wrote no image")
        image = _read_capture(os.path.join(directory, files[0]))[0]["combined"]
        if not image[..., :3].any():
            raise RuntimeError("the single render is black")
    finally:
        changes.restore()
        shutil.rmtree(directory, ignore_errors=True)
    return side * side * samples


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer samples, smaller tiles, 2 repeats")
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
    samples, resolution = (16, 8) if args.quick else (64, 16)
    repeats = args.repeats or (2 if args.quick else 3)

    scene = common.fresh_scene()
    room = demo_scene.build_room(scene, resolution=GRID, samples=samples, capture_resolution=resolution)
    settings = room.settings
    per_pass = -(-settings.samples // capture.COPIES)
    single_render(scene, 4096, 1)  # warm-up: kernels and first scene sync

    tiled, loop, single = common.Timing(), common.Timing(), common.Timing()
    shares = []
    for _ in range(repeats):
        result = tiled.run(bake_volume, scene, room.volume, settings, capture_path='TILED')
        report = result.report
        shares.append(report["timings"]["projection"] / report["timings"]["total"])
        looped = loop.run(bake_volume, scene, room.volume, settings, capture_path='PANORAMA').report
        single_rays = single.run(single_render, scene, report["rendered_rays"], per_pass)

    speedup = loop.wall / tiled.wall
    share = sorted(shares)[len(shares) // 2]
    over_single = tiled.wall / single.wall
    probes = math.prod(GRID)
    print(f"Demo room, {probes} probes ({'x'.join(map(str, GRID))}), {settings.samples} samples per direction, "
          f"capture resolution {settings.capture_resolution}, gradients {settings.gradient_mode}, "
          f"lamps {settings.lamp_mode}; Blender {bpy.app.version_string}, {os.cpu_count()} CPU threads; "
          f"median of {repeats} repeat(s).\n")
    rows = [
        ("one-pass bake (TILED)", f"{tiled.wall:.2f} s", f"{tiled.cpu:.2f} s",
         f"{report['renders']} renders, {report['rendered_rays']:,} rays", "", ""),
        ("per-probe loop (PANORAMA path)", f"{loop.wall:.2f} s", f"{loop.cpu:.2f} s",
         f"{looped['renders']} renders, {looped['rendered_rays']:,} rays", "", ""),
        ("speed-up of the one-pass bake", f"{speedup:.2f}x", f"{loop.cpu / tiled.cpu:.2f}x",
         f"{(loop.wall / looped['rendered_rays']) / (tiled.wall / report['rendered_rays']):.2f}x per ray",
         f">= {TARGET_SPEEDUP:g}x", common.verdict(speedup >= TARGET_SPEEDUP)),
        ("projection share of the bake", f"{100 * share:.2f} %", "", "projection, gradients, windowing",
         f"< {100 * TARGET_PROJECTION_SHARE:g} %", common.verdict(share < TARGET_PROJECTION_SHARE)),
        ("single Cycles render, same rays", f"{single.wall:.2f} s", f"{single.cpu:.2f} s",
         f"{single_rays:,} rays at {per_pass} samples", "", ""),
        ("bake / single render", f"{over_single:.2f}", f"{tiled.cpu / single.cpu:.2f}", "",
         f"<= {TARGET_OVER_SINGLE:g}", common.verdict(over_single <= TARGET_OVER_SINGLE)),
    ]
    print(common.markdown_table(("measure", "wall", "CPU", "work", "target", "met (wall)"), rows))
    timings = report["timings"]
    print("\nOne-pass bake breakdown (last repeat, wall s): "
          + ", ".join(f"{key} {value:.3f}" for key, value in timings.items()))


if __name__ == "__main__":
    main()
