"""Ordered registration of every Blender class, unregistered in reverse.

Each module in ``MODULES`` exposes ``classes`` (registered in order) and may expose
``register_extras()`` / ``unregister_extras()`` for PointerProperties, handlers and draw callbacks.
"""

import importlib
import os
import sys

import bpy

from ..cli import main as cli_main

MODULES = ("props", "operators", "bake_operator", "preview", "world", "panels", "probe_display")
CLI_COMMAND = "sh_probes"

_cli_handle = None


def _modules():
    return [importlib.import_module(f".{name}", __package__) for name in MODULES]


def oslquery_path():
    """Directory of the wheel's (or Blender's) bundled ``oslquery``, which OSL cameras need to compile."""
    version = "%d.%d" % bpy.app.version[:2]
    python = "python%d.%d" % sys.version_info[:2]  # 3.11 in 4.5 and 5.0, 3.13 from 5.1 on
    candidates = [
        os.path.join(os.path.dirname(bpy.__file__), version, "python", "lib", python, "site-packages"),
        os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib", python, "site-packages"),
    ]
    for candidate in candidates:
        if os.path.isdir(os.path.join(candidate, "oslquery")):
            return candidate
    return None


def ensure_oslquery_importable():
    path = oslquery_path()
    if path and path not in sys.path:
        sys.path.append(path)
    return path


def cli_handler(argv):
    return cli_main(argv)


def register():
    global _cli_handle
    ensure_oslquery_importable()
    for module in _modules():
        for cls in module.classes:
            bpy.utils.register_class(cls)
        if hasattr(module, "register_extras"):
            module.register_extras()
    _cli_handle = bpy.utils.register_cli_command(CLI_COMMAND, cli_handler)


def unregister():
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    for module in reversed(_modules()):
        if hasattr(module, "unregister_extras"):
            module.unregister_extras()
        for cls in reversed(module.classes):
            bpy.utils.unregister_class(cls)
