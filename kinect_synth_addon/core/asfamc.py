"""Acclaim ASF (skeleton) and AMC (motion) files: CMU and HDM05.

Parse, then map onto the engine's skeleton.  An ASF bone's motion is
``C @ M @ C^T`` in the world-aligned rest frame, with ``C`` the bone's
``axis`` and ``M`` its dof rotations applied in the listed order (for
``dof rx ry rz``: x first, so ``M = Rz Ry Rx``).  Lengths are in the file's
``:units length`` (CMU: 0.45, i.e. 1 unit = 1/0.45 inch); Y-up becomes Z-up.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import MotionFileError
from .motion import Motion
from .naming import FOLDED_ASF_BONES, JOINTS, PARENT_NAMES
from .rotations import Y_UP_TO_Z_UP, euler_to_matrix, matrix_to_rotvec
from .skeleton import N_JOINTS, Skeleton

INCH = 0.0254


@dataclass
class AsfBone:
    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray  # degrees
    axis_order: str
    dofs: tuple
    line: int


@dataclass
class Asf:
    path: str
    name: str = ""
    length_unit: float = 1.0  # file value of ``:units length``
    angle_deg: bool = True
    root_order: tuple = ("TX", "TY", "TZ", "RX", "RY", "RZ")
    root_axis_order: str = "XYZ"
    root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    root_orientation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bones: dict = field(default_factory=dict)
    parent: dict = field(default_factory=dict)  # bone -> parent bone ("root" for the root's children)

    @property
    def metres_per_unit(self) -> float:
        # ":units length 0.45" means file lengths times 1/0.45 are inches.
        return INCH / self.length_unit


def _floats(tokens, path, lineno, what):
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise MotionFileError(path, f"non-numeric value in {what}: {' '.join(tokens)!r}", lineno) from None


def parse_asf(path) -> Asf:
    path = Path(path)
    try:
        text = path.read_text(encoding="latin-1")
    except OSError as e:
        raise MotionFileError(path, f"cannot read: {e.strerror or e}") from None
    asf = Asf(str(path))
    section = None
    bone = None
    in_hier = False
    saw_bonedata = False
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        key = tok[0].lower()
        if key.startswith(":"):
            section = key
            if key == ":name" and len(tok) > 1:
                asf.name = tok[1]
            if key == ":bonedata":
                saw_bonedata = True
            continue
        if section == ":units":
            if key == "length" and len(tok) > 1:
                asf.length_unit = float(_floats(tok[1:2], path, lineno, "units")[0])
                if asf.length_unit <= 0:
                    raise MotionFileError(path, "units length must be positive", lineno)
            elif key == "angle" and len(tok) > 1:
                asf.angle_deg = tok[1].lower().startswith("deg")
        elif section == ":root":
            if key == "order":
                asf.root_order = tuple(t.upper() for t in tok[1:])
            elif key == "axis":
                asf.root_axis_order = tok[1].upper() if len(tok) > 1 else "XYZ"
            elif key == "position":
                asf.root_position = _floats(tok[1:4], path, lineno, "root position")
            elif key == "orientation":
                asf.root_orientation = _floats(tok[1:4], path, lineno, "root orientation")
        elif section == ":bonedata":
            if key == "begin":
                bone = {"line": lineno, "dofs": ()}
            elif key == "end":
                if bone is None or "name" not in bone:
                    raise MotionFileError(path, "bone block without a name", lineno)
                for req in ("direction", "length"):
                    if req not in bone:
                        raise MotionFileError(path, f"bone {bone['name']!r} has no {req}", bone["line"])
                asf.bones[bone["name"]] = AsfBone(
                    bone["name"], bone["direction"], bone["length"], bone.get("axis", np.zeros(3)),
                    bone.get("axis_order", "XYZ"), bone["dofs"], bone["line"])
                bone = None
            elif bone is not None:
                if key == "name":
                    bone["name"] = tok[1]
                elif key == "direction":
                    d = _floats(tok[1:4], path, lineno, "direction")
                    if d.shape != (3,):
                        raise MotionFileError(path, "direction needs 3 numbers", lineno)
                    bone["direction"] = d
                elif key == "length":
                    bone["length"] = float(_floats(tok[1:2], path, lineno, "length")[0])
                elif key == "axis":
                    a = _floats(tok[1:4], path, lineno, "axis")
                    if a.shape != (3,):
                        raise MotionFileError(path, "axis needs 3 angles and an order", lineno)
                    bone["axis"] = a
                    bone["axis_order"] = tok[4].upper() if len(tok) > 4 else "XYZ"
                elif key == "dof":
                    bone["dofs"] = tuple(t.lower() for t in tok[1:])
        elif section == ":hierarchy":
            if key == "begin":
                in_hier = True
            elif key == "end":
                in_hier = False
            elif in_hier:
                for child in tok[1:]:
                    asf.parent[child] = tok[0]
    if not saw_bonedata or not asf.bones:
        raise MotionFileError(path, "not an ASF skeleton: no :bonedata section with bones")
    for child, par in asf.parent.items():
        if child not in asf.bones:
            raise MotionFileError(path, f"hierarchy names unknown bone {child!r}")
        if par != "root" and par not in asf.bones:
            raise MotionFileError(path, f"hierarchy names unknown parent {par!r}")
    return asf


def _dof_rotation(names, values, angle_deg=True):
    """Rotation of dofs applied in the listed order: (T, n) values -> (T, 3, 3)."""
    rot = [(i, n[1].upper()) for i, n in enumerate(names) if n in ("rx", "ry", "rz")]
    T = values.shape[0]
    if not rot:
        return np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
    idx = [i for i, _ in rot][::-1]
    axes = "".join(a for _, a in rot)[::-1]
    ang = values[:, idx]
    if not angle_deg:
        ang = np.degrees(ang)
    return euler_to_matrix(ang, axes)


def _axis_matrix(angles, order):
    """ASF ``axis ax ay az XYZ``: rotations applied in the listed order (X first)."""
    return euler_to_matrix(np.array([angles["XYZ".index(c)] for c in order[::-1]])[None], order[::-1])[0]


def skeleton_from_asf(asf: Asf) -> Skeleton:
    """Rest offsets and bone vectors of the engine's joints, metres, Z-up."""
    missing = [n for n in JOINTS[1:] if n not in asf.bones]
    if missing:
        raise MotionFileError(asf.path, f"not the CMU skeleton topology: missing bones {', '.join(missing)} "
                              f"(other skeletons need a joint map)")
    s = asf.metres_per_unit
    vec = {n: Y_UP_TO_Z_UP @ (b.direction * b.length * s) for n, b in asf.bones.items()}
    offsets = np.zeros((N_JOINTS, 3))
    bones = np.zeros((N_JOINTS, 3))
    for j, n in enumerate(JOINTS):
        if n == "root":
            continue
        bones[j] = vec[n]
        par = asf.parent.get(n)
        off = np.zeros(3)
        # Walk up through folded (fixed) bones to the engine parent.
        while par is not None and par != PARENT_NAMES[n]:
            if par == "root" or par not in FOLDED_ASF_BONES:
                raise MotionFileError(asf.path, f"bone {n!r} hangs from {par!r}, not from {PARENT_NAMES[n]!r} "
                                      f"as in the CMU topology")
            off += vec[par]
            par = asf.parent.get(par)
        if par != "root":
            off += vec[par]
        offsets[j] = off
    return Skeleton(offsets, bones, asf.name or Path(asf.path).stem, {"source": asf.path})


