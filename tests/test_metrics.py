"""The paper's Euler metric from canonical Euler angles (kinect_synth_addon/core/metrics.py) on real AMC
files, including HDM05's unwrapped and gimbal-flipped values."""

import re

import numpy as np
import pytest

from kinect_synth_addon.core.asfamc import find_asf, load_amc, parse_amc, parse_asf
from kinect_synth_addon.core.metrics import (MAJOR_INDEX, canonical_euler, euler_error, geodesic_error, jitter,
                                             pose_metrics, root_aligned_error)
from kinect_synth_addon.core.naming import JOINT_INDEX, JOINTS
from kinect_synth_addon.core.rotations import wrap_deg
from tests.conftest import require_data


def raw_euler(amc, asf_path):
    """The AMC's own dof values as (T, 29, 3) (rx, ry, rz) degrees, 0 for dofs a bone lacks."""
    asf = parse_asf(asf_path)
    vals, frames, _ = parse_amc(amc, asf)
    out = np.zeros((len(frames), 29, 3))
    for j, name in enumerate(JOINTS):
        dofs = asf.root_order if name == "root" else asf.bones[name].dofs
        for k, d in enumerate(dofs):
            d = d.lower()
            if d in ("rx", "ry", "rz"):
                out[:, j, "xyz".index(d[1])] = vals[name][:, k]
    return out


def write_amc_with(src, asf_path, dst, euler, tweak=None):
    """``src`` rewritten with the rotation dofs from ``euler`` (T, 29, 3) (rx, ry, rz)."""
    asf = parse_asf(asf_path)
    out, f = [], -1
    for line in src.read_text(encoding="latin-1").splitlines():
        tok = line.split()
        if re.fullmatch(r"\d+", line.strip()):
            f += 1
        elif tok and tok[0] in JOINT_INDEX:
            j = JOINT_INDEX[tok[0]]
            dofs = asf.root_order if tok[0] == "root" else asf.bones[tok[0]].dofs
            for k, d in enumerate(dofs):
                if d.lower() in ("rx", "ry", "rz"):
                    tok[1 + k] = repr(float(euler[f, j, "xyz".index(d.lower()[1])]))
            line = " ".join(tok)
        out.append(line)
    dst.write_text("\n".join(out) + "\n", encoding="latin-1")
    return dst


def write_full_dof_copy(amc, asf_path, dst_dir, euler):
    """An ASF whose every rotating bone has ``dof rx ry rz`` and an AMC holding ``euler`` there:
    a round trip of any Euler triple (not only those a bone's own dofs can express)."""
    text = asf_path.read_text(encoding="latin-1")
    text = re.sub(r"(?m)^(\s*dof)\s+.*$", r"\1 rx ry rz", text)
    asf2 = dst_dir / asf_path.name
    asf2.write_text(text, encoding="latin-1")
    out, f = [], -1
    for line in amc.read_text(encoding="latin-1").splitlines():
        tok = line.split()
        if re.fullmatch(r"\d+", line.strip()):
            f += 1
        elif tok and tok[0] == "root":
            line = " ".join(tok[:4] + [repr(float(v)) for v in euler[f, 0]])
        elif tok and tok[0] in JOINT_INDEX:
            line = " ".join([tok[0]] + [repr(float(v)) for v in euler[f, JOINT_INDEX[tok[0]]]])
        out.append(line)
    amc2 = dst_dir / amc.name
    amc2.write_text("\n".join(out) + "\n", encoding="latin-1")
    return amc2, asf2


@pytest.fixture(scope="module")
def cmu_walk():
    d = require_data("mocap", "cmu", "asfamc")
    return d / "35_01.amc", d / "35.asf"


def test_canonical_euler_reproduces_a_cmu_files_dof_values(cmu_walk):
    amc, asf = cmu_walk
    m = load_amc(amc, asf)
    raw = raw_euler(amc, asf)
    e = canonical_euler(m.rotvecs)
    assert e.shape == raw.shape == (len(m), 29, 3)
    # CMU's own values lie in the canonical ranges: reproduced exactly (wrapped)
    assert np.abs(wrap_deg(e - raw)).max() < 1e-6
    # dofs a bone does not have come out 0 (1- and 2-dof bones: knees, feet, wrists...)
    assert np.abs(e[:, JOINT_INDEX["ltibia"], 1:]).max() < 1e-6
    assert np.abs(e[:, JOINT_INDEX["lfoot"], 1]).max() < 1e-6
    # canonical ranges
    assert e[..., [0, 2]].max() <= 180 and e[..., [0, 2]].min() > -180 and np.abs(e[..., 1]).max() <= 90


