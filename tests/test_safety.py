"""Safety: no user text reaches the OSL compiler, nothing read from a file is evaluated, files are written
only where asked, and nothing touches the network.

Static checks walk the package's syntax trees (every .py file); runtime checks watch Python's audit events
(``sys.addaudithook``: compile, exec, pickle, marshal, sockets, processes, file opens and renames) while a
file loads or a bake runs.
"""

import ast
import math
import os
import re
import string
import sys
import tempfile
import tomllib

import numpy as np
import pytest

from sh_probes_addon.errors import ProbeFileError
from sh_probes_addon.volume import ProbeVolume, local_from_grid

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sh_probes_addon")
NUMBER = r"-?(?:\d+(?:\.\d*)?|\.\d+)(?:e[-+]?\d+)?"
HOSTILE = '"); } shader evil() { printf("%s", "owned"); } //'
# Audit events of code being unpickled or run outside the modules' own imports, and of processes started.
RUNNING_EVENTS = {"pickle.find_class", "os.system", "subprocess.Popen", "os.exec", "os.posix_spawn", "os.spawn",
                  "os.startfile", "ctypes.dlopen"}


# Audit events -------------------------------------------------------------------------------------------


class Audit:
    """Records audit events while ``watching`` (a hook cannot be removed, so it stays installed but idle)."""

    events = None

    @classmethod
    def hook(cls, event, args):
        if cls.events is None:
            return
        if event in ("os.remove", "os.rmdir") and isinstance(args[1], int) and args[1] >= 0:
            # shutil.rmtree removes by name relative to an open directory: name the directory now (Linux).
            try:
                args = (os.path.join(os.readlink(f"/proc/self/fd/{args[1]}"), os.fsdecode(args[0])), None)
            except OSError:
                pass
        cls.events.append((event, args))

    def __enter__(self):
        if not getattr(Audit, "installed", False):
            sys.addaudithook(Audit.hook)
            Audit.installed = True
        Audit.events = []
        return self

    def __exit__(self, *exc):
        self.seen, Audit.events = Audit.events, None

    def evaluated(self):
        """Events of text compiled or code run, except a module's own .py file being imported, of unpickling,
        of processes started and of any socket use."""
        def imported(event, args):
            if event == "compile":
                return isinstance(args[1], str) and args[1].endswith(".py")
            return event == "exec" and getattr(args[0], "co_filename", "").endswith(".py")

        return [(event, args) for event, args in self.seen
                if (event in ("compile", "exec") and not imported(event, args)) or event in RUNNING_EVENTS
                or event.startswith("socket.")]

    def written_paths(self):
        """Paths opened for writing, created, renamed to or removed (Python-level calls only)."""
        paths = []
        for event, args in self.seen:
            if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
                mode, flags = args[1], args[2]
                if (isinstance(mode, str) and set(mode) & set("wax+")) or (
                        mode is None and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)):
                    paths.append(os.fsdecode(args[0]))
            elif event in ("os.mkdir", "os.remove", "os.rmdir"):
                paths.append(os.fsdecode(args[0]))
            elif event == "os.rename":
                paths += [os.fsdecode(args[0]), os.fsdecode(args[1])]
        return paths


def test_the_audit_sees_evaluation_sockets_processes_and_writes(tmp_path):
    import socket
    import subprocess

    with Audit() as audit:
        assert eval("1 + 1") == 2
        with socket.socket():
            pass
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        (tmp_path / "written").write_bytes(b"x")
    found = [event for event, _ in audit.evaluated()]
    assert "compile" in found and "subprocess.Popen" in found and any(event.startswith("socket.") for event in found)
    assert audit.written_paths() == [str(tmp_path / "written")]


# The OSL camera -----------------------------------------------------------------------------------------


def template_pattern():
    """A regex matching exactly the sources ``capture_source`` may produce: the template's text verbatim,
    a number in every field, and a comma-separated list of numbers for the origins."""
    from sh_probes_addon.blender import osl_camera

    pattern = ""
    for literal, field, _, _ in string.Formatter().parse(osl_camera.CAMERA_TEMPLATE):
        pattern += re.escape(literal)
        if field is not None:
            pattern += f"{NUMBER}(?:, {NUMBER})*" if field == "origins" else r"\d+"
    return re.compile(pattern)


