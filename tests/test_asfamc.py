"""ASF/AMC parsing and mapping onto the 87-DOF rig (kinect_synth_addon/core/asfamc.py) on every real
CMU and HDM05 file, a hand-computed FK case, physical checks on real walks, and bad input."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

from kinect_synth_addon.core.asfamc import find_asf, load_amc, load_asf, parse_amc, parse_asf
from kinect_synth_addon.core.catalog import file_fps
from kinect_synth_addon.core.errors import MotionFileError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX
from tests.conftest import require_data

CMU = 0.0254 / 0.45
FRAME_LINE = re.compile(rb"^\s*\d+\s*$", re.M)


def amc_files():
    cmu = sorted(require_data("mocap", "cmu", "asfamc").glob("*.amc"))
    hdm = sorted(p for p in require_data("mocap", "hdm05").iterdir() if p.suffix.lower() == ".amc")
    return cmu, hdm


@pytest.fixture(scope="module")
def motions():
    cmu, hdm = amc_files()
    return {p: load_motion(p) for p in cmu + hdm}


@pytest.fixture(scope="module")
def walk_paths():
    d = require_data("mocap", "cmu", "asfamc")
    return d / "35_01.amc", d / "35.asf"


# --- every real file ---------------------------------------------------------------------------

def test_every_cmu_and_hdm05_amc_loads(motions):
    cmu, hdm = amc_files()
    assert len(cmu) == 4 and len(hdm) > 200
    assert any(p.suffix == ".AMC" for p in hdm)  # HDM05 ships one upper-case name
    for p, m in motions.items():
        n_frames = len(FRAME_LINE.findall(p.read_bytes()))
        assert len(m) == n_frames > 30, p.name
        assert m.meta["frames"][0] == 1 and np.all(np.diff(m.meta["frames"]) == 1), p.name
        assert m.fps == 120.0
        assert np.all(np.isfinite(m.rotvecs)) and np.all(np.isfinite(m.root_pos)), p.name
        assert np.linalg.norm(m.rotvecs, axis=-1).max() <= math.pi + 1e-9
        assert Path(m.meta["asf"]).name == (p.name.split("_")[0] + ".asf" if p.name[0].isdigit()
                                            else "_".join(p.name.split("_")[:2]) + ".asf")


def test_upper_case_amc_finds_its_skeleton():
    p = next(p for p in amc_files()[1] if p.suffix == ".AMC")
    assert find_asf(p).name == "HDM_" + p.name.split("_")[1] + ".asf"
    assert len(load_motion(p)) > 0


def _asfs():
    return sorted(require_data("mocap", "cmu", "asfamc").glob("*.asf")) + sorted(
        require_data("mocap", "hdm05").glob("*.asf"))


def test_each_subject_keeps_its_asf_bone_lengths():
    skels = {}
    for path in _asfs():
        asf = parse_asf(path)
        sk = load_asf(path)
        skels[path.stem] = sk
        assert asf.length_unit == 0.45
        # each engine joint's offset is its parent bone's direction * length, inches / 0.45, Z-up
        for child, parent in (("ltibia", "lfemur"), ("lfoot", "ltibia"), ("rradius", "rhumerus"),
                              ("upperneck", "lowerneck"), ("lhumerus", "lclavicle"), ("thorax", "upperback")):
            b = asf.bones[parent]
            d = b.direction * b.length * CMU
            np.testing.assert_allclose(sk.offsets[JOINT_INDEX[child]], [d[0], -d[2], d[1]], atol=1e-12)
        # the femur hangs from the root through the fixed hip joint
        hip, fem = asf.bones["lhipjoint"], asf.bones["lfemur"]
        d = hip.direction * hip.length * CMU
        np.testing.assert_allclose(sk.offsets[JOINT_INDEX["lfemur"]], [d[0], -d[2], d[1]], atol=1e-12)
        d = fem.direction * fem.length * CMU
        np.testing.assert_allclose(sk.bone_vectors[JOINT_INDEX["lfemur"]], [d[0], -d[2], d[1]], atol=1e-12)
        assert 1.4 < sk.height() < 2.0, path.name
        # rest pose: faces -Y (toes forward), left side +X, head up
        rest = sk.rest_positions()
        assert rest[JOINT_INDEX["lfemur"], 0] > 0.05 and rest[JOINT_INDEX["rfemur"], 0] < -0.05
        assert rest[JOINT_INDEX["lhumerus"], 0] > 0.1 and rest[JOINT_INDEX["rhumerus"], 0] < -0.1
        assert sk.bone_vectors[JOINT_INDEX["ltoes"], 1] < -0.03 and rest[JOINT_INDEX["head"], 2] > 0.4
    # six subjects, six sets of bone lengths
    names = sorted(skels)
    assert len(names) == 6
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            la = np.linalg.norm(skels[a].offsets, axis=1)
            lb = np.linalg.norm(skels[b].offsets, axis=1)
            assert np.abs(la - lb).max() > 0.01, (a, b)


def test_hdm05_humerus_angles_are_unwrapped_yet_load(motions):
    # the reason rotations are not Euler angles inside the engine: some actor's humerus values
    # span thousands of degrees in the file
    line = re.compile(rb"^[lr]humerus\s+(.*)$", re.M)
    spans = {p: np.ptp(np.array([m.split() for m in line.findall(p.read_bytes())], dtype=float))
             for p in amc_files()[1]}
    worst = max(spans, key=spans.get)
    assert spans[worst] > 1000.0
    P = motions[worst].positions()
    assert np.all(np.isfinite(P))
    # the arms still move like arms: elbow-to-shoulder distance is the bone length in every frame
    sk = motions[worst].skeleton
    for side in "lr":
        d = np.linalg.norm(P[:, JOINT_INDEX[side + "radius"]] - P[:, JOINT_INDEX[side + "humerus"]], axis=1)
        np.testing.assert_allclose(d, np.linalg.norm(sk.offsets[JOINT_INDEX[side + "radius"]]), rtol=1e-9)


# --- FK against a hand-computed case -------------------------------------------------------------

def synthetic_asf(lfemur_axis="0 0 0"):
    """All the CMU bones (the topology the rig needs), simple geometry, dofs on the root, the left
    femur (rx ry rz, in an ``axis`` frame) and the left tibia (rx)."""
    down, up, left, right, fwd = "0 -1 0", "0 1 0", "1 0 0", "-1 0 0", "0 0 1"
    bones = [
        ("lhipjoint", left, 1, "0 0 0", ""), ("lfemur", down, 4, lfemur_axis, "rx ry rz"),
        ("ltibia", down, 5, "0 0 0", "rx"), ("lfoot", fwd, 2, "0 0 0", ""), ("ltoes", fwd, 1, "0 0 0", ""),
        ("rhipjoint", right, 1, "0 0 0", ""), ("rfemur", down, 4, "0 0 0", ""), ("rtibia", down, 5, "0 0 0", ""),
        ("rfoot", fwd, 2, "0 0 0", ""), ("rtoes", fwd, 1, "0 0 0", ""),
        ("lowerback", up, 2, "0 0 0", ""), ("upperback", up, 2, "0 0 0", ""), ("thorax", up, 2, "0 0 0", ""),
        ("lowerneck", up, 1, "0 0 0", ""), ("upperneck", up, 1, "0 0 0", ""), ("head", up, 1, "0 0 0", ""),
        ("lclavicle", left, 2, "0 0 0", ""), ("lhumerus", left, 3, "0 0 0", ""), ("lradius", left, 3, "0 0 0", ""),
        ("lwrist", left, 1, "0 0 0", ""), ("lhand", left, 1, "0 0 0", ""), ("lfingers", left, 1, "0 0 0", ""),
        ("lthumb", left, 1, "0 0 0", ""),
        ("rclavicle", right, 2, "0 0 0", ""), ("rhumerus", right, 3, "0 0 0", ""),
        ("rradius", right, 3, "0 0 0", ""), ("rwrist", right, 1, "0 0 0", ""), ("rhand", right, 1, "0 0 0", ""),
        ("rfingers", right, 1, "0 0 0", ""), ("rthumb", right, 1, "0 0 0", ""),
    ]
    out = [":version 1.10", ":name synthetic", ":units", "  mass 1.0", "  length 0.45", "  angle deg",
           ":root", "   order TX TY TZ RX RY RZ", "   axis XYZ", "   position 0 0 0", "   orientation 0 0 0",
           ":bonedata"]
    for i, (name, d, length, axis, dof) in enumerate(bones, 1):
        out += ["  begin", f"     id {i}", f"     name {name}", f"     direction {d}", f"     length {length}",
                f"     axis {axis} XYZ"]
        if dof:
            out.append(f"    dof {dof}")
        out.append("  end")
    out += [":hierarchy", "  begin", "    root lhipjoint rhipjoint lowerback",
            "    lhipjoint lfemur", "    lfemur ltibia", "    ltibia lfoot", "    lfoot ltoes",
            "    rhipjoint rfemur", "    rfemur rtibia", "    rtibia rfoot", "    rfoot rtoes",
            "    lowerback upperback", "    upperback thorax", "    thorax lowerneck lclavicle rclavicle",
            "    lowerneck upperneck", "    upperneck head",
            "    lclavicle lhumerus", "    lhumerus lradius", "    lradius lwrist", "    lwrist lhand lthumb",
            "    lhand lfingers",
            "    rclavicle rhumerus", "    rhumerus rradius", "    rradius rwrist", "    rwrist rhand rthumb",
            "    rhand rfingers", "  end"]
    return "\n".join(out) + "\n"


def test_fk_hand_computed_on_a_synthetic_asf_amc(tmp_path):
    asf = tmp_path / "synthetic.asf"
    asf.write_text(synthetic_asf(lfemur_axis="0 0 90"))
    amc = tmp_path / "synthetic_01.amc"
    amc.write_text(":FULLY-SPECIFIED\n:DEGREES\n"
                   "1\nroot 10 20 30 0 0 0\nlfemur 0 90 0\nltibia 0\n"
                   "2\nroot 10 20 30 0 90 0\nlfemur 30 0 0\nltibia 45\n"
                   "3\nroot 0 0 0 90 0 90\nlfemur 0 0 0\nltibia 0\n")
    m = load_amc(amc, asf)
    assert len(m) == 3
    P = m.positions()
    s = CMU
    z_up = lambda x, y, z: np.array([x, -z, y]) * s  # noqa: E731  ASF (Y up) -> Z up, metres
    J = JOINT_INDEX
    # The femur's axis frame is turned 90 degrees about Z: its dof x axis is the ASF's +Y, its
    # dof y axis the ASF's -X.
    # frame 1: root at (10, 20, 30); the hip 1 to the left (+X); femur ry = 90 about the bone's
    # y = ASF -X, i.e. Rx(-90): down (0,-4,0) turns to (0, 0, 4): the knee goes forward (+Z).
    np.testing.assert_allclose(P[0, J["root"]], z_up(10, 20, 30), atol=1e-12)
    np.testing.assert_allclose(P[0, J["lfemur"]], z_up(11, 20, 30), atol=1e-12)
    np.testing.assert_allclose(P[0, J["ltibia"]], z_up(11, 20, 34), atol=1e-12)
    np.testing.assert_allclose(P[0, J["lfoot"]], z_up(11, 20, 39), atol=1e-12)
    # frame 2: root yaw ry = 90: the hip (1,0,0) goes to (0,0,-1); femur rx = 30 about the
    # bone's x = ASF +Y: a vertical bone is unchanged; the tibia's rx = 45 (its own frame =
    # ASF axes) swings the shin: Rx(45) (0,-5,0) = (0, -5c, -5s), then the femur's
    # Ry(30) and the root's Ry(90): Ry(120) (x, y, z) = (x cos + z sin, y, -x sin + z cos).
    c45 = math.sqrt(0.5)
    shin = np.array([-5 * c45 * math.sin(math.radians(120)), -5 * c45, -5 * c45 * math.cos(math.radians(120))])
    np.testing.assert_allclose(P[1, J["lfemur"]], z_up(10, 20, 29), atol=1e-12)
    np.testing.assert_allclose(P[1, J["ltibia"]], z_up(10, 16, 29), atol=1e-12)
    np.testing.assert_allclose(P[1, J["lfoot"]], z_up(*(np.array([10, 16, 29]) + shin)), atol=1e-12)
    # frame 3: root rx = 90 and rz = 90 applied x first (M = Rz Ry Rx): the hip (1, 0, 0) stays
    # under Rx, then Rz(90) takes it to (0, 1, 0).  (The reversed order would give (0, 0, 1).)
    np.testing.assert_allclose(P[2, J["lfemur"]], z_up(0, 1, 0), atol=1e-12)
    # ... and the femur (0,-4,0): Rx(90) -> (0, 0, -4), Rz(90) keeps it: knee at (0, 1, -4)
    np.testing.assert_allclose(P[2, J["ltibia"]], z_up(0, 1, -4), atol=1e-12)
    # the right leg has no dofs: it follows the root only
    np.testing.assert_allclose(P[0, J["rtibia"]], z_up(9, 16, 30), atol=1e-12)


# --- physical checks on real walks ---------------------------------------------------------------

def reversed_order_copy(asf_path, amc_path, out):
    """The same files with every rotation dof list reversed (values swapped to match): the same
    angles applied in the opposite order."""
    asf = parse_asf(asf_path)
    rot = {n: b.dofs for n, b in asf.bones.items()}
    t = Path(asf_path).read_text(encoding="latin-1")
    t = re.sub(r"(?m)^(\s*dof)\s+(.*)$", lambda m: m.group(1) + " " + " ".join(m.group(2).split()[::-1]), t)
    t = t.replace("order TX TY TZ RX RY RZ", "order TX TY TZ RZ RY RX")
    (out / "rev.asf").write_text(t, encoding="latin-1")
    lines = []
    for line in Path(amc_path).read_text(encoding="latin-1").splitlines():
        tok = line.split()
        if tok and tok[0] == "root":
            line = " ".join(tok[:4] + tok[4:][::-1])
        elif tok and tok[0] in rot:
            line = " ".join(tok[:1] + tok[1:][::-1])
        lines.append(line)
    (out / "rev.amc").write_text("\n".join(lines) + "\n", encoding="latin-1")
    return out / "rev.amc", out / "rev.asf"


def toe_sliding(m):
    """Median horizontal toe speed (m/s) over the frames in each toe's lowest 20% of heights."""
    P = m.positions()
    out = []
    for toe in ("ltoes", "rtoes"):
        p = P[:, JOINT_INDEX[toe]]
        low = p[1:, 2] <= np.quantile(p[:, 2], 0.2)
        speed = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) * m.fps
        out.append(float(np.median(speed[low])))
    return np.array(out)


