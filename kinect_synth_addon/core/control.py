"""The control signal: chosen sensor joints, body frame, noise, calibration.

* :func:`control_signal_from_motion` makes a sensor-like signal from mocap by
  FK (the evaluation's ground truth and the stand-in performer), with a
  Kinect-like noise model: Gaussian jitter, joints dropped for stretches of
  frames, and occasional outliers.
* :func:`calibrate_performer` estimates the performer's proportions from the
  signal, so that the database's control features can be recomputed with the
  performer's bone lengths (Chai & Hodgins' virtual markers) instead of only
  scaling.
"""

from __future__ import annotations

import numpy as np

from .errors import KinectSynthError
from .motion import Motion
from .naming import JOINT_INDEX, KINECT_ON_SKELETON, KINECT_SEGMENTS, KINECT_V1_JOINTS, PAPER_SIX
from .signal import SkeletonSequence
from .skeleton import SCALE_GROUPS, Skeleton


def parse_joint_set(spec) -> tuple:
    """A joint set from a name ('six', 'all'), a comma list, or a sequence of Kinect v1 names."""
    if spec is None or spec in ("six", "paper", "default"):
        return PAPER_SIX
    if spec in ("all", "kinect", "20"):
        return KINECT_V1_JOINTS
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    bad = [n for n in names if n not in KINECT_ON_SKELETON]
    if bad:
        raise KinectSynthError(f"unknown control joint(s) {', '.join(bad)}; choose from {', '.join(KINECT_V1_JOINTS)}")
    if len(set(names)) != len(names) or not names:
        raise KinectSynthError("a control joint set needs at least one joint, each once")
    return tuple(names)


def control_signal_from_motion(motion: Motion, fps: float | None = 30.0, noise_cm: float = 0.0,
                               dropout: float = 0.0, outliers: float = 0.0, seed: int = 0,
                               joints=KINECT_V1_JOINTS) -> SkeletonSequence:
    """Sensor joints of a mocap clip by FK, with an optional noise model.

    ``noise_cm``: std of Gaussian jitter per coordinate; ``dropout``: share of
    joint-frames dropped, in stretches of 5-30 frames (confidence 0, NaN);
    ``outliers``: share of joint-frames displaced 15-40 cm while still
    reported as tracked.
    """
    m = motion.resampled(fps) if fps else motion
    P = m.skeleton.sensor_points(m.root_pos, m.rotvecs, joints)
    T, J = P.shape[:2]
    rng = np.random.default_rng(seed)
    conf = np.ones((T, J))
    if noise_cm > 0:
        P = P + rng.normal(scale=noise_cm / 100.0, size=P.shape)
    if outliers > 0:
        hit = rng.random((T, J)) < outliers
        d = rng.normal(size=(T, J, 3))
        d *= (rng.uniform(0.15, 0.40, size=(T, J)) / np.linalg.norm(d, axis=2))[..., None]
        P = np.where(hit[..., None], P + d, P)
    if dropout > 0:
        target = dropout * T * J
        dropped = 0
        guard = 0
        while dropped < target and guard < 100000:
            guard += 1
            j = rng.integers(J)
            length = int(rng.integers(5, 31))
            start = int(rng.integers(0, max(T - length, 1)))
            seg = conf[start:start + length, j]
            dropped += int(seg.sum())
            seg[:] = 0.0
        P = np.where(conf[..., None] > 0, P, np.nan)
    ts = np.arange(T) / m.fps
    return SkeletonSequence(ts, P, conf, tuple(joints), m.source or m.name, m.fps,
                            {"noise_cm": noise_cm, "dropout": dropout, "outliers": outliers, "seed": seed})


def select_joints(seq_names, joints) -> np.ndarray:
    """Column indices of ``joints`` in a signal with joints ``seq_names``."""
    missing = [j for j in joints if j not in seq_names]
    if missing:
        raise KinectSynthError(f"the signal has no {', '.join(missing)} (it has {', '.join(seq_names)})")
    return np.array([list(seq_names).index(j) for j in joints])