def _hdm_unwrapped():
    """HDM05 files whose values leave the canonical ranges the most (by raw text, fast)."""
    line = re.compile(rb"^(\w+)\s+(.*)$", re.M)
    scores = {}
    for p in sorted(require_data("mocap", "hdm05").iterdir()):
        if p.suffix.lower() != ".amc":
            continue
        worst = 0.0
        for name, vals in line.findall(p.read_bytes()):
            if name in (b"lhumerus", b"rhumerus", b"root"):
                v = np.array(vals.split(), dtype=float)
                worst = max(worst, np.abs(v[-3:]).max())
        scores[p] = worst
    return sorted(scores, key=scores.get)[-3:]


def test_hdm05_unwrapped_and_flipped_values(tmp_path):
    files = _hdm_unwrapped()
    for amc in files:
        asf = find_asf(amc)
        m = load_amc(amc, asf)
        raw = raw_euler(amc, asf)
        e = canonical_euler(m.rotvecs)
        # the file's values are far outside the canonical ranges ...
        assert np.abs(raw).max() > 360
        # ... and wrapping alone does not fix them everywhere (gimbal-flipped triples: the same
        # rotation with other angles), so raw differences would be a wrong metric
        assert np.abs(wrap_deg(e - raw)).max() > 90
        # canonical angles are the same rotations: written back into a file (every bone with
        # rx ry rz: a 1-dof wrist at ry = 187 is (180, -7, 180) canonically) they load as the
        # same motion ...
        m2 = load_amc(*write_full_dof_copy(amc, asf, tmp_path, e))
        assert geodesic_error(m.rotvecs, m2.rotvecs).max() < 1e-4  # arccos near 1
        np.testing.assert_allclose(m2.positions(), m.positions(), atol=1e-9)
        # ... and round trip to themselves: the metric sees ~0 between them
        assert np.abs(wrap_deg(canonical_euler(m2.rotvecs) - e)).max() < 1e-6
        assert euler_error(m.rotvecs, m2.rotvecs).max() < 1e-6
        # while the raw values as the "ground truth" read the same way give the same rotations
        m3 = load_amc(write_amc_with(amc, asf, tmp_path / ("raw_" + amc.name), raw), asf)
        assert geodesic_error(m.rotvecs, m3.rotvecs).max() < 1e-4


def test_euler_error_across_the_gimbal_boundary(tmp_path, cmu_walk):
    # a wrist (1 dof: ry) at 89 vs 91 degrees: canonical Euler flips the other two angles by 180
    # at |ry| = 90; the error is still 2 degrees on ry, not 180 on rx and rz
    amc, asf = cmu_walk
    raw = raw_euler(amc, asf)[:5]
    text = amc.read_text(encoding="latin-1").splitlines()
    cut = next(i for i, l in enumerate(text) if l.strip() == "6")
    short = tmp_path / "short.amc"
    short.write_text("\n".join(text[:cut]) + "\n", encoding="latin-1")
    gt, out = raw.copy(), raw.copy()
    j = JOINT_INDEX["lwrist"]
    gt[:, j, 1], out[:, j, 1] = 89.0, 91.0
    mg = load_amc(write_amc_with(short, asf, tmp_path / "gt.amc", gt), asf)
    mo = load_amc(write_amc_with(short, asf, tmp_path / "out.amc", out), asf)
    assert np.abs(canonical_euler(mo.rotvecs)[:, j, [0, 2]]).min() == pytest.approx(180.0)
    err = euler_error(mg.rotvecs, mo.rotvecs)
    np.testing.assert_allclose(err[:, j], [[0, 2, 0]] * 5, atol=1e-6)
    assert err.sum() == pytest.approx(10.0, abs=1e-5)
    # symmetric, and 3-dof joints near the boundary too
    np.testing.assert_allclose(euler_error(mo.rotvecs, mg.rotvecs), err, atol=1e-9)
    gt[:, JOINT_INDEX["lfemur"]] = [10, 88, -20]
    out[:, JOINT_INDEX["lfemur"]] = [10, 92, -20]
    mg = load_amc(write_amc_with(short, asf, tmp_path / "gt.amc", gt), asf)
    mo = load_amc(write_amc_with(short, asf, tmp_path / "out.amc", out), asf)
    assert euler_error(mg.rotvecs, mo.rotvecs)[:, JOINT_INDEX["lfemur"]].sum(axis=1) == pytest.approx([4] * 5)


