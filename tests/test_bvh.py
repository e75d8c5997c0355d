"""BVH parsing and mapping onto the 87-DOF rig (kinect_synth_addon/core/bvh.py), on CMU's real BVH files.

FK is checked against an independent reference: Blender's own BVH importer (the bpy module),
run in a subprocess on the same file.
"""

import json
import os
import subprocess
import sys
import textwrap
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinect_synth_addon.core.bvh import UNIT_SCALES, guess_unit, joint_rotations, load_bvh, parse_bvh
from kinect_synth_addon.core.errors import MotionFileError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import CMU_BVH_TO_ASF, JOINT_INDEX, JOINTS
from kinect_synth_addon.core.rotations import Y_UP_TO_Z_UP
from kinect_synth_addon.core.skeleton import default_skeleton
from tests.conftest import require_data

CMU = 0.0254 / 0.45  # metres per CMU length unit
BVH_NAME = {v: k for k, v in CMU_BVH_TO_ASF.items()}  # engine joint -> CMU BVH joint


@pytest.fixture(scope="module")
def walk_path():
    return require_data("mocap", "cmu", "bvh", "02_01.bvh")


@pytest.fixture(scope="module")
def walk(walk_path):
    return load_bvh(walk_path)


def header_frames(path):
    for line in Path(path).read_text(encoding="latin-1").splitlines():
        if line.strip().lower().startswith("frames:"):
            return int(line.split(":")[1])
    raise AssertionError("no Frames: line")


def write_bvh(bvh, path, orders=None, scale=1.0, newline="\n", indent="\t"):
    """Serialise a parsed Bvh, optionally with other rotation channel orders per joint (the same
    rotations, re-expressed with scipy) and lengths multiplied by ``scale``."""
    orders = orders or {}
    cols = []  # per joint: the new columns (T, k)
    channels = []
    for j in bvh.joints:
        pos = [c for c in j.channels if c.endswith("position")]
        rot = [c for c in j.channels if c.endswith("rotation")]
        block = [bvh.values[:, j.channel_start + j.channels.index(c)] * scale for c in pos]
        names = list(pos)
        if rot:
            order = orders.get(j.name, "".join(c[0].upper() for c in rot))
            R = joint_rotations(bvh, j)
            ang = Rotation.from_matrix(R).as_euler(order, degrees=True)  # intrinsic: R = R_a0 R_a1 R_a2
            block += [ang[:, k] for k in range(3)]
            names += [f"{a.lower()}rotation" for a in order]
        cols.append(np.stack(block, axis=1) if block else np.zeros((len(bvh.values), 0)))
        channels.append(names)
    out = ["HIERARCHY"]

    def emit(i, depth):
        j = bvh.joints[i]
        pad = indent * depth
        out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(pad + "{")
        out.append(pad + indent + "OFFSET " + " ".join(f"{v * scale:.9f}" for v in j.offset))
        if channels[i]:
            chan = " ".join(c[0].upper() + c[1:] for c in channels[i])
            out.append(f"{pad}{indent}CHANNELS {len(channels[i])} {chan}")
        for c in j.children:
            emit(c, depth + 1)
        if j.end_site is not None:
            out.extend([pad + indent + "End Site", pad + indent + "{",
                    pad + indent * 2 + "OFFSET " + " ".join(f"{v * scale:.9f}" for v in j.end_site),
                    pad + indent + "}"])
        out.append(pad + "}")

    emit(0, 0)
    values = np.concatenate(cols, axis=1)
    out += ["MOTION", f"Frames: {len(values)}", f"Frame Time: {bvh.frame_time:.9f}"]
    out += [" ".join(f"{v:.10f}" for v in row) for row in values]
    Path(path).write_bytes((newline.join(out) + newline).encode("latin-1"))
    return path


# --- the real files -------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["02_01", "05_06"])
def test_cmu_bvh_files_load(name):
    path = require_data("mocap", "cmu", "bvh", f"{name}.bvh")
    m = load_motion(path)
    assert len(m) == header_frames(path) > 100
    assert m.fps == pytest.approx(120.0, abs=0.01)
    assert m.meta["units"] == "cmu"
    assert 1.4 < m.skeleton.height() < 2.0
    P = m.positions()
    assert P.shape == (len(m), 29, 3) and np.all(np.isfinite(P))
    # standing on a floor: the toes come within a few cm of the lowest point of the clip
    assert P[:, [JOINT_INDEX["ltoes"], JOINT_INDEX["rtoes"]], 2].min() < P[:, :, 2].min() + 0.05
    # rest pose faces -Y with the left side at +X (skeleton convention)
    rest = m.skeleton.rest_positions()
    assert rest[JOINT_INDEX["lfemur"], 0] > 0.05 > -0.05 > rest[JOINT_INDEX["rfemur"], 0]
    assert rest[JOINT_INDEX["lhumerus"], 0] > 0.1 and rest[JOINT_INDEX["rhumerus"], 0] < -0.1
    assert m.skeleton.bone_vectors[JOINT_INDEX["ltoes"], 1] < -0.03  # toes point forward (-Y)


