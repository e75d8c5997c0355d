"""Online motion synthesis: a sparse control signal in, an 87-DOF pose out.

Per frame (method.md):
1. Reference frame: the previous frame's heading and root; the targets
   (chosen sensor joints, masked by confidence) are expressed in it.
2. Search: the k nearest database frames by masked control-feature distance,
   among the neighbour-graph neighbourhood of the last two frames' matches,
   falling back to the global k-d tree when that fits badly.
3. Root: a 2-D rigid fit (yaw + ground translation) of the matched features
   to the targets gives heading and position.
4. ``nn``: the nearest pose; ``lwr``: the kernel-weighted mean of the k;
   ``local``: a weighted local PCA of the k, then a Gauss-Newton solve of
   control error + smoothness ``|q_t - q_{t-1} - b (q_{t-1} - q_{t-2})|^2`` (the
   paper's second difference at b = 1; b = 0.5 damps what the signal does not
   hold) + a prior within the local model, warm-started from the previous frame.  ``solve="soft"``
   (default) solves all DOFs with the local model as a Gaussian prior;
   ``solve="hard"`` keeps the paper's hard constraint ``q = mean + U w``.
"""

from __future__ import annotations

import difflib
import json
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from .checks import Flag, Number, Numbers, Whole, shown
from .control import TargetFilter
from .database import MotionDatabase, body_heading
from .deps import from_scipy
from .errors import KinectSynthError
from .motion import Motion
from .naming import PAPER_SIX, PARENTS
from .rotations import (inverse_left_jacobian_z, matrix_to_rotvec, quat_to_rotvec, rotvec_to_matrix,
                        rotvec_to_matrix_and_jacobian, rotvec_to_quat, wrap_rad, yaw_matrix)
from .signal import SkeletonFrame, SkeletonSequence
from .smoothing import FixedLagPoseSmoother, smooth_poses, smooth_signal
from .skeleton import LEVEL_PARENTS, LEVELS, N_JOINTS, Skeleton, sensor_specs

(dposv,) = from_scipy("scipy.linalg.lapack", "dposv")  # a scipy that does not load: see core.deps
(cKDTree,) = from_scipy("scipy.spatial", "cKDTree")

METHODS = ("nn", "lwr", "local")
_EYE29 = np.broadcast_to(np.eye(3), (N_JOINTS, 3, 3))  # every joint's identity rotation
_THREADS_LIMITED = []


def db_limits(db, margin_deg: float = 5.0):
    """The database's joint limits, computed once per database and margin."""
    from .limits import JointLimits

    cache = db.__dict__.setdefault("_joint_limits", {})
    if margin_deg not in cache:
        cache[margin_deg] = JointLimits(db.rotvecs, margin_deg=margin_deg)
    return cache[margin_deg]


def _limit_threads_once():
    """The per-frame solves are tiny: one BLAS thread is much faster (core/blas.py)."""
    if not _THREADS_LIMITED:
        from .blas import limit_blas_threads

        _THREADS_LIMITED.append(limit_blas_threads(1))
SOLVES = ("soft", "hard")


@dataclass
class Pose:
    """One synthesized pose in the world frame."""

    root_pos: np.ndarray  # (3,)
    rotvecs: np.ndarray  # (29, 3), root rotation in world (heading included)
    timestamp: float = 0.0
    matches: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    fit_cm: float = float("nan")  # mean distance of the synthesized control joints to the targets
    tracked: int = 0
    used_global: bool = False
    prior_trust: float = 1.0  # the local model prior's weight this frame (see SynthesisParams.coverage_cm)


@dataclass
class SynthesisParams:
    k: int = 24  # neighbours for LWR and the local model
    kernel_scale: float = 0.2  # local model kernel bandwidth: this x the median squared feature distance of the k
    lwr_kernel_scale: float = 1.0  # the LWR baseline's (its best setting, measured)
    sigma_control_cm: float = 1.0  # control term: expected target noise (1.5 before: 1.0 is better clean and noisy, measured)
    robust_cm: float = 12.0  # residuals beyond this are down-weighted (outliers)
    smooth_rot_deg: float = 6.0  # smoothness: expected deviation per frame from the prediction ...
    smooth_pos_cm: float = 1.5
    predict_velocity: float = 0.5  # ... around the previous pose + this x its last change (1: constant velocity;
    # less damps the DOFs the signal does not hold, e.g. forearm twist, which otherwise swing; measured)
    prior_scale: float = 1.0  # weight of the local model prior ...
    coverage_cm: float = 8.0  # ... times (this / the nearest examples' fit)^2, between 1 and coverage_max: where the
    coverage_max: float = 3.0  # database holds poses close to the performer's (its fit running over coverage_frames),
    coverage_frames: float = 60.0  # its local model is trusted more; a thinly covered performer keeps 1 (0: off)
    # -- not in a two-way bake (two_sided below), where it no longer helps: held-out Bandai, every second clip,
    # MPJPE and control lower without it in every style tried, Euler within 0.6% (masculine 2.86 -> 2.76)
    prior_floor_scale: float = 0.3  # soft prior floor: this x each joint's database-wide spread ...
    prior_floor_deg: float = 0.1  # ... plus this isotropic floor (small: DOFs a joint never uses stay put)
    floor_per_origin: bool = True  # ... the spread within the neighbours' library when they all come from one
    pca_energy: float = 0.97  # local PCA: variance kept (hard solve)
    yaw_sigma_deg: float = 90.0  # the prior does not pin heading
    iterations: int = 2  # Gauss-Newton steps (a third changes nothing measurable)
    use_graph: bool = True  # search a neighbour graph when one is given (graph=...); the bake and live give none
    fallback_ratio: float = 1.25  # neighbourhood fits worse than this x the last global fit -> global search
    fallback_cm: float = 1.0  # ... plus this (per joint)
    k_search: int = 16  # matches kept per frame to seed the next frame's neighbourhood
    global_every: int = 0  # force a global search every n frames (0: only on bad fit)
    candidates_from: int = 8  # matches of the last frames whose neighbourhoods are searched
    start_headings: int = 12  # heading sweep at start-up when no left/right pair is tracked
    filter_targets: bool = True  # noise-adaptive smoothing of the targets (a clean signal passes untouched)
    filter_accel_cm: float = 0.5  # ... its expected change of velocity per frame (measured trade-off)
    joint_limits: bool = True  # clamp the solve's joints to the database's range of each DOF ...
    limit_margin_deg: float = 10.0  # ... widened by this (measured on the protocol)
    kd_eps: float = 0.5  # approximate k-d search: neighbours within (1 + eps) of the true distance
    scan_min_dims: int = 30  # many sensor joints (a Kinect's 20 = 60-D) over a database of at most ...
    scan_max_values: int = 3_000_000  # ... this many feature values: an exact scan in place of the k-d tree,
    # which visits most of its leaves in 60-D (the UTKinect bake's searches, 15k frames: 0.89 ms median against
    # 0.58 ms for the scan, the same neighbours); six points (18-D) keep the tree, as fast there
    # offline (baking) only: zero-phase smoothing of the whole take, see core/smoothing.py
    smooth_signal_accel_cm: float = 0.5  # the targets' expected change of velocity per frame
    smooth_pose_deg: float = 2.0  # the poses: per-frame wobble removed (measured: 1-3 all help) ...
    smooth_pose_exact_deg: float = 1.0  # ... or this from a signal known to be exact (a mocap clip played as the
    # signal: meta noise_cm 0): less is removed where less came in (held-out Bandai: the toes' and feet's quick
    # turns are kept; bk the same). A sensor's take is never taken for exact, even one too quiet to smooth first
    smooth_pose_cm: float = 0.7  # ... and of the root
    smooth_strength: float = 1.0  # the animator's control: the poses' wobble removed is this x the figures above
    # (2: smoother, 0.5: crisper; the measured defaults are 1)
    smooth_pose_accel_deg: float = 0.6  # the poses' expected change of angular velocity per frame ...
    smooth_pose_accel_fit: tuple = (0.6, 1.2, 2.4)  # ... or, per joint, the likeliest of these
    # given the take (a run's knees change faster than a walk's; empty: the fixed figure)
    smooth_refit_deg: float = 6.0  # then a step back onto the (smoothed) targets, each DOF held this close (0: off)
    smooth_refit_cm: float = 1.0  # ... and the root
    smooth_refit_again: float = 0.5  # then smooth again, this x as strongly (0: not)
    # offline (baking) only: the performer's posture.  A first pass measures how far the solve pulls each
    # DOF from its local model's mean, averaged over a window of the take; the passes after it add that to
    # every frame's mean, so a posture the database holds only nearby (a stoop, arms held in) carries
    # through the DOFs tied to it (held-out Bandai masculine: Euler 3.22 -> 3.04, bk 7.05 -> 7.01)
    posture_adapt: float = 1.0  # this x the average pull (0: off, no first pass)
    posture_window_s: float = 3.0  # the average's window (Gaussian sigma, seconds; 0: the whole take)
    # offline (baking) only: the take is solved forwards and then backwards in time (each frame's smoothness
    # prior then leans on its successor), and each frame's two poses are averaged before the smoothing. A
    # one-way solve lags behind quick changes, the two lags are opposite, and their errors are partly
    # independent (held-out Bandai feminine, every second clip: MPJPE 3.40 -> 3.08 cm; masculine Euler
    # 2.92 -> 2.76 deg; README "How the bake solves the take both ways"); a third pass over the take
    two_sided: bool = True
    parallel: bool = True  # ... and the backward pass runs beside the forward one on a second core (Linux);
    # a one-way bake (Draft) is solved in two halves side by side instead, the second from a fresh start
    split_overlap_s: float = 3.0  # ... this long before the middle, cross-faded into the first over that time