def test_osl_source_is_the_fixed_template_filled_with_numbers(blender, rng):
    from sh_probes_addon.blender import osl_camera

    pattern = template_pattern()
    cases = [(rng.normal(scale=10.0 ** rng.integers(-6, 7), size=(int(rng.integers(1, 40)), 3)),
              int(rng.integers(2, 33))) for _ in range(50)]
    cases.append((np.array([[1e-30, -1e30, 0.0]]), 2))
    for positions, resolution in cases:
        source = osl_camera.capture_source(positions, resolution)
        assert pattern.fullmatch(source) and source.isascii()
        origins = re.search(r"origins\[\d+\] = \{([^}]*)\}", source).group(1)
        np.testing.assert_allclose([float(value) for value in origins.split(", ")], positions.ravel(), rtol=1e-8)


@pytest.mark.parametrize("positions, resolution", [
    ([[0.0, 0.0, HOSTILE]], 8),
    ([[0.0, 0.0, math.nan]], 8),
    ([[0.0, math.inf, 0.0]], 8),
    ([[0.0, 0.0, 0.0]], HOSTILE),
    ([[0.0, 0.0]], 8),
])
def test_osl_source_refuses_anything_but_finite_numbers(blender, positions, resolution):
    from sh_probes_addon.blender import osl_camera

    with pytest.raises((ValueError, TypeError)):
        osl_camera.capture_source(positions, resolution)


@pytest.mark.render
def test_no_scene_text_reaches_the_osl_compiler(blender, monkeypatch):
    """Hostile names everywhere a scene holds text; the compiled sources are template and numbers only."""
    from sh_probes_addon.blender import osl_camera
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings
    from tests import scenes

    scene = blender.context.scene
    scene.name = "scene " + HOSTILE
    blender.context.view_layer.name = "layer " + HOSTILE
    scenes.world(scene, (0.5, 0.5, 0.5)).name = "world " + HOSTILE
    scenes.box(scene, "box " + HOSTILE, (0.0, 0.0, 2.0), 0.5, scenes.material("material " + HOSTILE))
    blender.data.texts.new("text " + HOSTILE).write(HOSTILE)
    volume = scenes.volume(scene, scale=(0.5, 0.5, 0.5), name="volume " + HOSTILE)
    compiled = []
    original = osl_camera.compile_source

    def recording(source, directory):
        compiled.append(source)
        return original(source, directory)

    monkeypatch.setattr(osl_camera, "compile_source", recording)
    result = bake_volume(scene, volume, BakeSettings(resolution=(2, 1, 1), lmax=1, samples=2, capture_resolution=4,
                                                     gradient_mode="NONE"), capture_path='TILED')
    assert result.volume.coefficients[..., 0, 0].min() > 0.5  # the world was captured: the camera ran
    pattern = template_pattern()
    assert compiled and all(pattern.fullmatch(source) for source in compiled)
    assert not any("evil" in source or "owned" in source for source in compiled)


# Files read are data, never code --------------------------------------------------------------------------


class PlainLamp:
    """Stands in for lamps.Lamp in files written here."""

    kind = "SUN"

    def __init__(self, name):
        self.name = name

    def direct_irradiance(self, points, normals):
        return np.zeros((len(points), 3))

    def to_dict(self):
        return {"kind": "SUN", "name": self.name, "power": 1.0, "matrix_world": np.eye(4).tolist()}


CODE_STRINGS = [
    "__import__('os').system('touch {marker}')",
    "exec(compile(\"open('{marker}', 'w')\", 'x', 'exec'))",
    "cos\nsystem\n(S'touch {marker}'\ntR.",  # a pickle program
    "!!python/object/apply:os.system ['touch {marker}']",  # a YAML tag
]


@pytest.mark.parametrize("code", CODE_STRINGS, ids=["python", "exec", "pickle", "yaml"])
def test_header_strings_are_data_and_never_evaluated(tmp_path, code):
    from tests.test_volume import rewrite

    marker = tmp_path / "evaluated"
    text = code.format(marker=marker)
    resolution = (2, 1, 1)
    volume = ProbeVolume(resolution, local_from_grid(resolution), 0, np.ones(resolution + (1, 3)),
                         settings={"note": text}, metadata={"scene": text, text: [text]})
    path = tmp_path / "volume.exr"
    volume.save(path)
    bad = {name: rewrite(path.read_bytes(), {name: text}) for name in ("shProbesSettings", "shProbesMetadata",
                                                                       "shProbesLamps", "shProbesFormat")}
    with Audit() as audit:
        loaded = ProbeVolume.load(path)
        refused = 0
        for name, data in bad.items():
            with pytest.raises(ProbeFileError, match=f"{name}|not a sh_probes volume"):
                ProbeVolume.from_bytes(data, "bad.exr")
            refused += 1
    assert loaded.settings["note"] == text and loaded.metadata[text] == [text]  # kept verbatim, as text
    assert refused == 4 and not marker.exists()
    assert audit.evaluated() == []


