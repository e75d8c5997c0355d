"""From an input file to a take (a :class:`core.motion.Motion`): the work both the UI and scripts do.

No ``bpy`` here.  Inputs:
* a skeleton recording (any format ``sources.recordings.load_recording``
  reads): synthesized over the motion database;
* a mocap clip (.bvh / .amc) as a stand-in performer until a sensor is at
  hand: its control points are computed by FK (optionally with sensor-like
  noise) and synthesized (``mode="synth"``), or its own poses are taken as
  they are (``mode="clip"``: a plain mocap import onto the rig).
"""

from __future__ import annotations

import threading
from pathlib import Path

from ..core.errors import KinectSynthError

MOCAP_SUFFIXES = (".bvh", ".amc")
MODES = ("auto", "synth", "clip")
JOINT_SETS = {"auto": "all 20 for a sensor or recording, the paper's six for a mocap clip",
              "six": "the paper's six (head, hip centre, hands, feet)", "all": "all 20 Kinect joints"}

_DB_CACHE: dict = {}
_DB_LOCK = threading.Lock()


def is_mocap(path) -> bool:
    return Path(path).suffix.lower() in MOCAP_SUFFIXES


def _db_key(sources, cache):
    from ..core.database import default_sources

    srcs = [Path(s) for s in sources] if sources else default_sources()
    return srcs, (tuple(str(s.resolve()) for s in srcs), str(cache))


def load_database(sources=None, cache=None, progress=None, cancel=None, rebuild: bool = False):
    """The motion database of ``sources`` (default: the data folder's CMU + HDM05 clips), kept in memory."""
    from ..core.database import MotionDatabase

    srcs, key = _db_key(sources, cache)
    for s in srcs:
        if not s.exists():
            raise KinectSynthError(f"database source {s} does not exist")
    with _DB_LOCK:
        db = None if rebuild else _DB_CACHE.get(key)
    if db is None:
        db = MotionDatabase.load_or_build(srcs, cache=cache, progress=progress, cancel=cancel, rebuild=rebuild)
        keep_database(db, sources, cache)
    elif progress:
        progress(1.0, "database already loaded")
    return db


def keep_database(db, sources=None, cache=None) -> None:
    """Keep ``db`` in memory as the database of ``sources`` and ``cache`` (what Build leaves behind)."""
    _, key = _db_key(sources, cache)
    with _DB_LOCK:
        _DB_CACHE[key] = db


def forget_databases() -> None:
    """Drop every database kept in memory (unregister: a disabled add-on holds no memory)."""
    with _DB_LOCK:
        _DB_CACHE.clear()


def loaded_database(sources=None, cache=None):
    """The database if it is in memory already, else None (for status lines)."""
    try:
        _, key = _db_key(sources, cache)
    except KinectSynthError:
        return None
    with _DB_LOCK:
        return _DB_CACHE.get(key)


def joint_set(name, sensor: bool = True):
    """The control joints for a name; ``"auto"``: every joint a real sensor gives (a
    recording's or a live sensor's: fits them far better than six, measured), the paper's six
    for a mocap clip standing in for a performer."""
    from ..core.control import parse_joint_set
    from ..core.naming import KINECT_V1_JOINTS, PAPER_SIX

    if isinstance(name, str) and name == "auto":
        return KINECT_V1_JOINTS if sensor else PAPER_SIX
    return parse_joint_set(name)


def performer_signal(motion, noise_cm: float = 0.0, dropout: float = 0.0, seed: int = 0, fps: float = 30.0):
    """The stand-in performer: a mocap clip's sensor joints by FK, with optional noise."""
    from ..core.control import control_signal_from_motion
    from ..core.naming import KINECT_V1_JOINTS

    return control_signal_from_motion(motion, fps=fps, noise_cm=noise_cm, dropout=dropout, seed=seed,
                                      joints=KINECT_V1_JOINTS)


