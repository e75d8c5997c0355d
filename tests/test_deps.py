"""scipy failing to import (kinect_synth_addon/core/deps.py): one clear message, at enable time and on Bake/Start.

The failure is made for real in a subprocess: an import hook makes every
``scipy`` module fail to load as the bundled wheel does on macOS 11 on Apple
Silicon (a loader error), before anything imports it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import require_data
from kinect_synth_addon.core import deps
from kinect_synth_addon.core.errors import KinectSynthError

ROOT = Path(__file__).resolve().parents[1]

LOADER_ERROR = ("dlopen(/Users/a/Library/Application Support/Blender/4.2/extensions/.local/lib/python3.11/"
                "site-packages/scipy/spatial/_ckdtree.cpython-311-darwin.so, 0x0002): Symbol not found: "
                "_aligned_alloc (which was built for Mac OS X 12.0)")

NO_SCIPY = f"""
import importlib.abc, sys

class _NoScipy(importlib.abc.MetaPathFinder):  # the extension's scipy wheel, there but not loadable
    def find_spec(self, name, path=None, target=None):
        if name == "scipy" or name.startswith("scipy."):
            raise ImportError({LOADER_ERROR!r})

sys.meta_path.insert(0, _NoScipy())
"""

SCRIPT = NO_SCIPY + """
import json
import bpy
import kinect_synth_addon

sys.path.insert(0, sys.argv[1])  # tests/: the panels' recording layout
from test_blender_panels import Layout, draw

out = {}
bpy.ops.wm.read_factory_settings(use_empty=True)
try:
    kinect_synth_addon.register()  # enabling the extension
    out["enabled"] = True
except Exception as e:
    out["enabled"] = f"{type(e).__name__}: {e}"
if out["enabled"] is True:
    from kinect_synth_addon.blender import panels, prefs

    out["panel"] = draw(panels.KSYNTH_PT_main, bpy.context).labels()
    layout = Layout()
    prefs.KSYNTH_AP_preferences.draw(type("Preferences", (), {"layout": layout})(), bpy.context)
    out["prefs"] = layout.labels()
    s = bpy.context.scene.kinect_synth
    s.source_path = sys.argv[2]
    for name in ("add_rig", "bake", "live_start", "build_database"):
        try:
            out[name] = f"{getattr(bpy.ops.ksynth, name)()}"
        except RuntimeError as e:  # an operator's ERROR report, as bpy.ops raises it without a window
            out[name] = str(e)
    kinect_synth_addon.unregister()
print("RESULT " + json.dumps(out))
"""


def test_the_message_names_the_cause_and_what_to_do():
    err = ImportError(LOADER_ERROR + "\nReferenced from: ...")
    mac = deps.scipy_problem_text(err, system="darwin", machine="arm64", mac_version="11.7.10")
    assert mac.startswith("Kinect Synth needs macOS 12 or later on Apple Silicon: this Mac runs macOS 11.7.10, "
                          "and scipy, which the add-on's engine needs, has no build for macOS 11"), mac
    assert mac.endswith("Update macOS to 12 or later, then enable the add-on again")
    assert "Symbol not found: _aligned_alloc" in mac and "Referenced from" not in mac  # its first line only
    for where in (("darwin", "arm64", "12.7"), ("darwin", "x86_64", "11.7"), ("linux", "x86_64", None),
                  ("win32", "AMD64", None)):
        other = deps.scipy_problem_text(err, *where)
        assert other.startswith("scipy cannot be imported (dlopen("), (where, other)
        assert "Install the zip made for this platform again (README, 'Install in Blender')" in other
    with pytest.raises(KinectSynthError) as ei:
        deps.Unavailable(err).from_rotvec  # a stand-in's use: the message (this machine's), as the UI shows errors
    assert str(ei.value) == deps.scipy_problem_text(err)
    assert deps.scipy_problem() is None  # here scipy imports
    deps.require_scipy()


def test_without_scipy_the_add_on_enables_and_says_why_on_bake_and_start(tmp_path):
    """scipy that cannot be imported (the bundled wheel on macOS 11, Apple Silicon) failed the add-on's enable
    with the loader's traceback, a line deep inside scipy.  It now enables; its panel and its preferences say
    why and what to do, and Bake, Start and Build Database report that one message instead of a traceback
    (Add Rig needs no scipy)."""
    take = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    env = dict(os.environ, HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT / "tests"), str(take)], capture_output=True,
                       text=True, env=env, cwd=tmp_path, timeout=300)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout + r.stderr
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["enabled"] is True, out
    message = deps.scipy_problem_text(ImportError(LOADER_ERROR))  # this machine's (Linux): reinstall the zip
    assert message.startswith("scipy cannot be imported (dlopen(")
    assert f"Kinect Synth: {message}" in r.stdout  # said once in the console at enable time
    for where in ("panel", "prefs"):  # the whole message, in lines a label can show
        assert "".join("".join(out[where]).split()) == "".join(message.split()), out[where]
        assert len(out[where]) > 3 and max(map(len, out[where])) <= 90, out[where]
    assert out["add_rig"] == "{'FINISHED'}"  # the sample rig needs no scipy: it is added
    for op in ("bake", "live_start", "build_database"):
        assert out[op].strip() == f"Error: {message}", (op, out[op])
    assert "Traceback" not in r.stderr, r.stderr


def test_without_scipy_the_installed_batch_says_why_before_any_work(tmp_path):
    """The installed extension's batch (README, "Batch": ``blender ... batch.run()``) imported the engine's
    scipy at its top, so without a scipy that loads it ended in the loader's ImportError traceback.  It now
    imports, says the one message as a batch error before any work, and exits 1 with nothing written."""
    take = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    out = tmp_path / "out.blend"
    script = NO_SCIPY + """
from kinect_synth_addon.blender import batch
sys.exit(batch.run(sys.argv[1:]))
"""
    env = dict(os.environ, HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", script, "--input", str(take), "--output", str(out)],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    log = r.stdout + r.stderr
    message = deps.scipy_problem_text(ImportError(LOADER_ERROR))
    assert r.returncode == 1, log
    assert f"batch_bake: error: {message}" in r.stdout, log
    assert "Traceback" not in log and not out.exists(), log