def test_bvh_offsets_are_the_files_in_metres_z_up(walk_path, walk):
    bvh = parse_bvh(walk_path)
    off = {j.name: j.offset for j in bvh.joints}
    A = Y_UP_TO_Z_UP
    sk = walk.skeleton
    for joint in ("ltibia", "lfoot", "ltoes", "rtibia", "upperback", "thorax", "head", "lradius", "rwrist"):
        np.testing.assert_allclose(sk.offsets[JOINT_INDEX[joint]], A @ off[BVH_NAME[joint]] * CMU, atol=1e-12)
    # (x, y, z) -> (x, -z, y)
    np.testing.assert_allclose(sk.offsets[JOINT_INDEX["ltoes"]],
                               np.array([1, -1, 1]) * off["LeftToeBase"][[0, 2, 1]] * CMU, atol=1e-12)
    # the folded hip joints keep the femur's distance from the root
    for side, hip, leg in (("l", "LHipJoint", "LeftUpLeg"), ("r", "RHipJoint", "RightUpLeg")):
        want = np.linalg.norm(off[hip] + off[leg]) * CMU
        assert np.linalg.norm(sk.offsets[JOINT_INDEX[side + "femur"]]) == pytest.approx(want, rel=1e-9)
    # cgspeed's End Sites are all zero: leaf bones (the head's top, toes, fingers) are the
    # reference skeleton's, scaled to the subject, so that the middle of the head is on the head
    head = bvh.joints[bvh.index("Head")]
    assert np.all(head.end_site == 0)
    assert set(sk.meta["filled_bones"]) == {"head", "ltoes", "rtoes", "lfingers", "rfingers", "lthumb", "rthumb"}
    ref = default_skeleton()
    h = JOINT_INDEX["head"]
    assert 0.07 < np.linalg.norm(sk.bone_vectors[h]) < 0.13 and sk.bone_vectors[h][2] > 0.07
    np.testing.assert_allclose(sk.bone_vectors[h] / np.linalg.norm(sk.bone_vectors[h]),
                               ref.bone_vectors[h] / np.linalg.norm(ref.bone_vectors[h]), atol=1e-12)
    # a non-leaf bone ends at its child joint
    np.testing.assert_allclose(sk.bone_vectors[JOINT_INDEX["ltibia"]], sk.offsets[JOINT_INDEX["lfoot"]], atol=1e-15)
    # root translation: the Hips position channels in metres, z up
    hips = bvh.joints[0]
    pos = bvh.values[:, [hips.channels.index(c) for c in ("xposition", "yposition", "zposition")]]
    np.testing.assert_allclose(walk.root_pos, (pos + hips.offset) @ A.T * CMU, atol=1e-12)


def test_bvh_keeps_its_own_bone_lengths(walk):
    # the file's subject, not the reference skeleton (CMU 35) the engine falls back to
    a = walk.skeleton
    ref = default_skeleton()
    la, lr = np.linalg.norm(a.offsets, axis=1), np.linalg.norm(ref.offsets, axis=1)
    differ = {n for j, n in enumerate(JOINTS) if abs(la[j] - lr[j]) > 5e-3}
    assert {"ltibia", "lfoot", "rtibia", "rfoot", "lclavicle"} <= differ


# --- FK against Blender's BVH importer ----------------------------------------------------------

BLENDER_SCRIPT = textwrap.dedent("""
    import json, sys
    import bpy
    path, out, scale, frames = sys.argv[1], sys.argv[2], float(sys.argv[3]), json.loads(sys.argv[4])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # Blender's own conversion: file forward -Z, up Y -> Blender's Z up
    bpy.ops.import_anim.bvh(filepath=path, axis_forward="-Z", axis_up="Y", global_scale=scale,
                            frame_start=1, use_fps_scale=False, update_scene_duration=True,
                            rotate_mode="NATIVE")
    arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    heads = []
    for f in frames:
        bpy.context.scene.frame_set(f + 1)
        ev = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
        heads.append({pb.name: list(ev.matrix_world @ pb.head) for pb in ev.pose.bones})
    json.dump(heads, open(out, "w"))
""")


