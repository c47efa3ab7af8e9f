"""The numerical core imports numpy and OpenEXR only: importing all of it loads no bpy."""

import subprocess
import sys

CORE_MODULES = (
    "sh_probes_addon.sh", "sh_probes_addon.volume", "sh_probes_addon.lamps", "sh_probes_addon.capture",
    "sh_probes_addon.validity", "sh_probes_addon.gradients", "sh_probes_addon.partition",
    "sh_probes_addon.quality", "sh_probes_addon.auto_plan", "sh_probes_addon.auto_visibility",
    "sh_probes_addon.environment", "sh_probes_addon.settings",
    "sh_probes_addon.errors", "sh_probes_addon.cli", "sh_probes_addon.export_three",
    "sh_probes_addon.preview_atlas", "sh_probes_addon.probe_batch", "sh_probes_addon.checkpoint",
    "sh_probes_addon.memory", "sh_probes_addon.lamp_shapes", "sh_probes_addon.surface_error",
    "sh_probes_addon.distributed",
)


def test_core_modules_do_not_import_bpy():
    script = (
        "import importlib, sys\n"
        f"for name in {CORE_MODULES!r}:\n"
        "    importlib.import_module(name)\n"
        "print(sorted(name for name in sys.modules if name == 'bpy' or name.startswith('bpy.')))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