# A bake's quality: "final" is the engine as measured (three passes: the performer's posture, then the take
# forwards and backwards); "draft" solves the take once, forwards, without the posture pass (README, "Using
# it": Bake).
BAKE_QUALITIES = {"final": {}, "draft": {"posture_adapt": 0.0, "two_sided": False}}


def bake_quality_options(quality) -> dict:
    """The :class:`SynthesisParams` a bake quality sets, or a KinectSynthError naming the choices."""
    if quality not in BAKE_QUALITIES:
        raise KinectSynthError(f"bake quality {quality!r}: choose from {', '.join(BAKE_QUALITIES)}")
    return dict(BAKE_QUALITIES[quality])


_POSITIVE = Number(0, above=True)
_NON_NEGATIVE = Number(0)
SMOOTH_STRENGTH = Number(0, 10, above=True)

#: What each :class:`SynthesisParams` field accepts, by what its comment says it means: the one place a
#: synthesis option's value is checked (:func:`check_synthesis_option`), for ``Synthesizer(**kw)``, a
#: ``params`` object and the scripts' ``--option NAME=VALUE`` alike.
OPTION_RULES = {
    "k": Whole(1, 1000), "kernel_scale": _POSITIVE, "lwr_kernel_scale": _POSITIVE,
    "sigma_control_cm": _POSITIVE, "robust_cm": _POSITIVE, "smooth_rot_deg": _POSITIVE, "smooth_pos_cm": _POSITIVE,
    "predict_velocity": Number(0, 1),  # 1: constant velocity; less damps
    "prior_scale": _POSITIVE,  # 0 leaves a first frame's solve without a prior (singular)
    "coverage_cm": _NON_NEGATIVE,  # 0: off
    "coverage_max": Number(1), "coverage_frames": Number(1),  # the trust is between 1 and coverage_max
    "prior_floor_scale": _NON_NEGATIVE,
    "prior_floor_deg": _POSITIVE,  # keeps the floor invertible when a joint never moves
    "floor_per_origin": Flag(), "pca_energy": Number(0, 1, above=True), "yaw_sigma_deg": _POSITIVE,
    "iterations": Whole(1, 100), "use_graph": Flag(),
    "fallback_ratio": _NON_NEGATIVE, "fallback_cm": _NON_NEGATIVE,  # 0 and 0: always the global search
    "k_search": Whole(1, 1000), "global_every": Whole(0),  # 0: only on bad fit
    "candidates_from": Whole(1, 1000), "start_headings": Whole(1, 360),
    "filter_targets": Flag(), "filter_accel_cm": _POSITIVE,
    "joint_limits": Flag(), "limit_margin_deg": Number(0, 180),
    "kd_eps": _NON_NEGATIVE,  # 0: the exact search
    "scan_min_dims": Whole(0), "scan_max_values": Whole(0),
    "smooth_signal_accel_cm": _POSITIVE,
    "smooth_pose_deg": _NON_NEGATIVE, "smooth_pose_exact_deg": _NON_NEGATIVE, "smooth_pose_cm": _NON_NEGATIVE,
    "smooth_strength": SMOOTH_STRENGTH,
    "smooth_pose_accel_deg": _POSITIVE, "smooth_pose_accel_fit": Numbers(_POSITIVE),  # empty: the fixed figure
    "smooth_refit_deg": _NON_NEGATIVE,  # 0: off
    "smooth_refit_cm": _POSITIVE, "smooth_refit_again": _NON_NEGATIVE,  # 0: not
    "posture_adapt": _NON_NEGATIVE,  # 0: off
    "posture_window_s": _NON_NEGATIVE,  # 0: the whole take
    "two_sided": Flag(), "parallel": Flag(), "split_overlap_s": _NON_NEGATIVE,
}
_LABELS = {"smooth_strength": "the smoothing strength"}  # what the UI and batch call it