@pytest.fixture(scope="module")
def blender_heads(walk_path, tmp_path_factory):
    if find_spec("bpy") is None:
        if os.environ.get("CI"):
            pytest.fail("the bpy module is required (pip install bpy==5.0.1)")
        pytest.skip("the bpy module is not installed")
    tmp = tmp_path_factory.mktemp("bpy_bvh")
    frames = np.linspace(0, header_frames(walk_path) - 1, 36).round().astype(int).tolist()
    out = tmp / "heads.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "user"))
    r = subprocess.run([sys.executable, "-c", BLENDER_SCRIPT, str(walk_path), str(out), repr(CMU),
                        json.dumps(frames)], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return frames, json.loads(out.read_text())


def test_fk_matches_blenders_bvh_importer(walk_path, walk, blender_heads):
    frames, heads = blender_heads
    P, G = walk.skeleton.fk(walk.root_pos[frames], walk.rotvecs[frames], return_rotations=True)
    ref = np.array([[h[BVH_NAME[n]] for n in JOINTS] for h in heads])  # (F, 29, 3)
    legs = [JOINT_INDEX[n] for n in JOINTS if n[1:] in ("femur", "tibia", "foot", "toes")]
    body = [j for j in range(29) if j not in legs]
    err = np.linalg.norm(P - ref, axis=2)
    # everything above the hips: the same positions to float32 precision
    assert err[:, body].max() < 1e-3, err[:, body].max()
    # the legs: every bone has the same direction and length (the joint rotations agree)
    for side in "lr":
        chain = [JOINT_INDEX[side + s] for s in ("femur", "tibia", "foot", "toes")]
        ours = np.diff(P[:, chain], axis=1)
        theirs = np.diff(ref[:, chain], axis=1)
        assert np.abs(ours - theirs).max() < 1e-3
    # ...but cgspeed's BVH animate the fixed hip joints (LHipJoint/RHipJoint) by up to ~13
    # degrees, which moves the femur heads: a non-rigid pelvis the 87-DOF rig cannot hold.  The
    # whole leg discrepancy is that motion: put the femur heads where the file's hip rotations
    # put them and the legs agree to float32 precision too.
    bvh = parse_bvh(walk_path)
    A = Y_UP_TO_Z_UP
    exact = P.copy()
    for side, hip, leg in (("l", "LHipJoint", "LeftUpLeg"), ("r", "RHipJoint", "RightUpLeg")):
        h, u = bvh.joints[bvh.index(hip)], bvh.joints[bvh.index(leg)]
        Rh = A @ joint_rotations(bvh, h)[frames] @ A.T
        head = P[:, 0] + np.einsum("fab,fb->fa", G[:, 0], A @ h.offset * CMU + Rh @ (A @ u.offset * CMU))
        shift = head - P[:, JOINT_INDEX[side + "femur"]]
        for s in ("femur", "tibia", "foot", "toes"):
            exact[:, JOINT_INDEX[side + s]] += shift
    assert np.linalg.norm(exact - ref, axis=2).max() < 1e-3
    # the rig's fixed hip (the file's mean hip rotation) stays within 1.5 cm of the animated one
    assert err[:, legs].max() < 0.02, err[:, legs].max()
    assert np.median(err[:, legs]) < 0.012


# --- real-world variation --------------------------------------------------------------------

def _variants(text):
    yield "crlf", text.replace("\n", "\r\n").encode("latin-1")
    yield "tabs", "\n".join("\t".join(l.split(" ")) for l in text.splitlines()).encode("latin-1")
    yield "spaces", "\n".join("  " + l.replace("\t", "    ") + "   " for l in text.splitlines()).encode("latin-1")
    yield "blank_lines", "\n\n".join(text.splitlines()).encode("latin-1") + b"\n\n\n"
    yield "bom", b"\xef\xbb\xbf" + text.encode("latin-1")
    yield "braces_on_name_line", text.replace("\n\t{", " {").replace("\n{", " {").encode("latin-1")


@pytest.mark.parametrize("variant", [v for v, _ in _variants("x")])
def test_layout_variants_load_identically(walk_path, walk, tmp_path, variant):
    data = dict(_variants(walk_path.read_text(encoding="latin-1")))[variant]
    p = tmp_path / "02_01.bvh"
    p.write_bytes(data)
    m = load_bvh(p)
    assert len(m) == len(walk)
    np.testing.assert_array_equal(m.root_pos, walk.root_pos)
    np.testing.assert_array_equal(m.rotvecs, walk.rotvecs)
    np.testing.assert_array_equal(m.skeleton.offsets, walk.skeleton.offsets)


def test_other_rotation_channel_orders_give_the_same_motion(walk_path, walk, tmp_path):
    bvh = parse_bvh(walk_path)
    # every joint's rotation re-expressed as X Y Z channels, some joints in other orders
    orders = {j.name: "XYZ" for j in bvh.joints}
    orders.update({"LeftArm": "YXZ", "RightUpLeg": "YZX", "Spine": "ZXY"})
    p = write_bvh(bvh, tmp_path / "xyz.bvh", orders)
    assert "CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation" in p.read_text()
    assert parse_bvh(p).joints[bvh.index("LeftArm")].channels == ("yrotation", "xrotation", "zrotation")
    m = load_bvh(p)
    np.testing.assert_allclose(m.positions(), walk.positions(), atol=1e-7)
    # the same rotations, whatever the Euler values in the file
    d = Rotation.from_rotvec(m.rotvecs.reshape(-1, 3)).inv() * Rotation.from_rotvec(walk.rotvecs.reshape(-1, 3))
    assert np.degrees(d.magnitude()).max() < 1e-6
    # and the values really are different numbers
    assert not np.allclose(parse_bvh(p).values[:, 3:6], bvh.values[:, 3:6])


@pytest.mark.parametrize("unit", ["cm", "m", "mm", "inch"])
def test_length_units_are_guessed(walk_path, walk, tmp_path, unit):
    bvh = parse_bvh(walk_path)
    p = write_bvh(bvh, tmp_path / f"02_01_{unit}.bvh", scale=CMU / UNIT_SCALES[unit])
    m = load_bvh(p)
    assert m.meta["units"] == unit
    np.testing.assert_allclose(m.positions(), walk.positions(), atol=1e-7)
    np.testing.assert_allclose(m.skeleton.offsets, walk.skeleton.offsets, atol=1e-9)
    # an explicit unit overrides the guess
    m2 = load_bvh(p, units="cmu")
    np.testing.assert_allclose(m2.root_pos, walk.root_pos * UNIT_SCALES["cmu"] / UNIT_SCALES[unit], rtol=1e-7)


def test_guess_unit_by_rest_height():
    assert [guess_unit(h) for h in (1.7, 30.1, 67.0, 170.0, 1700.0)] == ["m", "cmu", "inch", "cm", "mm"]


def test_unknown_units_argument(walk_path):
    with pytest.raises(MotionFileError, match="unknown units 'furlong'"):
        load_bvh(walk_path, units="furlong")


def test_other_frame_rate(walk_path, tmp_path):
    bvh = parse_bvh(walk_path)
    bvh.frame_time = 1 / 60
    m = load_bvh(write_bvh(bvh, tmp_path / "60.bvh"))
    assert m.fps == pytest.approx(60.0, abs=1e-4)


def test_non_cmu_skeleton_is_refused_clearly():
    path = next(iter(sorted(require_data("mocap", "bandai").rglob("*.bvh"))), None)
    if path is None:
        pytest.skip("no Bandai BVH file")
    bvh = parse_bvh(path)  # parses fine: it is a valid BVH
    assert len(bvh.joints) > 10
    with pytest.raises(MotionFileError) as e:
        load_bvh(path)
    assert e.value.path == str(path) and "not the CMU skeleton topology" in e.value.problem


# --- bad input ------------------------------------------------------------------------------

def _lines(path):
    return path.read_text(encoding="latin-1").splitlines()


def _motion_index(lines):
    return lines.index("MOTION")


def _bad_cases(lines):
    """(name, text, expected 1-based line, problem words, frames kept)"""
    mi = _motion_index(lines)
    first = mi + 3  # index of the first frame line

    def frame_line(k, new):
        out = list(lines)
        out[first + k] = new
        return "\n".join(out) + "\n"

    vals = lines[first + 7].split()
    yield "fewer_frames", "\n".join(lines[:first + 100]) + "\n", first + 100, "truncated: header says", 100
    yield "cut_mid_frame", "\n".join(lines[:first + 100]) + "\n" + lines[first + 100][:40], first + 101, \
        "truncated in frame 101", 100
    yield "cut_mid_hierarchy", "\n".join(lines[:60]), 60, "unexpected end of hierarchy", None
    yield "missing_value", frame_line(7, " ".join(vals[:-1])), first + 8, "frame 8 has 95 values", 7
    yield "extra_value", frame_line(7, " ".join(vals + ["1.0"])), first + 8, "frame 8 has 97 values", 7
    yield "non_numeric", frame_line(7, " ".join(vals[:10] + ["1.2.3"] + vals[11:])), first + 8, \
        "non-numeric value '1.2.3' in frame 8", 7
    yield "nan_value", frame_line(7, " ".join(vals[:10] + ["nan"] + vals[11:])), first + 8, "non-finite", 7
    yield "absurd_value", frame_line(7, " ".join(vals[:1] + ["1e30"] + vals[2:])), first + 8, \
        "value 1e30 in frame 8 is beyond any body or angle", 7
    yield "missing_motion", "\n".join(lines[:mi]) + "\n", mi, "no MOTION section", None
    yield "frames_not_a_number", "\n".join(lines[:mi + 1] + ["Frames: many"] + lines[mi + 2:]), mi + 2, \
        "bad number", None
    yield "zero_frames", "\n".join(lines[:mi + 1] + ["Frames: 0"] + lines[mi + 2:]), mi + 2, "at least 1", None
    yield "negative_frames", "\n".join(lines[:mi + 1] + ["Frames: -3"] + lines[mi + 2:]), mi + 2, "at least 1", None
    yield "zero_frame_time", "\n".join(lines[:mi + 2] + ["Frame Time: 0"] + lines[mi + 3:]), mi + 3, \
        "frame time must be a positive number", None
    yield "nan_frame_time", "\n".join(lines[:mi + 2] + ["Frame Time: nan"] + lines[mi + 3:]), mi + 3, \
        "frame time must be a positive number", None
    yield "absurd_frame_time", "\n".join(lines[:mi + 2] + ["Frame Time: 1e300"] + lines[mi + 3:]), mi + 3, \
        "frame time 1e300 s is not a frame rate between 0.1 and 10000 fps", None
    yield "no_frame_time", "\n".join(lines[:mi + 2]), mi + 2, "lacks 'Frames:' or 'Frame Time:'", None
    k = next(i for i, l in enumerate(lines) if "CHANNELS 3" in l)
    yield "fractional_channel_count", "\n".join(lines[:k] + [lines[k].replace("CHANNELS 3", "CHANNELS 2.5")]
                                                + lines[k + 1:]), k + 1, "whole number", None
    yield "unknown_channel", "\n".join(lines[:k] + [lines[k].replace("Yrotation", "Wrotation")] + lines[k + 1:]), \
        k + 1, "unknown channel 'Wrotation'", None
    k = next(i for i, l in enumerate(lines) if "OFFSET" in l and i > 5)
    yield "non_numeric_offset", "\n".join(lines[:k] + [lines[k].replace("OFFSET ", "OFFSET x")] + lines[k + 1:]), \
        k + 1, "non-numeric OFFSET value", None
    yield "absurd_offset", "\n".join(lines[:k] + [lines[k].replace("OFFSET ", "OFFSET 1e30 ", 1).rsplit(" ", 1)[0]]
                                      + lines[k + 1:]), k + 1, "OFFSET value 1e30 is beyond any body", None
    k = next(i for i, l in enumerate(lines) if "JOINT LeftLeg" in l)
    yield "duplicate_joint", "\n".join(lines[:k] + [l.replace("LeftLeg", "LeftUpLeg")
                                                    for l in lines[k:k + 1]] + lines[k + 1:]), k + 1, \
        "duplicate joint name 'LeftUpLeg'", None
    yield "second_root", "\n".join(lines[:mi] + ["ROOT Extra", "{", "OFFSET 0 0 0", "}"] + lines[mi:]), mi + 1, \
        "after the root joint", None
    yield "empty", "", 1, "not a BVH file", None
    yield "text_garbage", "Lorem ipsum dolor sit amet\n" * 20, 1, "not a BVH file", None
    yield "no_root", "HIERARCHY\nJOINT Hips\n{\n}\nMOTION\n", 2, "expected 'ROOT'", None


CASE_NAMES = ["fewer_frames", "cut_mid_frame", "cut_mid_hierarchy", "missing_value", "extra_value", "non_numeric",
              "nan_value", "missing_motion", "frames_not_a_number", "zero_frames", "negative_frames",
              "zero_frame_time", "nan_frame_time", "absurd_frame_time", "absurd_value", "absurd_offset",
              "no_frame_time", "fractional_channel_count", "unknown_channel", "non_numeric_offset", "duplicate_joint", "second_root", "empty", "text_garbage", "no_root"]


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_bvh_raises_motion_file_error_with_file_line_problem(walk_path, walk, tmp_path, case):
    cases = {c[0]: c[1:] for c in _bad_cases(_lines(walk_path))}
    assert set(cases) == set(CASE_NAMES)
    text, line, words, kept = cases[case]
    p = tmp_path / f"{case}.bvh"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(MotionFileError) as info:
        load_bvh(p)
    e = info.value
    assert e.path == str(p)
    assert e.line == line, str(e)
    assert words in e.problem, str(e)
    assert str(e).startswith(f"{p}:{line}: ")
    # the frames before a fault in the frame data are kept on the error
    if kept is None:
        assert getattr(e, "partial", None) is None
    else:
        assert len(e.partial) == kept
        np.testing.assert_array_equal(e.partial.rotvecs, walk.rotvecs[:kept])
        # the same skeleton (the fixed hips are the mean over the frames read, so may turn a little)
        hips = [JOINT_INDEX["lfemur"], JOINT_INDEX["rfemur"]]
        others = [j for j in range(29) if j not in hips]
        np.testing.assert_array_equal(e.partial.skeleton.offsets[others], walk.skeleton.offsets[others])
        np.testing.assert_allclose(np.linalg.norm(e.partial.skeleton.offsets[hips], axis=1),
                                   np.linalg.norm(walk.skeleton.offsets[hips], axis=1), rtol=1e-9)


def test_a_frames_count_below_the_lines_there_are_reads_them_all(walk_path, walk, tmp_path):
    """'Frames:' says fewer frames than the file's motion lines: each line is a frame (as Blender's own
    importer reads it), none dropped."""
    text = walk_path.read_text(encoding="latin-1").replace(f"Frames: {header_frames(walk_path)}", "Frames: 100")
    p = tmp_path / "count.bvh"
    p.write_text(text, encoding="latin-1")
    m = load_bvh(p)
    assert len(m) == len(walk) > 100
    np.testing.assert_array_equal(m.rotvecs, walk.rotvecs)


def test_binary_and_missing_files(tmp_path):
    p = tmp_path / "garbage.bvh"
    p.write_bytes(bytes(np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8)))
    with pytest.raises(MotionFileError, match="binary data") as e:
        load_bvh(p)
    assert e.value.path == str(p) and e.value.line is not None
    p.write_bytes(b"HIERARCHY\nROOT Hips\n{\x00\x01\x02")
    with pytest.raises(MotionFileError, match=r"garbage\.bvh:3: binary data"):
        load_bvh(p)
    with pytest.raises(MotionFileError, match="cannot read"):
        load_bvh(tmp_path / "missing.bvh")
    with pytest.raises(MotionFileError, match="cannot read"):
        load_bvh(tmp_path)  # a folder