def group_design(skeleton: Skeleton, root_pos, rotvecs, joints):
    """Sensor points as a linear function of bone-group scales.

    For fixed rotations every joint position is linear in the bone offsets,
    so ``points - root = sum_g s_g V[..., g]``.  Returns V (T, J, 3, G) and the
    group names.
    """
    groups = list(SCALE_GROUPS)
    V = []
    for g in groups:
        part = skeleton.scaled({h: (1.0 if h == g else 0.0) for h in groups})
        zero_root = np.zeros_like(np.asarray(root_pos))
        V.append(part.sensor_points(zero_root, rotvecs, joints))
    return np.stack(V, axis=-1), groups


TRACKED = 0.75  # confidence from which a joint counts as tracked (sources' TRACKED_MIN)


def sensor_segment_lengths(seq: SkeletonSequence, joints=KINECT_V1_JOINTS, min_frames: int = 10) -> dict:
    """Median length of each sensor segment (:data:`naming.KINECT_SEGMENTS`) over the take.

    Only segments with both ends in ``joints``; frames where both ends are
    tracked (confidence >= 0.75), or scored (>= 0.5) when the sensor rarely
    says tracked (MSR Action3D's hip centre, spine, feet).  Returns
    {(a, b): (median metres, frames used)}.
    """
    names = list(seq.joint_names)
    out = {}
    for (a, b) in KINECT_SEGMENTS:
        if a not in joints or b not in joints or a not in names or b not in names:
            continue
        ia, ib = names.index(a), names.index(b)
        L = np.linalg.norm(seq.positions[:, ia] - seq.positions[:, ib], axis=1)
        fin = np.isfinite(L)
        ca, cb = seq.confidence[:, ia], seq.confidence[:, ib]
        for lo in (TRACKED, 0.5):
            use = fin & (ca >= lo) & (cb >= lo)
            if use.sum() >= min_frames:
                out[(a, b)] = (float(np.median(L[use])), int(use.sum()))
                break
    return out


def body_segment_lengths(skel: Skeleton, segments) -> dict:
    """The rest-pose distance between the body's points for each segment's two sensor joints."""
    from .skeleton import sensor_specs

    P = skel.rest_positions()
    G = np.broadcast_to(np.eye(3), (len(P), 3, 3))
    out = {}
    for a, b in segments:
        pa, pb = skel.points(P, G, sensor_specs((a, b)))
        out[(a, b)] = float(np.linalg.norm(pa - pb))
    return out


def fit_segment_lengths(skel: Skeleton, seq: SkeletonSequence, joints, bounds=(0.5, 2.0)):
    """The skeleton with every bone a sensor segment spans scaled to the sensor's median length.

    A sensor measures these directly (two of its joints on one bone), whatever
    the pose, so no synthesis is needed; bones no segment spans keep their
    length.  Returns (skeleton, {segment name: factor}).
    """
    meas = sensor_segment_lengths(seq, joints)
    if not meas:
        return skel, {}
    rest = body_segment_lengths(skel, meas)
    off = skel.offsets.copy()
    bones = skel.bone_vectors.copy()
    factors = {}
    for seg, (L, _) in meas.items():
        if rest[seg] < 1e-4:
            continue
        f = float(np.clip(L / rest[seg], *bounds))
        factors[f"{seg[0]}-{seg[1]}"] = f
        for item in KINECT_SEGMENTS[seg]:
            name, _, what = item.partition(":")
            j = JOINT_INDEX[name]
            if what == "bone":
                bones[j] = skel.bone_vectors[j] * f
            else:
                off[j] = skel.offsets[j] * f
    from .naming import PARENTS

    for j, par in enumerate(PARENTS):  # a non-leaf bone vector ends at its child's joint
        if par >= 0 and np.allclose(skel.bone_vectors[par], skel.offsets[j]) and np.linalg.norm(skel.offsets[j]) > 0:
            bones[par] = off[j]
    return Skeleton(off, bones, skel.name, dict(skel.meta), markers=dict(skel.markers)), factors