@pytest.mark.parametrize("clip", ["cmu/asfamc/35_01.amc", "hdm05/HDM_bd_sneak2StepsLStart_002_120.amc",
                                  "hdm05/HDM_dg_jogLeftCircle4StepsRstart_010_120.amc"])
def test_feet_are_planted_and_left_is_left(clip, tmp_path):
    amc = require_data("mocap", *clip.split("/"))
    asf = find_asf(amc)
    m = load_amc(amc, asf)
    root_speed = np.median(np.linalg.norm(np.diff(m.root_pos[:, :2], axis=0), axis=1)) * m.fps
    ours = toe_sliding(m)
    rev = toe_sliding(load_amc(*reversed_order_copy(asf, amc, tmp_path)))
    assert root_speed > 0.5  # really travelling
    assert ours.max() < 0.3 * root_speed and ours.max() < 0.3, ours
    assert np.all(ours < 0.6 * rev), (ours, rev)  # Rz Ry Rx slides much less than Rx Ry Rz
    # facing -Y at rest means: walking forward, the left hip is on the walker's left
    P = m.positions()
    vel = np.gradient(P[:, 0, :2], axis=0)
    fwd = vel / np.linalg.norm(vel, axis=1, keepdims=True).clip(1e-9)
    left_dir = np.stack([-fwd[:, 1], fwd[:, 0]], axis=1)  # up x forward
    hips = P[:, JOINT_INDEX["lfemur"], :2] - P[:, JOINT_INDEX["rfemur"], :2]
    moving = np.linalg.norm(vel, axis=1) * m.fps > 0.3
    assert np.mean(np.sum(hips * left_dir, axis=1)[moving] > 0) > 0.9
    # and the toes point where the walker goes
    toe = m.skeleton.sensor_points(m.root_pos, m.rotvecs, ["FootLeft"])[:, 0, :2] - \
        m.skeleton.sensor_points(m.root_pos, m.rotvecs, ["AnkleLeft"])[:, 0, :2]
    assert np.mean(np.sum(toe * fwd, axis=1)[moving] > 0) > 0.7


