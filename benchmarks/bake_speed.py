"""Bake speed on the demo room (sh_probes_addon.blender.demo_scene), 4 x 4 x 4 = 64 probes, in one run:

1. the one-pass bake (``bake_volume``, TILED: every probe two R x R tiles of one OSL-camera image)
   against two per-probe render loops at equal samples and resolution (R x R pixels per probe and
   copy, the bake's samples); target >= 5x faster:
   - the persistent-data loop: the bake's own PANORAMA path (geometry pass and two radiance copies,
     one R x R equirect render per probe and pass, Cycles' persistent data kept between renders), so
     it traces the same camera rays per probe as the one-pass bake;
   - the home-made loop a user script is: one plain R x R equirect render per probe at all the
     bake's samples with ``bpy.ops.render.render`` in a for-loop, no persistent data (every render
     re-syncs the scene), written to EXR and read back. It is timed on an evenly spread subset of
     the probes (``--homemade-probes``, all 64 if asked) and scaled to 64 probes, said so in the table;
2. the share of the bake's wall time spent projecting captures to SH (report timings 'projection':
   projection, gradients, windowing); target < 5 %;
3. the bake's wall time over one plain Cycles render of the scene's own camera tracing the same number
   of camera rays (pixels x samples, the bake's report 'rendered_rays') at the bake's samples per pass,
   written to EXR and read back as the bake does; target <= 1.15.

Every render is checked not to be empty (an OSL camera Cycles cannot run renders black, fast): the
bakes' geometry pass raises on untraced pixels and their noise estimate is 0 on black radiance; the
single render must have light, and so must the home-made loop's renders but for probes inside closed
geometry (counted). Every time is the median of a few repeats, wall clock and CPU (all threads of this
process: the steadier figure on a shared machine). One warm-up render loads Cycles' kernels first.

Run: nice .venv/bin/python benchmarks/bake_speed.py [--quick] [--repeats N] [--homemade-probes N]
"""

import argparse
import math
import os
import shutil
import sys
import tempfile
from types import SimpleNamespace

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from sh_probes_addon import capture, sh  # noqa: E402
from sh_probes_addon.blender import demo_scene, osl_camera  # noqa: E402
from sh_probes_addon.blender.bake import Bake, bake_volume  # noqa: E402
from sh_probes_addon.blender.capture_io import read_capture  # noqa: E402
from sh_probes_addon.blender.capture_render import use_capture_film, use_capture_samples  # noqa: E402
from sh_probes_addon.blender.scene_state import SceneChanges  # noqa: E402
from sh_probes_addon.volume import local_from_grid  # noqa: E402

GRID = (4, 4, 4)
TARGET_SPEEDUP = 5.0
TARGET_PROJECTION_SHARE = 0.05
TARGET_OVER_SINGLE = 1.15


def capture_film(changes, scene, directory, stem, side, samples):
    """The capture's Cycles, film and EXR output settings through ``changes``, a ``side`` x ``side``
    image at ``samples`` written to ``directory``/``stem``."""
    use_capture_film(changes, scene)
    changes.set(scene.render, "filepath", os.path.join(directory, stem))
    changes.set(scene.render, "resolution_x", side)
    changes.set(scene.render, "resolution_y", side)
    use_capture_samples(changes, scene.cycles, samples)


def render_lit(scene, directory, what):
    """Render the scene's camera to EXR in ``directory``, read it back and delete it; True when the
    image has any light (a camera that traced nothing renders black). Raises when no image came."""
    bpy.ops.render.render(write_still=True, scene=scene.name)
    files = [name for name in os.listdir(directory) if name.endswith(".exr")]
    if len(files) != 1:
        raise RuntimeError(f"the {what} wrote no image")
    image = read_capture(os.path.join(directory, files[0]))[0]["combined"]
    os.remove(os.path.join(directory, files[0]))
    return bool(image[..., :3].any())


def single_render(scene, rays, samples):
    """One render of the scene's camera with ``rays`` / ``samples`` pixels (square) at ``samples``,
    with the capture's film settings; returns the rays traced. The scene is restored."""
    side = math.ceil(math.sqrt(rays / samples))
    changes = SceneChanges()
    directory = tempfile.mkdtemp(prefix="sh_probes_speed_")
    try:
        capture_film(changes, scene, directory, "single", side, samples)
        if not render_lit(scene, directory, "single render"):
            raise RuntimeError("the single render is black")
    finally:
        changes.restore()
        shutil.rmtree(directory, ignore_errors=True)
    return side * side * samples