def calibrate_performer(seq: SkeletonSequence, db, joints=PAPER_SIX, reference: Skeleton | None = None,
                        frames: int = 90, schedule=("nn", "nn", "local", "local"), ridge: float = 0.2,
                        bounds=(0.75, 1.33), marker_rounds: int = 0, max_marker_cm: float = 8.0,
                        lengths: bool = False, pelvis: bool = True, templates: bool = True) -> Skeleton:
    """Estimate the performer's proportions from their signal.

    Alternates (as Chai & Hodgins calibrate their virtual markers): replay the
    database on the current skeleton and synthesize each calibration frame
    (``schedule`` names the method of each round: nearest pose first, then the
    local model); then, the rotations fixed, the sensor points are linear in
    the bone-group scales, so the scales follow by ridge-regularised least
    squares.  Calibration frames are spread over the whole signal.  Scales
    stay within ``bounds`` of the reference: a real sensor's joints do not sit
    where mocap markers do, and six points leave some groups poorly
    determined.  ``marker_rounds`` then calibrates virtual markers: where each
    sensor joint sits relative to the body's point for it (a Kinect's hip
    centre, say, is not the mocap root), at most ``max_marker_cm`` away.

    With ``lengths`` (default), every bone two of the signal's joints span
    (:data:`naming.KINECT_SEGMENTS`: thigh from hip to knee, shin, forearm...)
    takes the sensor's own median length over the take, measured directly
    rather than through synthesized poses; the bone-group regression then
    only runs for groups no segment measures (the paper's six points).

    Without a ``reference``, and with ``templates``, a database of several
    libraries (:attr:`MotionDatabase.clip_origins`) calibrates from each
    library's mean skeleton as well as from the mean of all, and keeps the
    body the local model fits the calibration frames best with (a multi-start
    fit of the same objective, :func:`_calibration_fit`; six points cannot
    tell a stoop from a short spine, a library's own proportions often can).  ``meta["template"]`` names the one kept, ``meta["template_fit_cm"]``
    gives each one's fit.
    """
    cands = [(None, reference)] if reference is not None else library_templates(db) if templates else [(None, None)]
    if len(cands) == 1:
        return _calibrate(seq, db, joints, cands[0][1], frames, schedule, ridge, bounds, marker_rounds,
                          max_marker_cm, lengths, pelvis)
    best, fits = None, {}
    for name, ref in cands:
        skel = _calibrate(seq, db, joints, ref, frames, schedule, ridge, bounds, marker_rounds, max_marker_cm,
                          lengths, pelvis)
        fits[name] = _calibration_fit(seq, db, joints, skel, frames)
        if best is None or fits[name] < best[0]:
            best = (fits[name], name, skel)
    skel = best[2]
    skel.meta = {**skel.meta, "template": best[1], "template_fit_cm": fits}
    return skel


def library_templates(db) -> list:
    """[(name, skeleton)]: the database's mean skeleton, then, when its clips come from several
    libraries, each library's mean skeleton (over its distinct skeletons)."""
    from .skeleton import mean_skeleton

    out = [("database mean", db.reference_skeleton())]
    origins = list(getattr(db, "clip_origins", None) or [])
    if len(set(origins)) > 1:
        per = {}
        for o, k in zip(origins, np.asarray(db.clip_skeleton)):
            per.setdefault(o, set()).add(int(k))
        for o in sorted(per):
            out.append((f"{o} mean", mean_skeleton([db.skeletons[k] for k in sorted(per[o])], f"{o}-mean")))
    return out


def _calibration_frames(seq, joints, frames):
    cols = select_joints(seq.joint_names, joints)
    P = seq.positions[:, cols]
    C = seq.confidence[:, cols]
    finite = np.isfinite(P).all(axis=(1, 2))
    good = np.flatnonzero((C > 0.9).all(axis=1) & finite)
    if len(good) < 5:  # sensors that never say "tracked" (MSR Action3D's scores): take what they give
        good = np.flatnonzero((C >= 0.5).all(axis=1) & finite)
    pick = good[np.linspace(0, len(good) - 1, min(frames, len(good))).astype(int)] if len(good) >= 5 else good[:0]
    return P, C, pick


