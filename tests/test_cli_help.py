"""``--help`` of every command names the value each option takes when it is left out (no bpy)."""

import argparse
import re

import pytest

from sh_probes_addon import cli


def _help(capsys, monkeypatch, *command):
    monkeypatch.setenv("COLUMNS", "400")  # one line per option
    assert cli.main([*command, "--help"]) == 0
    return capsys.readouterr().out


def _option_line(text, option):
    """The help entry of ``option`` as one line (argparse puts a long invocation's help on the next line)."""
    entries = []
    for line in text.splitlines():
        if re.match(r"  -", line):
            entries.append(line.strip())
        elif entries and line.startswith("   "):
            entries[-1] += " " + line.strip()
        else:
            entries.append("")
    (entry,) = [entry for entry in entries if entry.split(" ")[0].rstrip(",") == option]
    return entry


def _subparsers():
    parser = cli.build_parser()
    (choices,) = [action.choices for action in parser._actions if isinstance(action, argparse._SubParsersAction)]
    return choices


def test_every_option_with_a_value_when_left_out_names_it(capsys, monkeypatch):
    checked = 0
    for name, sub in _subparsers().items():
        text = _help(capsys, monkeypatch, name)
        for action in sub._actions:
            if not action.option_strings or action.nargs == 0 or action.default is None:
                continue
            assert "default" in _option_line(text, action.option_strings[0]), (name, action.option_strings)
            checked += 1
    assert checked >= 5  # demo --out, bake --capture, the --dask numbers, project-world --order


@pytest.mark.parametrize("command, option, shown", [
    (("bake",), "--samples", "(default: the volume's; a new one's: 64)"),
    (("bake",), "--resolution", "(default: the volume's; a new one's: 4 4 4)"),
    (("bake",), "--gradients", "(default: the volume's; a new one's: analytic)"),
    (("bake",), "--window", "(default: the volume's; a new one's: none)"),
    (("bake",), "--tolerance", "(default: the volume's; a new one's: 0.02)"),
    (("bake",), "--capture", "(default: auto)"),
    (("demo",), "--size", "(default: 256 192; --quick: 48 36)"),
    (("demo",), "--out", "(default: out)"),
    (("project-world",), "--order", "(default: 2)"),
    (("bake",), "--dask-part-count", "(default: one per worker thread of the cluster)"),  # 0 means that
])
def test_help_shows_the_default(capsys, monkeypatch, command, option, shown):
    assert _option_line(_help(capsys, monkeypatch, *command), option).endswith(shown)


def test_flags_and_required_options_name_no_default(capsys, monkeypatch):
    text = _help(capsys, monkeypatch, "bake")
    assert "default" not in _option_line(text, "--force") and "default" not in _option_line(text, "--out")
