"""The add-on on the other Blender releases the manifest claims (4.2 - 5.0): 4.2 LTS keeps F-curves on
the Action, 4.4-4.5 have slotted Actions whose channelbags make F-curves without a group argument, 5.0
(every other Blender test) takes one.  Each release's bpy module runs tests/bpy_version_check.py in its
own venv (scripts/setup_bpy_versions.sh; scripts/test.sh sets KINECT_SYNTH_BPY_PYTHONS)."""

import json
import os
import subprocess
from pathlib import Path

import pytest

from conftest import require_data

ROOT = Path(__file__).resolve().parents[1]


def _pythons():
    found = [p for p in os.environ.get("KINECT_SYNTH_BPY_PYTHONS", "").split(":") if p]
    if not found:
        if os.environ.get("CI"):
            pytest.fail("no other Blender release to test: KINECT_SYNTH_BPY_PYTHONS is empty "
                        "(scripts/test.sh sets it from scripts/setup_bpy_versions.sh)")
        pytest.skip("KINECT_SYNTH_BPY_PYTHONS not set (scripts/setup_bpy_versions.sh)")
    return found


def test_bake_save_and_reopen_on_every_claimed_release(tmp_path):
    data = require_data()
    seen = set()
    for py in _pythons():
        env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user" / Path(py).parent.parent.name))
        r = subprocess.run([py, str(ROOT / "tests" / "bpy_version_check.py"), str(ROOT), str(data), str(tmp_path)],
                           capture_output=True, text=True, env=env, timeout=600)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        assert r.returncode == 0 and lines, f"{py}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
        rep = json.loads(lines[-1])
        v = rep["version"]
        assert rep["bake"] == ["FINISHED"], v
        assert rep["action"] == "take" and rep["fake_user"] and rep["actions"] == ["second", "take"], rep
        assert rep["curves"] == 119 and rep["groups"] == 29 and rep["ungrouped"] == 0, rep
        assert rep["frames"] > 60 and rep["max_rotation_error"] < 1e-4, rep
        seen.add(tuple(int(x) for x in v.split()[0].split(".")[:2]))
    # what the manifest claims, besides 5.0: the Action API before slots, and slots without group_name
    assert any(s < (4, 4) for s in seen) and any((4, 4) <= s < (5, 0) for s in seen), seen
