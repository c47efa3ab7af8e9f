"""``python -m sh_probes_addon merge`` on synthetic part files (bpy-free)."""

import os
import subprocess
import sys

import pytest

from sh_probes_addon import cli, partition
from sh_probes_addon.volume import ProbeVolume
from volumes import full_volume, split_into_parts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def part_files(rng, tmp_path):
    full = full_volume(rng)
    paths = []
    for index, part in enumerate(split_into_parts(full, 7, 3)):
        path = tmp_path / partition.part_file_name(index, 3)
        part.save(path)
        paths.append(str(path))
    return full, paths


def test_merge_round_trip_equals_the_single_machine_bake(part_files, tmp_path, capsys):
    full, paths = part_files
    out = tmp_path / "merged volume é.exr"
    assert cli.main(["merge", *paths[::-1], "--out", str(out)]) == 0
    merged = ProbeVolume.load(out)
    single = partition.apply_neighbour_steps(full)
    assert merged.allclose(single, rtol=0.0, atol=0.0, ignore=("metadata",)), merged.differences(single)
    dilated = int((merged.probe_state == 2).sum())
    assert f"merged 3 parts (60 probes, {dilated} dilated" in capsys.readouterr().out
    # Merging again gives the identical file.
    again = tmp_path / "again.exr"
    assert cli.main(["merge", *paths, "--out", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()
    assert sorted(os.listdir(tmp_path)) == sorted([os.path.basename(p) for p in paths] + [out.name, again.name])


def test_merge_of_refined_part_files_keeps_the_visibility_grid(rng, tmp_path, capsys):
    full = full_volume(rng, resolution=(3, 2, 4), refinement=(2, 2, 1))
    paths = []
    for index, part in enumerate(split_into_parts(full, 5, 2)):
        paths.append(str(tmp_path / partition.part_file_name(index, 2)))
        part.save(paths[-1])
    out = tmp_path / "merged.exr"
    assert cli.main(["merge", *paths, "--out", str(out)]) == 0
    merged = ProbeVolume.load(out)
    assert merged.visibility_refinement == (2, 2, 1)
    assert merged.allclose(partition.apply_neighbour_steps(full), rtol=0.0, atol=0.0, ignore=("metadata",))


def _fails(argv, capsys):
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sh_probes: error: ")
    return err


def test_missing_part_is_refused_without_output(part_files, tmp_path, capsys):
    _, paths = part_files
    out = tmp_path / "vol.exr"
    err = _fails(["merge", paths[0], paths[2], "--out", str(out)], capsys)
    assert "missing part 1/3" in err
    assert not out.exists()


def test_repeated_part_and_output_over_a_part_are_refused(part_files, tmp_path, capsys):
    _, paths = part_files
    err = _fails(["merge", *paths, paths[1], "--out", str(tmp_path / "vol.exr")], capsys)
    assert "part 1/3 is given twice" in err and paths[1] in err
    before = open(paths[2], "rb").read()
    err = _fails(["merge", *paths, "--out", paths[2]], capsys)
    assert "is one of the parts" in err
    assert open(paths[2], "rb").read() == before


def test_unreadable_part_is_named(part_files, tmp_path, capsys):
    _, paths = part_files
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr at all")
    err = _fails(["merge", paths[0], str(junk), paths[2], "--out", str(tmp_path / "vol.exr")], capsys)
    assert str(junk) in err


def test_command_line_failure_is_one_line_and_exit_1(part_files, tmp_path):
    _, paths = part_files
    result = subprocess.run(
        [sys.executable, "-m", "sh_probes_addon", "merge", paths[0], "--out", str(tmp_path / "vol.exr")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == ["sh_probes: error: missing parts 1/3, 2/3: 1 of 3 parts given"]
    assert not any(name.startswith("vol") for name in os.listdir(tmp_path))