def check_synthesis_option(name, value):
    """``value`` for the :class:`SynthesisParams` field ``name``, as the field's type (``3.0`` as ``3``, a
    list as a tuple), or a KinectSynthError that names the option and says what it must be."""
    rule = OPTION_RULES.get(name)
    if rule is None:
        close = difflib.get_close_matches(str(name), OPTION_RULES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise KinectSynthError(f"unknown synthesis option {name!r}{hint}")
    v = rule.accept(value)
    if v is None:
        raise KinectSynthError(f"option {name}={shown(value)}: {_LABELS.get(name, name)} must be {rule.wants}")
    return v


def check_synthesis_options(options) -> dict:
    """Every option of ``options`` (name: value) checked by :func:`check_synthesis_option`."""
    return {name: check_synthesis_option(name, value) for name, value in dict(options).items()}


def check_synthesis_params(params) -> "SynthesisParams":
    """A copy of ``params`` with every field checked by :func:`check_synthesis_option`."""
    if not isinstance(params, SynthesisParams):
        raise KinectSynthError(f"synthesis params must be a SynthesisParams, not {type(params).__name__}")
    return replace(params, **{f.name: check_synthesis_option(f.name, getattr(params, f.name)) for f in fields(params)})


def parse_synthesis_option(text: str):
    """``NAME=VALUE`` (a command line's ``--option``; the value as JSON) as a checked (name, value)."""
    name, sep, value = str(text).partition("=")
    name = name.strip()
    if not sep or not name:
        raise KinectSynthError(f"option {text!r}: give NAME=VALUE (a synthesis setting, the value as JSON)")
    if name not in OPTION_RULES:
        check_synthesis_option(name, None)  # says it is unknown
    try:
        v = json.loads(value)
    except ValueError:
        raise KinectSynthError(f"option {text!r}: the value must be JSON (a number, true/false, a list, "
                               f"a quoted string)") from None
    return name, check_synthesis_option(name, v)


def check_smooth_strength(value) -> float:
    """``value`` (a number, or its text) as a smoothing strength, or a KinectSynthError that says what is
    wrong with it (the rule of the ``smooth_strength`` option)."""
    v = value
    if isinstance(value, str):
        try:
            v = float(value)
        except ValueError:
            pass
    v = SMOOTH_STRENGTH.accept(v)
    if v is None:
        raise KinectSynthError(f"smoothing strength {value!r}: give a number above 0 and at most 10 (1: the default)")
    return v


class Synthesizer:
    """Streaming and batch synthesis over a :class:`MotionDatabase`."""

    def __init__(self, db: MotionDatabase, joints=PAPER_SIX, method: str = "local", solve: str = "soft",
                 performer: Skeleton | None = None, graph=None, params: SynthesisParams | None = None, **kw):
        if method not in METHODS:
            raise KinectSynthError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        if solve not in SOLVES:
            raise KinectSynthError(f"unknown solve {solve!r}; choose from {', '.join(SOLVES)}")
        _limit_threads_once()
        self.db = db
        self.joints = tuple(joints)
        self.method = method
        self.solve = solve
        # a checked copy: the caller's params are never changed, and a bad option is refused here
        self.params = replace(check_synthesis_params(params if params is not None else SynthesisParams()),
                              **check_synthesis_options(kw))
        self.graph = graph
        self.specs = sensor_specs(self.joints)
        self.J = len(self.joints)
        self._db_poses = db.rotvecs.reshape(len(db), -1)
        self._limits = (db_limits(db, self.params.limit_margin_deg)
                        if (self.params.joint_limits and method == "local") else None)
        self._floor_inv = self._prior_floor()
        self._prepare_jacobian_pairs()
        self.set_performer(performer if performer is not None else db.reference_skeleton())
        self._posture = None  # (T, 90) per-frame offsets of the local model's mean (second bake pass)
        self._pulls = None  # {frame: pull} while the first bake pass measures them ...
        self._measuring = False  # ... (set for that pass: its _solve_take gives them too)
        self._frame_t = 0
        self._two_way = False  # run() sets it for a two-way bake's passes: no coverage trust in them
        self.reset()

    @property
    def limits(self):
        """The joint limits the output is clamped to (None when off)."""
        return self._limits

    # ------------------------------------------------------------------ setup
    def set_performer(self, skeleton: Skeleton) -> None:
        """Replay the database on the performer's skeleton and rebuild the search tree."""
        self.performer = skeleton
        feats = self.db.features_for(skeleton, self.joints)
        self._feats = feats.reshape(len(self.db), -1).astype(np.float32)
        self._heights = self.db.scaled_root_height(skeleton)
        n, d = self._feats.shape
        self._scan = d >= self.params.scan_min_dims and n * d <= self.params.scan_max_values
        if self._scan:  # squared distance = |f|^2 - 2 f.q + |q|^2, per joint so a mask can drop joints
            sq = (self._feats.reshape(n, self.J, 3) ** 2).sum(axis=2)  # (N, J)
            self._feats_scan = np.ascontiguousarray(np.concatenate([self._feats, sq], axis=1))  # one product
            self._tree = None
        else:
            self._tree = cKDTree(self._feats)
        self._feat_mean = self._feats.mean(axis=0).reshape(self.J, 3).astype(np.float64)
        self._offsets = skeleton.offsets
        self._offsets_col = np.ascontiguousarray(skeleton.offsets[:, :, None])
        self._markers = skeleton.marker_offsets(self.joints)
        self._has_markers = bool(np.any(self._markers))
        self._bones = skeleton.bone_vectors
        # each control point's vector from its joint, in the joint's rest frame: along the bone and/or a marker
        self._spec_along = bool(np.any(self._spec_t))
        self._spec_vec = self._spec_t[:, None] * self._bones[self._spec_j] + self._markers

    def _prior_floor(self) -> np.ndarray:
        """Inverse of the soft prior's floor covariance: per joint, a share of the joint's 3x3
        covariance over the database, plus a small isotropic part; loose on the root's ground position.

        Also per library (clip origin), in ``self._origin_floor_inv``: a library whose skeleton
        lacks a joint (Bandai's one spine joint is spread over our three; it has no neck
        rotations) never moves that DOF on its own, so near its poses the floor holds it too."""
        p = self.params
        db = self.db
        n_frames = (db.clip_stops - db.clip_starts) if len(db.clip_starts) else np.array([len(db)])
        origins = list(db.clip_origins) if len(db.clip_origins) == len(db.clip_starts) else []
        names = sorted(set(origins))
        frame_origin = np.repeat(np.array([names.index(o) for o in origins], dtype=np.int64), n_frames) \
            if len(names) > 1 and p.floor_per_origin else np.zeros(len(db), dtype=np.int64)
        self._frame_origin = frame_origin

        def joint_covariances(rows):  # (29, 3, 3) of the rows' poses (of a fixed sample of 50k at most)
            if len(rows) > 50000:
                rows = np.random.default_rng(0).choice(rows, 50000, replace=False)
            X = self._db_poses[np.sort(rows)].astype(np.float64).reshape(len(rows), N_JOINTS, 3)
            Xc = X - X.mean(axis=0)
            return np.einsum("nja,njb->jab", Xc, Xc) / max(len(X) - 1, 1)

        def blocks_of(key, rows):
            cov = db.cached(("pose covariances", key), lambda: joint_covariances(rows))
            return p.prior_floor_scale ** 2 * cov + np.radians(p.prior_floor_deg) ** 2 * np.eye(3)

        everything = blocks_of(None, np.arange(len(db)))  # key None: all frames; else a library's name
        n_o = int(frame_origin.max()) + 1 if len(frame_origin) else 1
        self._origin_blocks = np.array([blocks_of(names[o], np.flatnonzero(frame_origin == o)) for o in range(n_o)]) \
            if n_o > 1 else everything[None]
        self._origin_floor_inv = [self._floor_matrix(np.linalg.inv(b)) for b in self._origin_blocks]
        return self._floor_matrix(np.linalg.inv(everything))

    @staticmethod
    def _floor_matrix(inv_blocks) -> np.ndarray:
        inv = np.zeros((3 + 3 * N_JOINTS, 3 + 3 * N_JOINTS))
        inv[0, 0] = inv[1, 1] = 1.0 / 0.10 ** 2  # root ground position: the rigid fit placed it
        inv[2, 2] = 1.0 / 0.04 ** 2
        for j in range(N_JOINTS):
            a = 3 + 3 * j
            inv[a:a + 3, a:a + 3] = inv_blocks[j]
        return inv

    def _floor_for(self, idx, w) -> np.ndarray:
        """The floor precision for a neighbour set: its library's, or, when the neighbours come
        from several libraries, that of their covariances mixed by the neighbours' weights."""
        if len(self._origin_floor_inv) == 1:
            return self._floor_inv
        o = self._frame_origin[idx]
        if np.all(o == o[0]):
            return self._origin_floor_inv[int(o[0])]
        mass = np.bincount(o, weights=w, minlength=len(self._origin_blocks))
        mix = np.tensordot(mass / mass.sum(), self._origin_blocks, axes=1)
        return self._floor_matrix(np.linalg.inv(mix))

    def reset(self) -> None:
        self._hist = []  # previous frames: (root_pos world, root R world, rotvecs local, heading)
        self._prev_matches = []  # last two frames' match indices
        self._prev_fit = None
        self._ref_fit = None
        self._frame_no = 0
        self._trust = 1.0
        self._floor_diag = None  # the last solve's prior floor (its diagonal), for the bake's refit
        self._coverage = None  # running (log) nearest-example fit, cm: how well the database covers the performer
        self._filter = TargetFilter(self.params.filter_accel_cm) if self.params.filter_targets else None

    def _prepare_jacobian_pairs(self):
        pc, pj = [], []
        for c, (j, t) in enumerate(self.specs):
            a = j  # its own rotation moves the point when it lies along the bone or off it (a marker)
            while a >= 0:
                pc.append(c)
                pj.append(a)
                a = PARENTS[a]
        self._pc = np.array(pc)
        self._pj = np.array(pj)
        self._pj_parent = np.array([max(PARENTS[j], 0) for j in pj])
        # FK only over the control points' joints and their ancestors
        need = set(pj) | {s[0] for s in self.specs}
        for j in list(need):
            while j >= 0:
                need.add(j)
                j = PARENTS[j]
        self._need = np.array(sorted(need))
        self._need_levels = [(idx[np.isin(idx, self._need)], par[np.isin(idx, self._need)])
                             for idx, par in zip(LEVELS, LEVEL_PARENTS)]
        self._need_levels = [(i, p_) for i, p_ in self._need_levels if len(i)]
        # the positions' sum: joint j's position is the root's plus the world offset of every joint on
        # its chain (itself included) below the root
        child = [j for j in self._need if j > 0]
        self._need_child = np.array(child)
        self._need_parent = np.array([PARENTS[j] for j in child])
        self._anc = np.zeros((N_JOINTS, len(child)))
        for c, j in enumerate(child):
            for a in range(N_JOINTS):
                b = a
                while b > 0 and b != j:
                    b = PARENTS[b]
                if b == j:
                    self._anc[a, c] = 1.0
        self._pj_at_root = self._pj == 0
        # the Jacobian's constant part (the root position moves every point alike) and where its blocks go
        self._J_root = np.zeros((3 * self.J, 3 + 3 * N_JOINTS))
        self._J_root[:, :3] = np.tile(np.eye(3), (self.J, 1))
        rows = 3 * self._pc[:, None, None] + np.arange(3)[None, :, None]
        cols = 3 + 3 * self._pj[:, None, None] + np.arange(3)[None, None, :]
        self._J_flat = (rows * (3 + 3 * N_JOINTS) + cols).reshape(-1)
        self._spec_j = np.array([s[0] for s in self.specs])
        self._spec_t = np.array([s[1] for s in self.specs])

    # ------------------------------------------------------------------ FK (one pose or a batch)
    def _fk1(self, root_pos, rv, jac=False):
        """FK over the joints the control points hang from, for one pose (root (3,), rv (29, 3)) or a
        batch (root (..., 3), rv (..., 29, 3)): global rotations, joint positions, the control
        points (and, with ``jac``, their Jacobian (..., 3J, 90))."""
        need = self._need
        batch = rv.shape[:-2]
        R = np.empty(batch + (N_JOINTS, 3, 3))
        R[...] = _EYE29
        if jac:
            Rn, Jn = rotvec_to_matrix_and_jacobian(rv[..., need, :].reshape(-1, 3))
        else:
            Rn = rotvec_to_matrix(rv[..., need, :].reshape(-1, 3))
        R[..., need, :, :] = Rn.reshape(batch + (len(need), 3, 3))
        G = np.empty_like(R)
        G[..., 0, :, :] = R[..., 0, :, :]
        for idx, par in self._need_levels:
            G[..., idx, :, :] = np.matmul(G[..., par, :, :], R[..., idx, :, :])
        # positions: the root plus every ancestor's offset turned into the world, summed down each chain
        P = self._anc @ np.matmul(G[..., self._need_parent, :, :], self._offsets_col[self._need_child])[..., 0]
        P += np.asarray(root_pos)[..., None, :]
        C = P[..., self._spec_j, :]
        if self._spec_along or self._has_markers:
            C = C + np.einsum("...jab,jb->...ja", G[..., self._spec_j, :, :], self._spec_vec)
        if jac:
            Jl = np.empty(R.shape)
            Jl[...] = _EYE29
            Jl[..., need, :, :] = Jn.reshape(batch + (len(need), 3, 3))
            return G, P, C, self._jacobian(Jl, G, P, C)
        return G, P, C

    def _jacobian(self, Jl, G, P, C):
        """d control points / d [root_pos, rotvecs]: (..., 3J, 90)."""
        pj = self._pj
        Gpar = G[..., self._pj_parent, :, :]
        Gpar[..., self._pj_at_root, :, :] = np.eye(3)  # the root's parent is the reference frame
        A = np.matmul(Gpar, Jl[..., pj, :, :])  # world angular velocity per unit rotvec change
        d = C[..., self._pc, :] - P[..., pj, :]
        # -skew(d) @ A, row by row: the point's velocity per unit rotation of each ancestor
        blocks = np.empty_like(A)
        blocks[..., 0, :] = d[..., 2, None] * A[..., 1, :] - d[..., 1, None] * A[..., 2, :]
        blocks[..., 1, :] = d[..., 0, None] * A[..., 2, :] - d[..., 2, None] * A[..., 0, :]
        blocks[..., 2, :] = d[..., 1, None] * A[..., 0, :] - d[..., 0, None] * A[..., 1, :]
        batch = A.shape[:-3]
        Jfull = np.empty(batch + self._J_root.shape)
        Jfull[...] = self._J_root
        Jfull.reshape(-1, self._J_root.size)[:, self._J_flat] = blocks.reshape(-1, self._J_flat.size)
        return Jfull

    # ------------------------------------------------------------------ search
    def _masked_dist2(self, idx, target, mask):
        F = self._feats[idx].reshape(len(idx), self.J, 3)
        d = ((F - target[None]) ** 2).sum(axis=2)
        return (d * mask[None]).sum(axis=1)

    def _global_search(self, target, mask, k, approx=None):
        if self._scan:
            return self._scan_search(target, mask, k)
        q = np.where(mask[:, None] > 0, target, self._fill(target, mask)).reshape(-1)
        kk = min(len(self.db), k if mask.all() else 3 * k)
        _, idx = self._tree.query(q, k=kk, eps=self.params.kd_eps if approx is None else approx)
        idx = np.atleast_1d(idx)
        d2 = self._masked_dist2(idx, target, mask)
        o = np.argsort(d2)[:k]
        return idx[o], d2[o]

    def _scan_search(self, target, mask, k):
        """Exact masked nearest neighbours by one pass over the features (float32), the
        best few re-measured in float64 and sorted."""
        w = np.asarray(mask, dtype=np.float64)  # confidences weigh joints as _masked_dist2 does
        q = np.concatenate([(-2.0 * target * w[:, None]).reshape(-1), w]).astype(np.float32)
        d = self._feats_scan @ q  # [f, |f_j|^2] . [-2 w q, w]
        kk = min(len(d), k + 8)  # a margin for float32 rounding at the k-th place
        idx = np.argpartition(d, kk - 1)[:kk] if kk < len(d) else np.arange(len(d))
        d2 = self._masked_dist2(idx, target, mask)
        o = np.argsort(d2, kind="stable")[:k]
        return idx[o], d2[o]

    def _fill(self, target, mask):
        """Values for masked joints in a k-d tree query: the last pose's, else the database mean."""
        if self._hist and getattr(self, "_last_body_points", None) is not None:
            return self._last_body_points
        return self._feat_mean

    def _search(self, target, mask, k):
        p = self.params
        used_global = False
        if (p.use_graph and self.graph is not None and self._prev_matches
                and not (p.global_every and self._frame_no % p.global_every == 0)):
            seeds = np.concatenate([m[: p.candidates_from] for m in self._prev_matches])
            cand = self.graph.neighbourhood(seeds)
            d2 = self._masked_dist2(cand, target, mask)
            o = np.argsort(d2)[:k]
            idx, dd = cand[o], d2[o]
            n = max(mask.sum(), 1)
            fit = np.sqrt(dd[0] / n)
            # Compare with the fit of the last global search, so slow drift is caught too.
            if self._ref_fit is None or fit > p.fallback_ratio * self._ref_fit + p.fallback_cm / 100.0:
                gi, gd = self._global_search(target, mask, k)
                used_global = True
                self._ref_fit = np.sqrt(gd[0] / n)
                if gd[0] < dd[0]:
                    idx, dd = gi, gd
        else:
            idx, dd = self._global_search(target, mask, k)
            used_global = True
            self._ref_fit = np.sqrt(dd[0] / max(mask.sum(), 1))
        return idx, dd, used_global

    # ------------------------------------------------------------------ per frame
    def step(self, frame: SkeletonFrame) -> Pose:
        """Synthesize one frame; state (history, matches) is kept between calls."""
        p = self.params
        cols = self._columns(frame.joint_names)
        world = np.asarray(frame.positions, dtype=np.float64)[cols]
        conf = np.asarray(frame.confidence, dtype=np.float64)[cols]
        ok = (conf > 0) & np.all(np.isfinite(world), axis=1)
        conf = np.where(ok, conf, 0.0)
        world = np.where(ok[:, None], world, 0.0)
        if not ok.any():
            return self._hold(frame)
        if self._filter is not None:
            world = self._filter.update(world, ok)
        # -- reference frame
        if self._hist:
            h_ref = self._hist[-1][3]
            if len(self._hist) > 1:
                h_ref = h_ref + 0.5 * wrap_rad(self._hist[-1][3] - self._hist[-2][3])
            origin = self._predict_root()
        else:
            h_ref = None
            origin = np.zeros(3)
        ip = self.joints.index("HipCenter") if "HipCenter" in self.joints else -1
        if ip >= 0 and ok[ip]:
            origin = np.array([world[ip, 0], world[ip, 1], 0.0])
        elif not self._hist:
            origin = np.array([*(world[ok, :2].mean(axis=0)), 0.0])
        origin[2] = 0.0
        k = p.k if self.method != "nn" else 1
        ks = max(k, p.k_search)
        if h_ref is None:
            h_ref, idx, d2, used_global = self._start_heading(world, origin, conf, ks)
            # refine: rigid fit to the best match, then search again (exactly) in that frame
            for _ in range(2):
                dyaw, dxy = _rigid2d(self._feats[idx[0]].reshape(self.J, 3), (world - origin) @ yaw_matrix(h_ref),
                                     conf)
                origin = origin + yaw_matrix(h_ref) @ np.array([dxy[0], dxy[1], 0.0])
                h_ref = h_ref + dyaw
                idx, d2 = self._global_search((world - origin) @ yaw_matrix(h_ref), conf, ks, approx=0.0)
        else:
            target = (world - origin) @ yaw_matrix(h_ref)  # rows: R(-h) x
            idx, d2, used_global = self._search(target, conf, ks)
        seeds = idx
        idx, d2 = idx[:k], d2[:k]
        target = (world - origin) @ yaw_matrix(h_ref)
        # -- 2-D rigid fit of the matches to the targets -> refine the reference frame
        w = self._kernel(d2)
        if self.method == "nn":
            F = self._feats[idx[0]].reshape(self.J, 3)
        else:
            F = (w[:, None, None] * self._feats[idx].reshape(len(idx), self.J, 3)).sum(0) / w.sum()
        dyaw, dxy = _rigid2d(F, target, conf)
        h = h_ref + dyaw
        origin = origin + yaw_matrix(h_ref) @ np.array([dxy[0], dxy[1], 0.0])
        target = (world - origin) @ yaw_matrix(h)
        self._frame_origin_for_history = origin
        # -- pose in the reference frame (root at origin, heading h)
        if self.method == "nn":
            rv = self._db_poses[idx[0]].reshape(N_JOINTS, 3).astype(np.float64)
            root = np.array([0.0, 0.0, self._heights[idx[0]]])
        elif self.method == "lwr":
            rv, root = self._weighted_mean(idx, w)
        else:
            nn_cm = 100.0 * np.sqrt(d2[0] / max(conf.astype(bool).sum(), 1))
            lg = np.log(max(nn_cm, 0.1))
            a = 1.0 / max(p.coverage_frames, 1.0)
            self._coverage = lg if self._coverage is None else (1 - a) * self._coverage + a * lg
            rv, root, C = self._solve(idx, w, target, conf, h)
        if self._limits is not None:
            rv, changed = self._limits.clamp(rv)  # what reaches the rig stays within the limits
            if changed.any():
                _, _, C = self._fk1(root, rv)
        if self.method != "local":
            _, _, C = self._fk1(root, rv)
        fit = float(np.mean(np.linalg.norm(C[conf > 0] - target[conf > 0], axis=1)))
        # -- back to world
        Rh = yaw_matrix(h)
        root_w = origin + Rh @ root
        Rroot_w = Rh @ rotvec_to_matrix(rv[0])
        out_rv = rv.copy()
        out_rv[0] = matrix_to_rotvec(Rroot_w)
        h_new = float(body_heading(Rroot_w))
        self._hist = (self._hist + [(root_w, Rroot_w, rv, h_new)])[-2:]
        self._last_body_points = C  # in frame h; a fair fill for masked joints next frame
        self._prev_matches = (self._prev_matches + [seeds])[-2:]
        self._prev_fit = np.sqrt(d2[0] / max(conf.astype(bool).sum(), 1))
        self._frame_no += 1
        return Pose(root_w, out_rv, float(frame.timestamp), idx, fit * 100.0, int(ok.sum()), used_global,
                    self._trust if self.method == "local" else 1.0)

    def _columns(self, names):
        key = tuple(names)
        cache = getattr(self, "_col_cache", None)
        if cache is None or cache[0] != key:
            missing = [j for j in self.joints if j not in key]
            if missing:
                raise KinectSynthError(f"the source gives no {', '.join(missing)} (needed by the joint set)")
            self._col_cache = (key, np.array([key.index(j) for j in self.joints]))
        return self._col_cache[1]

    def _hold(self, frame):
        """No joint tracked: keep the last pose (or the database's first) so a take never breaks."""
        if self._hist:
            root_w, Rroot, rv, h = self._hist[-1]
            out = rv.copy()
            out[0] = matrix_to_rotvec(Rroot)
            self._frame_no += 1
            return Pose(root_w.copy(), out, float(frame.timestamp), np.zeros(0, dtype=np.int64), float("nan"), 0)
        rv = self._db_poses[0].reshape(N_JOINTS, 3).astype(np.float64)
        return Pose(np.array([0, 0, self._heights[0]]), rv, float(frame.timestamp), np.zeros(0, dtype=np.int64),
                    float("nan"), 0)

    def _predict_root(self):
        r = self._hist[-1][0].copy()
        if len(self._hist) > 1:
            r = r + (self._hist[-1][0] - self._hist[-2][0])
        r[2] = 0.0
        return r

    def _start_heading(self, world, origin, conf, k):
        """Heading with no history: a guess from the body's left-right axis (or a sweep),
        each candidate tried with a quick approximate search, the best searched exactly."""
        guess = _lateral_heading(world, conf, self.joints)
        if guess is None:
            cands = np.linspace(-np.pi, np.pi, self.params.start_headings, endpoint=False)
        else:
            cands = guess + np.radians([-40.0, -20.0, 0.0, 20.0, 40.0])
        best = None
        for h in cands:
            target = (world - origin) @ yaw_matrix(h)
            _, d2 = self._global_search(target, conf, 1, approx=2.0)
            if best is None or d2[0] < best[1]:
                best = (h, d2[0])
        h = best[0]
        idx, d2 = self._global_search((world - origin) @ yaw_matrix(h), conf, k)
        return h, idx, d2, True

    def _kernel(self, d2):
        d2 = np.asarray(d2, dtype=np.float64)
        scale = self.params.lwr_kernel_scale if self.method == "lwr" else self.params.kernel_scale
        bw = max(scale * np.median(d2), 1e-6)
        return np.exp(-d2 / (2.0 * bw)) + 1e-12

    def _weighted_mean(self, idx, w):
        X = self._db_poses[idx].astype(np.float64)
        wn = w / w.sum()
        rv = (wn[:, None] * X).sum(0).reshape(N_JOINTS, 3)
        root = np.array([0.0, 0.0, float((wn * self._heights[idx]).sum())])
        return rv, root

    # ------------------------------------------------------------------ the local model and solve
    def _solve(self, idx, w, target, conf, h):
        p = self.params
        X = np.concatenate([np.zeros((len(idx), 2)), self._heights[idx, None],
                            self._db_poses[idx].astype(np.float64)], axis=1)  # (k, 90)
        wn = w / w.sum()
        mu = (wn[:, None] * X).sum(0)
        D = (X - mu) * np.sqrt(wn)[:, None]
        mu0 = mu
        if self._posture is not None and self._frame_t < len(self._posture):
            mu = mu + self._posture[self._frame_t]
        n = X.shape[1]
        # heading is not part of the local model: free yaw direction on the root rotation
        u = np.zeros(n)
        u[3:6] = inverse_left_jacobian_z(mu[3:6])
        u /= np.linalg.norm(u)
        # previous frames in this reference frame
        hist = self._history_in_frame(h)
        Wc = np.repeat(conf / (p.sigma_control_cm / 100.0) ** 2, 3)
        S = np.empty(n)
        S[:3] = 1.0 / (p.smooth_pos_cm / 100.0) ** 2
        S[3:] = 1.0 / np.radians(p.smooth_rot_deg) ** 2
        self._trust = 1.0
        if self.solve == "soft" and p.coverage_cm > 0 and self._coverage is not None and not self._two_way:
            self._trust = float(np.clip((p.coverage_cm / np.exp(self._coverage)) ** 2, 1.0, p.coverage_max))
        pred = None
        if len(hist) == 2:
            h0 = _same_branch(hist[0], hist[1])
            pred = hist[1] + p.predict_velocity * (hist[1] - h0)
        elif len(hist) == 1:
            pred = hist[0]
            S = S * 0.25
        if self.solve == "soft":
            # precision of the Gaussian prior: the neighbours' weighted covariance (the local PCA's
            # directions and variances, D^T D) + a floor shaped like each joint's spread over the whole
            # database (so DOFs a joint never uses stay locked), inverted by Woodbury's identity:
            # (F + D^T D)^-1 = F^-1 - F^-1 D^T (I + D F^-1 D^T)^-1 D F^-1
            Finv = self._floor_for(idx, w)  # (90, 90) block diagonal
            self._floor_diag = Finv.diagonal()
            FD = Finv @ D.T
            core = D @ FD
            core[np.diag_indices(len(core))] += 1.0
            Lam = Finv - FD @ _spd_solve(core, FD.T)
            yaw_var = np.radians(p.yaw_sigma_deg) ** 2
            Lu = Lam @ u
            Lam = Lam - np.outer(Lu, Lu) / (1.0 / yaw_var + u @ Lu)
            Lam *= p.prior_scale
            Lam *= self._trust
            x = (pred if pred is not None else mu).copy()
            if pred is not None:
                x[3:] = 0.5 * (pred[3:] + mu[3:])
            for _ in range(p.iterations):
                rv = x[3:].reshape(N_JOINTS, 3)
                G, P, C, Jc = self._fk1(x[:3], rv, jac=True)
                r = (C - target).reshape(-1)
                Wr = Wc * self._robust(r)
                H = Jc.T @ (Wr[:, None] * Jc) + Lam
                g = Jc.T @ (Wr * r) + Lam @ (x - mu)
                if pred is not None:
                    H[np.diag_indices(n)] += S
                    g += S * (x - pred)
                dx = _spd_solve(H, g)
                x = x - dx
            C_lin = C - (Jc @ dx).reshape(-1, 3)
            if self._pulls is not None:
                self._pulls[self._frame_t] = x - mu0
        else:
            # the paper's hard constraint: x = mu + B w within the local model (local PCA)
            _, s, Vt = np.linalg.svd(D, full_matrices=False)
            var = s ** 2
            keep = max(1, int(np.searchsorted(np.cumsum(var) / max(var.sum(), 1e-12), p.pca_energy) + 1))
            keep = min(keep, int(np.sum(var > 1e-10)) or 1)
            B = np.concatenate([Vt[:keep].T, u[:, None]], axis=1)
            lam_w = np.concatenate([1.0 / np.maximum(var[:keep], 1e-8), [1.0 / np.radians(p.yaw_sigma_deg) ** 2]])
            B = np.concatenate([np.eye(n)[:, :3], B], axis=1)  # root position free too
            lam_w = np.concatenate([np.diag(self._floor_inv)[:3], lam_w]) * p.prior_scale
            wv = np.zeros(B.shape[1])
            if pred is not None:
                wv = np.linalg.lstsq(B, pred - mu, rcond=None)[0]
            for _ in range(p.iterations):
                x = mu + B @ wv
                rv = x[3:].reshape(N_JOINTS, 3)
                G, P, C, Jc = self._fk1(x[:3], rv, jac=True)
                r = (C - target).reshape(-1)
                Wr = Wc * self._robust(r)
                Jw = Jc @ B
                H = Jw.T @ (Wr[:, None] * Jw) + np.diag(lam_w)
                g = Jw.T @ (Wr * r) + lam_w * wv
                if pred is not None:
                    BS = B * S[:, None]
                    H += B.T @ BS
                    g += BS.T @ (x - pred)
                dw = np.linalg.solve(H, g)
                wv = wv - dw
            x = mu + B @ wv
            C_lin = C - (Jw @ dw).reshape(-1, 3)
        # the control points after the last step, to first order (saves a forward kinematics pass)
        return x[3:].reshape(N_JOINTS, 3).copy(), x[:3].copy(), C_lin

    def _refit(self, seq: SkeletonSequence, root, rvs, floors):
        """In place: one Gauss-Newton step per frame from the smoothed pose back towards the
        (smoothed) targets, every DOF held near the smoothed pose, so smoothing does not pull
        the body off the sensor joints.  ``floors`` (T, 90): each frame's prior floor (diagonal)."""
        p = self.params
        cols = self._columns(seq.joint_names)
        W = np.asarray(seq.positions, dtype=np.float64)[:, cols]
        conf = np.asarray(seq.confidence, dtype=np.float64)[:, cols]
        conf = np.where(np.isfinite(W).all(axis=2), conf, 0.0)
        W = np.nan_to_num(W)
        lam = np.empty(3 + 3 * N_JOINTS)
        lam[:3] = 1.0 / (p.smooth_refit_cm / 100.0) ** 2
        lam[3:] = 1.0 / np.radians(p.smooth_refit_deg) ** 2
        n = len(lam)
        live = np.flatnonzero(conf.any(axis=1))  # frames with a target to go back to
        batches = [live[a:a + 256] for a in range(0, len(live), 256)]

        def step(t):  # the frames do not depend on each other: in batches, half of them beside
            _, _, C, Jc = self._fk1(root[t], rvs[t], jac=True)
            r = (C - W[t]).reshape(len(t), -1)
            Wr = np.repeat(conf[t] / (p.sigma_control_cm / 100.0) ** 2, 3, axis=1) * self._robust(r)
            Jt = np.swapaxes(Jc, 1, 2)
            H = Jt @ (Wr[:, :, None] * Jc)
            H[:, np.arange(n), np.arange(n)] += np.maximum(lam, floors[t])  # a DOF its library never moves stays
            return np.linalg.solve(H, Jt @ (Wr * r)[..., None])[..., 0]

        for t, dx in zip(batches, map_beside(step, batches, min_items=2 if self.params.parallel else 10 ** 9)):
            root[t] -= dx[:, :3]
            rvs[t] -= dx[:, 3:].reshape(len(t), N_JOINTS, 3)

    def _measure_posture(self, seq: SkeletonSequence, progress=None, cancel=None, passes: int = 2) -> np.ndarray:
        """The bake's first pass: (T, 90) offsets of the local model's mean, this take's average
        pull of the solve over a window (:attr:`SynthesisParams.posture_window_s`), times
        ``posture_adapt``.  The root's place and orientation get none: heading is free in the prior,
        and where the body is is not posture.  ``passes``: the bake's passes in all (for progress)."""
        from scipy.ndimage import gaussian_filter1d

        p = self.params
        T = len(seq)
        self._measuring = True
        try:
            X, have = self._solve_split(seq, True, progress, cancel, 0, passes * T, "measuring the posture")[5:]
        finally:
            self._measuring = False
        out = np.zeros((T, 3 + 3 * N_JOINTS))
        if not have.any():
            return out
        sigma = p.posture_window_s * float(seq.fps or 30.0)
        if sigma > 0 and T > 1:
            num = gaussian_filter1d(X, sigma, axis=0, mode="constant", truncate=3.0)
            den = gaussian_filter1d(have, sigma, mode="constant", truncate=3.0)
            mean = num / np.maximum(den, 1e-9)[:, None]
        else:
            mean = np.broadcast_to(X.sum(0) / have.sum(), out.shape)
        out[:] = p.posture_adapt * mean
        out[:, :6] = 0.0
        return out

    def _robust(self, r):
        """Weights of control residuals (..., 3J): a point further off than ``robust_cm`` counts less."""
        tau = self.params.robust_cm / 100.0
        rr = (r.reshape(r.shape[:-1] + (-1, 3)) ** 2).sum(axis=-1)
        return np.repeat(1.0 / (1.0 + rr / tau ** 2), 3, axis=-1)

    def _history_in_frame(self, h):
        """The last frames' states [root_pos, rotvecs] in the reference frame of heading h and this origin."""
        out = []
        if not self._hist:
            return out
        Rinv = yaw_matrix(-h)
        origin = self._frame_origin_for_history
        roots = matrix_to_rotvec(Rinv @ np.array([e[1] for e in self._hist]))  # one call for all of them
        for (root_w, _, rv, _), r0 in zip(self._hist, roots):
            x = np.empty(3 + 3 * N_JOINTS)
            x[:3] = Rinv @ (root_w - origin)
            x[3:] = rv.reshape(-1)
            x[3:6] = r0
            out.append(x)
        return out

    # ------------------------------------------------------------------ batch
    def _solve_take(self, seq, order, smooth, live, progress, cancel, at, label):
        """One pass over the take's frames in ``order`` (forwards or backwards) from a fresh state:
        (root, rotvecs, fits, prior trust, each frame's prior floor), indexed by frame, and in the
        posture pass (``_measuring``) each frame's pull and whether it has one.  ``live``: a
        :class:`LiveSmoother` whose late poses fill the frames in order; ``at``: (steps done before
        this pass, steps in all) for progress."""
        self.reset()
        if smooth:
            self._filter = None  # the targets are already smoothed, without lag
        order = list(order)
        T = len(seq)
        root = np.zeros((T, 3))
        rvs = np.zeros((T, N_JOINTS, 3))
        fits = np.full(T, np.nan)
        trust = np.ones(T)
        floors = np.tile(np.diag(self._floor_inv), (T, 1))  # each frame's prior floor (the bake's refit)
        if self._measuring:
            self._pulls = {}
        step = live.step if live else self.step
        n = 0
        for c, i in enumerate(order):
            if cancel is not None and cancel():
                raise KinectSynthError(f"synthesis cancelled at frame {i}")
            self._frame_t = i
            for pose in [step(seq.frame(i))] + (live.flush() if live and c == len(order) - 1 else []):
                if pose is not None:
                    j = order[n]
                    root[j], rvs[j], fits[j], trust[j] = pose.root_pos, pose.rotvecs, pose.fit_cm, pose.prior_trust
                    if self._floor_diag is not None:
                        floors[j] = self._floor_diag
                    n += 1
            if progress and (c % 100 == 0 or c == len(order) - 1):
                progress((at[0] + c + 1) / at[1], f"{label} {c + 1}/{T}")
        if not self._measuring:
            return root, rvs, fits, trust, floors
        pulls, self._pulls = self._pulls, None
        X, have = np.zeros((T, 3 + 3 * N_JOINTS)), np.zeros(T)
        for t, v in pulls.items():
            X[t], have[t] = v, 1.0
        return root, rvs, fits, trust, floors, X, have

    def _solve_both_ways(self, seq, smooth, live, progress, cancel, done, total):
        """The take solved forwards and backwards: (forward pass, backward pass) as :meth:`_solve_take`
        gives them.  The two are independent, so the backward one runs beside the forward one where it
        can (:meth:`_solve_beside`)."""
        T = len(seq)
        return self._solve_beside(seq, smooth, live, progress, cancel, done, total, 2 * T,
                                  range(T), range(T - 1, -1, -1), "synthesized", "solved backwards")

    def _solve_split(self, seq, smooth, progress, cancel, done, total, label="synthesized"):
        """A one-way bake in two halves side by side (:meth:`_solve_beside`): the first half here, the
        second in the other process from a fresh start ``split_overlap_s`` before the middle; over that
        overlap the two are cross-faded (the second half's start-up is behind it by then, and the
        smoothing after runs over the whole take).  A take too short to split, or no second core: one
        forward pass.  The bake's posture pass is split the same way (its pulls cross-faded too)."""
        T = len(seq)
        ov = int(round(self.params.split_overlap_s * (seq.fps or 30.0)))
        if ov < 1 or T < 4 * ov or not self.params.parallel or _fork_context() is None:
            return self._solve_take(seq, range(T), smooth, None, progress, cancel, (done, total), label)
        m = (T + ov) // 2
        first, second = self._solve_beside(seq, smooth, None, progress, cancel, done, total, T, range(m),
                                           range(m - ov, T), label, f"{label} from the middle")
        lo = m - ov
        out = [a.copy() for a in first]  # root, rotvecs, fits, prior trust, floors (, pulls, have)
        for a, b in zip(out, second):
            a[m:] = b[m:]
        w = (np.arange(ov) + 0.5) / ov  # the second half's share over the overlap: 0 -> 1
        out[0][lo:m], out[1][lo:m] = _mean_poses(first[0][lo:m], first[1][lo:m], second[0][lo:m],
                                                 second[1][lo:m], w)
        for a, x, y in zip(out[2:], first[2:], second[2:]):
            ww = w.reshape((-1,) + (1,) * (x.ndim - 1))
            a[lo:m] = (1.0 - ww) * x[lo:m] + ww * y[lo:m]
        return tuple(out)

    def _solve_beside(self, seq, smooth, live, progress, cancel, done, total, span, mine, theirs, label_mine,
                      label_theirs):
        """Two passes over the take (frame orders ``mine`` and ``theirs``, each from a fresh state), as
        (:meth:`_solve_take` of ``mine``, of ``theirs``).  Where a second core and ``fork`` are there
        (:func:`_fork_context`, :attr:`SynthesisParams.parallel`) ``theirs`` runs in a forked child
        process (the same code on a copy of this state: the same poses) while this one solves
        ``mine``, and progress counts both (``span``: the steps of ``total`` the two stand for).
        A child that dies without its result, or falls silent for :data:`CHILD_SILENCE_S` (hung), is
        replaced by its pass run here; cancelling stops it."""
        mine, theirs = list(mine), list(theirs)
        ctx = _fork_context() if self.params.parallel else None
        if ctx is None:
            a = self._solve_take(seq, mine, smooth, live, progress, cancel, (done, total), label_mine)
            return a, self._solve_take(seq, theirs, smooth, None, progress, cancel, (done + len(mine), total),
                                       label_theirs)
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_pass_child, args=(self, seq, theirs, smooth, send), daemon=True)
        state = {"mine": 0, "theirs": 0, "result": None, "heard": time.perf_counter()}
        work = len(mine) + len(theirs)

        def drain(timeout=0.0):
            try:
                while state["result"] is None and recv.poll(timeout):
                    msg = recv.recv()
                    state["heard"] = time.perf_counter()
                    if msg[0] == "progress":
                        state["theirs"] = msg[1]
                    else:
                        state["result"] = msg
                    timeout = 0.0
            except (EOFError, OSError):  # the child is gone
                state["result"] = state["result"] or ("lost", None)

        def report(frac=None, msg=""):
            if frac is not None:
                state["mine"] = int(round(frac * len(mine)))
            drain()
            if progress:
                progress((done + span * (state["mine"] + state["theirs"]) / work) / total,
                         f"{label_mine} {state['mine']}/{len(mine)}, {label_theirs} {state['theirs']}/{len(theirs)}")

        proc.start()
        send.close()
        try:
            a = self._solve_take(seq, mine, smooth, live, report, cancel, (0, len(mine)), label_mine)
            while state["result"] is None:
                if cancel is not None and cancel():
                    raise KinectSynthError(f"synthesis cancelled at frame {theirs[min(state['theirs'], len(theirs) - 1)]}"
                                           f" ({label_theirs})")
                drain(0.1)
                if state["result"] is None and not proc.is_alive():
                    drain()
                    state["result"] = state["result"] or ("lost", None)
                elif state["result"] is None and time.perf_counter() - state["heard"] > CHILD_SILENCE_S:
                    state["result"] = ("lost", None)  # alive but silent (hung): stopped below, its pass done here
            kind, value = state["result"]
            if kind == "error":
                raise KinectSynthError(value)
            if kind == "done":
                state["theirs"] = len(theirs)
                report()
                return a, value
            # the child died (killed, out of memory) or hung: its pass here
            if proc.is_alive():
                proc.terminate()
            return a, self._solve_take(seq, theirs, smooth, None, progress, cancel, (done + span * len(mine) / work,
                                                                                      total), label_theirs)
        finally:
            recv.close()
            if state["result"] is not None and state["result"][0] in ("done", "error"):
                proc.join(5.0)  # it has said all it will and is ending on its own
            if proc.is_alive():  # cancelled, or an error here: stop it
                proc.terminate()
            proc.join(5.0)

    def run(self, seq: SkeletonSequence, progress=None, cancel=None, smooth: bool = False, lag: int = 0) -> Motion:
        """Synthesize a whole recording.

        ``smooth=False``: the same poses as calling :meth:`step` frame by frame
        (live); ``lag`` > 0 smooths them as the live path does (:class:`LiveSmoother`).
        ``smooth=True`` (baking): the take is known in full, so the
        targets are smoothed zero-phase before the solve (short dropouts
        bridged) and the poses after it (:mod:`.smoothing`): no lag, less
        jitter and lower error than the causal filter.  The local model's
        bake first measures the performer's posture (:meth:`_measure_posture`),
        then solves the take forwards and backwards and averages the two
        (:attr:`SynthesisParams.two_sided`)."""
        p = self.params
        if smooth:
            seq = smooth_signal(seq, accel_cm=p.smooth_signal_accel_cm)
        self._posture = None
        two = smooth and p.posture_adapt > 0 and self.method == "local" and self.solve == "soft"
        both = smooth and p.two_sided and self.method == "local" and self.solve == "soft"
        T = len(seq)
        passes = 1 + two + both
        self._two_way = both  # no coverage trust in any of its passes (SynthesisParams.coverage_cm)
        try:
            if two:
                self._posture = self._measure_posture(seq, progress, cancel, passes)
            t0 = time.perf_counter()
            live = LiveSmoother(self.step, lag, p, self._limits) if lag > 0 and not smooth else None
            if both:
                fwd, bwd = self._solve_both_ways(seq, smooth, live, progress, cancel, T * two, T * passes)
                (root, rvs, fits, trust, floors), (rb, vb, fb, tb, flb) = fwd, bwd
                root, rvs = _mean_poses(root, rvs, rb, vb)
                fits, trust, floors = (fits + fb) / 2.0, (trust + tb) / 2.0, (floors + flb) / 2.0
            elif smooth and self.method == "local" and self.solve == "soft" and p.parallel:
                root, rvs, fits, trust, floors = self._solve_split(seq, smooth, progress, cancel, T * two, T * passes)
            else:
                root, rvs, fits, trust, floors = self._solve_take(seq, range(T), smooth, live, progress, cancel,
                                                                  (T * two, T * passes), "synthesized")
        finally:
            self._posture = None  # this take's offsets do not outlive it
            self._two_way = False
        if smooth:
            # a noisy signal was smoothed before the solve: what it leaves in the poses is not white,
            # and a fit of the motion's pace would take it for motion (measured on Kinect takes)
            noisy = bool(seq.meta.get("smoothed_noise_cm"))
            fit = None if noisy else (p.smooth_pose_accel_fit or None)
            exact = not noisy and seq.meta.get("noise_cm") == 0.0  # see control.control_signal_from_motion
            noise_deg = (p.smooth_pose_exact_deg if exact else p.smooth_pose_deg) * p.smooth_strength
            noise_cm = p.smooth_pose_cm * p.smooth_strength
            root, rvs = smooth_poses(root, rvs, accel_deg=p.smooth_pose_accel_deg, noise_deg=noise_deg,
                                     noise_cm=noise_cm, accel_grid_deg=fit)
            if p.smooth_refit_deg > 0 and self.method == "local":  # part of the local model's fit
                self._refit(seq, root, rvs, floors)
                if p.smooth_refit_again > 0:  # smooth what the step put back, lighter
                    a = p.smooth_refit_again
                    root, rvs = smooth_poses(root, rvs, accel_deg=p.smooth_pose_accel_deg,
                                             noise_deg=a * noise_deg, noise_cm=a * noise_cm,
                                             accel_grid_deg=fit)
            if self._limits is not None:
                # an average of poses within the limits is all but always within them
                rvs = self._limits.clamp_many(rvs)[0]
        m = Motion(self.performer, seq.fps, root, rvs, f"{self.method}:{seq.source}", seq.source,
                   {"fit_cm": fits, "prior_trust": trust, "seconds": time.perf_counter() - t0, "smoothed": smooth})
        return m


