"""The house rules of docs/ARCHITECTURE.md, read from the source (AST, no imports, no bpy):

- a name with a leading underscore (not a dunder) is private to its module: no other project module
  imports it or reads it as an attribute of a module (``module._name``, ``module.Class._name``); a
  private module (``sh/_validate.py``) is imported only from inside its own package;
- no file in ``sh_probes_addon/`` is over MAX_LINES lines unless its docstring says why after
  LONG_MODULE_MARKER;
- only ``blender/`` and ``commands/`` import Blender's modules, and ``commands/`` only inside functions
  (``run`` and its helpers), so ``--help`` and the bpy-free commands run without bpy;
- the rooms of docs/ARCHITECTURE.md: ``sh/`` imports numpy and the standard library only, the other
  bpy-free modules import neither ``blender/`` nor ``commands/`` at module level, ``blender/`` never
  imports ``commands/``, and nothing in the add-on imports the truth, the tests or the benchmarks.
"""

import ast
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "sh_probes_addon"
PROJECT_DIRS = (PACKAGE, "sh_probes_truth", "benchmarks", "scripts", "tests")
# Folders whose modules import each other by bare name (they put themselves on sys.path).
SCRIPT_DIRS = ("benchmarks", "scripts", "tests")
BLENDER_MODULES = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "gpu_extras", "_cycles", "addon_utils"}
BLENDER_GLUE = (os.path.join(PACKAGE, "blender"), os.path.join(PACKAGE, "commands"))
MAX_LINES = 600
LONG_MODULE_MARKER = "Long module:"  # followed by the reason, in the module docstring

# (file relative to ROOT, what private_uses reports) -> why it is allowed. Empty while a public name will do.
ALLOWED_PRIVATE = {}


def _python_files(*folders):
    for folder in folders:
        for directory, subdirectories, files in os.walk(os.path.join(ROOT, folder)):
            subdirectories[:] = sorted(name for name in subdirectories
                                       if name != "__pycache__" and not name.startswith(".") and name != "node_modules")
            for name in sorted(files):
                if name.endswith(".py"):
                    yield os.path.relpath(os.path.join(directory, name), ROOT)


def _parse(path):
    with open(os.path.join(ROOT, path), encoding="utf-8") as file:
        return ast.parse(file.read(), path)


def _is_private(name):
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _bare_modules():
    """Module names the benchmarks, scripts and tests import without a package (``tradeoff``, ``scenes``)."""
    names = set()
    for folder in SCRIPT_DIRS:
        for entry in os.listdir(os.path.join(ROOT, folder)):
            path = os.path.join(ROOT, folder, entry)
            if entry.endswith(".py"):
                names.add(entry[:-3])
            elif os.path.isfile(os.path.join(path, "__init__.py")):
                names.add(entry)
    return names


BARE_MODULES = _bare_modules()


def _package_of(path):
    """The package a file's relative imports start from: sh_probes_addon/blender/bake.py (or its
    __init__.py) -> ['sh_probes_addon', 'blender']."""
    return path[:-3].split(os.sep)[:-1]


def _resolve(path, node):
    """The absolute dotted module of an ImportFrom (relative ones resolved), or None outside the project."""
    if node.level:
        package = _package_of(path)
        base = package[: len(package) - node.level + 1]
        return ".".join(base + ([node.module] if node.module else []))
    return node.module if _in_project(node.module) else None


def _in_project(module):
    first = module.split(".")[0]
    return first in PROJECT_DIRS or first in BARE_MODULES


def _private_module_misuse(path, module):
    """A private module component of ``module`` imported from outside the package that holds it."""
    parts = module.split(".")
    importer = ".".join(_package_of(path))
    for index, part in enumerate(parts):
        holder = ".".join(parts[:index])
        if _is_private(part) and not (importer == holder or importer.startswith(holder + ".")):
            return part
    return None


def private_uses(path):
    """(line, what) for every private name of another project module that ``path`` imports or reads."""
    tree = _parse(path)
    found = []
    modules = set()  # local names bound to project modules
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if _in_project(alias.name):
                    if _private_module_misuse(path, alias.name):
                        found.append((node.lineno, f"import {alias.name}"))
                    modules.add(alias.asname or alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(path, node)
            if module is None:
                continue
            if _private_module_misuse(path, module):
                found.append((node.lineno, f"from {module} import ..."))
            for alias in node.names:
                if _is_private(alias.name):
                    found.append((node.lineno, f"from {module} import {alias.name}"))
                else:  # may be a module (from sh_probes_addon.blender import bake) or a class: both are read
                    modules.add(alias.asname or alias.name)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            if isinstance(root, ast.Name) and root.id in modules:
                found.append((node.lineno, f"{ast.unparse(node.value)}.{node.attr}"))
    return sorted((line, what) for line, what in found if (path, what) not in ALLOWED_PRIVATE)


def _docstring(path):
    return ast.get_docstring(_parse(path)) or ""


def _line_count(path):
    with open(os.path.join(ROOT, path), encoding="utf-8") as file:
        return sum(1 for _ in file)


def blender_imports(path):
    """(line, module, inside a function) for every import of a Blender module in ``path``."""
    tree = _parse(path)
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            names = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom) and not child.level and child.module:
                names = [child.module]
            for name in names:
                if name.split(".")[0] in BLENDER_MODULES:
                    found.append((child.lineno, name, in_function))
            visit(child, nested)

    visit(tree, False)
    return found