# --- real-world variation -------------------------------------------------------------------

def _variants(text):
    yield "crlf", text.replace("\n", "\r\n").encode("latin-1")
    yield "tabs", "\n".join("\t".join(l.split(" ")) for l in text.splitlines()).encode("latin-1")
    yield "spaces", "\n".join("   " + l + "  \t " for l in text.splitlines()).encode("latin-1")
    yield "blank_lines", "\n\n".join(text.splitlines()).encode("latin-1") + b"\n\n"
    yield "bom", b"\xef\xbb\xbf" + text.encode("latin-1")


VARIANTS = ["crlf", "tabs", "spaces", "blank_lines", "bom"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_layout_variants_load_identically(walk_paths, tmp_path, variant):
    amc, asf = walk_paths
    ref = load_amc(amc, asf)
    a = tmp_path / "35.asf"
    b = tmp_path / "35_01.amc"
    a.write_bytes(dict(_variants(asf.read_text(encoding="latin-1")))[variant])
    b.write_bytes(dict(_variants(amc.read_text(encoding="latin-1")))[variant])
    m = load_motion(b)  # finds 35.asf beside it
    assert len(m) == len(ref)
    np.testing.assert_array_equal(m.rotvecs, ref.rotvecs)
    np.testing.assert_array_equal(m.root_pos, ref.root_pos)
    np.testing.assert_array_equal(m.skeleton.offsets, ref.skeleton.offsets)


def test_frame_rates_from_the_names():
    import csv

    rows = list(csv.DictReader(open(require_data("meta", "CMU data.csv"), encoding="utf-8", errors="replace")))
    sixty = next(r for r in rows if r["framerate"].strip() == "60")
    name = f"{int(sixty['Subject']):02d}_{int(sixty['Trial #']):02d}.amc"
    assert file_fps(name) == 60.0
    assert file_fps("35_01.amc") == 120.0
    assert file_fps("HDM_bk_sneak2StepsLStart_006_120.AMC") == 120.0
    # a 60 fps trial is loaded at its rate when asked to
    amc, asf = require_data("mocap", "cmu", "asfamc", "35_01.amc"), require_data("mocap", "cmu", "asfamc", "35.asf")
    m = load_amc(amc, asf, fps=file_fps(name))
    assert m.fps == 60.0 and m.duration == pytest.approx(len(m) / 60.0)


# --- bad input ------------------------------------------------------------------------------

def _amc_cases(lines):
    """(name, text, 1-based line, problem words, complete frames kept)"""
    first = next(i for i, l in enumerate(lines) if l.strip() == "1")
    per = next(i for i, l in enumerate(lines) if l.strip() == "2") - first  # lines per frame
    f5 = first + 4 * per  # index of the "5" line

    def edit(k, new):
        out = list(lines)
        out[k] = new
        return "\n".join(out) + "\n"

    k = f5 + 3
    name, vals = lines[k].split()[0], lines[k].split()[1:]
    yield "unknown_joint", edit(k, "lshin " + " ".join(vals)), k + 1, "unknown joint 'lshin' in frame 5", 4
    yield "too_many_dof", edit(k, lines[k] + " 1.5"), k + 1, f"joint {name!r} has {len(vals) + 1} values", 4
    yield "too_few_dof", edit(k, lines[k].rsplit(" ", 1)[0]), k + 1, f"has {len(vals) - 1} values in frame 5", 4
    yield "non_numeric", edit(k, f"{name} {vals[0]} x{vals[1]} " + " ".join(vals[2:])), k + 1, \
        "non-numeric value", 4
    yield "nan", edit(k, f"{name} nan " + " ".join(vals[1:])), k + 1, "non-finite value", 4
    yield "absurd_value", edit(k, f"{name} 1e30 " + " ".join(vals[1:])), k + 1, \
        f"value 1e+30 for joint {name!r} in frame 5 is beyond any body or angle", 4
    yield "duplicate_joint", "\n".join(lines[:k + 1] + lines[k:]), k + 2, "appears twice in frame 5", 4
    yield "truncated_mid_frame", "\n".join(lines[:f5 + 10]) + "\n", f5 + 1, "frame 5 is incomplete", 4
    j = next(i for i in range(f5 + 6, f5 + per) if len(lines[i].split()) >= 3)
    cut = " ".join(lines[j].split()[:2])
    yield "truncated_mid_line", "\n".join(lines[:j]) + "\n" + cut, j + 1, "(file truncated?)", 4
    yield "missing_joint_in_frame", "\n".join(lines[:k] + lines[k + 1:]), f5 + 1, "frame 5 is incomplete", 4
    yield "joint_before_first_frame", "\n".join(lines[:first] + ["root 0 0 0 0 0 0"] + lines[first:]), first + 1, \
        "expected a frame number", 0
    yield "empty", "", None, "no frames", 0
    yield "header_only", "\n".join(lines[:first]) + "\n", None, "no frames", 0
    yield "text_garbage", "This is not motion capture.\nJust words.\n", 1, "expected a frame number", 0
    yield "huge_frame_number", edit(f5, "9" * 30), f5 + 1, "implausible frame number", 4
    yield "frame_number_back", edit(f5, "3"), f5 + 1, "frame number 3 follows frame 4 (expected 5)", 4
    yield "frame_number_repeated", edit(f5, "4"), f5 + 1, "frame number 4 follows frame 4", 4
    yield "frame_number_skips", edit(f5, "30"), f5 + 1, "frame number 30 follows frame 4", 4


AMC_CASES = ["unknown_joint", "too_many_dof", "too_few_dof", "non_numeric", "nan", "duplicate_joint",
             "truncated_mid_frame", "truncated_mid_line", "missing_joint_in_frame", "joint_before_first_frame",
             "empty", "header_only", "text_garbage", "huge_frame_number", "absurd_value", "frame_number_back",
             "frame_number_repeated", "frame_number_skips"]


@pytest.mark.parametrize("case", AMC_CASES)
def test_bad_amc_raises_motion_file_error_with_file_line_problem(walk_paths, tmp_path, case):
    amc, asf = walk_paths
    cases = {c[0]: c[1:] for c in _amc_cases(amc.read_text(encoding="latin-1").splitlines())}
    assert set(cases) == set(AMC_CASES)
    text, line, words, kept = cases[case]
    p = tmp_path / f"{case}.amc"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(MotionFileError) as info:
        load_amc(p, asf)
    e = info.value
    assert e.path == str(p) and e.line == line, str(e)
    assert words in e.problem, str(e)
    assert str(e).startswith(f"{p}:{line}: " if line else f"{p}: ")
    if kept:
        ref = load_amc(amc, asf)
        assert len(e.partial) == kept
        np.testing.assert_array_equal(e.partial.rotvecs, ref.rotvecs[:kept])
        np.testing.assert_array_equal(e.partial.root_pos, ref.root_pos[:kept])
    else:
        assert e.partial is None


def test_an_asf_direction_is_taken_as_a_unit_vector(walk_paths, tmp_path):
    """The format's direction is a unit vector; the bone's size is its length.  One written longer
    (here 10x) gives the same skeleton, not a ten-times-longer shin."""
    amc, asf = walk_paths
    lines = asf.read_text(encoding="latin-1").splitlines()
    k = next(i for i, l in enumerate(lines) if l.split()[:2] == ["name", "ltibia"])
    d = next(i for i in range(k, len(lines)) if lines[i].split()[:1] == ["direction"])
    vals = [10 * float(v) for v in lines[d].split()[1:4]]
    lines[d] = "     direction " + " ".join(f"{v:.9g}" for v in vals)
    p = tmp_path / "35.asf"
    p.write_text("\n".join(lines) + "\n", encoding="latin-1")
    np.testing.assert_allclose(load_amc(amc, p).skeleton.offsets, load_amc(amc, asf).skeleton.offsets, atol=1e-6)


def _asf_cases(text):
    lines = text.splitlines()

    def at(word, start=0):
        return next(i for i, l in enumerate(lines) if i >= start and l.split()[:2] == word.split()[:2]) \
            if " " in word else next(i for i, l in enumerate(lines) if i >= start and l.split()[:1] == [word])

    def edit(k, new):
        return "\n".join(lines[:k] + ([new] if new is not None else []) + lines[k + 1:]) + "\n"

    k = at("name ltibia")
    yield "name_without_value", edit(k, "     name"), k + 1, "'name' without a bone name"
    k = at("length", k)
    yield "length_without_value", edit(k, "     length"), k + 1, "length needs 1 number"
    yield "length_not_a_number", edit(k, "     length seven"), k + 1, "non-numeric value in length"
    yield "negative_length", edit(k, "     length -2"), k + 1, "negative bone length"
    yield "absurd_length", edit(k, "     length 1e30"), k + 1, "bone length 1e+30 is not a body's"
    k = at("direction", at("name ltibia"))
    yield "direction_two_numbers", edit(k, "     direction 0 1"), k + 1, "direction needs 3 numbers"
    yield "direction_zero", edit(k, "     direction 0 0 0"), k + 1, "bone 'ltibia': direction 0 0 0 points nowhere"
    k = at("axis", at("name ltibia"))
    yield "axis_bad_order", edit(k, "     axis 0 0 20 XYW"), k + 1, "permutation of XYZ"
    k = at("dof", at("name ltibia"))
    yield "unknown_dof", edit(k, "    dof rw"), k + 1, "unknown dof 'rw'"
    k = at("end", at("name ltibia"))
    b = max(i for i in range(at("name lfoot")) if lines[i].strip() == "begin")
    yield "bone_not_closed", edit(k, None), b, "'begin' inside the bone block"  # b + 1 - the removed line
    k = at("position")
    yield "root_position_short", edit(k, "   position 0 0"), k + 1, "root position needs 3 numbers"
    k = at("order")
    yield "root_order_unknown", edit(k, "   order TX TY TZ RX RY RW"), k + 1, "unknown root order channel 'RW'"
    k = at("length 0.45")
    yield "units_zero", edit(k, "  length 0"), k + 1, "units length must be positive"
    k = at("lfemur ltibia")
    yield "hierarchy_unknown_bone", edit(k, "    lfemur lshin"), k + 1, "hierarchy names unknown bone 'lshin'"
    yield "bone_not_attached", edit(k, None), at("name ltibia") - 1, "'ltibia' is not attached"  # its 'begin'
    yield "empty", "", None, "not an ASF skeleton"


ASF_CASES = ["name_without_value", "length_without_value", "length_not_a_number", "negative_length",
             "absurd_length", "direction_two_numbers", "direction_zero", "axis_bad_order", "unknown_dof", "bone_not_closed", "root_position_short",
             "root_order_unknown", "units_zero", "hierarchy_unknown_bone", "bone_not_attached", "empty"]


@pytest.mark.parametrize("case", ASF_CASES)
def test_bad_asf_raises_motion_file_error_with_file_line_problem(walk_paths, tmp_path, case):
    amc, asf = walk_paths
    cases = {c[0]: c[1:] for c in _asf_cases(asf.read_text(encoding="latin-1"))}
    assert set(cases) == set(ASF_CASES)
    text, line, words = cases[case]
    p = tmp_path / "35.asf"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(MotionFileError) as info:
        load_amc(amc, p)
    e = info.value
    assert e.path == str(p), str(e)
    assert words in e.problem, str(e)
    if line is not None:
        assert e.line == line, str(e)


def test_asf_missing_a_cmu_bone(walk_paths, tmp_path):
    amc, asf = walk_paths
    text = asf.read_text(encoding="latin-1")
    # drop the lthumb bone block and its hierarchy entry
    text = re.sub(r"  begin\s+id \d+\s+name lthumb.*?\n  end\n", "", text, flags=re.S)
    text = text.replace("lwrist lhand lthumb", "lwrist lhand")
    p = tmp_path / "35.asf"
    p.write_text(text, encoding="latin-1")
    parse_asf(p)  # a valid ASF ...
    with pytest.raises(MotionFileError) as e:
        load_amc(amc, p)  # ... but not on the CMU topology
    assert e.value.path == str(p) and "missing bones lthumb" in e.value.problem
    # an AMC still naming it: its frames name a joint the skeleton lacks
    with pytest.raises(MotionFileError, match=r"35_01\.amc:\d+: unknown joint 'lthumb' in frame 1"):
        parse_amc(amc, parse_asf(p))


def test_binary_and_missing_files(walk_paths, tmp_path):
    amc, asf = walk_paths
    junk = bytes(np.random.default_rng(5).integers(0, 256, 4096, dtype=np.uint8))
    (tmp_path / "j.amc").write_bytes(junk)
    (tmp_path / "j.asf").write_bytes(junk)
    with pytest.raises(MotionFileError, match=r"j\.amc:\d+: binary data"):
        load_amc(tmp_path / "j.amc", asf)
    with pytest.raises(MotionFileError, match=r"j\.asf:\d+: binary data"):
        load_amc(amc, tmp_path / "j.asf")
    with pytest.raises(MotionFileError, match="cannot read"):
        load_amc(tmp_path / "none.amc", asf)
    with pytest.raises(MotionFileError, match="cannot read"):
        load_amc(amc, tmp_path / "none.asf")
    with pytest.raises(MotionFileError, match="unsupported motion file type '.c3d'"):
        load_motion(tmp_path / "x.c3d")


def test_find_asf_refuses_to_guess(tmp_path):
    for n in ("a.asf", "b.asf"):
        (tmp_path / n).write_text("")
    (tmp_path / "walk.amc").write_text("")
    with pytest.raises(MotionFileError, match="cannot tell which skeleton"):
        find_asf(tmp_path / "walk.amc")
    (tmp_path / "07.asf").write_text("")
    assert find_asf(tmp_path / "07_03.amc").name == "07.asf"


@pytest.mark.parametrize("which", ["amc", "asf"])
def test_random_truncations_never_escape_raw_errors(walk_paths, tmp_path, which):
    amc, asf = walk_paths
    src = amc if which == "amc" else asf
    data = src.read_bytes()
    rng = np.random.default_rng(7 if which == "amc" else 8)
    cuts = rng.integers(1, len(data) if which == "asf" else 40000, 30)
    p = tmp_path / ("35_01.amc" if which == "amc" else "35.asf")
    errors = 0
    for cut in cuts:
        p.write_bytes(data[:cut])
        try:
            m = load_amc(p, asf) if which == "amc" else load_amc(amc, p)
            assert np.all(np.isfinite(m.positions()))
        except MotionFileError as e:
            assert e.path == str(p), str(e)
            errors += 1
    assert errors >= 20