_LR_PAIRS = (("HandLeft", "HandRight"), ("FootLeft", "FootRight"), ("ShoulderLeft", "ShoulderRight"),
             ("HipLeft", "HipRight"), ("ElbowLeft", "ElbowRight"), ("KneeLeft", "KneeRight"),
             ("AnkleLeft", "AnkleRight"), ("WristLeft", "WristRight"))


# A forked child that says nothing for this long (seconds) while alive is taken for hung: it is
# stopped and its work done in the parent (its progress comes every 100 frames, a fraction of a second).
CHILD_SILENCE_S = 30.0


def _fork_context():
    """multiprocessing's fork context where a second pass can run beside this one: Linux (fork is
    cheap and safe there for numpy work; macOS and Windows have no safe fork) with two or more
    cores for this process; else None (the passes run one after the other)."""
    import os
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    if cores < 2:
        return None
    import multiprocessing

    try:
        return multiprocessing.get_context("fork")
    except ValueError:
        return None


def map_beside(fn, items, min_items: int = 8) -> list:
    """``[fn(x) for x in items]``, the second half worked out in a forked child process beside this
    one where one can run (:func:`_fork_context`), for short work without progress or cancelling
    (the calibration's frames).  ``fn`` must not depend on what the first half does to shared
    state.  A child that fails, dies or hangs (no answer :data:`CHILD_SILENCE_S` plus four times
    this half's time after this half is done) is stopped and leaves its half to this process
    (where an error is then raised as it would be without the child)."""
    items = list(items)
    ctx = _fork_context() if len(items) >= min_items else None
    if ctx is None:
        return [fn(x) for x in items]
    h = len(items) // 2
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_map_child, args=(fn, items[h:], send), daemon=True)
    proc.start()
    send.close()
    theirs = None
    try:
        t0 = time.perf_counter()
        mine = [fn(x) for x in items[:h]]
        try:  # the child's half is as long as this one: long past that, it has hung
            if recv.poll(CHILD_SILENCE_S + 4.0 * (time.perf_counter() - t0)):
                kind, value = recv.recv()
                theirs = value if kind == "done" else None
        except (EOFError, OSError):  # the child is gone
            pass
    finally:
        recv.close()
        if theirs is None and proc.is_alive():  # an error here, or the child's: no need to wait
            proc.terminate()
        proc.join(5.0)
    return mine + (theirs if theirs is not None else [fn(x) for x in items[h:]])


