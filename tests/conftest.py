"""Shared fixtures. Tests that touch bpy ask for ``blender`` (an empty factory scene);
tests that render with Cycles also carry ``@pytest.mark.render``. Keep renders tiny and few."""

import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def pytest_collection_modifyitems(items):
    for item in items:
        if {"blender", "addon"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.blender)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def blender():
    """bpy with an empty factory scene; the add-on is not registered."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


@pytest.fixture
def addon(blender):
    """bpy with an empty scene and the add-on registered for this test only."""
    import sh_probes_addon

    sh_probes_addon.register()
    try:
        yield blender
    finally:
        sh_probes_addon.unregister()
