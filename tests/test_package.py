"""`make package` end to end: build the zips, install the Linux one into a fresh user extension directory
through the wheel's own extension machinery, enable it, bake and preview from the installed copy (on
whichever Blender runs the suite: 4.5 and 5.0 pick the cp311 wheel, 5.2 and 5.3 the cp313 one).

The install runs in a subprocess whose user directories all point into tmp_path, so neither the test
process nor the user's real Blender configuration sees it, and the repository is not on its path.
"""

import json
import os
import subprocess
import sys
import tomllib
import zipfile

import numpy as np
import pytest

from test_manifest import PLATFORM_OF_WHEEL_TAG, package

pytestmark = pytest.mark.blender  # the bpy wheel builds, validates and installs the zips

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
INSTALLED_MODULE = "bl_ext.user_default.sh_probes"
GREY = 0.5  # world radiance of the tiny bake

INSTALL_AND_BAKE = r"""
import importlib.util, json, os, sys
import bpy
import addon_utils

zip_path, tests_dir = sys.argv[1:3]
assert importlib.util.find_spec("sh_probes_addon") is None, "the repository leaked into the install test"
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
module = "{module}"
installed = importlib.import_module(module)
props = importlib.import_module(module + ".blender.props")

sys.path.insert(0, tests_dir)
import scenes

for obj in list(bpy.data.objects):
    bpy.data.objects.remove(obj)
scene = bpy.context.scene
scenes.world(scene, color=({grey}, {grey}, {grey}))
bpy.ops.mesh.primitive_plane_add(size=4.0, location=(0.0, 0.0, -1.0))
bpy.ops.sh_probes.add_volume(fit_selection=False, size=0.5, resolution=(2, 1, 1))
volume_object = bpy.context.active_object
settings = volume_object.sh_probes
settings.samples, settings.capture_resolution, settings.gradient_mode = 4, 8, 'NONE'
bake_result = bpy.ops.sh_probes.bake()
volume = props.stored_volume(volume_object)
positions = volume.probe_positions().reshape(-1, 3)
up = volume.irradiance(positions, [(0.0, 0.0, 1.0)] * len(positions))

# Preview on the plane, seen from above by a tiny Cycles render.
plane = bpy.data.objects["Plane"]
plane.select_set(True)
bpy.context.view_layer.objects.active = volume_object
preview_result = bpy.ops.sh_probes.apply_preview()
camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
camera.data.type, camera.data.ortho_scale, camera.location = "ORTHO", 1.0, (0.0, 0.0, 5.0)
scene.collection.objects.link(camera)
scene.camera = camera
scene.render.engine = "CYCLES"
scene.render.resolution_x = scene.render.resolution_y = 4
scene.render.resolution_percentage = 100
scene.cycles.samples, scene.cycles.use_denoising = 1, False
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format, scene.render.image_settings.color_depth = "OPEN_EXR", "32"
scene.render.filepath = os.path.join(os.getcwd(), "preview.exr")
bpy.ops.render.render(write_still=True)
import OpenEXR
preview_pixels = OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels[..., :3]

python = "python%d.%d" % sys.version_info[:2]
site_packages = bpy.utils.user_resource('EXTENSIONS', path=os.path.join(".local", "lib", python, "site-packages"))
print(json.dumps({{
    "install": sorted(result), "bake": sorted(bake_result), "preview": sorted(preview_result),
    "preview_pixels": preview_pixels.tolist(),
    "enabled": list(addon_utils.check(module)),
    "module_file": installed.__file__,
    "operator_module": bpy.types.SH_PROBES_OT_bake.__module__,
    "extension_site_packages": sorted(os.listdir(site_packages)) if os.path.isdir(site_packages) else [],
    "probe_count": volume_object.sh_probes.probe_count,
    "up_irradiance": up.tolist(),
}}))
""".format(module=INSTALLED_MODULE, grey=GREY)


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    try:
        return package.build(str(tmp_path_factory.mktemp("dist")))
    except package.WheelDownloadError as error:
        pytest.skip(f"cannot download the bundled OpenEXR wheels, so no zip can be built: {error}")


def test_one_zip_per_platform_with_only_its_wheels(zips):
    manifest = package.read_manifest()
    assert [os.path.basename(path) for path in zips] == [
        package.zip_name(manifest, platform) for platform in manifest["platforms"]
    ]
    wheels_of_platform = {platform: [] for platform in manifest["platforms"]}
    for wheel in package.manifest_wheel_names(manifest):
        wheels_of_platform[PLATFORM_OF_WHEEL_TAG[package.parse_wheel_name(wheel).platform]].append(wheel)
    for path, platform in zip(zips, manifest["platforms"]):
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            generated = tomllib.loads(archive.read("blender_manifest.toml").decode())["build"]["generated"]
        wheels = wheels_of_platform[platform]
        assert len(wheels) == 2  # one for Python 3.11 (4.5, 5.0), one for 3.13 (5.1 on)
        assert sorted(name for name in names if name.startswith("wheels/")) == sorted(f"wheels/{w}" for w in wheels)
        assert generated["platforms"] == [platform]
        assert sorted(generated["wheels"]) == sorted(f"./wheels/{wheel}" for wheel in wheels)
        assert "blender_manifest.toml" in names and "__init__.py" in names and "blender/bake.py" in names
        assert not any("__pycache__" in name or name.startswith("tests/") for name in names)
        assert not any("truth" in name for name in names)  # sh_probes_truth is for tests and benchmarks


@pytest.mark.render
@pytest.mark.slow
def test_linux_zip_installs_enables_and_bakes(zips, tmp_path):
    linux_zip = next(path for path in zips if path.endswith("linux_x64.zip"))
    user = {name: str(tmp_path / name) for name in ("extensions", "config", "scripts", "datafiles")}
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    env.update({
        "BLENDER_USER_EXTENSIONS": user["extensions"], "BLENDER_USER_CONFIG": user["config"],
        "BLENDER_USER_SCRIPTS": user["scripts"], "BLENDER_USER_DATAFILES": user["datafiles"],
    })
    completed = subprocess.run(
        [sys.executable, "-c", INSTALL_AND_BAKE, linux_zip, TESTS_DIR],
        cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    report = json.loads(completed.stdout.strip().splitlines()[-1])
    assert report["install"] == ["FINISHED"] and report["enabled"] == [True, True]
    installed_dir = os.path.join(user["extensions"], "user_default", "sh_probes")
    assert report["module_file"] == os.path.join(installed_dir, "__init__.py")
    assert report["operator_module"].startswith(INSTALLED_MODULE + ".")
    python_tag = "%d%d" % sys.version_info[:2]
    assert f"OpenEXR.cpython-{python_tag}-x86_64-linux-gnu.so" in report["extension_site_packages"]  # bundled
    assert report["bake"] == ["FINISHED"] and report["probe_count"] == 2
    # Upward normals see only the grey world: irradiance pi * radiance (the plane is below); measured +0.2%.
    assert report["up_irradiance"] == pytest.approx(np.full((2, 3), np.pi * GREY), rel=0.02)
    # The preview shows irradiance / pi: the grey world's radiance on the upward-facing plane.
    assert report["preview"] == ["FINISHED"]
    assert np.asarray(report["preview_pixels"]) == pytest.approx(np.full((4, 4, 3), GREY), rel=0.02)