def _map_child(fn, items, conn):
    try:
        conn.send(("done", [fn(x) for x in items]))
    except Exception as e:  # noqa: BLE001 - the parent works the half out again and raises it there
        conn.send(("error", str(e)))
    finally:
        conn.close()


def _pass_child(synth, seq, order, smooth, conn):
    """In the forked child: a pass over the frames in ``order``, its progress and its result (or error)
    to ``conn``."""
    n = len(order)
    try:
        res = synth._solve_take(seq, order, smooth, None,
                                lambda f, msg="": conn.send(("progress", int(round(f * n)))), None, (0, n), "")
        conn.send(("done", res))
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", str(e) or type(e).__name__))
    finally:
        conn.close()


def _spd_solve(A, b):
    """A^-1 b for a symmetric positive definite A (Cholesky, LAPACK's posv: half the cost of a general
    solve at this size); a general solve where A turns out not to be positive definite."""
    _, x, info = dposv(A, b)
    return x if info == 0 else np.linalg.solve(A, b)


def _mean_poses(root_a, rv_a, root_b, rv_b, w=None):
    """Two estimates of each frame's pose, averaged: the roots' mean and each joint's mean
    rotation (its two quaternions, sign-aligned, summed and normalised).  ``w`` (T,): the second
    estimate's weight per frame (default one half)."""
    qa = rotvec_to_quat(rv_a.reshape(-1, 3))
    qb = rotvec_to_quat(rv_b.reshape(-1, 3))
    qb *= np.where((qa * qb).sum(axis=1) < 0, -1.0, 1.0)[:, None]
    if w is None:
        q = qa + qb
        root = (root_a + root_b) / 2.0
    else:
        wq = np.repeat(np.asarray(w, dtype=np.float64), rv_a.shape[1])[:, None]
        q = (1.0 - wq) * qa + wq * qb
        root = (1.0 - w)[:, None] * root_a + w[:, None] * root_b
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return root, quat_to_rotvec(q).reshape(rv_a.shape)