# The calibration's own solve settings, fixed so that it does not move with the synthesis tuning: a
# looser control term than the synthesis default keeps "how well does this body let the local model
# reach the signal" discriminating (with a tight one every body reaches it and the multi-start picks
# at random: measured, held-out Bandai elderly MPJPE 0.42x -> 0.90x NN), and each calibration frame is
# solved on its own with the database-wide prior (no history, no coverage estimate).
CALIBRATION_SOLVE = dict(use_graph=False, sigma_control_cm=1.5, coverage_cm=0.0, floor_per_origin=False)


def _solve_frames(db, joints, method, skel, seq, pick) -> list:
    """The poses of calibration frames ``pick``, each synthesized on its own (global search, heading
    from the data), half of them in a second process where one can run beside this one."""
    from .synthesis import Synthesizer, map_beside

    syn = Synthesizer(db, joints=joints, method=method, performer=skel, **CALIBRATION_SOLVE)

    def one(i):
        syn.reset()
        return syn.step(seq.frame(int(i)))

    return map_beside(one, pick)


def _calibration_fit(seq, db, joints, skel, frames) -> float:
    """Mean distance (cm) of the local model's control joints from the signal on the calibration
    frames, each synthesized on its own: what the calibration minimises, so comparing it across
    starting skeletons makes the calibration a multi-start fit."""
    _, _, pick = _calibration_frames(seq, tuple(joints), frames)
    fits = [pose.fit_cm for pose in _solve_frames(db, joints, "local", skel, seq, pick)]
    return float(np.nanmean(fits)) if fits else float("inf")


def _calibrate(seq, db, joints, reference, frames, schedule, ridge, bounds, marker_rounds, max_marker_cm,
               lengths, pelvis):
    joints = tuple(joints)
    if "HipCenter" not in joints:
        raise KinectSynthError("calibration needs HipCenter (the pelvis) in the joint set; "
                               "give the performer's skeleton instead")
    ref = reference if reference is not None else db.reference_skeleton()
    P, C, pick = _calibration_frames(seq, joints, frames)
    if len(pick) < 5:
        return ref
    ip = joints.index("HipCenter")
    skel, scales, groups = ref, {}, None
    seg_factors = {}
    if lengths:
        skel, seg_factors = fit_segment_lengths(ref, seq, joints)
    for method in (schedule if len(seg_factors) < len(KINECT_SEGMENTS) else ()):
        used, poses = [], []
        for i, pose in zip(pick, _solve_frames(db, joints, method, skel, seq, pick)):
            if len(pose.matches):
                used.append(int(i))
                poses.append(pose.rotvecs)
        if not used:
            return ref
        V, groups = group_design(ref, np.zeros((len(used), 3)), np.array(poses), joints)  # (F, J, 3, G), world
        A = (V - V[:, ip:ip + 1]).reshape(-1, V.shape[-1])
        b = (P[used] - P[used, ip:ip + 1]).reshape(-1)
        G = A.shape[1]
        lam = ridge * np.trace(A.T @ A) / G
        a1 = A.sum(axis=1)  # the ridge keeps the reference's proportions, not its size
        s0 = float(np.clip(a1 @ b / max(a1 @ a1, 1e-12), *bounds))
        s = np.clip(np.linalg.solve(A.T @ A + lam * np.eye(G), A.T @ b + lam * s0 * np.ones(G)), *bounds)
        scales = dict(zip(groups, s))
        skel = ref.scaled(scales, name="performer")
        if lengths:
            skel, seg_factors = fit_segment_lengths(skel, seq, joints)
    skel.name = "performer"
    if pelvis:
        skel = _fit_pelvis(seq, db, joints, skel, pick, P, C)
    for _ in range(marker_rounds):
        skel.markers = _marker_round(seq, db, joints, skel, pick, P, C, max_marker_cm / 100.0)
    skel.meta = {"scales": {k: float(v) for k, v in scales.items()}, "frames": int(len(pick)),
                 "segments": seg_factors,
                 "markers_cm": {k: float(np.linalg.norm(v) * 100) for k, v in skel.markers.items()}}
    return skel


