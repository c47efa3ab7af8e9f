"""Distributed bake on a local Dask cluster (loopback only): merged chunks equal the single-process bake.

The cluster runs two worker processes on 127.0.0.1; each chunk is a real ``python -m sh_probes_addon
bake`` process rendering one probe of a 3 x 1 x 1 grid (one probe per render chunk), so the middle
probe, inside an emissive cube, can only be dilated after the merge.
"""

import argparse
import json
import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sh_probes_addon import chunks, distributed
from sh_probes_addon.errors import BakeError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAKE_ARGS = ["--bounds", "-3", "-1", "-1", "3", "1", "1", "--resolution", "3", "1", "1", "--order", "1",
             "--samples", "4", "--capture-resolution", "8", "--probes-per-render", "1"]


def _cli(*argv, timeout=180):
    return subprocess.run([sys.executable, "-m", "sh_probes_addon", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


# Forwarding the bake options, no cluster needed ---------------------------------------------------


def _bake_like_parser():
    parser = argparse.ArgumentParser(prog="bake")
    parser.add_argument("blend")
    parser.add_argument("--out", required=True)
    parser.add_argument("--volume")
    parser.add_argument("--bounds", type=float, nargs=6)
    parser.add_argument("--resolution", type=int, nargs=3)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--gradients", choices=["none", "analytic", "finite-difference"], default="analytic")
    parser.add_argument("--indirect-only", action="store_true")
    parser.add_argument("--denoise", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--exclude", action="append")
    parser.add_argument("--verbose", "-v", action="count", default=0)
    parser.add_argument("--chunk", default="0/1")
    parser.add_argument("--report")
    parser.add_argument("--save", action="store_true")
    distributed.add_arguments(parser)
    return parser


def test_bake_options_are_forwarded_and_the_client_options_are_not():
    parser = _bake_like_parser()
    args = parser.parse_args([
        "my scene.blend", "--out", "v.exr", "--samp", "4", "--bounds", "-1", "-2", "-3", "1", "2", "3.5",
        "--resolution", "4", "4", "2", "--volume", "-odd name-", "--gradients", "finite-difference",
        "--indirect-only", "--no-denoise", "--exclude", "a", "--exclude", "b", "-vv", "--report", "r.json",
        "--save", "--dask", "tcp://127.0.0.1:1", "--dask-chunks", "5",
    ])
    blend, argv = distributed.forwarded_bake_args(parser, args)
    assert blend == "my scene.blend"
    assert argv == ["--volume=-odd name-", "--bounds", "-1.0", "-2.0", "-3.0", "1.0", "2.0", "3.5",
                    "--resolution", "4", "4", "2", "--samples=4", "--gradients=finite-difference",
                    "--indirect-only", "--no-denoise", "--exclude=a", "--exclude=b", "--verbose", "--verbose"]
    defaults = parser.parse_args(["s.blend", "--out", "v.exr", "--dask", "tcp://127.0.0.1:1"])
    assert distributed.forwarded_bake_args(parser, defaults) == ("s.blend", [])


def test_chunk_does_not_combine_with_dask():
    parser = _bake_like_parser()
    args = parser.parse_args(["s.blend", "--out", "v.exr", "--chunk", "1/3", "--dask", "tcp://127.0.0.1:1"])
    with pytest.raises(BakeError, match="--chunk and --dask"):
        distributed.run_from_args(args)


def test_missing_dask_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(BakeError, match="requirements-distributed.txt"):
        distributed.bake_distributed(tmp_path / "s.blend", tmp_path / "v.exr", [], "tcp://127.0.0.1:1", 2)


def test_unreachable_scheduler_is_a_clear_error(monkeypatch, tmp_path):
    pytest.importorskip("distributed")
    monkeypatch.setattr(distributed, "SCHEDULER_TIMEOUT_SECONDS", 1.0)
    blend = tmp_path / "s.blend"
    blend.write_bytes(b"")
    with pytest.raises(BakeError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        distributed.bake_distributed(blend, tmp_path / "v.exr", [], "tcp://127.0.0.1:9", 2)


# A real cluster and real bakes ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    """A furnace world (radiance 0.5) and an emissive unit cube around the middle probe, saved to a .blend."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    world = bpy.data.worlds.new("Furnace")
    world.use_nodes = True
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
    background.inputs["Strength"].default_value = 1.0
    scene.world = world
    corners = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh = bpy.data.meshes.new("Cube")
    mesh.from_pydata(corners, [], faces)
    material = bpy.data.materials.new("Glow")
    material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (1.0, 0.4, 0.1, 1.0)
    emission.inputs["Strength"].default_value = 3.0
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    mesh.materials.append(material)
    scene.collection.objects.link(bpy.data.objects.new("Cube", mesh))
    path = tmp_path_factory.mktemp("scene") / "furnace cube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return str(path)


@pytest.fixture(scope="module")
def reference(scene_path, tmp_path_factory):
    """The single-process bake of the same scene."""
    from sh_probes_addon.volume import ProbeVolume

    out = tmp_path_factory.mktemp("reference") / "single.exr"
    result = _cli("bake", scene_path, *BAKE_ARGS, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return ProbeVolume.load(out)


@pytest.fixture(scope="module")
def cluster():
    local = pytest.importorskip("distributed").LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    try:
        yield local
    finally:
        local.close()


def _assert_same_bake(volume, reference):
    assert volume.allclose(reference, rtol=0.0, atol=0.0, ignore=("metadata",)), volume.differences(reference)


@pytest.mark.render
def test_dask_bake_equals_the_single_process_bake(cluster, scene_path, reference, tmp_path):
    from sh_probes_addon.volume import ProbeVolume

    # The middle probe sits inside the cube: invalid in its part, dilated after the merge.
    assert reference.probe_state.ravel().tolist() == [0, 2, 0]
    out, parts, report_path = tmp_path / "vol.exr", tmp_path / "parts", tmp_path / "report.json"
    result = _cli("bake", scene_path, *BAKE_ARGS, "--out", str(out), "--dask", cluster.scheduler_address,
                  "--dask-chunks", "3", "--dask-parts", str(parts), "--report", str(report_path))
    assert result.returncode == 0, result.stdout + result.stderr
    _assert_same_bake(ProbeVolume.load(out), reference)
    assert "(3 of 3 chunks)" in result.stdout

    report = json.loads(report_path.read_text())
    assert report["chunk_count"] == 3 and [c["index"] for c in report["chunks"]] == [0, 1, 2]
    assert len({c["worker"] for c in report["chunks"]}) == 2  # both workers baked
    assert all(c["peak_rss_mib"] > 50 for c in report["chunks"])  # a bpy process, not the worker itself
    names = sorted(os.listdir(parts))
    assert names == [chunks.part_file_name(i, 3) for i in range(3)]

    # Re-running a chunk writes the same file, and merging the parts again gives the same volume.
    rerun = tmp_path / "rerun.exr"
    result = _cli("bake", scene_path, *BAKE_ARGS, "--chunk", "1/3", "--out", str(rerun))
    assert result.returncode == 0, result.stderr
    assert rerun.read_bytes() == (parts / names[1]).read_bytes()
    again = tmp_path / "again.exr"
    result = _cli("merge", *(str(parts / name) for name in names), "--out", str(again))
    assert result.returncode == 0, result.stderr
    assert again.read_bytes() == out.read_bytes()


KILL_ONCE = textwrap.dedent("""
    # Test fault: the first attempt of chunk 1/3 kills the Dask worker running it, mid-bake.
    import os, signal, subprocess, sys, time
    marker, command = sys.argv[1], sys.argv[3:]
    if command[command.index("--chunk") + 1] == "1/3" and not os.path.exists(marker):
        with open(marker, "w") as stream:
            stream.write(str(os.getppid()))
        bake = subprocess.Popen(command)
        time.sleep(1.0)
        os.kill(os.getppid(), signal.SIGKILL)
        bake.kill()
        bake.wait()
        sys.exit(1)
    sys.exit(subprocess.call(command))
""")


@pytest.mark.render
def test_a_killed_worker_does_not_change_the_result(cluster, scene_path, reference, tmp_path):
    from sh_probes_addon.volume import ProbeVolume

    wrapper, marker = tmp_path / "kill_once.py", tmp_path / "killed"
    wrapper.write_text(KILL_ONCE)
    messages = []
    out = tmp_path / "vol.exr"
    report = distributed.bake_distributed(
        scene_path, out, BAKE_ARGS, cluster.scheduler_address, 3, progress=lambda f, m: messages.append((f, m)),
        chunk_command=[sys.executable, str(wrapper), str(marker), "--", sys.executable, "-m", "sh_probes_addon"],
    )
    killed = int(marker.read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(killed, 0)  # the fault fired: that worker process is gone
    _assert_same_bake(ProbeVolume.load(out), reference)
    assert [f for f, _ in messages] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert messages[-1][1].endswith("(3 of 3 chunks)")
    assert report["chunk_count"] == 3 and not os.path.exists(f"{out}.parts")
    assert np.isfinite(report["timings"]["merge"]) and report["timings"]["merge"] < report["timings"]["total"]
