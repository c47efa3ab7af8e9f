"""Distributed bake on a local Dask cluster (loopback only): merged parts equal the single-process bake.

The cluster runs two spawned worker processes on 127.0.0.1; each part is a real ``python -m
sh_probes_addon bake`` process rendering one probe of a 3 x 1 x 1 grid (one probe per render batch), so
the middle probe, deep inside an emissive cube (too deep to be moved out), can only be dilated after the
merge. The Deadline-style shell example of farm/ runs the same parts through the plain CLI.
"""

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sh_probes_addon import distributed, partition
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
    parser.add_argument("--part", default="0/1")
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
        "--save", "--dask", "tcp://127.0.0.1:1", "--dask-part-count", "5",
    ])
    blend, argv = distributed.forwarded_bake_args(parser, args)
    assert blend == "my scene.blend"
    assert argv == ["--volume=-odd name-", "--bounds", "-1.0", "-2.0", "-3.0", "1.0", "2.0", "3.5",
                    "--resolution", "4", "4", "2", "--samples=4", "--gradients=finite-difference",
                    "--indirect-only", "--no-denoise", "--exclude=a", "--exclude=b", "--verbose", "--verbose"]
    defaults = parser.parse_args(["s.blend", "--out", "v.exr", "--dask", "tcp://127.0.0.1:1"])
    assert distributed.forwarded_bake_args(parser, defaults) == ("s.blend", [])


def test_the_bake_command_forwards_its_own_options():
    from sh_probes_addon import cli

    args = cli.build_parser().parse_args([
        "bake", "s.blend", "--out", "v.exr", "--resolution", "4", "4", "2", "--probes-per-render", "3",
        "--capture", "tiled", "--indirect-only", "--seed", "5", "--report", "r.json", "--dask", "tcp://127.0.0.1:1",
        "--dask-chunks", "2",
    ])
    blend, argv = distributed.forwarded_bake_args(args.bake_parser, args)
    assert args.dask_part_count == 2  # --dask-chunks is --dask-part-count's old name, still accepted
    forwarded = {a.split("=")[0] for a in argv}
    assert blend == "s.blend" and not {"--out", "--report", "--dask", "--dask-part-count"} & forwarded
    part_args = vars(args.bake_parser.parse_args([blend, *argv, "--out", "part.exr"]))
    client_only = {"out", "report", "dask", "dask_part_count", "run_command"}
    assert {k: v for k, v in part_args.items() if k not in client_only} == \
        {k: v for k, v in vars(args).items() if k not in client_only | {"command"}}
    assert part_args["probes_per_render"] == 3 and part_args["resolution"] == [4, 4, 2]


def test_part_does_not_combine_with_dask():
    parser = _bake_like_parser()
    args = parser.parse_args(["s.blend", "--out", "v.exr", "--part", "1/3", "--dask", "tcp://127.0.0.1:1"])
    with pytest.raises(BakeError, match="--part and --dask"):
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
    """A furnace world (radiance 0.5) and an emissive cube of half-size 0.95 m around the middle probe,
    saved to a .blend. Cells are 2 m, so the way out (0.95 m) is beyond relocation's reach (1 m, margin
    included): the probe stays invalid and is dilated."""
    bpy = pytest.importorskip("bpy")
    import scenes

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scenes.world(scene, (0.5, 0.5, 0.5))
    scenes.box(scene, "Cube", (0.0, 0.0, 0.0), 0.95, scenes.material("Glow", emission=(3.0, 1.2, 0.3)))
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
def cluster(scene_path):
    """Two worker processes on loopback, started after this process imported bpy (scene_path), so a
    forked worker would show bpy in its modules."""
    dask = pytest.importorskip("dask")
    distributed_module = pytest.importorskip("distributed")
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        local = distributed_module.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    try:
        yield local
    finally:
        local.close()


def _workers_with_bpy(cluster):
    from distributed import Client

    with Client(cluster) as client:
        return [address for address, loaded in client.run(lambda: "bpy" in sys.modules).items() if loaded]


def _assert_same_bake(volume, reference):
    assert volume.allclose(reference, rtol=0.0, atol=0.0, ignore=("metadata",)), volume.differences(reference)