# Rigid parts whose offsets a sensor fixes as vectors, not only lengths: (engine joint, sensor
# joint at it, sensor joint at its parent, the engine joint whose frame holds the offset).
RIGID_OFFSETS = (("lfemur", "HipLeft", "HipCenter", "root"), ("rfemur", "HipRight", "HipCenter", "root"),
                 ("upperback", "Spine", "HipCenter", "lowerback"))


def _fit_pelvis(seq, db, joints, skel, pick, P, C, min_frames: int = 5):
    """Where the sensor's hips and spine sit on the pelvis: each offset of :data:`RIGID_OFFSETS`
    becomes the median, in the pelvis' frame of the synthesized calibration poses, of the
    sensor's vector between the two joints (a Kinect's hips sit higher and wider than a mocap
    skeleton's hip joints; the thighs then start there, with the sensor's thigh length)."""
    todo = [r for r in RIGID_OFFSETS if r[1] in joints and r[2] in joints]
    if not todo:
        return skel
    vec = {r[0]: [] for r in todo}
    for i, pose in zip(pick, _solve_frames(db, joints, "local", skel, seq, pick)):
        _, G = skel.fk(pose.root_pos, pose.rotvecs, return_rotations=True)
        for j, a, b, frame in todo:
            ca, cb = joints.index(a), joints.index(b)
            if C[i, ca] >= 0.5 and C[i, cb] >= 0.5 and np.isfinite(P[i, [ca, cb]]).all():
                vec[j].append(G[JOINT_INDEX[frame]].T @ (P[i, ca] - P[i, cb]))
    off = skel.offsets.copy()
    bones = skel.bone_vectors.copy()
    from .naming import PARENTS

    for j, v in vec.items():
        if len(v) < min_frames:
            continue
        k = JOINT_INDEX[j]
        new = np.median(np.array(v), axis=0)
        par = PARENTS[k]
        if par >= 0 and np.allclose(bones[par], off[k]):
            bones[par] = new
        off[k] = new
    return Skeleton(off, bones, skel.name, dict(skel.meta), markers=dict(skel.markers))


def _marker_round(seq, db, joints, skel, pick, P, C, max_len):
    """Virtual markers: the median offset, in each joint's frame, of the sensor joint from the
    synthesized body's point for it, added to the current markers (bounded in length)."""
    from .skeleton import sensor_specs

    specs = sensor_specs(joints)
    cur = skel.marker_offsets(joints)
    res = [[] for _ in joints]
    for i, pose in zip(pick, _solve_frames(db, joints, "local", skel, seq, pick)):
        Pj, Gj = skel.fk(pose.root_pos, pose.rotvecs, return_rotations=True)
        pts = skel.points(Pj, Gj, specs, cur)
        for c, (j, _) in enumerate(specs):
            if C[i, c] > 0.9 or (C[i, c] >= 0.5 and not (C[:, c] > 0.9).any()):
                res[c].append(Gj[j].T @ (P[i, c] - pts[c]))
    out = {}
    for c, name in enumerate(joints):
        if len(res[c]) < 5:
            continue
        m = cur[c] + np.median(np.array(res[c]), axis=0)
        n = np.linalg.norm(m)
        if n > max_len:
            m = m * (max_len / n)
        out[name] = m
    return out