_FRAME_RE = re.compile(r"^\d+$")


def parse_amc(path, asf: Asf):
    """Raw dof values per bone: dict bone -> (T, ndof) and the frame numbers."""
    path = Path(path)
    try:
        text = path.read_text(encoding="latin-1")
    except OSError as e:
        raise MotionFileError(path, f"cannot read: {e.strerror or e}") from None
    ndof = {n: len(b.dofs) for n, b in asf.bones.items()}
    ndof["root"] = len(asf.root_order)
    values = {n: [] for n in ndof}
    frames = []
    current = None  # bones seen in the current frame
    frame_line = 0
    angle_deg = True
    header_done = False

    def close_frame(lineno):
        if current is None:
            return
        missing = [n for n in ndof if ndof[n] > 0 and n not in current]
        if missing:
            raise MotionFileError(path, f"frame {frames[-1]} is incomplete (missing {', '.join(missing[:4])}"
                                  f"{'...' if len(missing) > 4 else ''}): file truncated?", frame_line)

    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            if line.upper().startswith(":RADIANS"):
                angle_deg = False
            continue
        if _FRAME_RE.match(line):
            close_frame(lineno)
            frames.append(int(line))
            current = set()
            frame_line = lineno
            header_done = True
            continue
        if not header_done:
            raise MotionFileError(path, f"expected a frame number, got {line[:40]!r}", lineno)
        tok = line.split()
        name = tok[0]
        if name not in ndof:
            raise MotionFileError(path, f"unknown joint {name!r} (not in {Path(asf.path).name})", lineno)
        if len(tok) - 1 != ndof[name]:
            raise MotionFileError(path, f"joint {name!r} has {len(tok) - 1} values, the skeleton gives it "
                                  f"{ndof[name]} dof", lineno)
        if name in current:
            raise MotionFileError(path, f"joint {name!r} appears twice in frame {frames[-1]}", lineno)
        try:
            vals = [float(t) for t in tok[1:]]
        except ValueError:
            raise MotionFileError(path, f"non-numeric value for joint {name!r}: {' '.join(tok[1:])!r}", lineno) from None
        if not all(np.isfinite(vals)):
            raise MotionFileError(path, f"non-finite value for joint {name!r}", lineno)
        values[name].append(vals)
        current.add(name)
    close_frame(None)
    if not frames:
        raise MotionFileError(path, "no frames (empty or not an AMC file)")
    out = {n: np.array(v, dtype=np.float64).reshape(len(frames), ndof[n]) for n, v in values.items() if ndof[n] > 0}
    return out, np.array(frames), angle_deg