@pytest.mark.render
def test_dask_bake_equals_the_single_process_bake(cluster, scene_path, reference, tmp_path):
    from sh_probes_addon.volume import ProbeVolume

    # The middle probe sits inside the cube: invalid in its part, dilated after the merge.
    assert reference.probe_state.ravel().tolist() == [0, 2, 0]
    out, parts, report_path = tmp_path / "vol.exr", tmp_path / "parts", tmp_path / "report.json"
    result = _cli("bake", scene_path, *BAKE_ARGS, "--out", str(out), "--dask", cluster.scheduler_address,
                  "--dask-part-count", "3", "--dask-parts", str(parts), "--report", str(report_path))
    assert result.returncode == 0, result.stdout + result.stderr
    _assert_same_bake(ProbeVolume.load(out), reference)
    assert "(3 of 3 parts)" in result.stdout

    # Spawned, not forked: this process holds bpy, the workers never loaded it (the bakes ran in their children).
    assert "bpy" in sys.modules and _workers_with_bpy(cluster) == []

    report = json.loads(report_path.read_text())
    assert report["part_count"] == 3 and [c["index"] for c in report["parts"]] == [0, 1, 2]
    assert len({c["worker"] for c in report["parts"]}) == 2  # both workers baked
    # A bpy process each, not the worker itself: Blender's memory, and its start alone costs CPU.
    assert all(c["peak_rss_mib"] > 50 and c["cpu_seconds"] > 0.3 for c in report["parts"])
    names = sorted(os.listdir(parts))
    assert names == [partition.part_file_name(i, 3) for i in range(3)]

    # Re-running a part (with --part's old name --chunk) writes the same file, and merging the parts
    # again gives the same volume.
    rerun = tmp_path / "rerun.exr"
    result = _cli("bake", scene_path, *BAKE_ARGS, "--chunk", "1/3", "--out", str(rerun))
    assert result.returncode == 0, result.stderr
    assert rerun.read_bytes() == (parts / names[1]).read_bytes()
    again = tmp_path / "again.exr"
    result = _cli("merge", *(str(parts / name) for name in names), "--out", str(again))
    assert result.returncode == 0, result.stderr
    assert again.read_bytes() == out.read_bytes()


KILL_ONCE = textwrap.dedent("""
    # Test faults: the first attempt of part 1/3 kills the Dask worker running it once its bake has
    # started (scene open, probes set up), then the bake itself; the first attempt of part 2/3 fails.
    import os, signal, subprocess, sys
    marker, command = sys.argv[1], sys.argv[3:]
    part = command[command.index("--part") + 1]
    if part == "2/3" and not os.path.exists(marker + ".failed"):
        open(marker + ".failed", "w").close()
        sys.exit("test fault: part 2/3 fails once")
    if part == "1/3" and not os.path.exists(marker):
        bake = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
        for line in bake.stderr:
            if "sh_probes: baking" in line:
                break
        part = command[command.index("--out") + 1]
        with open(marker, "w") as stream:
            stream.write(f"{os.getppid()} {os.path.exists(part)}")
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
        bake_command=[sys.executable, str(wrapper), str(marker), "--", sys.executable, "-m", "sh_probes_addon"],
    )
    assert os.path.exists(f"{marker}.failed")  # part 2/3 failed once and was retried
    killed, part_existed = marker.read_text().split()
    assert part_existed == "False"  # killed mid-bake, before its part was written
    with pytest.raises(ProcessLookupError):
        os.kill(int(killed), 0)  # the fault fired: that worker process is gone
    _assert_same_bake(ProbeVolume.load(out), reference)
    assert [f for f, _ in messages] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert messages[-1][1].endswith("(3 of 3 parts)")
    assert report["part_count"] == 3 and not os.path.exists(f"{out}.parts")
    assert np.isfinite(report["timings"]["merge"]) and report["timings"]["merge"] < report["timings"]["total"]


def test_a_part_failing_every_retry_stops_the_bake(cluster, scene_path, tmp_path):
    failing = [sys.executable, "-c", "import sys; print('test fault: no Blender here'); sys.exit(3)"]
    with pytest.raises(BakeError, match=r"part \d/2 failed after 1 retries: .*status 3.*no Blender here"):
        distributed.bake_distributed(scene_path, tmp_path / "vol.exr", BAKE_ARGS, cluster.scheduler_address, 2,
                                     retries=1, bake_command=failing)
    assert not (tmp_path / "vol.exr").exists()


# The Deadline-style shell example, on the plain CLI -------------------------------------------------


@pytest.mark.render
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_shell_farm_example_bakes_three_parts_equal_to_one(scene_path, reference, tmp_path):
    """1 part against 3 parts, compared exactly, through farm/deadline/bake_chunks.sh; then the merge
    it runs refuses a missing part and a part of another bake."""
    from sh_probes_addon.volume import ProbeVolume

    out = tmp_path / "level.exr"
    environment = dict(os.environ, SCENE=scene_path, OUT=str(out), CHUNKS="3", BAKE_ARGS=" ".join(BAKE_ARGS),
                       SH_PROBES=f"{sys.executable} -m sh_probes_addon")

    def farm(*argv):
        return subprocess.run(["bash", os.path.join(ROOT, "farm", "deadline", "bake_chunks.sh"), *argv], cwd=ROOT,
                              env=environment, capture_output=True, text=True, timeout=180)

    result = farm("all")
    assert result.returncode == 0, result.stderr
    _assert_same_bake(ProbeVolume.load(out), reference)
    part = out.parent / f"{out.name}.parts" / partition.part_file_name(1, 3)

    part.unlink()
    result = farm("merge")
    assert result.returncode == 1 and "sh_probes: error: missing part 1/3: 2 of 3 parts given" in result.stderr

    environment["BAKE_ARGS"] += " --seed 7"
    result = farm("bake", "1")
    assert result.returncode == 0, result.stderr
    result = farm("merge")
    assert result.returncode == 1
    assert f"{part} is not from the same bake as" in result.stderr and "setting seed 7 differs from 0" in result.stderr