class TargetFilter:
    """Causal, noise-adaptive smoothing of the sensor joints (an alpha-beta filter per coordinate).

    The noise level is estimated online from the signal itself: the third
    difference of a smooth trajectory is tiny, that of white noise of std s
    has std s * sqrt(20), so ``s = median|d3| / 0.6745 / sqrt(20)`` over the
    recent frames.  The filter's gains are the steady-state Kalman gains of
    a constant-velocity model for that noise and ``accel_cm`` (the expected
    change of velocity per frame); a clean signal (mocap, a good sensor)
    passes through untouched.
    """

    def __init__(self, accel_cm: float = 0.5, window: int = 90, bypass_cm: float = 0.3):
        self.accel = accel_cm / 100.0
        self.window = window
        self.bypass = bypass_cm / 100.0
        self.reset()

    def reset(self):
        self.x = None
        self.v = None
        self.hist = []  # last raw positions (for the third difference)
        self.d3 = []  # recent |third differences|, pooled over joints and axes
        self.noise = 0.0

    def gains(self):
        if self.noise <= self.bypass:
            return 1.0, 0.0
        lam = self.accel / self.noise
        r = (4.0 + lam - np.sqrt(8.0 * lam + lam * lam)) / 4.0
        alpha = 1.0 - r * r
        beta = 2.0 * (2.0 - alpha) - 4.0 * np.sqrt(1.0 - alpha)
        return alpha, beta

    def update(self, z: np.ndarray, ok: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        self.hist = (self.hist + [np.where(ok[:, None], z, np.nan)])[-4:]
        if len(self.hist) == 4:
            h = self.hist
            d3 = h[3] - 3 * h[2] + 3 * h[1] - h[0]
            d3 = np.abs(d3[np.isfinite(d3)])
            if d3.size:
                self.d3 = (self.d3 + [d3])[-self.window:]
                self.noise = float(np.median(np.concatenate(self.d3)) / 0.6745 / np.sqrt(20.0))
        if self.x is None:
            self.x = np.where(ok[:, None], z, np.nan)
            self.v = np.zeros_like(z)
            return z.copy()
        alpha, beta = self.gains()
        if beta == 0.0:  # clean signal: pass it through, keep the state current
            v = np.where(ok[:, None] & np.isfinite(self.x), z - np.nan_to_num(self.x), self.v)
            self.x = np.where(ok[:, None], z, self.x + self.v)
            self.v = v
            return z.copy()
        pred = self.x + self.v
        fresh = ok & ~np.isfinite(self.x).all(axis=1)  # first sight of a joint: take it as is
        res = np.where(ok[:, None], z - np.nan_to_num(pred), 0.0)
        x = np.where(ok[:, None], pred + alpha * res, pred)
        v = np.where(ok[:, None], self.v + beta * res, self.v)
        x[fresh] = z[fresh]
        v[fresh] = 0.0
        self.x, self.v = x, v
        return np.where(ok[:, None], x, z)


FOOT_JOINTS = ("FootLeft", "FootRight", "AnkleLeft", "AnkleRight")


def floor_offset(seq: SkeletonSequence, db=None, min_frames: int = 5) -> float:
    """How far to raise a recording so its floor is the engine's (z = 0), metres.

    A depth sensor's skeleton space has the camera at the origin, so the floor
    sits about a camera height below z = 0 and the database's poses (feet on
    z = 0) are searched at the wrong height.  The floor is taken where the
    performer's lowest foot joint usually is (the median over frames of the
    lowest tracked foot/ankle joint), matched to the same statistic of the
    database's poses (``db``'s features; 4 cm without one).  0.0 when no foot is
    tracked in ``min_frames`` frames.
    """
    names = list(seq.joint_names)
    cols = [names.index(j) for j in FOOT_JOINTS if j in names]
    if not cols:
        return 0.0
    z = np.where(seq.confidence[:, cols] >= 0.5, seq.positions[:, cols, 2], np.nan)
    low = z[np.isfinite(z).any(axis=1)]
    if len(low) < min_frames:
        return 0.0
    sensor = float(np.median(np.nanmin(low, axis=1)))
    ref = 0.04
    if db is not None:
        fc = [KINECT_V1_JOINTS.index(j) for j in FOOT_JOINTS if j in names]
        ref = float(np.median(np.asarray(db.features)[:, fc, 2].min(axis=1)))
    return ref - sensor


def level_to_floor(seq: SkeletonSequence, db=None) -> SkeletonSequence:
    """The recording raised by :func:`floor_offset` (a rigid shift; ``meta['floor_offset_m']``)."""
    dz = floor_offset(seq, db)
    meta = dict(seq.meta)
    meta["floor_offset_m"] = dz
    return SkeletonSequence(seq.timestamps, seq.positions + np.array([0.0, 0.0, dz]), seq.confidence,
                            seq.joint_names, seq.source, seq.fps, meta)


# A recording's clock that jumps further than this between two frames has a bad timestamp (a sensor
# pause is seconds or minutes); and no take is longer than MAX_FRAMES (a day at 30 fps is 2.6 million).
MAX_CLOCK_JUMP_S = 3600.0
MAX_FRAMES = 10_000_000


def resample_signal(seq: SkeletonSequence, fps: float = 30.0, max_gap: float = 0.5) -> SkeletonSequence:
    """The signal on a uniform timeline (the engine's frame rate), by its timestamps.

    Joints are interpolated linearly between the samples around each new
    instant when both are tracked and at most ``max_gap`` seconds apart;
    otherwise the joint is missing there.  Recordings with skipped frames
    (UTKinect keeps only tracked frames) keep their real timing this way.
    A clock jump over :data:`MAX_CLOCK_JUMP_S` ends the take there, with a warning.
    """
    ts = np.asarray(seq.timestamps, dtype=np.float64)
    if len(ts) < 2:
        return seq
    name = seq.source or "signal"
    if not np.isfinite(ts).all():
        raise KinectSynthError(f"{name}: frame {int(np.flatnonzero(~np.isfinite(ts))[0])}: the time is not finite")
    if np.any(np.diff(ts) <= 0):
        bad = int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
        raise KinectSynthError(f"{name}: timestamps do not increase at frame {bad}")
    meta = dict(seq.meta)
    jumps = np.flatnonzero(np.diff(ts) > MAX_CLOCK_JUMP_S)
    if len(jumps):  # a bad timestamp, not a pause: keep the frames before it (a take loses nothing it had)
        j = int(jumps[0]) + 1
        meta["warnings"] = list(meta.get("warnings", [])) + [
            f"{name}: frame {j}: the clock jumps {ts[j] - ts[j - 1]:.4g} s (more than {MAX_CLOCK_JUMP_S:g} s: a bad "
            f"timestamp); kept the {j} frames before it"]
        seq = SkeletonSequence(ts[:j], seq.positions[:j], seq.confidence[:j], seq.joint_names, seq.source, seq.fps,
                               meta)
        ts = ts[:j]
        if j < 2:
            return seq
    if (ts[-1] - ts[0]) * fps > MAX_FRAMES:
        raise KinectSynthError(f"{name}: {ts[-1] - ts[0]:.4g} s of recording is more than {MAX_FRAMES} frames at "
                               f"{fps:g} fps")
    out_t = ts[0] + np.arange(int(np.floor((ts[-1] - ts[0]) * fps + 1e-9)) + 1) / fps
    i1 = np.clip(np.searchsorted(ts, out_t, side="left"), 1, len(ts) - 1)
    i0 = i1 - 1
    exact = np.isclose(ts[i1], out_t)
    i0 = np.where(exact, i1, i0)
    span = ts[i1] - ts[i0]
    a = np.where(span > 0, (out_t - ts[i0]) / np.where(span > 0, span, 1.0), 0.0)
    P0, P1 = seq.positions[i0], seq.positions[i1]
    C0, C1 = seq.confidence[i0], seq.confidence[i1]
    P = P0 * (1 - a)[:, None, None] + P1 * a[:, None, None]
    conf = np.minimum(C0, C1)
    ok = (conf > 0) & (span <= max_gap)[:, None] & np.isfinite(P).all(axis=2)
    conf = np.where(ok, conf, 0.0)
    P = np.where(ok[..., None], P, np.nan)
    meta["resampled_from"] = {"frames": len(ts), "fps": float(fps)}
    return SkeletonSequence(out_t, P, conf, seq.joint_names, seq.source, float(fps), meta)