def glue_imports(path):
    """(line, module) for every module-level import of ``blender/`` in ``path`` (a command module)."""
    found = []
    for node in _parse(path).body:
        if isinstance(node, ast.ImportFrom):
            module = _resolve(path, node) or ""
            names = [f"{module}.{alias.name}" for alias in node.names]
            if any(name.startswith(f"{PACKAGE}.blender") for name in [module] + names):
                found.append((node.lineno, module))
    return found


@pytest.mark.parametrize("path", list(_python_files(*PROJECT_DIRS)))
def test_no_private_name_of_another_module_is_used(path):
    assert private_uses(path) == []


@pytest.mark.parametrize("path", list(_python_files(PACKAGE)))
def test_long_modules_say_why(path):
    if _line_count(path) <= MAX_LINES:
        return
    docstring = _docstring(path)
    assert LONG_MODULE_MARKER in docstring, f"{path}: {_line_count(path)} lines, no {LONG_MODULE_MARKER!r} reason"
    assert len(docstring.split(LONG_MODULE_MARKER, 1)[1].split()) >= 5, f"{path}: the reason is missing"


@pytest.mark.parametrize("path", list(_python_files(PACKAGE)))
def test_only_the_glue_imports_blender(path):
    imports = blender_imports(path)
    if not path.startswith(BLENDER_GLUE):
        assert imports == [], f"{path} is bpy-free by the house rules"
    elif path.startswith(BLENDER_GLUE[1]):
        assert [entry for entry in imports if not entry[2]] == [], f"{path}: bpy only inside run"
        assert glue_imports(path) == [], f"{path}: blender/ only inside run"


def project_imports(path, module_level_only=False):
    """(line, absolute module) of every import of a project module in ``path``; each name of a
    ``from package import name`` counts as ``package.name``."""
    tree = _parse(path)
    nodes = tree.body if module_level_only else ast.walk(tree)
    found = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names if _in_project(alias.name)]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(path, node)
            if module is not None:
                found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
    return found


def other_imports(path):
    """Top modules of every import in ``path`` that is neither relative nor of the project."""
    found = set()
    for node in ast.walk(_parse(path)):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names if not _in_project(alias.name)}
        elif isinstance(node, ast.ImportFrom) and not node.level and not _in_project(node.module):
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("path", list(_python_files(os.path.join(PACKAGE, "sh"))))
def test_the_sh_core_imports_numpy_and_itself_only(path):
    assert other_imports(path) - set(sys.stdlib_module_names) <= {"numpy"}
    assert all(module.startswith(f"{PACKAGE}.sh.") for _, module in project_imports(path)), path


@pytest.mark.parametrize("path", list(_python_files(PACKAGE)))
def test_each_room_imports_only_the_rooms_above_it(path):
    modules = [module for _, module in project_imports(path)]
    assert not [module for module in modules if not module.startswith(PACKAGE)], f"{path}: imports outside the add-on"
    glue = (f"{PACKAGE}.blender.", f"{PACKAGE}.commands.")
    if path.startswith(os.path.join(PACKAGE, "blender")):
        assert not [module for module in modules if module.startswith(glue[1])], path
    elif not path.startswith(BLENDER_GLUE[1]) and path != os.path.join(PACKAGE, "cli.py"):
        # register() imports the glue inside the function: importing the package needs no bpy.
        module_level = [module for _, module in project_imports(path, module_level_only=True)]
        assert not [module for module in module_level if module.startswith(glue)], path


# The checks themselves, on small sources: each rule fails where it should.


def _write(tmp_path, relative, text):
    path = tmp_path / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return os.path.relpath(path, ROOT)


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """A throwaway project root holding sh_probes_addon/ and tests/, for checking the checks."""
    monkeypatch.setitem(globals(), "ROOT", str(tmp_path))
    return tmp_path


def test_the_private_check_sees_imports_attributes_and_private_modules(scratch):
    source = ("import numpy as np\nfrom sh_probes_addon import volume\nfrom ..sh._validate import band_limit\n"
              "from .capture import _seed\nx = volume._resolution(1)\ny = volume.ProbeVolume._chunks\n"
              "z = np._private\nw = volume.__doc__\n")
    path = _write(scratch, os.path.join(PACKAGE, "blender", "thing.py"), source)
    assert [what for _, what in private_uses(path)] == [
        "from sh_probes_addon.sh._validate import ...", "from sh_probes_addon.blender.capture import _seed",
        "volume._resolution", "volume.ProbeVolume._chunks"]
    inside = _write(scratch, os.path.join(PACKAGE, "sh", "basis.py"), "from ._validate import band_limit\n")
    assert private_uses(inside) == []


def test_the_blender_check_sees_module_level_and_lazy_imports(scratch):
    path = _write(scratch, os.path.join(PACKAGE, "commands", "thing.py"),
                  "import os\nfrom ..blender import props\n\ndef run():\n    import bpy\n")
    assert blender_imports(path) == [(5, "bpy", True)]
    assert glue_imports(path) == [(2, "sh_probes_addon.blender")]
    core = _write(scratch, os.path.join(PACKAGE, "core.py"), "from mathutils import Vector\n")
    assert blender_imports(core) == [(1, "mathutils", False)]


def test_the_room_checks_see_what_a_module_imports(scratch):
    path = _write(scratch, os.path.join(PACKAGE, "thing.py"),
                  "import numpy\nfrom .blender import props\nfrom sh_probes_truth.plane import plane_truth\n")
    assert project_imports(path) == [(2, "sh_probes_addon.blender.props"), (3, "sh_probes_truth.plane.plane_truth")]
    assert other_imports(path) == {"numpy"}