def _package_trees():
    for directory, _, files in os.walk(PACKAGE):
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(directory, name)
                with open(path, encoding="utf-8") as handle:
                    yield os.path.relpath(path, PACKAGE), ast.parse(handle.read(), path)


def _imports(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_the_package_never_evaluates_or_unpickles():
    forbidden_calls = {"eval", "exec", "compile", "__import__", "execfile", "input"}
    forbidden_modules = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle", "yaml", "code", "codeop"}
    found, files = [], 0
    for relative, tree in _package_trees():
        files += 1
        found += [f"{relative}: import {name}" for name in _imports(tree) if name in forbidden_modules]
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                function = node.func
                if isinstance(function, ast.Name) and function.id in forbidden_calls:
                    found.append(f"{relative}:{node.lineno}: {function.id}()")
                if isinstance(function, ast.Attribute) and function.attr == "load" and any(
                        keyword.arg == "allow_pickle" and not (isinstance(keyword.value, ast.Constant)
                                                               and keyword.value.value is False)
                        for keyword in node.keywords):
                    found.append(f"{relative}:{node.lineno}: load(allow_pickle=...)")
                if isinstance(function, ast.Attribute) and function.attr == "load" and isinstance(
                        function.value, ast.Name) and function.value.id in ("np", "numpy") and not any(
                        keyword.arg == "allow_pickle" for keyword in node.keywords):
                    found.append(f"{relative}:{node.lineno}: np.load without allow_pickle=False")
    assert files >= 30 and found == []


# Network --------------------------------------------------------------------------------------------------

NETWORK_MODULES = {"socket", "ssl", "urllib", "urllib3", "http", "requests", "httpx", "aiohttp", "ftplib",
                   "smtplib", "poplib", "imaplib", "telnetlib", "xmlrpc", "websocket", "websockets", "asyncio",
                   "socketserver", "distributed", "dask", "webbrowser"}
# The farm mode (``bake --dask ADDRESS``, docs/farm.md) talks to the scheduler the user names; it is the only
# module allowed near the network, and there ``socket`` only gives the host name for messages.
FARM_MODULE = "distributed.py"


def test_only_the_opt_in_farm_module_imports_network_code():
    found, farm_socket_uses = [], set()
    for relative, tree in _package_trees():
        names = set(_imports(tree)) & NETWORK_MODULES
        if relative == FARM_MODULE:
            assert names <= {"socket", "distributed"}, names
            farm_socket_uses = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)
                                and isinstance(node.value, ast.Name) and node.value.id == "socket"}
        elif names:
            found.append(f"{relative}: {sorted(names)}")
    assert found == []
    assert farm_socket_uses == {"gethostname"}


def test_manifest_asks_for_files_only():
    with open(os.path.join(os.path.dirname(PACKAGE), "blender_manifest.toml"), "rb") as handle:
        manifest = tomllib.load(handle)
    assert set(manifest["permissions"]) == {"files"}
    assert "network" not in manifest["permissions"]


@pytest.mark.render
def test_a_bake_and_save_write_only_where_asked_and_open_no_socket(blender, tmp_path, monkeypatch):
    from sh_probes_addon.blender.bake import bake_volume
    from sh_probes_addon.settings import BakeSettings
    from tests import scenes

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    scene = blender.context.scene
    scenes.world(scene, (0.5, 0.5, 0.5))
    scenes.box(scene, "box", (0.0, 0.0, 2.0), 0.5)
    sun = blender.data.objects.new("sun", blender.data.lights.new("sun", 'SUN'))
    scene.collection.objects.link(sun)
    volume = scenes.volume(scene, scale=(0.5, 0.5, 0.5))
    out = tmp_path / "out" / "volume.exr"
    out.parent.mkdir()
    cwd_before = sorted(os.listdir(os.getcwd()))
    with Audit() as audit:
        result = bake_volume(scene, volume, BakeSettings(resolution=(2, 1, 1), lmax=1, samples=2,
                                                         capture_resolution=4, shadow_rays=2))
        result.volume.save(out)
    written = audit.written_paths()
    allowed = [str(scratch) + os.sep, str(out.parent) + os.sep + ".volume.exr.", str(out)]
    assert written and all(any(path == prefix or path.startswith(prefix) for prefix in allowed) for path in written), \
        written
    assert any(path.startswith(str(scratch)) for path in written)  # the capture's files were seen
    assert audit.evaluated() == []
    assert os.listdir(scratch) == [] and os.listdir(out.parent) == ["volume.exr"]
    assert sorted(os.listdir(os.getcwd())) == cwd_before