def test_euler_error_of_identical_and_offset_motions(cmu_walk, tmp_path):
    amc, asf = cmu_walk
    m = load_amc(amc, asf)
    assert euler_error(m.rotvecs, m.rotvecs).max() == 0.0
    raw = raw_euler(amc, asf)
    for joint, dof in (("ltibia", 0), ("lfemur", 2), ("root", 1)):
        off = raw.copy()
        off[:, JOINT_INDEX[joint], dof] += 10.0
        m2 = load_amc(write_amc_with(amc, asf, tmp_path / f"off_{joint}.amc", off), asf)
        err = euler_error(m.rotvecs, m2.rotvecs)
        assert err.mean() == pytest.approx(10.0 / 87.0, abs=1e-6), joint  # per DOF per frame over 87 DOF
        np.testing.assert_allclose(err[:, JOINT_INDEX[joint], dof], 10.0, atol=1e-6)
        err[:, JOINT_INDEX[joint], dof] = 0
        assert err.max() < 1e-6
        # the rotation moved by exactly 10 degrees
        np.testing.assert_allclose(geodesic_error(m.rotvecs, m2.rotvecs)[:, JOINT_INDEX[joint]], 10.0, atol=1e-6)
    # a wrap-around offset (+350 degrees) is a 10 degree error, not 350
    off = raw.copy()
    off[:, JOINT_INDEX["ltibia"], 0] -= 350.0
    m3 = load_amc(write_amc_with(amc, asf, tmp_path / "wrap.amc", off), asf)
    assert euler_error(m.rotvecs, m3.rotvecs).mean() == pytest.approx(10.0 / 87.0, abs=1e-6)


def test_pose_metrics(cmu_walk, tmp_path):
    amc, asf = cmu_walk
    m = load_amc(amc, asf)
    same = pose_metrics(m.skeleton, m.root_pos, m.rotvecs, m.root_pos, m.rotvecs)
    assert same["euler_deg"] == 0 and same["euler_deg_major"] == 0 and same["mpjpe_cm"] == 0
    assert same["geodesic_deg"] < 1e-5 and same["jitter"] == same["jitter_gt"] > 0
    raw = raw_euler(amc, asf)
    raw[:, JOINT_INDEX["ltibia"], 0] += 10.0
    m2 = load_amc(write_amc_with(amc, asf, tmp_path / "knee.amc", raw), asf)
    r = pose_metrics(m.skeleton, m.root_pos, m.rotvecs, m2.root_pos, m2.rotvecs)
    assert r["euler_deg"] == pytest.approx(10 / 87, abs=1e-6)
    assert r["euler_deg_major"] == pytest.approx(10 / (3 * len(MAJOR_INDEX)), abs=1e-6)
    assert r["geodesic_deg"] == pytest.approx(10 / 29, abs=1e-5)
    # bending the knee by 10 degrees moves the ankle by 2 sin(5 deg) * shin, the toes a bit more
    shin = np.linalg.norm(m.skeleton.offsets[JOINT_INDEX["lfoot"]])
    d = root_aligned_error(m.skeleton, m.root_pos, m.rotvecs, m2.root_pos, m2.rotvecs)
    np.testing.assert_allclose(d[:, JOINT_INDEX["lfoot"]], 2 * np.sin(np.radians(5)) * shin, rtol=1e-6)
    assert d[:, JOINT_INDEX["ltibia"]].max() < 1e-12 and d[:, JOINT_INDEX["head"]].max() < 1e-12


def test_jitter_units():
    t = np.arange(50, dtype=float)
    still = np.zeros((50, 29, 3))
    assert jitter(still) == 0.0
    assert np.isnan(jitter(still[:3]))
    cubic = still.copy()
    cubic[:, :, 0] = (t ** 3 / 6.0)[:, None] * 0.01  # third difference: 0.01 m = 1 cm every frame
    assert jitter(cubic) == pytest.approx(1.0)
