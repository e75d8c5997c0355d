"""The motion database: real mocap as flat arrays, cached on disk.

A struct of arrays (after orangeduck's Motion-Matching): per frame the
heading-normalised pose, the root height and the body-frame positions of
the 20 sensor joints computed by FK with the clip's own skeleton; per clip
its frame range, name, source file, class, actor and skeleton.  Queries never
cross clip boundaries.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .catalog import actor_of, file_class
from .errors import KinectSynthError, MotionFileError
from .motion import load_motion
from .naming import KINECT_V1_JOINTS
from .rotations import matrix_to_rotvec, rotvec_to_matrix, wrap_rad, yaw_matrix
from .skeleton import (FORWARD, Skeleton, global_rotations_frames_last, mean_skeleton, positions_frames_last,
                       sensor_specs)

DB_VERSION = 4
# the temporary file a cache save writes (MotionDatabase.save): "<cache name>.<pid>.<thread id>.tmp"
_SAVE_TMP = re.compile(r"^(?P<cache>.+\.npz)\.(?P<pid>\d+)\.\d+\.tmp$")
MOTION_SUFFIXES = (".bvh", ".amc")


class BuildCancelled(KinectSynthError):
    """The user cancelled a database build."""


def body_heading(R_root: np.ndarray) -> np.ndarray:
    """Heading (radians about +Z, 0 = facing -Y) of root rotations (..., 3, 3).

    Uses both the forward axis and the lateral axis projected on the ground,
    so it stays defined when the body pitches (lying on the back) or rolls.
    """
    f = R_root @ FORWARD
    lat = R_root @ np.array([1.0, 0.0, 0.0])
    # lateral (left) axis turned to forward: left x up
    f2 = np.stack([lat[..., 1], -lat[..., 0]], axis=-1)
    v = f[..., :2] + f2
    return wrap_rad(np.arctan2(v[..., 1], v[..., 0]) - np.arctan2(FORWARD[1], FORWARD[0]))


def normalise_heading(root_pos: np.ndarray, rotvecs: np.ndarray):
    """Remove each frame's heading and horizontal position.

    Returns (heading (T,), root rotations with heading removed as rotvecs (T,3)).
    """
    R = rotvec_to_matrix(rotvecs[:, 0])
    h = body_heading(R)
    Rn = yaw_matrix(-h) @ R
    return h, matrix_to_rotvec(Rn)


def collect_motion_files(sources, what: str = "database source") -> list[Path]:
    """Motion files from a list of files and folders (folders searched recursively); ``what`` says in
    an error what the sources are for (a missing path: "test clip /x.amc does not exist")."""
    out = []
    for s in sources:
        p = Path(s).expanduser()
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in MOTION_SUFFIXES)
        elif p.is_file():
            if p.suffix.lower() not in MOTION_SUFFIXES:
                raise MotionFileError(p, "not a motion file (.bvh or .amc)")
            out.append(p)
        else:
            raise KinectSynthError(f"{what} {p} does not exist")
    # de-duplicate, keep order
    seen, uniq = set(), []
    for p in out:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(p)
    return uniq


def _check_sources(sources, files) -> None:
    """A database needs sources, and a motion file in them (``files``: theirs)."""
    if not sources:
        raise KinectSynthError("no database sources: give folders or files of motion clips (.bvh, .amc)")
    if not files:
        raise KinectSynthError("no motion files (.bvh, .amc) in the database sources: "
                               + ", ".join(str(s) for s in sources))


def file_dependencies(path, folders: dict | None = None) -> list[Path]:
    """The files a motion file is read with: an AMC's skeleton (.asf), a BVH's library joint map
    (``folders``: as :func:`.jointmap.find_library_map` takes it)."""
    from .asfamc import find_asf
    from .jointmap import find_library_map

    p = Path(path)
    if p.suffix.lower() == ".amc":
        try:
            return [find_asf(p)]
        except MotionFileError:  # reported when the file is loaded
            return []
    found = find_library_map(p, folders) if p.suffix.lower() == ".bvh" else None
    return [found] if found else []


def sources_key(files, settings: dict) -> str:
    """A cache key: the settings, and each motion file and the files it is read with (path, size, time)."""
    h = hashlib.sha256()
    h.update(json.dumps({"version": DB_VERSION, **settings}, sort_keys=True).encode())
    folders = {}
    for p in files:
        for q in (p, *file_dependencies(p, folders)):
            st = Path(q).stat()
            h.update(f"{Path(q).resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


# The largest database whose global rotations are kept for replaying skeletons on it (about 200k frames).
GLOBAL_ROTATIONS_MAX_BYTES = 512 * 2 ** 20


# The arrays of a cache file: (their kind, their shape with N frames and C clips).
_CACHE_ARRAYS = {"rotvecs": ("f", ("N", 29, 3)), "root_height": ("f", ("N",)), "root_motion": ("f", ("N", 3)),
                 "features": ("f", ("N", len(KINECT_V1_JOINTS), 3)), "clip_starts": ("i", ("C",)),
                 "clip_stops": ("i", ("C",)), "clip_skeleton": ("i", ("C",))}


def _cache_fields(header: dict, arrays: dict) -> dict:
    """The database's fields from a cache file's header, checked with its arrays: a ValueError (or a
    KeyError, TypeError) saying what does not fit."""
    sizes = {"N": len(arrays["rotvecs"]), "C": len(arrays["clip_starts"])}
    for name, (kind, shape) in _CACHE_ARRAYS.items():
        a = arrays[name]
        want = tuple(sizes.get(d, d) for d in shape)
        if a.dtype.kind != kind or a.shape != want:
            raise ValueError(f"array {name!r} is {a.dtype} {a.shape}, expected {'float' if kind == 'f' else 'int'} "
                             f"{want}")
        if kind == "f" and not np.isfinite(a).all():
            raise ValueError(f"array {name!r} has values that are not finite")
    starts, stops, N = arrays["clip_starts"], arrays["clip_stops"], sizes["N"]
    if not (sizes["C"] and starts[0] == 0 and stops[-1] == N and (stops > starts).all()
            and (starts[1:] == stops[:-1]).all()):
        raise ValueError(f"the clips' frame ranges do not cover the {N} frames")
    skeletons = [Skeleton.from_dict(d) for d in header["skeletons"]]
    if not all(np.isfinite(sk.offsets).all() and np.isfinite(sk.bone_vectors).all() for sk in skeletons):
        raise ValueError("a skeleton's bone lengths are not finite")
    if not (0 <= arrays["clip_skeleton"]).all() or not (arrays["clip_skeleton"] < len(skeletons)).all():
        raise ValueError(f"clips use skeletons beyond its {len(skeletons)}")
    fps = header["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (0 < fps < float("inf")):
        raise ValueError(f"fps {fps!r} is not a positive number")
    fields = {"fps": float(fps), "skeletons": skeletons, "meta": header.get("meta", {}),
              "clip_origins": header.get("clip_origins", [])}
    if not isinstance(fields["meta"], dict):
        raise ValueError("its meta is not an object")
    for name in ("clip_names", "clip_sources", "clip_classes", "clip_actors", "clip_origins"):
        value = header[name] if name != "clip_origins" else fields["clip_origins"]
        if not isinstance(value, list) or len(value) != sizes["C"] and not (name == "clip_origins" and not value):
            raise ValueError(f"{name!r} does not list its {sizes['C']} clips")
        fields[name] = value
    return fields


@dataclass
class MotionDatabase:
    fps: float
    rotvecs: np.ndarray  # (N, 29, 3) float32, root rotation heading-normalised
    root_height: np.ndarray  # (N,) float32, metres (the clip actor's)
    root_motion: np.ndarray  # (N, 3) float32: body-frame root velocity x, y (m/s) and yaw rate (rad/s)
    features: np.ndarray  # (N, 20, 3) float32: body-frame sensor joints, the clip's own skeleton
    clip_starts: np.ndarray  # (C,) int64
    clip_stops: np.ndarray  # (C,) int64
    clip_names: list
    clip_sources: list
    clip_classes: list
    clip_actors: list
    clip_skeleton: np.ndarray  # (C,) int64 index into skeletons
    skeletons: list
    meta: dict = field(default_factory=dict)
    clip_origins: list = field(default_factory=list)  # per clip: the library / joint map it came through

    # ------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.rotvecs.shape[0])

    @property
    def n_clips(self) -> int:
        return len(self.clip_starts)

    def frame_clip(self, i):
        return np.searchsorted(self.clip_stops, np.asarray(i), side="right")

    def frame_leg_length(self) -> np.ndarray:
        legs = np.array([s.leg_length() for s in self.skeletons])
        per_clip = legs[self.clip_skeleton]
        return np.repeat(per_clip, self.clip_stops - self.clip_starts)

    def reference_skeleton(self) -> Skeleton:
        return mean_skeleton(self.skeletons, "database-mean")

    def poses(self, idx) -> np.ndarray:
        """Flat pose vectors (k, 87) of frames ``idx`` (float64)."""
        return self.rotvecs[idx].reshape(len(idx), -1).astype(np.float64)

    def features_for(self, skeleton: Skeleton | None, joints=KINECT_V1_JOINTS, chunk: int = 65536) -> np.ndarray:
        """Body-frame sensor joints of every frame, (N, J, 3) float32.

        With a skeleton, the database's poses are replayed on it (the
        performer's bone lengths) and root heights scaled by leg length;
        without, each clip's own skeleton (the stored features).
        """
        cols = [KINECT_V1_JOINTS.index(j) for j in joints]
        if skeleton is None:
            return np.ascontiguousarray(self.features[:, cols])
        specs = sensor_specs(joints)
        out = np.empty((len(self), len(joints), 3), dtype=np.float32)
        heights = self.root_height / self.frame_leg_length() * skeleton.leg_length()
        G = self._global_rotations()
        if G is not None:  # the rotations replayed once; only the positions depend on the skeleton
            root = np.zeros((len(self), 3))
            root[:, 2] = heights
            P = positions_frames_last(G, root, skeleton.offsets)
            idx = np.array([j for j, _ in specs])
            t = np.array([t for _, t in specs], dtype=np.float64)
            pts = P[idx] + np.einsum("jabn,jb->jan", G[idx], t[:, None] * skeleton.bone_vectors[idx]
                                     + skeleton.marker_offsets(joints))
            out[:] = np.moveaxis(pts, -1, 0)
            return out
        for a in range(0, len(self), chunk):
            b = min(a + chunk, len(self))
            root = np.zeros((b - a, 3))
            root[:, 2] = heights[a:b]
            P, G = skeleton.fk(root, self.rotvecs[a:b].astype(np.float64), return_rotations=True)
            out[a:b] = skeleton.points(P, G, specs, skeleton.marker_offsets(joints))
        return out

    def _global_rotations(self):
        """(29, 3, 3, N) every frame's global joint rotations, frames last, made on first use and
        kept while the database lives (they are the same for every skeleton: each calibration
        round and synthesizer replays only positions on them); None for a database too large to
        keep them (:data:`GLOBAL_ROTATIONS_MAX_BYTES`)."""
        if len(self) * 29 * 9 * 8 > GLOBAL_ROTATIONS_MAX_BYTES:
            return None
        return self.cached("global rotations", lambda: global_rotations_frames_last(
            np.moveaxis(rotvec_to_matrix(self.rotvecs.astype(np.float64)), 0, -1)))

    def cached(self, key, make):
        """``make()``, made once per database object and key and kept while it lives (figures that
        depend only on the database: every synthesizer and calibration round on it shares them).
        A database's frames are not changed once it is built."""
        cache = self.__dict__.setdefault("_derived", {})
        if key not in cache:
            cache[key] = make()
        return cache[key]

    def scaled_root_height(self, skeleton: Skeleton | None) -> np.ndarray:
        if skeleton is None:
            return self.root_height.astype(np.float64)
        return (self.root_height / self.frame_leg_length() * skeleton.leg_length()).astype(np.float64)

    def summary(self) -> str:
        cls = {}
        for c, a, b in zip(self.clip_classes, self.clip_starts, self.clip_stops):
            cls[c] = cls.get(c, 0) + int(b - a)
        parts = ", ".join(f"{k} {v}" for k, v in sorted(cls.items()))
        return f"{len(self)} frames in {self.n_clips} clips at {self.fps:g} fps ({parts})"

    # ------------------------------------------------------------------
    @classmethod
    def from_motions(cls, motions, fps: float = 30.0, classes=None, actors=None, progress=None, cancel=None):
        motions = list(motions)
        if not motions:
            raise KinectSynthError("the database has no motion clips")
        rot, hgt, rmo, feats = [], [], [], []
        starts, stops, names, sources, clss, acts, skel_idx, skels = [], [], [], [], [], [], [], []
        origins = []
        skel_key = {}
        n = 0
        specs = sensor_specs(KINECT_V1_JOINTS)
        for ci, m in enumerate(motions):
            if cancel is not None and cancel():
                raise BuildCancelled("database build cancelled")
            m = m.resampled(fps)
            if len(m) < 3:
                continue
            h, root_rv = normalise_heading(m.root_pos, m.rotvecs)
            rv = m.rotvecs.copy()
            rv[:, 0] = root_rv
            root = np.zeros((len(m), 3))
            root[:, 2] = m.root_pos[:, 2]
            P, G = m.skeleton.fk(root, rv, return_rotations=True)
            feats.append(m.skeleton.points(P, G, specs).astype(np.float32))
            # body-frame root velocity and yaw rate (central differences)
            d = np.gradient(m.root_pos[:, :2], axis=0) * fps
            c, s = np.cos(-h), np.sin(-h)
            vel = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=1)
            yaw_rate = np.gradient(np.unwrap(h)) * fps
            rmo.append(np.concatenate([vel, yaw_rate[:, None]], axis=1).astype(np.float32))
            rot.append(rv.astype(np.float32))
            hgt.append(m.root_pos[:, 2].astype(np.float32))
            key = m.skeleton.offsets.tobytes() + m.skeleton.bone_vectors.tobytes()
            if key not in skel_key:
                skel_key[key] = len(skels)
                skels.append(m.skeleton)
            skel_idx.append(skel_key[key])
            starts.append(n)
            n += len(m)
            stops.append(n)
            names.append(m.name)
            sources.append(m.source)
            clss.append(classes[ci] if classes else file_class(m.source or m.name))
            acts.append(actors[ci] if actors else actor_of(m.source or m.name))
            origins.append(m.meta.get("origin", "cmu"))
            if progress:
                progress(0.6 + 0.4 * (ci + 1) / len(motions), f"features {ci + 1}/{len(motions)}")
        if n == 0:
            raise KinectSynthError("the database clips are all shorter than 3 frames")
        return cls(
            fps=float(fps),
            rotvecs=np.concatenate(rot),
            root_height=np.concatenate(hgt),
            root_motion=np.concatenate(rmo),
            features=np.concatenate(feats),
            clip_starts=np.array(starts, dtype=np.int64),
            clip_stops=np.array(stops, dtype=np.int64),
            clip_names=names,
            clip_sources=sources,
            clip_classes=clss,
            clip_actors=acts,
            clip_skeleton=np.array(skel_idx, dtype=np.int64),
            skeletons=skels,
            clip_origins=origins,
        )

    @classmethod
    def build(cls, sources, fps: float = 30.0, exclude=(), progress=None, cancel=None, strict: bool = False):
        """Load every motion file in ``sources`` (files and folders) into a database.

        ``exclude``: files never to include (held-out test clips); a file
        that fails to load is skipped with a warning (or raises when ``strict``).
        """
        sources = list(sources)
        files = collect_motion_files(sources)
        excl = {Path(e).resolve() for e in exclude}
        skipped = [p for p in files if p.resolve() in excl]
        files = [p for p in files if p.resolve() not in excl]
        _check_sources(sources, files)
        motions, warnings = [], []
        t0 = time.perf_counter()
        for i, p in enumerate(files):
            if cancel is not None and cancel():
                raise BuildCancelled("database build cancelled")
            try:
                m = load_motion(p)  # an AMC at its rate (catalog.file_fps)
                motions.append(m)
            except MotionFileError as e:
                if strict:
                    raise
                warnings.append(str(e))
            if progress:
                progress(0.6 * (i + 1) / len(files), f"loaded {i + 1}/{len(files)}: {p.name}")
        if not motions:
            more = f" (and {len(warnings) - 1} more)" if len(warnings) > 1 else ""
            raise KinectSynthError(f"none of the {len(files)} motion file(s) in the database sources could be "
                                   f"read: {warnings[0]}{more}")
        db = cls.from_motions(motions, fps=fps, progress=progress, cancel=cancel)
        db.meta.update({
            "warnings": warnings,
            "excluded": [str(p) for p in skipped],
            "build_seconds": time.perf_counter() - t0,
        })
        return db

    # ------------------------------------------------------------------
    def save(self, path, key: str = "") -> None:
        """Write the cache: to a temporary file beside ``path``, renamed over it when complete, so a reader
        never sees half a file; a save that fails or is interrupted removes the temporary file.  The temporary
        files of saves whose process was killed (``kill -9``, a crash) are removed first
        (:func:`remove_dead_saves`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_dead_saves(path)
        header = {
            "version": DB_VERSION, "key": key, "fps": self.fps,
            "clip_names": self.clip_names, "clip_sources": self.clip_sources,
            "clip_classes": self.clip_classes, "clip_actors": self.clip_actors, "clip_origins": self.clip_origins,
            "skeletons": [s.to_dict() for s in self.skeletons], "meta": self.meta,
        }
        # a private temporary name: two processes building the same cache never share it
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez(f, header=np.array(json.dumps(header)), rotvecs=self.rotvecs, root_height=self.root_height,
                         root_motion=self.root_motion, features=self.features, clip_starts=self.clip_starts,
                         clip_stops=self.clip_stops, clip_skeleton=self.clip_skeleton)
            os.replace(tmp, path)
        except BaseException:  # a full disk, Ctrl-C (the batch's SIGTERM too): no half-written file left beside it
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    @classmethod
    def load(cls, path, key: str | None = None) -> "MotionDatabase":
        """Load a cache file; raises KinectSynthError if it is stale (version or key) or damaged.

        Damaged is anything but what :meth:`save` writes: a file cut short or with bytes changed (the zip's
        checksums), arrays missing or of the wrong shape or kind, values that are not finite, a header
        that does not describe them: the error names the file and what is wrong (load_or_build rebuilds).
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(str(z["header"])) if "header" in z.files else None
                if not isinstance(header, dict):
                    raise ValueError("no header describing the database")
                if header.get("version") != DB_VERSION:
                    raise KinectSynthError(f"{path}: database cache version {header.get('version')} "
                                           f"is not {DB_VERSION}; rebuild it")
                if key is not None and header.get("key") != key:
                    raise KinectSynthError(f"{path}: database cache is out of date with its sources")
                arrays = {k: z[k] for k in _CACHE_ARRAYS}
            fields = _cache_fields(header, arrays)
        except KinectSynthError:
            raise
        except Exception as e:  # noqa: BLE001 - the zip, .npy and JSON layers have many faults: all one here
            raise KinectSynthError(f"{path}: not a readable database cache ({type(e).__name__}: {e})") from None
        db = cls(**fields, **arrays)
        db.meta["cache_key"] = header.get("key")
        return db

    @classmethod
    def load_or_build(cls, sources, cache=None, fps: float = 30.0, exclude=(), progress=None, cancel=None,
                      rebuild: bool = False) -> "MotionDatabase":
        """The cached database of ``sources``, rebuilt when sources or settings changed.

        ``cache``: a file path, or a folder (a file named by the sources' key
        goes there), or None for the user cache folder.
        """
        from .paths import cache_dir

        sources = list(sources)
        files = collect_motion_files(sources)
        _check_sources(sources, files)
        excl = sorted(str(Path(e).resolve()) for e in exclude)
        key = sources_key(files, {"fps": fps, "exclude": excl})
        if cache is None:
            cache = cache_dir()
        cache = Path(cache)
        path = cache / f"motiondb-{key}.npz" if cache.is_dir() or cache.suffix == "" else cache
        if path.is_file() and not rebuild:
            try:
                db = cls.load(path, key=key)
                if progress:
                    progress(1.0, f"loaded cached database {path.name}")
                db.meta["cache_path"] = str(path)
                db.meta["from_cache"] = True
                return db
            except KinectSynthError:
                pass  # stale: rebuild below
        db = cls.build(files, fps=fps, exclude=exclude, progress=progress, cancel=cancel)
        db.save(path, key=key)
        db.meta["cache_path"] = str(path)
        db.meta["from_cache"] = False
        return db


