"""The bake's memory estimate (``sh_probes_addon.memory``) against the measured peak, 100 to 16k probes.

Each benchmark scene (benchmarks/scenes) is saved to a .blend once; every size is then baked by its
own CLI process (``python -m sh_probes_addon bake``), so the measured peak is that process's alone:
its maximum resident set size from ``os.wait4`` (Linux and macOS), which includes the EXR write after
the bake. The estimate is the one the bake printed before its first render (the report's
``memory.estimate``). The table gives both, the ratio estimate / measured, and the same for the
growth over the process's resident memory at the start of the bake (what the estimate predicts
rather than reads). Target: every ratio of the peak within 25 % (0.75 to 1.25).

Renders are kept cheap (2 samples, 4 px capture tiles, 4 shadow rays): the sizes, not the noise, are
measured. The defaults are the runs ``memory``'s constants were read from; ``--capture-resolution 8
--order 3`` is a check on settings they were not read from.
Run: nice .venv/bin/python benchmarks/bake_memory.py [--scenes room ...] [--sizes 100 16384]
[--capture-resolution R] [--order L]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402  (puts the repository on sys.path)

SIZES = {100: (5, 5, 4), 1000: (10, 10, 10), 4096: (16, 16, 16), 16384: (32, 32, 16)}
TARGET = 0.25
FAST = ["--samples", "2", "--shadow-rays", "4", "--gradients", "analytic"]

SAVE_SCENE = """
import sys
sys.path.insert(0, {root!r})
import bpy
import sh_probes_addon
from benchmarks import scenes
bpy.ops.wm.read_factory_settings(use_empty=True)
sh_probes_addon.register()
built = scenes.build({name!r}, bpy.context.scene)
built.volume.sh_probes.is_volume = True
bpy.ops.wm.save_as_mainfile(filepath={path!r})
print(built.volume.name)
"""


def save_scene(name, path):
    """Build benchmark scene ``name`` in a fresh process and save it to ``path``; returns its volume's name."""
    result = subprocess.run([sys.executable, "-c", SAVE_SCENE.format(root=common.ROOT, name=name, path=path)],
                            capture_output=True, text=True, cwd=common.ROOT)
    if result.returncode != 0:
        sys.exit(f"building {name} failed:\n{result.stderr[-2000:]}")
    return result.stdout.strip().splitlines()[-1]


def bake(blend, volume, resolution, directory, capture_resolution, order):
    """Bake in a fresh process: (estimate dict, peak RSS MiB measured, process seconds)."""
    report = os.path.join(directory, "report.json")
    argv = [sys.executable, "-m", "sh_probes_addon", "bake", blend, "--volume", volume, "--out",
            os.path.join(directory, "volume.exr"), "--report", report, "--resolution", *map(str, resolution), *FAST,
            "--capture-resolution", str(capture_resolution), "--order", str(order)]
    process = subprocess.Popen(argv, cwd=common.ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stderr = process.stderr.read()
    _, status, usage = os.wait4(process.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"bake {resolution} failed:\n{stderr[-2000:]}")
    with open(report) as handle:
        data = json.load(handle)
    peak = usage.ru_maxrss / (2**20 if sys.platform == "darwin" else 2**10)
    return data["memory"]["estimate"], peak, data["timings"]["total"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["room", "outdoor", "sphere_light"])
    parser.add_argument("--sizes", nargs="+", type=int, default=sorted(SIZES), choices=sorted(SIZES))
    parser.add_argument("--capture-resolution", type=int, default=4, help="capture tile side in pixels (default 4)")
    parser.add_argument("--order", type=int, default=2, help="SH order (default 2)")
    args = parser.parse_args()
    rows, ratios, growth_ratios = [], [], []
    with tempfile.TemporaryDirectory(prefix="sh_probes_memory_") as directory:
        for name in args.scenes:
            blend = os.path.join(directory, f"{name}.blend")
            volume = save_scene(name, blend)
            for size in args.sizes:
                estimate, peak, seconds = bake(blend, volume, SIZES[size], directory, args.capture_resolution,
                                               args.order)
                start = estimate["parts_mb"]["process at start"]
                ratio = estimate["peak_mb"] / peak
                growth = (estimate["peak_mb"] - start) / max(1e-9, peak - start)
                ratios.append(ratio)
                growth_ratios.append(growth)
                rows.append((name, size, f"{start:.0f}", f"{estimate['peak_mb']:.0f}", f"{peak:.0f}", f"{ratio:.3f}",
                             f"{peak - start:.0f}", f"{growth:.2f}", f"{seconds:.0f}",
                             common.verdict(abs(ratio - 1) <= TARGET)))
                print(" | ".join(map(str, rows[-1])), flush=True)
    print(f"\ncapture {args.capture_resolution} px, order {args.order}, {' '.join(FAST)}")
    print(common.markdown_table(
        ("scene", "probes", "RSS at start MB", "estimate MB", "measured peak MB", "estimate / peak",
         "measured growth MB", "estimated / measured growth", "bake s", f"within {TARGET:.0%}"), rows))
    errors = sorted(abs(ratio - 1.0) for ratio in ratios)
    p90 = errors[min(len(errors) - 1, int(round(0.9 * (len(errors) - 1))))]
    print(f"\npeak error |estimate / peak - 1|: median {statistics.median(errors):.1%}, p90 {p90:.1%}, "
          f"max {errors[-1]:.1%} over {len(errors)} bakes (target {TARGET:.0%})")
    growth_errors = sorted(abs(ratio - 1.0) for ratio in growth_ratios)
    print(f"growth error: median {statistics.median(growth_errors):.1%}, max {growth_errors[-1]:.1%}")


if __name__ == "__main__":
    main()