def load_signal(path, noise_cm: float = 0.0, dropout: float = 0.0, seed: int = 0):
    """A sensor-like signal from any input: a recording, or a mocap clip as stand-in performer.

    A recording with a bad frame keeps the frames before it (what the sensor recorded is not
    lost); the problem is in ``meta["warnings"]``, with every other warning of the reader.  No
    frame before it, or no joint tracked in any frame, is an error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise KinectSynthError(f"{path}: no such file")
    if is_mocap(path):
        from ..core.motion import load_motion

        return performer_signal(load_motion(path), noise_cm=noise_cm, dropout=dropout, seed=seed)
    import numpy as np

    from ..core.control import resample_signal
    from ..sources.recordings import RecordingError, load_recording

    seq = load_recording(path, on_error="keep")
    if len(seq) == 0:  # nothing to keep: the reader's own error (file:line: problem)
        load_recording(path)
        raise RecordingError(path, "no frame could be read")
    if not np.any(np.asarray(seq.confidence) > 0):
        raise RecordingError(path, f"no joint is tracked in any of its {len(seq)} frames: nothing to synthesize from")
    # a recording's own timing (skipped frames, 15 fps sensors) onto the engine's 30 fps timeline
    return resample_signal(seq, 30.0)


def take_seconds(path) -> float | None:
    """About how long an input's take is, in seconds, read cheaply (a BVH's header, an AMC's first and last
    frame numbers at the rate its take is read at, a recording's first and last times or line count: no
    frame parsed), or None: what a batch weighs the takes it has left by (a take's work is its frames on the
    engine's 30 fps timeline, whatever the file's rate or size)."""
    p = Path(path)
    try:
        if p.suffix.lower() == ".bvh":
            from ..core.bvh import bvh_seconds

            return bvh_seconds(p)
        if p.suffix.lower() == ".amc":
            from ..core.asfamc import amc_seconds
            from ..core.catalog import file_fps

            return amc_seconds(p, file_fps(p))
    except (OSError, ValueError):
        return None
    from ..sources.recordings import take_seconds as recording_seconds

    return recording_seconds(p)


def check_input(path, mode: str = "auto") -> Path:
    """An input's checks that need no database: the file is there, the mode is known and fits it."""
    path = Path(path)
    if mode not in MODES:
        raise KinectSynthError(f"unknown mode {mode!r}; choose from {', '.join(MODES)}")
    if not path.is_file():
        raise KinectSynthError(f"{path}: no such file")
    if mode == "clip" and not is_mocap(path):
        raise KinectSynthError(f"{path}: mode 'clip' needs a mocap clip (.bvh or .amc)")
    return path


def make_synthesizer(db, joints="auto", method: str = "local", performer=None, **options):
    """A Synthesizer; ``options``: SynthesisParams fields (e.g. ``smooth_strength``)."""
    from ..core.synthesis import Synthesizer

    return Synthesizer(db, joints=joint_set(joints), method=method, performer=performer, **options)


def make_live_step(db, joints="auto", method: str = "local", calibrate_frames: int = 90, lag: int = 3,
                   sensor: bool = True):
    """The live worker's step: synthesis that calibrates the performer from the first frames,
    its poses smoothed with ``lag`` frames of delay (0: none); ``sensor``: a real sensor or
    recording (False: a mocap clip as stand-in, for ``joints="auto"``).  The step returns None
    while frames are held; ``step.__self__.flush()`` gives them at the end of a take."""
    from ..core.synthesis import CalibratingSynthesizer, LiveSmoother

    synth = make_synthesizer(db, joint_set(joints, sensor), method)
    step = CalibratingSynthesizer(synth, frames=calibrate_frames).step
    return LiveSmoother(step, lag, synth.params, synth.limits).step if lag > 0 else step


def calibrate(seq, db, joints="auto", markers: bool = False):
    """The performer's proportions from a whole take (None when the joint set has no pelvis);
    with ``markers``, also where a real sensor's joints sit on the body (virtual markers)."""
    from ..core.control import calibrate_performer

    js = joint_set(joints)
    if "HipCenter" not in js:
        return None
    return calibrate_performer(seq, db, js, frames=40, schedule=("nn", "local"), ridge=0.2,
                               marker_rounds=1 if markers else 0)


def take_from_file(path, mode: str = "auto", db=None, joints="auto", method: str = "local", noise_cm: float = 0.0,
                   dropout: float = 0.0, seed: int = 0, progress=None, cancel=None, db_sources=None, db_cache=None,
                   smooth: bool = True, smooth_strength: float = 1.0, quality: str = "final"):
    """The take for one input file as a Motion.

    ``mode``: "clip" bakes a mocap clip's own poses; "synth" synthesizes from
    the input's control points; "auto" is "synth" for everything.
    ``smooth``: zero-phase smoothing of the whole take (see core/smoothing.py);
    off gives exactly what the live path would have shown; ``smooth_strength`` scales how much
    per-frame wobble the pose smoothing removes (1: the measured default, 2: smoother, 0.5: crisper).
    ``quality``: "final" (the bake's three passes: posture, forwards, backwards) or "draft" (one, forwards;
    see :data:`core.synthesis.BAKE_QUALITIES`).
    """
    from ..core.synthesis import bake_quality_options, check_smooth_strength

    path = check_input(path, mode)
    smooth_strength = check_smooth_strength(smooth_strength)
    options = bake_quality_options(quality)
    if mode == "clip":
        from ..core.motion import load_motion

        m = load_motion(path)
        m.name = m.name or path.stem
        return m
    joints = joint_set(joints, sensor=not is_mocap(path))
    seq = load_signal(path, noise_cm=noise_cm, dropout=dropout, seed=seed)
    if len(seq) == 0:
        raise KinectSynthError(f"{path}: the recording holds no frames")
    if db is None:
        db = load_database(db_sources, db_cache)
    if not is_mocap(path):  # a sensor's camera is at z = 0: put the take on the database's floor
        from ..core.control import level_to_floor

        seq = level_to_floor(seq, db)
    synth = make_synthesizer(db, joints, method, performer=calibrate(seq, db, joints, markers=not is_mocap(path)),
                             smooth_strength=smooth_strength, **options)
    m = synth.run(seq, progress=progress, cancel=cancel, smooth=smooth)
    m.name = path.stem
    m.source = str(path)
    m.meta["warnings"] = list(seq.meta.get("warnings", []))  # the reader's (a bad frame, a truncated tail)
    return m
