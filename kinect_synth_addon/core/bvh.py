"""BVH files (CMU cgspeed conversion and anything on the CMU topology).

Parse into a joint tree with channels, then map onto the engine's skeleton.
BVH joints have identity rest orientations, so a joint's channel rotation
(the product of its rotation channels in the order listed) is already its
local rotation in the world-aligned rest frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .deps import from_scipy

(Rotation,) = from_scipy("scipy.spatial.transform", "Rotation")  # a scipy that does not load: see core.deps

from .errors import MotionFileError
from .motion import MAX_ABS_VALUE, Motion, read_text_file
from .naming import CMU_BVH_TO_ASF, FOLDED_ASF_BONES, JOINTS, PARENT_NAMES
from .rotations import Y_UP_TO_Z_UP, euler_to_matrix, matrix_to_rotvec
from .skeleton import N_JOINTS, Skeleton, default_skeleton

_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}

# metres per file unit, by plausible rest height in that unit
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}


@dataclass
class BvhJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: tuple = ()
    channel_start: int = 0
    end_site: np.ndarray | None = None
    children: list = field(default_factory=list)
    line: int = 0


@dataclass
class Bvh:
    path: str
    joints: list
    frame_time: float
    values: np.ndarray  # (T, n_channels)

    def index(self, name):
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        return -1


class _Tokens:
    def __init__(self, path, text):
        self.path = path
        self.items = []  # (token, line)
        self.lines = text.splitlines()
        self.pos = 0
        self.motion_line = None
        for lineno, line in enumerate(self.lines, 1):
            if line.strip().upper() == "MOTION":
                self.motion_line = lineno
                break
            for t in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((t, lineno))

    def next(self, what="a token"):
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise MotionFileError(self.path, f"unexpected end of hierarchy, expected {what}", last)
        t = self.items[self.pos]
        self.pos += 1
        return t

    def expect(self, word):
        t, line = self.next(repr(word))
        if t.upper() != word.upper():
            raise MotionFileError(self.path, f"expected {word!r}, got {t!r}", line)
        return line

    def number(self, what):
        t, line = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise MotionFileError(self.path, f"non-numeric {what}: {t!r}", line) from None
        if not np.isfinite(v):
            raise MotionFileError(self.path, f"non-finite {what}: {t!r}", line)
        if abs(v) > MAX_ABS_VALUE:
            raise MotionFileError(self.path, f"{what} {t} is beyond any body (over {MAX_ABS_VALUE:g})", line)
        return v, line


def parse_bvh(path) -> Bvh:
    path = Path(path)
    text = read_text_file(path, "BVH")
    if not text.lstrip().upper().startswith("HIERARCHY"):
        raise MotionFileError(path, "not a BVH file (no HIERARCHY header)", 1)
    toks = _Tokens(path, text)
    toks.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    n_channels = 0

    def parse_joint(parent):
        nonlocal n_channels
        name, line = toks.next("a joint name")
        if name in ("{", "}"):
            raise MotionFileError(path, f"expected a joint name, got {name!r}", line)
        if any(o.name == name for o in joints):
            raise MotionFileError(path, f"duplicate joint name {name!r}", line)
        toks.expect("{")
        j = BvhJoint(name, parent, np.zeros(3), line=line)
        idx = len(joints)
        joints.append(j)
        while True:
            t, tline = toks.next("OFFSET, CHANNELS, JOINT, End Site or }")
            u = t.upper()
            if u == "OFFSET":
                j.offset = np.array([toks.number("OFFSET value")[0] for _ in range(3)])
            elif u == "CHANNELS":
                n, nline = toks.number("channel count")
                if n != int(n) or not 0 <= n <= 6:
                    raise MotionFileError(path, f"channel count of joint {name!r} must be a whole number 0-6, "
                                          f"got {n:g}", nline)
                chans = []
                for _ in range(int(n)):
                    c, cline = toks.next("a channel name")
                    if c.lower() not in _CHANNELS:
                        raise MotionFileError(path, f"unknown channel {c!r} for joint {name!r}", cline)
                    if c.lower() in chans:
                        raise MotionFileError(path, f"channel {c!r} listed twice for joint {name!r}", cline)
                    chans.append(c.lower())
                j.channels = tuple(chans)
                j.channel_start = n_channels
                n_channels += len(chans)
            elif u == "JOINT":
                j.children.append(parse_joint(idx))
            elif u == "END":
                toks.expect("Site")
                toks.expect("{")
                toks.expect("OFFSET")
                j.end_site = np.array([toks.number("End Site OFFSET value")[0] for _ in range(3)])
                toks.expect("}")
            elif u == "}":
                return idx
            else:
                raise MotionFileError(path, f"unexpected {t!r} in joint {name!r}", tline)

    toks.expect("ROOT")
    parse_joint(-1)
    if toks.pos < len(toks.items):
        t, tline = toks.items[toks.pos]
        raise MotionFileError(path, f"unexpected {t!r} after the root joint's closing brace "
                              f"(one ROOT per file, then MOTION)", tline)
    if toks.motion_line is None:
        raise MotionFileError(path, "no MOTION section (file truncated?)", len(toks.lines))
    # MOTION header
    lines = toks.lines
    i = toks.motion_line  # index of the line after MOTION (0-based == motion_line)
    n_frames = frame_time = None
    while i < len(lines) and (n_frames is None or frame_time is None):
        s = lines[i].strip()
        i += 1
        if not s:
            continue
        key, _, val = s.partition(":")
        key = " ".join(key.split())
        try:
            if key.strip().lower() == "frames":
                n_frames = int(val)
                if n_frames < 1:
                    raise MotionFileError(path, f"'Frames:' must be at least 1, got {n_frames}", i)
            elif key.strip().lower() == "frame time":
                frame_time = float(val)
                if not np.isfinite(frame_time) or frame_time <= 0:
                    raise MotionFileError(path, f"frame time must be a positive number, got {val.strip()!r}", i)
                if not 1e-4 <= frame_time <= 10.0:
                    raise MotionFileError(path, f"frame time {val.strip()} s is not a frame rate between 0.1 and "
                                                f"10000 fps", i)
            else:
                raise MotionFileError(path, f"expected 'Frames:' and 'Frame Time:', got {s[:40]!r}", i)
        except ValueError:
            raise MotionFileError(path, f"bad number in {s[:60]!r}", i) from None
    if n_frames is None or frame_time is None:
        raise MotionFileError(path, "MOTION section lacks 'Frames:' or 'Frame Time:'", i)
    data = [(k + 1, l) for k, l in enumerate(lines[i:], start=i) if l.strip()]
    n_read = min(n_frames, len(data))
    # a 'Frames:' count below the lines there are: the whole frames after it are frames too (Blender's importer
    # reads every line), up to anything that is not one (junk after the last frame is left out)
    while n_read < len(data) and len(data[n_read][1].split()) == n_channels and all(
            _isfloat(t) for t in data[n_read][1].split()):
        n_read += 1
    values = np.empty((n_read, n_channels))

    def fault(problem, line, n_good):
        # Keep the frames read before the fault: err.partial is a Bvh of them.
        err = MotionFileError(path, problem, line)
        err.partial = Bvh(str(path), joints, frame_time, values[:n_good].copy())
        return err

    for f, (lineno, l) in enumerate(data[:n_read]):
        tok = l.split()
        if len(tok) != n_channels:
            if f == len(data) - 1 and len(tok) < n_channels and len(data) < n_frames:
                raise fault(f"file truncated in frame {f + 1}: {len(tok)} of {n_channels} values "
                            f"(header says {n_frames} frames)", lineno, f)
            raise fault(f"frame {f + 1} has {len(tok)} values, the hierarchy has {n_channels} channels",
                        lineno, f)
        try:
            values[f] = [float(t) for t in tok]
        except ValueError:
            bad = next(t for t in tok if not _isfloat(t))
            raise fault(f"non-numeric value {bad[:40]!r} in frame {f + 1}", lineno, f) from None
        if not np.all(np.isfinite(values[f])):
            raise fault(f"non-finite value in frame {f + 1}", lineno, f)
        if np.abs(values[f]).max(initial=0.0) > MAX_ABS_VALUE:
            bad = tok[int(np.argmax(np.abs(values[f])))]
            raise fault(f"value {bad[:40]} in frame {f + 1} is beyond any body or angle (over {MAX_ABS_VALUE:g})",
                        lineno, f)
    if len(data) < n_frames:
        last = data[-1][0] if data else i
        raise fault(f"file truncated: header says {n_frames} frames, found {len(data)}", last, n_read)
    return Bvh(str(path), joints, frame_time, values)


def bvh_seconds(path) -> float | None:
    """A BVH clip's length in seconds from its MOTION header (``Frames:`` times ``Frame Time:``), the frames not
    read; None when the header does not say."""
    frames = None
    with open(path, "rb") as f:
        for raw in f:
            key, _, value = raw.decode("latin-1").strip().partition(":")
            key = key.strip().lower()
            try:
                if key == "frames":
                    frames = int(value)
                elif key == "frame time":
                    return frames * float(value) if frames is not None else None
            except ValueError:
                return None
    return None


def _isfloat(t):
    try:
        float(t)
        return True
    except ValueError:
        return False


def joint_rotations(bvh: Bvh, j: BvhJoint) -> np.ndarray:
    """(T, 3, 3) rotation of a joint from its rotation channels, in listed order."""
    rot = [(k, c[0].upper()) for k, c in enumerate(j.channels) if c.endswith("rotation")]
    T = bvh.values.shape[0]
    if not rot:
        return np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
    cols = [j.channel_start + k for k, _ in rot]
    return euler_to_matrix(bvh.values[:, cols], "".join(a for _, a in rot))


def joint_translation(bvh: Bvh, j: BvhJoint) -> np.ndarray | None:
    cols = {c[0]: j.channel_start + k for k, c in enumerate(j.channels) if c.endswith("position")}
    if not cols:
        return None
    out = np.zeros((bvh.values.shape[0], 3))
    for axis, col in cols.items():
        out[:, "xyz".index(axis)] = bvh.values[:, col]
    return out


def _mean_rotation(R: np.ndarray) -> np.ndarray:
    """The chordal mean of rotation matrices (T, 3, 3) -> (3, 3)."""
    if np.allclose(R, np.eye(3)):
        return np.eye(3)
    return Rotation.from_matrix(R).mean().as_matrix()


def guess_unit(height_in_file_units: float) -> str:
    """The length unit a skeleton of this rest height is most plausibly in."""
    h = height_in_file_units
    if h < 4:
        return "m"
    if h < 45:
        return "cmu"
    if h < 110:
        return "inch"
    if h < 400:
        return "cm"
    return "mm"


def _cmu_names(bvh: Bvh):
    """Map BVH joint index -> ASF-style name for CMU-topology files, or raise."""
    names = {}
    for i, j in enumerate(bvh.joints):
        asf = CMU_BVH_TO_ASF.get(j.name)
        if asf is None and j.name in JOINTS + FOLDED_ASF_BONES:
            asf = j.name
        if asf is not None:
            names[i] = asf
    found = set(names.values())
    missing = [n for n in JOINTS if n not in found]
    if missing:
        raise MotionFileError(bvh.path, f"not the CMU skeleton topology: no joint for {', '.join(missing[:6])}"
                              f"{'...' if len(missing) > 6 else ''} (other skeletons need a joint map)")
    return names


def load_bvh(path, units: str = "auto") -> Motion:
    """A BVH clip on the CMU topology as a :class:`Motion` (metres, Z-up).

    On a fault in the frame data the :class:`MotionFileError` carries the
    frames read before it as ``err.partial`` (a :class:`Motion`, or None).
    """
    try:
        bvh = parse_bvh(path)
    except MotionFileError as e:
        part = getattr(e, "partial", None)
        e.partial = None
        if isinstance(part, Bvh) and len(part.values):
            try:
                e.partial = _motion_from_bvh(part, path, units)
            except MotionFileError:
                pass
        raise
    return _motion_from_bvh(bvh, path, units)


def _motion_from_bvh(bvh: Bvh, path, units: str) -> Motion:
    names = _cmu_names(bvh)
    by_name = {v: k for k, v in names.items()}
    A = Y_UP_TO_Z_UP
    # rest geometry in file units
    rest = {}
    for i, j in enumerate(bvh.joints):
        rest[i] = j.offset + (rest[j.parent] if j.parent >= 0 else 0)
    ys = [p[1] for p in rest.values()] + [rest[i][1] + j.end_site[1] for i, j in enumerate(bvh.joints)
                                         if j.end_site is not None]
    height = max(ys) - min(ys)
    unit = guess_unit(height) if units == "auto" else units
    if unit not in UNIT_SCALES:
        raise MotionFileError(path, f"unknown units {unit!r}; one of {', '.join(UNIT_SCALES)}")
    s = UNIT_SCALES[unit]
    T = bvh.values.shape[0]
    local = np.empty((T, N_JOINTS, 3, 3))
    offsets = np.zeros((N_JOINTS, 3))
    bones = np.zeros((N_JOINTS, 3))
    for jn, name in enumerate(JOINTS):
        i = by_name[name]
        j = bvh.joints[i]
        local[:, jn] = A @ joint_rotations(bvh, j) @ A.T
        if name == "root":
            continue
        off = j.offset.copy()
        par = j.parent
        while par >= 0 and names.get(par) != PARENT_NAMES[name]:
            if names.get(par) not in FOLDED_ASF_BONES:
                raise MotionFileError(path, f"joint {j.name!r} does not hang from the CMU parent "
                                      f"{PARENT_NAMES[name]!r}", j.line)
            # Fold a fixed hip joint: its rotation goes into its child.  Where the
            # file animates it (cgspeed's BVH do, by up to ~13 degrees, so the
            # pelvis is not rigid there) the child's offset is turned by its
            # mean rotation: the closest fixed hip the 87-DOF rig can hold.
            Rp = joint_rotations(bvh, bvh.joints[par])
            local[:, jn] = (A @ Rp @ A.T) @ local[:, jn]
            off = _mean_rotation(Rp) @ off + bvh.joints[par].offset
            par = bvh.joints[par].parent
        offsets[jn] = A @ (off * s)
    for jn, name in enumerate(JOINTS):
        j = bvh.joints[by_name[name]]
        child = next((c for c in j.children if PARENT_NAMES.get(names.get(c, ""), None) == name), None)
        if child is not None:
            bones[jn] = offsets[JOINTS.index(names[child])]
        elif j.end_site is not None:
            bones[jn] = A @ (j.end_site * s)
    # Leaf bones the file gives no length (cgspeed's End Sites are all zero): the
    # reference skeleton's, scaled to this subject, so that end points such as
    # the middle of the head sit where they do on ASF skeletons.
    leaves = set(JOINTS) - set(PARENT_NAMES.values())
    filled = [n for jn, n in enumerate(JOINTS) if n in leaves and np.linalg.norm(bones[jn]) < 1e-9]
    if filled:
        ref = default_skeleton()
        size = np.linalg.norm(offsets, axis=1).sum() / np.linalg.norm(ref.offsets, axis=1).sum()
        for n in filled:
            bones[JOINTS.index(n)] = ref.bone_vectors[JOINTS.index(n)] * size
    root = bvh.joints[by_name["root"]]
    tr = joint_translation(bvh, root)
    root_pos = ((tr if tr is not None else np.zeros((T, 3))) + root.offset) * s @ A.T
    p = Path(path)
    skel = Skeleton(offsets, bones, p.stem, {"source": str(p), "units": unit, "filled_bones": filled})
    return Motion(skel, 1.0 / bvh.frame_time, root_pos, matrix_to_rotvec(local), p.stem, str(p),
                  {"units": unit})