def test_random_truncations_and_corruptions_never_escape_raw_errors(walk_path, tmp_path):
    data = walk_path.read_bytes()
    rng = np.random.default_rng(20240601)
    outcomes = {"loaded": 0, "error": 0}
    p = tmp_path / "fuzz.bvh"
    cuts = rng.integers(1, len(data), 30)
    for cut in cuts:
        p.write_bytes(data[:cut])
        try:
            load_bvh(p)
            outcomes["loaded"] += 1
        except MotionFileError as e:
            assert e.path == str(p) and e.line is not None and e.line >= 1
            outcomes["error"] += 1
    # corruptions: a few bytes replaced by random printable characters
    for _ in range(30):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), 3):
            b[pos] = int(rng.choice(list(b"{}-.eE+0 \n\tx")))
        p.write_bytes(bytes(b))
        try:
            m = load_bvh(p)
            assert np.all(np.isfinite(m.positions()))
            outcomes["loaded"] += 1
        except MotionFileError as e:
            assert e.path == str(p)
            outcomes["error"] += 1
    assert outcomes["error"] >= 25  # nearly every truncation is one


def test_full_file_cut_only_after_its_last_frame_still_loads(walk_path, walk, tmp_path):
    text = walk_path.read_text(encoding="latin-1").rstrip("\r\n")
    p = tmp_path / "no_final_newline.bvh"
    p.write_text(text, encoding="latin-1")
    assert len(load_bvh(p)) == len(walk)
    p.write_text(text + "\n0 0 0\n", encoding="latin-1")  # junk after the frames the header counts
    assert len(load_bvh(p)) == len(walk)