def probe_positions(volume, resolution):
    """World positions (n, 3) of every probe of ``volume``, flat C order (the bake's)."""
    world_from_grid = np.asarray(volume.matrix_world, dtype=np.float64) @ local_from_grid(
        resolution, volume.empty_display_size)
    return capture.grid_positions(world_from_grid, capture.grid_indices(resolution, np.arange(math.prod(resolution))))


def persistent_loop(scene, volume, settings):
    """The bake's PANORAMA path with R x R equirect captures (the tiles' pixel count): one render per
    probe, copy and pass, persistent data kept. Returns the BakeResult."""
    bake = Bake(scene, volume, settings, capture_path='PANORAMA')
    bake.start()
    side = settings.capture_resolution
    bake.layout = SimpleNamespace(  # Bake.start lays a panorama out 2R x R; this is R x R
        width=side, height=side,
        directions=sh.equirect_directions(side, side).reshape(-1, 3),
        solid_angles=sh.equirect_solid_angles(side, side).ravel(),
        basis=capture.panorama_basis(side, side, settings.lmax),
    )
    while not bake.step():
        pass
    return bake.finish()


def homemade_loop(scene, positions, side, samples):
    """A user's script: for every probe position one plain ``side`` x ``side`` equirect render at
    ``samples`` with no persistent data, saved and read back. Returns (rays traced, black renders):
    a probe inside closed geometry sees black, but a loop of only black renders traced nothing and raises."""
    changes = SceneChanges()
    directory = tempfile.mkdtemp(prefix="sh_probes_homemade_")
    try:
        capture_film(changes, scene, directory, "probe", side, samples)
        changes.set(scene.render, "use_persistent_data", False)
        camera = changes.adopt("objects", bpy.data.objects.new(
            "probe camera", changes.adopt("cameras", bpy.data.cameras.new("probe camera"))))
        osl_camera.configure_panorama(camera.data)
        camera.rotation_euler = osl_camera.PANORAMA_ROTATION
        scene.collection.objects.link(camera)
        changes.set(scene, "camera", camera)
        black = 0
        for position in positions:
            camera.location = tuple(position)
            black += not render_lit(scene, directory, "home-made probe render")
        if black == len(positions):
            raise RuntimeError("every home-made probe render is black")
    finally:
        changes.restore()
        shutil.rmtree(directory, ignore_errors=True)
    return len(positions) * side * side * samples, black


