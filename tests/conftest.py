"""Shared fixtures: the real data folder, found through the data setting.

Tests that need real data fail (not skip) when ``CI`` is set and it is missing.
"""

import os
import sys
from pathlib import Path

# One BLAS thread before numpy loads (the engine's solves are small: core/blas.py).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from kinect_synth_addon.core.paths import data_dir  # noqa: E402


def require_data(*parts) -> Path:
    path = data_dir().joinpath(*parts)
    if not path.exists():
        msg = f"real data missing: {path} (set KINECT_SYNTH_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def data_root() -> Path:
    return require_data()


@pytest.fixture(scope="session")
def default_db(tmp_path_factory):
    """The default motion database (the data folder's CMU + HDM05 clips), built once per session."""
    from kinect_synth_addon.core.database import MotionDatabase, default_sources

    require_data("mocap", "hdm05")
    return MotionDatabase.load_or_build(default_sources(), cache=tmp_path_factory.mktemp("default_db"))


@pytest.fixture(scope="session")
def bpy(tmp_path_factory):
    """The bpy module (Blender as a Python module), with user resources in a temporary folder."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(tmp_path_factory.mktemp("blender_user")))
    try:
        import bpy as _bpy
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("the bpy module is required (pip install bpy==5.0.1)")
        pytest.skip("the bpy module is not installed")
    return _bpy


@pytest.fixture
def addon(bpy):
    """An empty scene with the add-on registered (unregistered afterwards)."""
    import kinect_synth_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    kinect_synth_addon.register()
    yield bpy
    kinect_synth_addon.unregister()