def _same_branch(x, ref):
    """Pose vector x with each joint's rotation vector on the branch nearest ref's (r and
    r - 2 pi r/|r| are one rotation), so differences of poses do not jump near 180 degrees."""
    out = x.copy()
    r = x[3:].reshape(-1, 3)
    q = ref[3:].reshape(-1, 3)
    ang = np.linalg.norm(r, axis=1, keepdims=True)
    alt = r - 2.0 * np.pi * r / np.maximum(ang, 1e-12)
    pick = (np.linalg.norm(alt - q, axis=1) < np.linalg.norm(r - q, axis=1)) & (ang[:, 0] > 1e-9)
    o = out[3:].reshape(-1, 3)
    o[pick] = alt[pick]
    return out


def _lateral_heading(world, conf, joints):
    """Heading whose left (+X at rest) best matches the tracked left-minus-right joint pairs."""
    v = np.zeros(2)
    for a, b in _LR_PAIRS:
        if a in joints and b in joints:
            i, j = joints.index(a), joints.index(b)
            if conf[i] > 0 and conf[j] > 0:
                d = world[i, :2] - world[j, :2]
                nrm = np.linalg.norm(d)
                if nrm > 0.05:
                    v += d / nrm
    if np.linalg.norm(v) < 0.5:
        return None
    return float(np.arctan2(v[1], v[0]))