def checked(result, what):
    """``result`` (BakeResult) after checking its radiance was not black (noise estimate 0 everywhere)."""
    if not result.report["noise"]["median"] > 0.0:
        raise RuntimeError(f"the {what} rendered black radiance")
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer samples, smaller tiles, 2 repeats")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--homemade-probes", type=int, default=8,
                        help="probes the home-made loop is timed on (spread evenly; 64 for all)")
    args = parser.parse_args(argv)
    samples, resolution = (16, 8) if args.quick else (64, 16)
    repeats = args.repeats or (2 if args.quick else 3)

    scene = common.fresh_scene()
    room = demo_scene.build_room(scene, resolution=GRID, samples=samples, capture_resolution=resolution)
    settings = room.settings
    probes = math.prod(GRID)
    per_pass = -(-settings.samples // capture.COPIES)
    subset_size = max(1, min(probes, args.homemade_probes))
    subset = probe_positions(room.volume, GRID)[np.linspace(0, probes - 1, subset_size).round().astype(int)]
    single_render(scene, 4096, 1)  # warm-up: kernels and first scene sync

    tiled, loop, homemade, single = common.Timing(), common.Timing(), common.Timing(), common.Timing()
    breakdowns = []  # the one-pass bake's report timings, one per repeat
    for _ in range(repeats):
        tiled_result = checked(tiled.run(bake_volume, scene, room.volume, settings, capture_path='TILED'),
                               "one-pass bake")
        report = tiled_result.report
        breakdowns.append(report["timings"])
        loop_result = checked(loop.run(persistent_loop, scene, room.volume, settings), "persistent-data loop")
        homemade_rays, homemade_black = homemade.run(homemade_loop, scene, subset, resolution, settings.samples)
        single_rays = single.run(single_render, scene, report["rendered_rays"], per_pass)
    looped = loop_result.report

    scale = probes / subset_size  # the home-made loop's cost is per probe: scaled to every probe
    homemade_wall, homemade_cpu = scale * homemade.wall, scale * homemade.cpu
    tiled_l00 = tiled_result.volume.coefficients[..., 0, :].reshape(-1, 3) @ capture.LUMINANCE
    loop_l00 = loop_result.volume.coefficients[..., 0, :].reshape(-1, 3) @ capture.LUMINANCE
    agreement = float(np.median(np.abs(loop_l00 / tiled_l00 - 1.0)))
    share = float(np.median([timing["projection"] / timing["total"] for timing in breakdowns]))
    over_single = tiled.wall / single.wall
    pixels = resolution * resolution
    print(f"Demo room, {probes} probes ({'x'.join(map(str, GRID))}), {settings.samples} samples per direction, "
          f"capture resolution {settings.capture_resolution} ({pixels} pixels per probe and copy), gradients "
          f"{settings.gradient_mode}, lamps {settings.lamp_mode}; Blender {bpy.app.version_string}, "
          f"{os.cpu_count()} CPU threads; median of {repeats} repeat(s).\n")

    def speedup(wall, cpu):
        return f"{wall / tiled.wall:.2f}x", f"{cpu / tiled.cpu:.2f}x"

    homemade_label = ("home-made loop (no persistent data)" if subset_size == probes else
                      f"home-made loop (no persistent data), {subset_size} probes timed, x{scale:g} to {probes}")
    rows = [
        ("one-pass bake (TILED)", f"{tiled.wall:.2f} s", f"{tiled.cpu:.2f} s",
         f"{report['renders']} renders, {report['rendered_rays']:,} rays", "1x", "1x", "", ""),
        ("persistent-data loop (PANORAMA path, R x R)", f"{loop.wall:.2f} s", f"{loop.cpu:.2f} s",
         f"{looped['renders']} renders, {looped['rendered_rays']:,} rays", *speedup(loop.wall, loop.cpu),
         f">= {TARGET_SPEEDUP:g}x", common.verdict(loop.wall / tiled.wall >= TARGET_SPEEDUP)),
        (homemade_label, f"{homemade_wall:.2f} s", f"{homemade_cpu:.2f} s",
         f"{probes} renders, {round(scale * homemade_rays):,} rays ({homemade.wall / subset_size:.2f} s wall, "
         f"{homemade.cpu / subset_size:.2f} s CPU per probe; {homemade_black} of {subset_size} black: "
         "inside geometry)", *speedup(homemade_wall, homemade_cpu),
         f">= {TARGET_SPEEDUP:g}x", common.verdict(homemade_wall / tiled.wall >= TARGET_SPEEDUP)),
        ("projection share of the bake", f"{100 * share:.2f} %", "", "projection, gradients, windowing", "", "",
         f"< {100 * TARGET_PROJECTION_SHARE:g} %", common.verdict(share < TARGET_PROJECTION_SHARE)),
        ("single Cycles render, same rays", f"{single.wall:.2f} s", f"{single.cpu:.2f} s",
         f"1 render, {single_rays:,} rays at {per_pass} samples", "", "", "", ""),
        ("bake / single render", f"{over_single:.2f}", f"{tiled.cpu / single.cpu:.2f}", "", "", "",
         f"<= {TARGET_OVER_SINGLE:g}", common.verdict(over_single <= TARGET_OVER_SINGLE)),
    ]
    print(common.markdown_table(("measure", "wall", "CPU", "work", "loop / bake (wall)", "loop / bake (CPU)",
                                 "target", "met (wall)"), rows))
    columns, rows_of_tiles = capture.tile_grid(capture.COPIES * probes)
    print(f"\nRays per probe: one-pass bake {report['rendered_rays'] / probes:,.0f} (its image pads "
          f"{columns * rows_of_tiles - capture.COPIES * probes} "
          f"unused tiles, and the relocation survey re-renders moved probes), persistent-data loop "
          f"{looped['rendered_rays'] / probes:,.0f}, home-made loop {homemade_rays / subset_size:,.0f} "
          "(radiance only: no geometry pass, no copies).")
    print(f"Median |L00 loop / L00 bake - 1| over the probes: {100 * agreement:.1f} % "
          "(two captures of the same light).")
    timings = sorted(breakdowns, key=lambda timing: timing["total"])[len(breakdowns) // 2]
    print("One-pass bake breakdown (the median repeat, wall s and share of its total; Cycles' own scene sync "
          "counts as sync): " + ", ".join(f"{key} {value:.3f} ({100 * value / timings['total']:.1f} %)"
                                          for key, value in timings.items()))


if __name__ == "__main__":
    main()
