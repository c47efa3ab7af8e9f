"""Distributed bake on this machine: one Dask worker against two, the merge cost and memory per worker.

Run: nice .venv/bin/python benchmarks/distributed_scaling.py [--resolution 4 4 2 --samples 64 --parts 4]
Needs requirements-distributed.txt (Linux or macOS). A LocalCluster of spawned worker processes on 127.0.0.1 bakes the
same scene (a furnace world and two emissive boxes) that a plain single-process ``bake`` bakes first;
every distributed result is checked bit for bit against it. Prints one markdown table:
- wall: the whole ``bake_distributed`` call (connect, part processes, merge), cluster start excluded
  (a farm's cluster is already running);
- merge: loading the parts, merging, dilating and writing the volume, on the client;
- bake CPU: user + system CPU seconds of the bake processes, which other load on the machine barely
  changes; its excess over the single bake, per part, is what one more part costs (a Blender start
  and a scene sync);
- bake RSS: the peak resident size of the part bake processes a worker ran (each is its own bpy
  process); worker RSS: the Dask worker process itself, after the bake.
Each row runs the same part count on 1 and on 2 workers, and parts = workers, where only one
process start per worker is paid. Cycles already renders on every core, so on one machine this
measures the overhead of parts and Dask rather than a gain; see docs/farm.md for measured tables.
"""

import argparse
import json
import logging
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import dask
import psutil  # a dependency of distributed
from distributed import Client, LocalCluster

import common  # noqa: E402  (puts the repository on sys.path)
from sh_probes_addon import distributed, partition  # noqa: E402
from sh_probes_addon.volume import ProbeVolume  # noqa: E402

SCENE_SCRIPT = """
import sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.engine = "CYCLES"
world = bpy.data.worlds.new("Furnace")
if world.node_tree is None:
    world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
scene.world = world
for name, centre, colour in (("Warm", (-1.0, 0.0, 0.0), (1.0, 0.4, 0.1, 1.0)),
                             ("Cold", (1.2, 0.5, 0.3), (0.1, 0.3, 1.0, 1.0))):
    bpy.ops.mesh.primitive_cube_add(size=0.6, location=centre)
    material = bpy.data.materials.new(name)
    if material.node_tree is None:
        material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = colour
    emission.inputs["Strength"].default_value = 3.0
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    bpy.context.object.data.materials.append(material)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])
"""


def _cli(*argv):
    result = subprocess.run([sys.executable, "-m", "sh_probes_addon", *argv], cwd=common.ROOT, capture_output=True,
                            text=True)
    if result.returncode != 0:
        sys.exit(f"{' '.join(argv[:2])} failed:\n{result.stderr[-2000:]}")


def _children_cpu_seconds():
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _worker_rss_mib(cluster):
    with Client(cluster) as client:
        return client.run(lambda: psutil.Process().memory_info().rss / 2**20)


def _distributed_run(cluster, blend, bake_args, part_count, directory):
    out = os.path.join(directory, f"dask_{len(cluster.workers)}w_{part_count}c.exr")
    report = distributed.bake_distributed(blend, out, bake_args, cluster.scheduler_address, part_count)
    bake_rss = {}
    for part in report["parts"]:
        bake_rss[part["worker"]] = max(bake_rss.get(part["worker"], 0.0), part["peak_rss_mib"] or 0.0)
    return ProbeVolume.load(out), report, bake_rss


def _cell(value, digits):
    return "-" if value is None else f"{value:.{digits}f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", nargs=3, type=int, default=(4, 4, 2), metavar=("NX", "NY", "NZ"))
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--capture-resolution", type=int, default=8)
    parser.add_argument("--probes-per-render", type=int, default=4)
    parser.add_argument("--parts", type=int, default=4, help="part count of the fixed-part-count rows")
    options = parser.parse_args()

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    directory = tempfile.mkdtemp(prefix="sh_probes_distributed_bench_")
    blend = os.path.join(directory, "bench.blend")
    subprocess.run([sys.executable, "-c", SCENE_SCRIPT, blend], check=True, capture_output=True)
    bake_args = ["--bounds", "-2", "-1", "-1", "2", "1", "1", "--resolution", *map(str, options.resolution),
                 "--order", "2", "--samples", str(options.samples), "--capture-resolution",
                 str(options.capture_resolution), "--probes-per-render", str(options.probes_per_render)]

    single_path, report_path = os.path.join(directory, "single.exr"), os.path.join(directory, "single.json")
    started, cpu_before = time.perf_counter(), _children_cpu_seconds()
    _cli("bake", blend, *bake_args, "--out", single_path, "--report", report_path)
    single_seconds, single_cpu = time.perf_counter() - started, _children_cpu_seconds() - cpu_before
    single = ProbeVolume.load(single_path)
    with open(report_path, encoding="utf-8") as stream:
        single_rss = json.load(stream)["memory"]["peak_rss_mb"]
    probes = options.resolution[0] * options.resolution[1] * options.resolution[2]
    render_batches = partition.render_batch_count(options.resolution, options.probes_per_render)

    rows = [("single process, no Dask", 1, 1, single_seconds, single_cpu, None, single_rss, None, True)]
    cluster_start = {}
    for workers in (1, 2):
        started = time.perf_counter()
        with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, silence_logs=logging.ERROR)
        cluster_start[workers] = time.perf_counter() - started
        try:
            for part_count in sorted({workers, options.parts}):
                volume, report, bake_rss = _distributed_run(cluster, blend, bake_args, part_count, directory)
                identical = volume.allclose(single, rtol=0.0, atol=0.0, ignore=("metadata",))
                worker_rss = _worker_rss_mib(cluster)
                rows.append(("Dask LocalCluster", workers, part_count, report["timings"]["total"],
                             sum(part["cpu_seconds"] for part in report["parts"]), report["timings"]["merge"],
                             max(bake_rss.values()), max(worker_rss.values()), identical))
        finally:
            cluster.close()

    print(f"{probes} probes ({' x '.join(map(str, options.resolution))}), L2, {options.samples} samples, "
          f"{options.capture_resolution} px tiles, {render_batches} render batches of {options.probes_per_render}; "
          f"{os.cpu_count()} CPU cores; cluster start (not in wall): "
          + ", ".join(f"{seconds:.1f} s for {workers}" for workers, seconds in cluster_start.items()))
    if load_before is not None:
        print(f"load average (1 min) {load_before:.1f} before, {os.getloadavg()[0]:.1f} after: "
              "other processes shared these cores")
    print()
    print(common.markdown_table(
        ["run", "workers", "parts", "wall (s)", "speed-up", "bake CPU (s)", "CPU overhead / part (s)", "merge (s)",
         "bake RSS / worker (MiB)", "worker RSS (MiB)", "bit-identical"],
        [(name, workers, part_count, f"{wall:.2f}", f"{single_seconds / wall:.2f}", f"{cpu:.2f}",
          f"{(cpu - single_cpu) / part_count:.2f}", _cell(merge, 3), _cell(bake_rss, 0), _cell(worker_rss, 0),
          "yes" if identical else "NO")
         for name, workers, part_count, wall, cpu, merge, bake_rss, worker_rss, identical in rows]))
    shutil.rmtree(directory)
    if not all(row[-1] for row in rows):
        sys.exit("a distributed bake differs from the single-process bake")


if __name__ == "__main__":
    main()