def load_asf(path) -> Skeleton:
    return skeleton_from_asf(parse_asf(path))


def load_amc(amc_path, asf_path, fps: float = 120.0) -> Motion:
    """An AMC clip on the engine's skeleton (with the ASF subject's bone lengths)."""
    asf = parse_asf(asf_path) if not isinstance(asf_path, Asf) else asf_path
    skel = skeleton_from_asf(asf)
    vals, frames, angle_deg = parse_amc(amc_path, asf)
    deg = asf.angle_deg and angle_deg
    T = len(frames)
    A = Y_UP_TO_Z_UP
    local = np.empty((T, N_JOINTS, 3, 3))
    # Root: translation and rotation from its ``order``.
    order = [o.lower() for o in asf.root_order]
    rv = vals["root"]
    trans = np.zeros((T, 3))
    for i, o in enumerate(order):
        if o in ("tx", "ty", "tz"):
            trans[:, "xyz".index(o[1])] = rv[:, i]
    C = _axis_matrix(asf.root_orientation, asf.root_axis_order)
    M = _dof_rotation(order, rv, deg)
    local[:, 0] = A @ (C @ M @ C.T) @ A.T
    root_pos = (trans + asf.root_position) * asf.metres_per_unit @ A.T
    folded = {}
    for name, b in asf.bones.items():
        n = name
        v = vals.get(name)
        if v is None:
            L = np.broadcast_to(np.eye(3), (T, 3, 3))
        else:
            C = _axis_matrix(b.axis, b.axis_order)
            L = C @ _dof_rotation(b.dofs, v, deg) @ C.T
        L = A @ L @ A.T
        if n in FOLDED_ASF_BONES:
            folded[n] = L
            continue
        if n not in JOINTS:
            continue
        local[:, JOINTS.index(n)] = L
    # Fold fixed hip joints into the femurs (identity for CMU/HDM05 files).
    for n, L in folded.items():
        child = "lfemur" if n.startswith("l") else "rfemur"
        j = JOINTS.index(child)
        local[:, j] = L @ local[:, j]
    rotvecs = matrix_to_rotvec(local)
    p = Path(amc_path)
    return Motion(skel, fps, root_pos, rotvecs, p.stem, str(p), {"frames": frames, "asf": asf.path})


def find_asf(amc_path) -> Path:
    """The skeleton of an AMC file: ``HDM_<actor>.asf`` for ``HDM_<actor>_*.amc``,
    ``<subject>.asf`` for ``<subject>_<trial>.amc``, else the only ASF in its folder."""
    p = Path(amc_path)
    folder = p.parent
    stem = p.stem
    cands = []
    m = re.match(r"^(HDM_[A-Za-z]+)_", stem)
    if m:
        cands.append(m.group(1))
    m = re.match(r"^(\d+)_\d+", stem)
    if m:
        cands += [m.group(1), m.group(1).lstrip("0") or "0", m.group(1).zfill(2)]
    asfs = {q.stem: q for q in folder.iterdir() if q.suffix.lower() == ".asf"} if folder.is_dir() else {}
    for c in cands:
        if c in asfs:
            return asfs[c]
    if len(asfs) == 1:
        return next(iter(asfs.values()))
    raise MotionFileError(p, f"cannot tell which skeleton (.asf) this AMC file belongs to: "
                          f"{len(asfs)} ASF files in {folder}; give one with --asf")
