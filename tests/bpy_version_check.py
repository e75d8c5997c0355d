"""What a Blender release must do with the add-on: run by tests/test_blender_versions.py in another
Python that holds that release's bpy module (``python bpy_version_check.py REPO DATA OUT_DIR``).

Registers the add-on, bakes a real CMU clip onto the sample rig with the panel's operator (clip mode:
the clip's own poses, so no database and no scipy solve is needed), saves, reopens, and checks that the
Action is the rig's, with every DOF's F-curve, grouped per bone, and the keys equal the clip's poses.
Also bakes through the live take's path (keys written while recording). Prints one JSON line.
"""

import json
import os
import sys
from pathlib import Path

repo, data, out = (Path(a) for a in sys.argv[1:4])
sys.path.insert(0, str(repo))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import kinect_synth_addon  # noqa: E402
from kinect_synth_addon.blender.bake import action_fcurves, bake_poses  # noqa: E402
from kinect_synth_addon.core.motion import load_motion  # noqa: E402
from kinect_synth_addon.core.rotations import quat_to_matrix, rotvec_to_matrix  # noqa: E402

report = {"version": bpy.app.version_string}
bpy.ops.wm.read_factory_settings(use_empty=True)
kinect_synth_addon.register()
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = 30, 1.0
bpy.ops.ksynth.add_rig()
s = scene.kinect_synth
clip = data / "mocap" / "cmu" / "asfamc" / "35_01.amc"
s.source_path, s.clip_mode, s.action_name = str(clip), "clip", "take"
report["bake"] = sorted(bpy.ops.ksynth.bake())
rig = s.target
motion = load_motion(clip).resampled(30.0)
bake_poses(rig, motion.root_pos[:10], motion.rotvecs[:10], "second", assign=False)  # a second Action beside it
path = out / f"bake_{bpy.app.version[0]}_{bpy.app.version[1]}.blend"
bpy.ops.wm.save_as_mainfile(filepath=str(path))
bpy.ops.wm.open_mainfile(filepath=str(path))
rig = next(o for o in bpy.data.objects if o.type == "ARMATURE")
action = rig.animation_data.action
curves = action_fcurves(action, rig)
report.update(action=action.name, curves=len(curves), fake_user=action.use_fake_user,
              actions=sorted(a.name for a in bpy.data.actions),
              groups=len({fc.group.name for fc in curves if fc.group is not None}),
              ungrouped=sum(fc.group is None for fc in curves))
by = {(fc.data_path, fc.array_index): fc for fc in curves}


def keys(fc):
    co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co.reshape(-1, 2)[:, 1]


from kinect_synth_addon.core.naming import JOINTS  # noqa: E402

q = np.stack([np.stack([keys(by[(f'pose.bones["{j}"].rotation_quaternion', i)]) for i in range(4)], -1)
              for j in JOINTS], 1)
B = np.array([np.array(rig.data.bones[j].matrix_local.to_3x3()) for j in JOINTS])
R = np.einsum("jab,tjbc,jdc->tjad", B, quat_to_matrix(q), B)
report["frames"] = int(len(q))
report["max_rotation_error"] = float(np.abs(R - rotvec_to_matrix(motion.rotvecs)).max())
print(json.dumps(report), flush=True)
os._exit(0)  # 4.2's bpy module can crash in its own teardown at exit, after all of the above
