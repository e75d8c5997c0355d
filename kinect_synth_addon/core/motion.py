"""A clip of poses on the engine's skeleton."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import KinectSynthError
from .rotations import slerp_rotvecs
from .skeleton import N_JOINTS, Skeleton


@dataclass
class Motion:
    """T poses of one subject: root translation (T, 3) and local rotations (T, 29, 3)."""

    skeleton: Skeleton
    fps: float
    root_pos: np.ndarray
    rotvecs: np.ndarray
    name: str = ""
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.root_pos = np.asarray(self.root_pos, dtype=np.float64).reshape(-1, 3)
        self.rotvecs = np.asarray(self.rotvecs, dtype=np.float64).reshape(-1, N_JOINTS, 3)

    def __len__(self) -> int:
        return int(self.rotvecs.shape[0])

    @property
    def duration(self) -> float:
        return len(self) / self.fps if self.fps else 0.0

    def positions(self) -> np.ndarray:
        return self.skeleton.fk(self.root_pos, self.rotvecs)

    def slice(self, start: int, stop: int) -> "Motion":
        return Motion(self.skeleton, self.fps, self.root_pos[start:stop], self.rotvecs[start:stop],
                      self.name, self.source, dict(self.meta))

    def resampled(self, fps: float) -> "Motion":
        """The clip at another frame rate (slerp between neighbouring frames)."""
        if abs(fps - self.fps) < 1e-9 or len(self) < 2:
            return self
        if not (np.isfinite(fps) and fps > 0 and np.isfinite(self.fps) and self.fps > 0):
            raise KinectSynthError(f"{self.name or 'motion'}: cannot resample {self.fps:g} fps to {fps:g} fps")
        if (len(self) - 1) * fps / self.fps > 10_000_000:
            raise KinectSynthError(f"{self.name or 'motion'}: {len(self)} frames at {self.fps:g} fps would be more "
                                   f"than 10 million at {fps:g} fps")
        n_out = int(np.floor((len(self) - 1) * fps / self.fps)) + 1
        t = np.arange(n_out) * (self.fps / fps)
        i0 = np.minimum(np.floor(t).astype(np.int64), len(self) - 1)
        i1 = np.minimum(i0 + 1, len(self) - 1)
        a = t - i0
        if np.allclose(a, 0.0):  # integer ratio: just pick frames
            return Motion(self.skeleton, fps, self.root_pos[i0], self.rotvecs[i0], self.name, self.source, dict(self.meta))
        root = self.root_pos[i0] * (1 - a)[:, None] + self.root_pos[i1] * a[:, None]
        rv = slerp_rotvecs(self.rotvecs[i0], self.rotvecs[i1], np.repeat(a[:, None], N_JOINTS, axis=1))
        return Motion(self.skeleton, fps, root, rv, self.name, self.source, dict(self.meta))


# No offset, position (any unit: 1e6 cm is 10 km) or angle (degrees: thousands of turns) in a real
# motion file (BVH, AMC) comes near this; a value beyond it is corruption, not motion.
MAX_ABS_VALUE = 1e6


def read_text_file(path, kind: str) -> str:
    """The text of a motion file: UTF-8 (a leading BOM dropped) or Latin-1.

    Raises :class:`MotionFileError` if the file cannot be read or holds binary
    data (NUL bytes) rather than ``kind`` text.
    """
    from .errors import MotionFileError

    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise MotionFileError(path, f"cannot read: {e.strerror or e}") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    if b"\x00" in raw[:65536]:
        line = raw[: raw.index(b"\x00")].count(b"\n") + 1
        raise MotionFileError(path, f"binary data (NUL bytes), not a text {kind} file", line)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def file_end_lines(path, n_bytes: int = 65536) -> tuple[list, list]:
    """The non-blank lines (stripped) in the first and in the last ``n_bytes`` of a text file: a cheap look at
    a long take's first and last frames, the rest of the file not read.  The last line may be cut short
    (a take being written), the first of the tail is cut where the tail begins: a line of the head or tail
    lists that does not parse is to be skipped."""
    with open(path, "rb") as f:
        head = f.read(n_bytes)
        size = f.seek(0, 2)
        f.seek(max(size - n_bytes, len(head)))
        tail = head + f.read() if size <= 2 * n_bytes else f.read()
    lines = [[s for s in (ln.strip() for ln in part.decode("latin-1").splitlines()) if s] for part in (head, tail)]
    return lines[0], lines[1]


def load_motion(path, asf=None, joint_map=None, **kw) -> Motion:
    """Load a BVH or AMC file (AMC finds its ASF: see :func:`asfamc.find_asf`).

    An AMC is read at its rate from CMU's trial table or an HDM05 name (:func:`.catalog.file_fps`;
    120 fps when neither gives one) unless ``fps`` is given.
    A BVH of another skeleton (Bandai, Daz, Mixamo, Rokoko...) goes through a
    joint map (:mod:`.jointmap`): ``joint_map`` names a preset or a JSON file;
    when None, the library's own map file in the BVH's folder or one above it
    (:func:`.jointmap.find_library_map`), else the preset detected from the
    file's joint names.
    """
    from pathlib import Path

    from .errors import MotionFileError

    p = Path(path)
    ext = p.suffix.lower()
    if ext == ".bvh":
        from .bvh import load_bvh
        from .jointmap import find_library_map, load_mapped_bvh

        if joint_map is None:
            joint_map = find_library_map(p)
        if joint_map is not None:
            return load_mapped_bvh(p, joint_map, **kw)
        try:
            return load_bvh(p, **kw)
        except MotionFileError as e:
            if "not the CMU skeleton topology" not in e.problem:
                raise
        return load_mapped_bvh(p, None, **kw)
    if ext == ".amc":
        from .asfamc import find_asf, load_amc
        from .catalog import file_fps

        kw.setdefault("fps", file_fps(p))  # an AMC has no rate: CMU's trial table's, or an HDM05 name's
        return load_amc(p, asf if asf is not None else find_asf(p), **kw)
    raise MotionFileError(p, f"unsupported motion file type {p.suffix!r} (expected .bvh or .amc)")


def inspect_motion(path) -> dict:
    """What ``scripts/inspect_recording.py`` says of a mocap clip (.bvh, .amc), read as the Bake and the batch
    read it (:func:`load_motion`): its frames, rate and duration, the file's own joints, the skeleton or joint
    map it is read with, its units and its problems (``warnings``).  A file that cannot be read raises the
    reader's error (``file:line: problem``), as the bake would."""
    import os

    from .catalog import file_fps

    p = Path(path)
    m = load_motion(p)
    info = {"path": os.fspath(p), "format": p.suffix.lower().lstrip(".")}
    warnings = []
    if info["format"] == "bvh":
        from .bvh import parse_bvh
        from .jointmap import find_library_map

        names = [j.name for j in parse_bvh(p).joints]
        library, used = find_library_map(p), m.meta.get("joint_map")
        info["description"] = "BVH motion clip"
        info["skeleton"] = ("the CMU skeleton's joints, by name (no joint map)" if used is None else
                            f"joint map {used!r} from {library}" if library is not None else
                            f"joint map {used!r}, the preset its joint names fit")
    else:
        from .asfamc import parse_asf

        asf = parse_asf(m.meta["asf"])
        names = ["root", *asf.bones]
        info["description"] = "ASF/AMC motion clip"
        info["skeleton"] = m.meta["asf"]
        info["units"] = f"{asf.metres_per_unit * 100:.2f} cm per ASF length unit"
        if not file_fps(p, default=0.0):  # load_motion's rate: CMU's trial table, or an HDM05 name's
            warnings.append(f"AMC files carry no frame rate, and neither CMU's trial table nor the file name gives "
                            f"this one's: read at {m.fps:g} fps")
    info.update({"frames": len(m), "duration": m.duration, "fps": m.fps, "joint_names": names,
                 "units": info.get("units") or m.meta.get("units"),
                 "bake": "a stand-in performer (its control points by FK; the paper's six with joints auto), "
                         "or its own poses with clip mode",
                 "warnings": warnings})
    return info

