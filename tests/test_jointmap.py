"""Joint maps: Bandai, Daz, Mixamo and Rokoko skeletons onto the 87-DOF rig, on real files."""

import json
import re

import numpy as np
import pytest

import map_files
from conftest import require_data
from map_files import preset_json, preset_with, set_field
from kinect_synth_addon.core.bvh import UNIT_SCALES, load_bvh, parse_bvh
from kinect_synth_addon.core.errors import KinectSynthError, MotionFileError
from kinect_synth_addon.core.jointmap import (JointMap, JointMapError, axes_rotation, detect_joint_map, load_joint_map, map_bvh,
                                              preset_names, source_globals, source_positions, suggest_rest)
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import CMU_BVH_TO_ASF, JOINT_INDEX, JOINTS
from kinect_synth_addon.core.rotations import Y_UP_TO_Z_UP, rotvec_to_matrix

BANDAI1 = ("mocap", "bandai", "dataset-1", "data")
BANDAI2 = ("mocap", "bandai", "dataset-2", "data")
DAZ = ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh")
CMU_BVH = ("mocap", "cmu", "bvh", "02_01.bvh")


def bandai_files(n_per_set=4):
    out = []
    for parts in (BANDAI1, BANDAI2):
        files = sorted(require_data(*parts).glob("*.bvh"))
        step = max(1, len(files) // n_per_set)
        out += files[::step][:n_per_set]
    return out


def exact_position_error(path, preset):
    bvh = parse_bvh(path)
    jm = load_joint_map(preset)
    m = map_bvh(bvh, jm)
    P = m.positions()
    Ps, idx = source_positions(bvh, jm)
    return m, max(float(np.abs(P[:, JOINT_INDEX[j]] - Ps[:, i]).max()) for j, i in idx.items())


def test_presets_are_data_files():
    assert {"bandai", "cmu_daz", "mixamo", "rokoko"} <= set(preset_names("source"))
    for name in preset_names("source"):
        jm = load_joint_map(name)
        assert jm.joints["root"]
        # a preset round-trips through its dict form
        again = JointMap.from_dict(json.loads(json.dumps(jm.to_dict())))
        assert again.joints == jm.joints
        for s, R in jm.rest.items():
            np.testing.assert_allclose(again.rest[s], R)


def test_bandai_clips_map_exactly_and_stand_upright():
    for path in bandai_files():
        bvh = parse_bvh(path)
        jm, cover = detect_joint_map([j.name for j in bvh.joints])
        assert jm.name == "bandai" and cover == 1.0
        m, err = exact_position_error(path, jm)
        assert err < 1e-6, (path.name, err)  # every mapped joint exactly where the source had it
        assert abs(m.fps - 30.0) < 1e-3
        assert m.meta["origin"] == "bandai"
        P = m.positions()
        head, toes = P[:, JOINT_INDEX["head"]], P[:, [JOINT_INDEX["ltoes"], JOINT_INDEX["rtoes"]]]
        assert np.all(head[:, 2] > 1.0), path.name  # Z up, metres
        assert -0.05 < toes[..., 2].min() < 0.15, path.name  # on the floor
        # left is +X in the body frame: the left hip sits on the root's left
        R0 = rotvec_to_matrix(m.rotvecs[:, 0])
        lat = np.einsum("tba,tb->ta", R0, P[:, JOINT_INDEX["lfemur"]] - P[:, JOINT_INDEX["rfemur"]])
        assert np.all(lat[:, 0] > 0.05), path.name


def test_bandai_walk_goes_forward():
    path = require_data(*BANDAI1, "dataset-1_walk_normal_001.bvh")
    m = load_motion(path)
    d = m.root_pos[-1] - m.root_pos[0]
    assert d[1] < -1.0 and abs(d[0]) < 0.5 * abs(d[1])  # the engine's rest pose faces -Y
    # the body faces where it walks: the root's forward axis
    fwd = rotvec_to_matrix(m.rotvecs[:, 0]) @ np.array([0.0, -1.0, 0.0])
    assert np.mean(fwd[:, 1]) < -0.9


def test_bandai_rest_axes_found_from_a_standing_frame():
    path = require_data(*BANDAI2, "dataset-2_walk_normal_001.bvh")
    bvh = parse_bvh(path)
    jm = load_joint_map("bandai")
    guess_map = JointMap(jm.name, dict(jm.joints), jm.up, jm.forward, jm.units)  # no rest axes
    rest, worst = suggest_rest(bvh, guess_map, frame=0)
    assert worst < 35
    for name, axes in rest.items():
        np.testing.assert_allclose(axes_rotation(axes), jm.rest[name], err_msg=name)
    # the map as a file, as the README's recipe has it (and as load_motion takes it)
    assert jm.path.endswith("bandai.json")
    assert suggest_rest(bvh, jm.path, frame=0)[0].keys() == suggest_rest(bvh, jm, frame=0)[0].keys()


def test_daz_clips_map_exactly():
    files = sorted(require_data(*DAZ).glob("*.bvh"))
    assert len(files) == 4
    for path in files:
        m = load_motion(path)
        assert m.meta["joint_map"] == "cmu_daz"
        _, err = exact_position_error(path, "cmu_daz")
        assert err < 1e-6
        assert abs(m.fps - 120.0) < 1e-3
        P = m.positions()
        assert 1.2 < m.skeleton.height() < 2.1
        assert -0.05 < P[:, [JOINT_INDEX["lfoot"], JOINT_INDEX["rfoot"]], 2].min() < 0.2


def test_rest_alignment_makes_rotations_comparable_across_libraries():
    """Aligned to the CMU rest, a walk's mean knee flexion and hip adduction agree across skeletons."""
    clips = {
        "cmu": require_data(*CMU_BVH),
        "bandai": require_data(*BANDAI2, "dataset-2_walk_normal_001.bvh"),
        "daz": require_data(*DAZ, "14_19.bvh"),
    }
    mean = {}
    for k, p in clips.items():
        R = rotvec_to_matrix(load_motion(p).rotvecs)
        M = {}
        for j in ("lfemur", "rfemur"):
            u, _, vt = np.linalg.svd(R[:, JOINT_INDEX[j]].mean(0))
            M[j] = u @ vt
        mean[k] = M
    for k in ("bandai", "daz"):
        for j in ("lfemur", "rfemur"):
            ang = np.degrees(np.arccos(np.clip((np.trace(mean[k][j].T @ mean["cmu"][j]) - 1) / 2, -1, 1)))
            assert ang < 25, (k, j, ang)


def _renamed_cmu(tmp_path, mapping, prefix=""):
    """The real CMU 02_01 BVH with its joints renamed (another library's naming, same motion)."""
    src = require_data(*CMU_BVH)
    text = src.read_text(encoding="latin-1")

    def sub(mo):
        name = mo.group(2)
        return f"{mo.group(1)}{prefix}{mapping.get(name, name)}"

    out = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", sub, text, flags=re.M)
    p = tmp_path / "renamed.bvh"
    p.write_text(out, encoding="latin-1")
    return src, p


MIXAMO_NAMES = {"LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Spine2"}
ROKOKO_NAMES = {"LowerBack": "Spine1", "Spine": "Spine2", "Spine1": "Spine4", "LeftUpLeg": "LeftThigh",
                "LeftLeg": "LeftShin", "LeftToeBase": "LeftToe", "RightUpLeg": "RightThigh", "RightLeg": "RightShin",
                "RightToeBase": "RightToe"}


@pytest.mark.parametrize("preset,names,prefix", [("mixamo", MIXAMO_NAMES, "mixamorig:"), ("rokoko", ROKOKO_NAMES, "")])
def test_mixamo_and_rokoko_naming_on_a_real_clip(tmp_path, preset, names, prefix):
    src, renamed = _renamed_cmu(tmp_path, names, prefix)
    m = load_motion(renamed)  # detected from the names
    assert m.meta["joint_map"] == preset
    # against the original file's own forward kinematics, by its CMU names
    bvh = parse_bvh(src)
    _, Pfile = source_globals(bvh)
    ref = load_bvh(src)
    assert m.meta["units"] == ref.meta["units"] == "cmu"  # same unit guess
    Q = Pfile @ Y_UP_TO_Z_UP.T * UNIT_SCALES[ref.meta["units"]]
    by_asf = {asf: bvh.index(name) for name, asf in CMU_BVH_TO_ASF.items()}
    P = m.positions()
    for j in JOINTS:
        if load_joint_map(preset).joints[j] is None:
            continue
        err = np.abs(P[:, JOINT_INDEX[j]] - Q[:, by_asf[j]]).max()
        # the legs hang from CMU's hip joints and the head from Neck1, which rotate a little and
        # which these presets do not name: exact elsewhere
        tol = 0.03 if j[1:] in ("femur", "tibia", "foot", "toes") or j == "head" else 1e-6
        assert err < tol, (j, err)



def test_spread_shares_a_rotation_and_keeps_the_chain_end(tmp_path):
    base = load_joint_map("mixamo").to_dict()
    _, renamed = _renamed_cmu(tmp_path, MIXAMO_NAMES)
    rigid = map_bvh(parse_bvh(renamed), JointMap.from_dict(base))
    d = dict(base, spread=["upperneck"])
    spread = map_bvh(parse_bvh(renamed), JointMap.from_dict(d))
    Rr = rotvec_to_matrix(rigid.rotvecs)
    Rs = rotvec_to_matrix(spread.rotvecs)
    ln, un, hd = JOINT_INDEX["lowerneck"], JOINT_INDEX["upperneck"], JOINT_INDEX["head"]
    # two equal halves that compose to the rigid neck rotation, the head's global rotation unchanged
    np.testing.assert_allclose(Rs[:, ln] @ Rs[:, un], Rr[:, ln] @ Rr[:, un], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(spread.rotvecs[:, ln], axis=1),
                               np.linalg.norm(spread.rotvecs[:, un], axis=1), atol=1e-9)
    np.testing.assert_allclose(Rs[:, hd], Rr[:, hd], atol=1e-9)
    moved = np.linalg.norm(spread.positions()[:, hd] - rigid.positions()[:, hd], axis=1)
    assert moved.max() < 0.03 and moved.max() > 0


def test_unknown_skeleton_names_the_file_and_the_missing_joints(tmp_path):
    src = require_data(*BANDAI1, "dataset-1_walk_normal_001.bvh")
    text = src.read_text().replace("UpperLeg_L", "Thigh_Left").replace("Chest", "Torso")
    bad = tmp_path / "odd.bvh"
    bad.write_text(text)
    with pytest.raises(MotionFileError) as e:
        load_motion(bad)
    msg = str(e.value)
    assert "odd.bvh" in msg and "bandai" in msg and "UpperLeg_L" in msg
    # an explicit map says which joints the file lacks
    with pytest.raises(MotionFileError, match="Chest"):
        load_motion(bad, joint_map="bandai")


def test_bad_joint_map_files(tmp_path):
    with pytest.raises(JointMapError, match="unknown engine joints"):
        JointMap.from_dict({"name": "x", "joints": {"root": "Hips", "pelvis": "Hips"}})
    with pytest.raises(JointMapError, match="root"):
        JointMap.from_dict({"name": "x", "joints": {"lfemur": "LeftUpLeg"}})
    with pytest.raises(JointMapError, match="right-handed"):
        JointMap.from_dict({"name": "x", "joints": {"root": "Hips"}, "rest": {"Hips": {"x": "+Y", "y": "+Y"}}})
    p = tmp_path / "broken.json"
    p.write_text('{"name": "x", "joints": {')
    with pytest.raises(KinectSynthError, match="broken.json"):
        load_joint_map(p)
    with pytest.raises(JointMapError, match="presets"):
        load_joint_map("no_such_preset")


def test_user_joint_map_file(tmp_path):
    """A library's own map as a JSON file, passed by path."""
    d = load_joint_map("bandai").to_dict()
    d["name"] = "my_bandai"
    p = tmp_path / "my_bandai.json"
    p.write_text(json.dumps(d))
    m = load_motion(require_data(*BANDAI1, "dataset-1_run_normal_001.bvh"), joint_map=str(p))
    assert m.meta["joint_map"] == "my_bandai"


def test_database_accepts_mixed_sources(tmp_path):
    from kinect_synth_addon.core.database import MotionDatabase

    files = [require_data(*CMU_BVH), require_data(*BANDAI1, "dataset-1_walk_normal_001.bvh"),
             require_data(*BANDAI2, "dataset-2_run_normal_001.bvh"), require_data(*DAZ, "14_19.bvh")]
    db = MotionDatabase.build(files, fps=30.0, strict=True)
    assert len(db.clip_starts) == 4
    assert [s for s in db.clip_sources] == [str(f) for f in files]
    assert len(db.skeletons) == 4
    assert np.all(np.isfinite(db.features)) and np.all(np.isfinite(db.rotvecs))
    # every clip's frames are there, at the database rate
    b = load_motion(files[1])
    k = 1
    assert abs(int(db.clip_stops[k] - db.clip_starts[k]) - len(b)) <= 1  # 30.00003 fps resampled to 30
    assert db.clip_origins == ["cmu", "bandai", "bandai", "cmu_daz"]


def test_a_library_folder_with_its_own_joint_map(tmp_path):
    """A library whose names no preset knows goes into the database through its own map file in its folder
    (kinect_synth_joint_map.json, for every BVH below it); the cache is rebuilt when the map changes."""
    import os

    from kinect_synth_addon.core.database import MotionDatabase
    from kinect_synth_addon.core.jointmap import LIBRARY_MAP_FILE

    d = load_joint_map("bandai").to_dict()
    names = sorted({n for n in d["joints"].values() if n} | set(d.get("rest", {})), key=len, reverse=True)
    ours = {n: f"hero_{i:02d}" for i, n in enumerate(names)}  # no preset knows these names

    def rename(text):
        return re.sub(r"\b(" + "|".join(map(re.escape, names)) + r")\b", lambda m: ours[m.group(1)], text)

    lib = tmp_path / "studio_library"
    (lib / "walks").mkdir(parents=True)
    srcs = [require_data(*BANDAI1, "dataset-1_walk_normal_001.bvh"), require_data(*BANDAI1, "dataset-1_run_normal_001.bvh")]
    for src in srcs:
        (lib / "walks" / src.name).write_text(rename(src.read_text()))
    with pytest.raises(MotionFileError, match="no joint map fits this skeleton"):
        load_motion(lib / "walks" / srcs[0].name)
    d["name"] = "studio"
    d["joints"] = {j: ours.get(n) if n else None for j, n in d["joints"].items()}
    d["rest"] = {ours[n]: axes for n, axes in d.get("rest", {}).items()}
    (lib / LIBRARY_MAP_FILE).write_text(json.dumps(d))
    m = load_motion(lib / "walks" / srcs[0].name)  # the map in the folder above applies
    ref = load_motion(srcs[0])
    assert m.meta["joint_map"] == "studio"
    np.testing.assert_allclose(m.positions(), ref.positions(), atol=1e-9)
    cache = tmp_path / "cache"
    cache.mkdir()
    db = MotionDatabase.load_or_build([lib, require_data(*CMU_BVH)], cache=cache)
    assert db.clip_origins == ["studio", "studio", "cmu"] and not db.meta.get("from_cache")
    assert MotionDatabase.load_or_build([lib, require_data(*CMU_BVH)], cache=cache).meta.get("from_cache")
    # the map edited: the cache is not used, the clips are read again with it
    d["description"] = "edited"
    (lib / LIBRARY_MAP_FILE).write_text(json.dumps(d))
    st = (lib / LIBRARY_MAP_FILE).stat()
    os.utime(lib / LIBRARY_MAP_FILE, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    assert not MotionDatabase.load_or_build([lib, require_data(*CMU_BVH)], cache=cache).meta.get("from_cache")
    # a map that does not fit a file under it names the map file
    (lib / "walks" / "other.bvh").write_text(src.read_text())
    with pytest.raises(MotionFileError) as e:
        load_motion(lib / "walks" / "other.bvh")
    assert "other.bvh" in str(e.value) and f"'studio' ({lib / LIBRARY_MAP_FILE}) needs joints" in str(e.value)


def test_bandai_missing_joints_are_the_same_identity_in_database_and_test_clips():
    """What a held-out Bandai evaluation compares against: the DOFs Bandai's 22 joints lack (lower back,
    upper neck, hands, fingers, thumbs) are exactly identity, the spine is not spread (lowerback rigid with
    the pelvis), and a clip enters the database with the very rotations a test clip loads with."""
    from kinect_synth_addon.core.database import MotionDatabase, normalise_heading

    jm = load_joint_map("bandai")
    assert not jm.spread
    absent = [j for j, s in jm.joints.items() if not s]
    assert set(absent) == {"lowerback", "upperneck", "lhand", "lfingers", "lthumb", "rhand", "rfingers", "rthumb"}
    f = require_data(*BANDAI2, "dataset-2_walk_elderly_001.bvh")
    m = load_motion(f)
    idx = [JOINT_INDEX[j] for j in absent]
    assert np.abs(m.rotvecs[:, idx]).max() < 1e-9
    # the joints it has do move
    present = [JOINT_INDEX[j] for j in ("upperback", "thorax", "lradius", "lwrist", "lfoot")]
    assert np.degrees(np.linalg.norm(m.rotvecs[:, present], axis=2)).std(axis=0).min() > 0.3
    db = MotionDatabase.build([f], fps=30.0, strict=True)
    g = m.resampled(30.0)
    n = min(len(db), len(g))
    np.testing.assert_allclose(db.rotvecs[:n, 1:], g.rotvecs[:n, 1:], atol=1e-5)  # float32 in the database
    _, root = normalise_heading(g.root_pos, g.rotvecs)
    np.testing.assert_allclose(db.rotvecs[:n, 0], root[:n], atol=1e-5)


# --- a user's joint map file: every mistake named with the file and the field --------------------------------

BANDAI_WALK = BANDAI1 + ("dataset-1_walk_normal_001.bvh",)


def preset_file_dict(name, kind="source"):
    return preset_json(name, kind)


def write_map(tmp_path, content, name="my_map.json"):
    return map_files.write_map(tmp_path, content, name)


def test_joint_map_file_with_a_byte_order_mark_loads(tmp_path):
    d = preset_file_dict("bandai")
    p = write_map(tmp_path, b"\xef\xbb\xbf" + json.dumps(d, indent=2).encode("utf-8"))
    jm = load_joint_map(p)
    ref = load_joint_map("bandai")
    assert jm.joints == ref.joints and jm.units == ref.units and jm.rest.keys() == ref.rest.keys()
    m = load_motion(require_data(*BANDAI_WALK), joint_map=str(p))
    assert m.meta["joint_map"] == "bandai"


def test_joint_map_file_not_utf8_names_the_file_and_line(tmp_path):
    d = preset_file_dict("mixamo")
    text = json.dumps(d, indent=2).replace('"Mixamo characters', '"Mixamo caf\u00e9 characters')
    p = write_map(tmp_path, text.encode("latin-1"))
    with pytest.raises(KinectSynthError) as e:
        load_motion(require_data(*BANDAI_WALK), joint_map=str(p))
    msg = str(e.value)
    assert msg.startswith(f"{p}:4: ") and "not UTF-8" in msg and "0xe9" in msg, msg
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")  # a binary file given by mistake
    with pytest.raises(KinectSynthError, match=re.escape(f"{p}:1: not UTF-8 text: byte 0x89")):
        load_joint_map(p)


def bandai_with(change):
    return preset_with("bandai", "source", change)


_set = set_field


BAD_JOINT_MAPS = [  # (a map file's contents, what the error says after "<file>: ")
    ([1, 2, 3], "a joint map is a JSON object ({\"name\": ..., \"joints\": {engine joint: source joint}, ...}), "
                "got [1, 2, 3]"),
    ("bandai", "a joint map is a JSON object"),
    (bandai_with(_set("joints", "head", value=5)), "'joints'.'head' must be a bone name (a string) or null, got 5"),
    (bandai_with(_set("joints", "head", value=["Head"])),
     "'joints'.'head' must be a bone name (a string) or null, got [\"Head\"]"),
    (bandai_with(_set("joints", value=["Hips"])), "a joint map needs a 'joints' object (engine joint -> source joint), "
                                                 "got [\"Hips\"]"),
    (bandai_with(_set("up", value=5)), "'up' must be an axis (+X, -X, +Y, -Y, +Z, -Z), got 5"),
    (bandai_with(_set("forward", value="+Y")), "'up' '+Y' and 'forward' '+Y' must be perpendicular"),
    (bandai_with(_set("rest", "Hips", "x", value=5)), "'rest'.'Hips'.'x' must be an axis (+X, -X, +Y, -Y, +Z, -Z), "
                                                      "got 5"),
    (bandai_with(_set("rest", "Hips", value="x")), "'rest'.'Hips' must be an object giving where the joint's axes"),
    (bandai_with(_set("rest", value=["Hips"])), "'rest' must be \"tpose\" or an object of per-joint axes"),
    (bandai_with(_set("spread", value=5)), "'spread' must be a list of engine joints, got 5"),
    (bandai_with(_set("spread", value=["lowerback", 7])), "'spread' lists 7, which is not an engine joint"),
    (bandai_with(_set("spread", value="thorax")), "'spread' joint 'thorax' must be an engine joint without a source "
                                                  "joint (it has 'Chest')"),
    # a thumb spread from the wrist, whose chain goes on to the hand: it was left rigid, silently
    (bandai_with(lambda d: (set_field("joints", "lthumb", value=None)(d), set_field("spread", value=["lthumb"])(d))),
     "'spread' joint 'lthumb' must continue a chain from a mapped joint (its parent 'lwrist' mapped or spread too, "
     "and 'lthumb' that parent's chain child, not 'lhand'); it would be left rigid"),
    # the left thigh given the right one's name: both legs would hang from one hip
    (bandai_with(_set("joints", "lfemur", value="UpperLeg_R")),
     "'joints': 'UpperLeg_R' is given for both 'lfemur' and 'rfemur'; a source joint drives one engine joint"),
    (bandai_with(_set("units", value="furlongs")), "'units' must be \"auto\" or one of m, cm, mm, inch, cmu, "
                                                   "got \"furlongs\""),
    (bandai_with(_set("name", value=5)), "'name' must be a string, got 5"),
    (preset_file_dict("mixamo", "target"), "this is a bone map for a character (kind \"target\"), not a joint map"),
    # a misspelt field was ignored (the neck went rigid, not spread); a key given twice kept the last one silently
    (bandai_with(_set("spred", value=["upperneck"])),
     "unknown field \"spred\" (did you mean 'spread'?); a joint map has name, kind, description, up, forward, "
     "units, joints, rest, spread"),
    (map_files.with_repeated_key(preset_file_dict("bandai"), "joints", "head", value="Neck"),
     "'joints'.'head' is given twice; give each key once (JSON would keep only the last one)"),
    (map_files.with_repeated_key(preset_file_dict("bandai"), "up", value="+Z"), "'up' is given twice"),
    (map_files.with_repeated_key(preset_file_dict("bandai"), "rest", "Hips", "x", value="+Z"),
     "'rest'.'Hips'.'x' is given twice"),
]


@pytest.mark.parametrize("content,problem", BAD_JOINT_MAPS, ids=range(len(BAD_JOINT_MAPS)))
def test_bad_joint_map_file_names_the_file_and_the_field(tmp_path, content, problem):
    """A copied preset with one mistake: the error names the user's file (not the map's "name", not the motion
    file) and the field, when the motion is loaded, before its BVH is read."""
    p = write_map(tmp_path, content)
    with pytest.raises(KinectSynthError) as e:
        load_motion(require_data(*BANDAI_WALK), joint_map=str(p))
    assert str(e.value).startswith(f"{p}: {problem}"), str(e.value)
    with pytest.raises(JointMapError, match=re.escape(f"{p}: {problem}")):
        load_joint_map(p)


def test_joint_map_spread_may_be_one_joint(tmp_path):
    """"spread": "upperneck" is that one joint (it was read as its letters: "spread joint 'u'")."""
    d = preset_file_dict("mixamo")
    one = load_joint_map(write_map(tmp_path, dict(d, spread="upperneck"), "one.json"))
    listed = load_joint_map(write_map(tmp_path, dict(d, spread=["upperneck"]), "listed.json"))
    assert one.spread == listed.spread == ("upperneck",)
    _, renamed = _renamed_cmu(tmp_path, MIXAMO_NAMES)
    np.testing.assert_array_equal(load_motion(renamed, joint_map=str(tmp_path / "one.json")).rotvecs,
                                  load_motion(renamed, joint_map=str(tmp_path / "listed.json")).rotvecs)


AGAINST_THE_FILE = [  # (a mistake only the motion file shows, the error after "<bvh>: joint map 'bandai' (<map>)")
    # a rest entry for a joint the file lacks (it used to be ignored, and that joint's T-pose with it)
    (_set("rest", "Tail", value={"x": "+Y", "y": "-X"}),
     ": 'rest' gives T-pose axes for 'Tail', which this file lacks"),
    # two names that differ in case only, both the file's right thigh
    (_set("joints", "lfemur", value="upperleg_r"),
     ": 'joints' gives 'upperleg_r' for 'lfemur' and 'UpperLeg_R' for 'rfemur', both this file's joint 'UpperLeg_R'; "
     "a source joint drives one engine joint"),
    # a joint the file lacks: the map is named by its file too
    (_set("joints", "head", value="Skull"), " needs joints this file lacks: Skull"),
]


@pytest.mark.parametrize("change,problem", AGAINST_THE_FILE, ids=["rest", "same_joint", "missing"])
def test_joint_map_against_the_motion_file_names_both_files(tmp_path, change, problem):
    """What only the motion file can tell: the error names the BVH, the map's file and the joints."""
    walk = require_data(*BANDAI_WALK)
    p = write_map(tmp_path, bandai_with(change))
    with pytest.raises(MotionFileError) as e:
        load_motion(walk, joint_map=str(p))
    assert str(e.value) == f"{walk}: joint map 'bandai' ({p}){problem}", str(e.value)


@pytest.mark.parametrize("value, problem", [(b"[" * 3000 + b"]" * 3000, "nested more than 500 deep"),
                                            (b"9" * 5000, "'joints'.'head' must be a bone name (a string) or null, "
                                                          "got Infinity")])
def test_joint_map_nested_too_deep_or_with_a_huge_number_names_the_file_and_line(tmp_path, value, problem):
    text = json.dumps(bandai_with(_set("joints", "head", value="__value__")), indent=2).encode("utf-8")
    line = text[:text.index(b'"__value__"')].count(b"\n") + 1
    p = write_map(tmp_path, text.replace(b'"__value__"', value))
    with pytest.raises(KinectSynthError) as e:
        load_joint_map(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}: " if b"[" in value else f"{p}: ") and problem in msg, msg


def test_random_damage_to_joint_map_files_never_escapes_raw_errors(tmp_path):
    from map_files import fuzz_map_file

    from kinect_synth_addon.core.jointmap import preset_path

    bvh = parse_bvh(require_data(*BANDAI_WALK))
    loaded = 0
    for k, name in enumerate(preset_names("source")):
        loaded += fuzz_map_file(load_joint_map, preset_path(name), tmp_path, seed=20250200 + k, rounds=2,
                                then=lambda m: map_bvh(bvh, m))
    assert loaded  # (a BOM, CRLF, a description changed...)
