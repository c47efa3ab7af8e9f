"""blender_manifest.toml against issues 2 and 6, and against the bpy wheel's own extension validator."""

import glob
import importlib.util
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLATFORM_OF_WHEEL_TAG = {  # pip platform tag -> Blender platform
    "manylinux_2_28_x86_64": "linux-x64",
    "win_amd64": "windows-x64",
    "macosx_11_0_arm64": "macos-arm64",
    "macosx_10_15_x86_64": "macos-x64",
}
BLENDER_PYTHONS = ("3.11", "3.13")  # 4.5 LTS and 5.0; 5.1 and later (5.2 LTS, 5.3)
TERSE_MAX = 64  # Blender's limit on tagline and permission reasons


def load_package_script():
    spec = importlib.util.spec_from_file_location("package_script", os.path.join(ROOT, "scripts", "package.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


package = load_package_script()


@pytest.fixture(scope="module")
def manifest():
    return package.read_manifest()


def pinned_openexr():
    with open(os.path.join(ROOT, "requirements.txt")) as file:
        (version,) = re.findall(r"^OpenEXR==(\S+)$", file.read(), flags=re.MULTILINE | re.IGNORECASE)
    return version


def parse_version(text):
    assert re.fullmatch(r"\d+\.\d+\.\d+", text), f"{text!r} is not MAJOR.MINOR.PATCH"
    return tuple(int(part) for part in text.split("."))


def test_required_fields(manifest):
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "sh_probes" and manifest["type"] == "add-on"
    assert manifest["blender_version_min"] == "4.5.0"
    for key in ("name", "tagline", "maintainer"):
        assert isinstance(manifest[key], str) and manifest[key].strip(), key
    assert len(manifest["tagline"]) <= TERSE_MAX and manifest["tagline"][-1].isalnum()
    assert manifest["license"] and all(entry.startswith("SPDX:") for entry in manifest["license"])


def test_versions_parse_and_fit_the_running_blender(manifest):
    assert parse_version(manifest["version"]) >= (0, 1, 0)
    minimum = parse_version(manifest["blender_version_min"])
    bpy = pytest.importorskip("bpy")
    assert tuple(bpy.app.version) >= minimum


def test_permissions_are_files_only_with_a_terse_reason(manifest):
    permissions = manifest["permissions"]
    assert set(permissions) == {"files"}  # in particular no network
    reason = permissions["files"]
    assert len(reason) <= TERSE_MAX and reason[-1].isalnum()
    assert "EXR" in reason and "temp" in reason  # what is written: probe files, and the bake's temporary renders


def test_wheels_cover_every_platform_and_python_and_leave_numpy_out(manifest):
    version = pinned_openexr()
    names = package.manifest_wheel_names(manifest)
    assert all(path.startswith("./wheels/") for path in manifest["wheels"])
    found = []
    for name in names:
        wheel = package.parse_wheel_name(name)
        assert wheel.requirement.lower() == f"openexr=={version}".lower(), name
        found.append((PLATFORM_OF_WHEEL_TAG[wheel.platform], wheel.python_version))
    expected = [(platform, python) for platform in PLATFORM_OF_WHEEL_TAG.values() for python in BLENDER_PYTHONS]
    assert sorted(found) == sorted(expected)
    assert sorted(manifest["platforms"]) == sorted(PLATFORM_OF_WHEEL_TAG.values())
    assert not any("numpy" in name.lower() for name in names)


def test_every_requirements_file_pins_the_bundled_openexr():
    version = pinned_openexr()
    for path in glob.glob(os.path.join(ROOT, "requirements*.txt")):
        with open(path) as file:
            pins = re.findall(r"^OpenEXR==(\S+)$", file.read(), flags=re.MULTILINE | re.IGNORECASE)
        assert pins in ([], [version]), path


def test_wheel_name_parses_into_pip_download_arguments():
    parsed = package.parse_wheel_name("openexr-3.5.3-cp313-cp313-win_amd64.whl")
    assert parsed == ("openexr==3.5.3", "3.13", "win_amd64")
    assert package.parse_wheel_name("openexr-3.5.3-cp311-cp311-manylinux_2_28_x86_64.whl").python_version == "3.11"


def downloaded_wheels(manifest):
    """The wheels in wheels/, downloading them first as `make package` does (skipped only offline)."""
    try:
        package.ensure_wheels(manifest)
    except package.WheelDownloadError as error:
        pytest.skip(f"cannot download the bundled OpenEXR wheels: {error}")
    directory = package.WHEELS_DIR
    return sorted(name for name in os.listdir(directory) if name.endswith(".whl"))


def test_the_shipped_source_holds_no_test_or_benchmark_reference(tmp_path):
    """The plane truth (``sh_probes_truth``) is a reference for tests and benchmarks: the extension's source
    neither holds it nor imports it, nor anything else from outside the add-on."""
    build_dir = package.assemble(str(tmp_path / "source"))
    shipped = sorted(os.path.relpath(path, build_dir)
                     for path in glob.glob(os.path.join(build_dir, "**", "*.py"), recursive=True))
    assert "blender/bake.py" in shipped and not any("truth" in name for name in shipped)
    outside = re.compile(r"^\s*(from|import)\s+(sh_probes_truth|tests|benchmarks|scripts)\b", re.MULTILINE)
    for name in shipped:
        with open(os.path.join(build_dir, name), encoding="utf-8") as file:
            assert not outside.search(file.read()), name


def test_downloaded_wheels_match_the_list(manifest):
    assert downloaded_wheels(manifest) == sorted(package.manifest_wheel_names(manifest))


@pytest.mark.blender
def test_bundled_extension_tool_validates_the_source(manifest, tmp_path):
    downloaded_wheels(manifest)
    build_dir = package.assemble(str(tmp_path / "source"), package.ensure_wheels(manifest))
    assert "Success" in package.validate(build_dir)


@pytest.mark.blender
def test_bundled_extension_tool_rejects_a_reason_over_the_limit(manifest, tmp_path):
    """The validator is strict enough to catch a bad manifest, so its success above means something."""
    downloaded_wheels(manifest)
    build_dir = package.assemble(str(tmp_path / "source"), package.ensure_wheels(manifest))
    path = os.path.join(build_dir, "blender_manifest.toml")
    with open(path) as file:
        text = file.read()
    reason = manifest["permissions"]["files"]
    with open(path, "w") as file:
        file.write(text.replace(reason, reason + " and more" * 4))
    with pytest.raises(package.PackageError, match="files"):
        package.validate(build_dir)