def _rigid2d(F, target, conf):
    """Yaw and ground translation that best map features F onto targets (weighted, 2-D Procrustes)."""
    w = conf / max(conf.sum(), 1e-12)
    a = F[:, :2]
    b = target[:, :2]
    ca = (w[:, None] * a).sum(0)
    cb = (w[:, None] * b).sum(0)
    a0, b0 = a - ca, b - cb
    # rotation taking a to b
    sxx = (w * (a0[:, 0] * b0[:, 0] + a0[:, 1] * b0[:, 1])).sum()
    sxy = (w * (a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0])).sum()
    if (conf > 0).sum() < 2 or (abs(sxx) + abs(sxy)) < 1e-9:
        yaw = 0.0
    else:
        yaw = float(np.arctan2(sxy, sxx))
    c, s = np.cos(yaw), np.sin(yaw)
    Ra = np.array([[c, -s], [s, c]])
    t = cb - Ra @ ca
    # features are in the frame rotated by yaw: targets in the new frame are R(-yaw)(b - t)
    # so the new origin (in the old frame) is t, and the new heading is old + yaw.
    return yaw, t


class CalibratingSynthesizer:
    """For live use: the first ``frames`` frames (those with a joint tracked: a sensor's
    frames before it finds the performer do not count) are synthesized with the database's
    reference proportions and kept; then the performer is calibrated from them
    (proportions and, with ``markers``, virtual markers), the synthesizer switches to
    the calibrated skeleton and carries on.  With ``floor``, every frame is raised onto
    the database's floor (a sensor has the camera at z = 0: :func:`.control.floor_offset`),
    estimated from the frames so far and frozen at calibration.  Runs in the caller's
    thread (the live worker), so the calibration pause never reaches Blender's UI."""

    def __init__(self, synth: Synthesizer, frames: int = 90, markers: bool = True, floor: bool = True):
        self.synth = synth
        self.frames = int(frames)
        self.markers = markers
        self.floor = floor
        self.buffer = []
        self.calibrated = False
        self.performer = None
        self.floor_offset = 0.0

    def step(self, frame: SkeletonFrame) -> Pose:
        # a frame with no joint tracked (a sensor that has not found the performer yet) teaches nothing: the
        # calibration and the floor wait for ``frames`` frames that show them
        if not self.calibrated and np.any(np.asarray(frame.confidence) > 0):
            self.buffer.append(SkeletonFrame(frame.timestamp, np.array(frame.positions, dtype=np.float64),
                                             np.array(frame.confidence, dtype=np.float64), frame.frame_index,
                                             frame.user_id, tuple(frame.joint_names)))
            n = len(self.buffer)
            if self.floor and (n <= 10 or n % 10 == 0 or n >= self.frames):
                from .control import floor_offset

                self.floor_offset = floor_offset(SkeletonSequence.from_frames(self.buffer), self.synth.db)
            if n >= self.frames:
                self._calibrate()
        if self.floor_offset:
            frame = SkeletonFrame(frame.timestamp, np.asarray(frame.positions, dtype=np.float64)
                                  + np.array([0.0, 0.0, self.floor_offset]), frame.confidence, frame.frame_index,
                                  frame.user_id, tuple(frame.joint_names))
        return self.synth.step(frame)

    def _calibrate(self):
        self.calibrated = True
        if "HipCenter" in self.synth.joints:  # nothing to calibrate without a pelvis
            from .control import calibrate_performer

            seq = SkeletonSequence.from_frames(self.buffer, source="live calibration")
            seq.positions = seq.positions + np.array([0.0, 0.0, self.floor_offset])
            self.performer = calibrate_performer(seq, self.synth.db, self.synth.joints, frames=40,
                                                 schedule=("nn", "local"), ridge=0.2,
                                                 marker_rounds=1 if self.markers else 0)
            self.synth.set_performer(self.performer)
            self.synth.reset()
        self.buffer = []


