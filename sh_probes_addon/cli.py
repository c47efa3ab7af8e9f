"""Command line: ``python -m sh_probes_addon COMMAND ...`` and ``blender -c sh_probes COMMAND ...``.

Each command lives in ``commands/<name>.py`` (found by listing the package) with ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import bpy only inside ``run``, so ``--help`` and the
bpy-free commands start fast.
"""

import argparse
import importlib
import pkgutil
import sys

from . import commands
from .errors import SHProbesError


def command_names():
    """CLI names of the shipped commands: module ``project_world`` is command ``project-world``."""
    return sorted(info.name.replace("_", "-") for info in pkgutil.iter_modules(commands.__path__))


class _Parser(argparse.ArgumentParser):
    """Bad arguments are one line on stderr, like every other CLI error (subparsers inherit the class)."""

    def error(self, message):
        self.exit(2, f"sh_probes: error: {self.prog}: {message} (see --help)\n")


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Each option's help ends with its default, unless the help names it already or there is none to
    show (a flag, or an option that is simply left out)."""

    def _get_help_string(self, action):
        text = action.help or ""
        flag = action.nargs == 0  # --force, --help: nothing to show
        shown = action.option_strings and not flag and action.default not in (None, argparse.SUPPRESS)
        if not shown or "default" in text:
            return text
        default = action.default
        if isinstance(default, (list, tuple)):
            default = " ".join(str(part) for part in default)
        return f"{text} (default: {str(default).replace('%', '%%')})"


def build_parser():
    parser = _Parser(prog="sh_probes", description="Bake and query SH light-probe volumes.")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in command_names():
        module = importlib.import_module(f".commands.{name.replace('-', '_')}", __package__)
        sub = subparsers.add_parser(name, help=module.HELP, description=module.HELP,
                                    formatter_class=DefaultsHelpFormatter)
        module.add_arguments(sub)
        sub.set_defaults(run_command=module.run)
    return parser


def main(argv=None):
    """Run one command; a domain error becomes one line on stderr and exit status 1."""
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as stop:  # --help, or a bad argument argparse has already reported in one line
        return stop.code if isinstance(stop.code, int) else 2
    try:
        return int(args.run_command(args) or 0)
    except SHProbesError as error:
        print(f"sh_probes: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sh_probes: cancelled", file=sys.stderr)
        return 130