def _process_alive(pid: int) -> bool:
    """False only when no process ``pid`` runs on this machine (when in doubt: true)."""
    if pid <= 0:
        return True
    if sys.platform == "win32":  # os.kill(pid, 0) would end the process there (TerminateProcess)
        import ctypes

        kernel32 = ctypes.WinDLL("kernel32", use_last_error=True)
        kernel32.OpenProcess.restype = ctypes.c_void_p
        kernel32.OpenProcess.argtypes = (ctypes.c_ulong, ctypes.c_int, ctypes.c_ulong)
        kernel32.GetExitCodeProcess.argtypes = (ctypes.c_void_p, ctypes.POINTER(ctypes.c_ulong))
        kernel32.CloseHandle.argtypes = (ctypes.c_void_p,)
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.get_last_error() != 87  # ERROR_INVALID_PARAMETER: no such process
        try:
            code = ctypes.c_ulong()
            return not kernel32.GetExitCodeProcess(handle, ctypes.byref(code)) or code.value == 259  # STILL_ACTIVE
        finally:
            kernel32.CloseHandle(handle)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process: it is there
        return True
    return True


def remove_dead_saves(path) -> list:
    """Remove the temporary files beside the cache ``path`` that saves left when their process was killed
    (``kill -9``, a crash, a SIGTERM outside the batch: nothing ran to remove them), and return them.  Only
    the names :meth:`MotionDatabase.save` writes (a ``motiondb-*.npz`` cache's, or ``path``'s), and only
    those whose process (the pid in the name) is gone: a live one may be saving right now.  Silent: a file
    that cannot be removed is left for the next save."""
    path = Path(path)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _SAVE_TMP.match(p.name)
        if m is None or not (m["cache"].startswith("motiondb-") or m["cache"] == path.name):
            continue
        if _process_alive(int(m["pid"])):
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def default_sources():
    """The default database: the CMU and HDM05 ASF/AMC clips of the data folder."""
    from .paths import data_dir

    root = data_dir(required=True) / "mocap"
    out = [p for p in (root / "cmu" / "asfamc", root / "hdm05") if p.is_dir()]
    if not out:
        raise KinectSynthError(f"no default motion data under {root}: run scripts/fetch_data.py")
    return out