class LiveSmoother:
    """Live poses smoothed with a fixed lag: each pose comes out ``lag`` frames late
    (``lag`` / fps seconds of latency), as the exact smoothed estimate given every frame
    so far (:class:`.smoothing.FixedLagPoseSmoother`, the bake's pose model).

    ``step`` returns None while the first ``lag`` frames are held; ``flush`` returns
    the held frames at the end of a take.  ``lag=0`` smooths causally."""

    def __init__(self, step, lag: int = 2, params: SynthesisParams | None = None, limits=None):
        p = params or SynthesisParams()
        self._step = step
        self.lag = int(lag)
        self.limits = limits  # JointLimits: what reaches the rig stays within them after smoothing too
        self._settings = dict(accel_deg=p.smooth_pose_accel_deg, noise_deg=p.smooth_pose_deg,
                              noise_cm=p.smooth_pose_cm)
        self.reset()

    def step(self, frame: SkeletonFrame) -> Pose | None:
        pose = self._step(frame)
        out = self._sm.push(pose.root_pos, pose.rotvecs, pose)
        return None if out is None else self._out(*out)

    def flush(self) -> list:
        return [self._out(*o) for o in self._sm.flush()]

    def reset(self) -> None:
        self._sm = FixedLagPoseSmoother(N_JOINTS, self.lag, **self._settings)


    def _out(self, root, rotvecs, pose: Pose) -> Pose:
        if self.limits is not None:
            rotvecs = self.limits.clamp(rotvecs)[0]
        return replace(pose, root_pos=root, rotvecs=rotvecs)
