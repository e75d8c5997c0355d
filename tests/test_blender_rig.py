"""The sample rig (kinect_synth_addon/blender/rig.py, scripts/make_sample_rig.py) with the bpy module."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinect_synth_addon.core.naming import JOINTS, PARENTS
from kinect_synth_addon.core.skeleton import default_skeleton

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def empty(bpy):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


def test_rig_topology_and_rest_pose(empty):
    bpy = empty
    from kinect_synth_addon.blender.rig import build_rig

    obj = build_rig(bpy.context)
    bones = obj.data.bones
    assert [b.name for b in bones] == list(JOINTS)
    for j, name in enumerate(JOINTS):
        parent = bones[name].parent
        assert (parent.name if parent else None) == (JOINTS[PARENTS[j]] if PARENTS[j] >= 0 else None)
    skel = default_skeleton()
    rest = skel.rest_positions()
    lift = obj["kinect_synth_root_height"]
    heads = np.array([bones[n].head_local for n in JOINTS])
    tails = np.array([bones[n].tail_local for n in JOINTS])
    # rest pose = the engine's rest skeleton, lifted so the lowest point is on the ground
    np.testing.assert_allclose(heads, rest + [0, 0, lift], atol=1e-5)
    ends = rest + skel.bone_vectors
    assert abs(min(rest[:, 2].min(), ends[:, 2].min()) + lift) < 1e-6
    nonzero = np.linalg.norm(skel.bone_vectors, axis=1) > 1e-4
    np.testing.assert_allclose((tails - heads)[nonzero], skel.bone_vectors[nonzero], atol=1e-5)
    assert np.linalg.norm(tails[0] - heads[0]) > 0.05  # the root got a real bone
    assert all(pb.rotation_mode == "QUATERNION" for pb in obj.pose.bones)


def test_body_shapes_follow_the_bones(empty):
    bpy = empty
    from kinect_synth_addon.blender.rig import build_rig

    obj = build_rig(bpy.context)
    body = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(body) == 1 and body[0].parent == obj
    body = body[0]
    assert sorted(g.name for g in body.vertex_groups) == sorted(JOINTS)
    assert body.modifiers[0].type == "ARMATURE" and body.modifiers[0].object == obj
    # raise the left arm: its shape's vertices move, the right arm's do not
    def verts():
        dg = bpy.context.evaluated_depsgraph_get()
        ev = body.evaluated_get(dg)
        return np.array([v.co for v in ev.to_mesh().vertices])

    before = verts()
    obj.pose.bones["lhumerus"].rotation_quaternion = (0.7071, 0.7071, 0, 0)  # about the bone's X: a swing, not a twist
    bpy.context.view_layer.update()
    after = verts()
    moved = np.linalg.norm(after - before, axis=1) > 1e-4
    g = {grp.name: grp.index for grp in body.vertex_groups}
    in_group = lambda name: np.array([any(e.group == g[name] for e in v.groups) for v in body.data.vertices])  # noqa: E731
    assert moved[in_group("lradius")].all() and moved[in_group("lhumerus")].any()
    assert not moved[in_group("rradius")].any() and not moved[in_group("root")].any()


def test_add_rig_operator_is_undoable_and_targets(empty):
    bpy = empty
    import kinect_synth_addon

    kinect_synth_addon.register()
    try:
        assert bpy.ops.ksynth.add_rig() == {"FINISHED"}
        s = bpy.context.scene.kinect_synth
        assert s.target is not None and s.target.type == "ARMATURE" and len(s.target.data.bones) == 29
        assert "UNDO" in bpy.types.KSYNTH_OT_add_rig.bl_options
    finally:
        kinect_synth_addon.unregister()


def test_make_sample_rig_script(tmp_path):
    out = tmp_path / "rig.blend"
    env = dict(os.environ, HOME=str(tmp_path))
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_sample_rig.py"), "--output", str(out)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert out.is_file() and "29 bones" in r.stdout
    check = tmp_path / "check.py"
    check.write_text(
        "import bpy, sys\n"
        f"bpy.ops.wm.open_mainfile(filepath={str(out)!r})\n"
        "arms = [o for o in bpy.data.objects if o.type == 'ARMATURE']\n"
        "print('ARMS', len(arms), len(arms[0].data.bones), sum(o.type == 'MESH' for o in bpy.data.objects))\n")
    r = subprocess.run([sys.executable, str(check)], capture_output=True, text=True, env=env, timeout=120)
    assert "ARMS 1 29 1" in r.stdout, r.stdout + r.stderr
