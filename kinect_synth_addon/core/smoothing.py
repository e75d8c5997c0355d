"""Zero-phase (offline) smoothing for baking: a take is known in full, so
noise can be removed without the lag a causal filter has.

Both passes are the same Rauch-Tung-Striebel smoother of a constant-velocity
model, vectorised over channels, with the measurement noise estimated from
the data itself (the third difference of a smooth trajectory is tiny, that of
white noise of std ``s`` has std ``s * sqrt(20)``), so a clean signal passes
almost untouched and a noisy one is smoothed as much as its noise calls for.

- :func:`smooth_signal` smooths the sensor joints before the solve and
  bridges short dropouts (the bridged joints get a low confidence);
- :func:`smooth_poses` smooths the synthesized poses (unit quaternions per
  joint, sign-aligned, and the root position) after it: it removes what the
  per-frame solve adds (the local model's neighbour set changes from frame to
  frame).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .rotations import continuous_quats, quat_to_rotvec, rotvec_to_quat
from .signal import SkeletonSequence

_MAD = 0.6745
_D3 = np.sqrt(20.0)


def noise_level(z: np.ndarray, ok: np.ndarray | None = None, axis_pool: bool = True) -> np.ndarray:
    """Robust std of the white noise on each channel of ``z`` (T, C); NaN/``~ok`` samples ignored.

    Pooled over all channels when ``axis_pool`` (one figure), else per channel."""
    z = np.asarray(z, dtype=np.float64)
    if ok is not None:
        z = np.where(ok, z, np.nan)
    if len(z) < 4:
        return np.zeros(() if axis_pool else z.shape[1])
    d3 = np.abs(z[3:] - 3 * z[2:-1] + 3 * z[1:-2] - z[:-3])
    if axis_pool:
        d = d3[np.isfinite(d3)]
        return np.asarray(np.median(d) / _MAD / _D3 if d.size else 0.0)
    with np.errstate(all="ignore"):
        out = np.nanmedian(d3, axis=0) / _MAD / _D3
    return np.nan_to_num(out)


class _CV:
    """Kalman filter of a constant-velocity model on C independent channels.

    State (x, v) per channel, covariance [[a, b], [b, c]]; one step is
    ``predict()`` then ``update(z, ok)``.  ``snapshot()`` gives what the RTS
    backward pass needs."""

    BIG = 1e8

    def __init__(self, C: int, noise, accel: float):
        self.R = np.maximum(np.broadcast_to(np.asarray(noise, dtype=np.float64) ** 2, (C,)).copy(), 1e-12)
        q = np.broadcast_to(np.asarray(accel, dtype=np.float64) ** 2, (C,)).copy()
        self.q = (0.25 * q, 0.5 * q, q)
        self.x = np.zeros(C)
        self.v = np.zeros(C)
        self.a = np.full(C, self.BIG)
        self.b = np.zeros(C)
        self.c = np.full(C, self.BIG)
        self.seen = np.zeros(C, dtype=bool)
        self.loglik = np.zeros(C)  # of the innovations so far (what :func:`fit_accel` maximises)

    def predict(self):
        q00, q01, q11 = self.q
        a, b, c = self.a, self.b, self.c
        self.x = self.x + self.v
        self.a, self.b, self.c = a + 2 * b + c + q00, b + c + q01, c + q11
        return self.snapshot()

    def update(self, z, ok):
        first = ok & ~self.seen
        if first.any():  # first sight of a channel: start it there
            self.x = np.where(first, z, self.x)
            self.v = np.where(first, 0.0, self.v)
            self.a = np.where(first, self.R, self.a)
            self.b = np.where(first, 0.0, self.b)
            self.c = np.where(first, self.BIG, self.c)
            self.seen |= first
        upd = ok & ~first
        if upd.all():  # every channel measured (the usual case): the same step without the masks
            a, b, c = self.a, self.b, self.c
            s = a + self.R
            k0, k1 = a / s, b / s
            r = z - self.x
            self.loglik -= 0.5 * (np.log(s) + r * r / s)
            self.x = self.x + k0 * r
            self.v = self.v + k1 * r
            self.a, self.b, self.c = (1 - k0) * a, (1 - k0) * b, c - k1 * b
        elif upd.any():
            a, b, c = self.a, self.b, self.c
            s = a + self.R
            k0, k1 = a / s, b / s
            r = np.where(upd, z - self.x, 0.0)
            self.loglik -= np.where(upd, 0.5 * (np.log(s) + r * r / s), 0.0)
            self.x = np.where(upd, self.x + k0 * r, self.x)
            self.v = np.where(upd, self.v + k1 * r, self.v)
            self.a = np.where(upd, (1 - k0) * a, a)
            self.b = np.where(upd, (1 - k0) * b, b)
            self.c = np.where(upd, c - k1 * b, c)
        return self.snapshot()

    def snapshot(self):
        return self.x, self.v, self.a, self.b, self.c


def _rts_back(filt, pred, smoothed_next):
    """One RTS step: filtered state at t, predicted state at t+1, smoothed state at t+1 -> smoothed at t."""
    x, v, a, b, c = filt
    xp, vp, pa, pb, pc = pred
    sx, sv, sa, sb, sc = smoothed_next
    G00, G01, G10, G11 = _rts_gains(a, b, c, pa, pb, pc)
    dx, dv = sx - xp, sv - vp
    da, db, dc = sa - pa, sb - pb, sc - pc
    na = a + G00 * (G00 * da + G01 * db) + G01 * (G00 * db + G01 * dc)
    nb = b + G00 * (G10 * da + G11 * db) + G01 * (G10 * db + G11 * dc)
    nc = c + G10 * (G10 * da + G11 * db) + G11 * (G10 * db + G11 * dc)
    return x + G00 * dx + G01 * dv, v + G10 * dx + G11 * dv, na, nb, nc


def _forward(z: np.ndarray, ok: np.ndarray, noise, accel, states: bool = True):
    """The Kalman filter of :class:`_CV` over ``z`` (T, C): (filtered states (T, 5, C), predicted
    states (T, 5, C), row 0 unused; each state is x, v and the covariance a, b, c) and the
    innovations' log-likelihood per channel.  Without ``states``, only the log-likelihood is kept
    (the states are None): a filter run to compare figures needs no (T, 5, C) arrays."""
    T, C = z.shape
    kf = _CV(C, noise, accel)
    if not states:
        for t in range(T):
            if t > 0:
                kf.predict()
            kf.update(z[t], ok[t])
        return None, None, kf.loglik
    filt = np.empty((T, 5, C))
    pred = np.empty((T, 5, C))
    for t in range(T):
        if t > 0:
            pred[t] = kf.predict()
        filt[t] = kf.update(z[t], ok[t])
    return filt, pred, kf.loglik


_GAIN_BLOCK = 1024  # frames whose RTS gains :func:`_backward` works out together


def _backward(filt: np.ndarray, pred: np.ndarray, variance: bool = True):
    """The RTS pass back over :func:`_forward`'s states: (smoothed values (T, C), their variance,
    or None without ``variance``: then the gains, which the states' covariances alone fix, are
    worked out for every frame at once and only the means are run back)."""
    T, _, C = filt.shape
    out = np.empty((T, C))
    if variance:
        var = np.empty((T, C))
        sm = tuple(filt[-1])
        out[-1], var[-1] = sm[0], sm[2]
        for t in range(T - 2, -1, -1):
            sm = _rts_back(filt[t], pred[t + 1], sm)
            out[t], var[t] = sm[0], sm[2]
        return out, var
    x, v = filt[:, 0], filt[:, 1]
    xp, vp = pred[:, 0], pred[:, 1]
    sx, sv = x[-1], v[-1]
    out[-1] = sx
    for hi in range(T - 1, 0, -_GAIN_BLOCK):  # frames lo..hi-1's gains at once: a long take's memory stays flat
        lo = max(hi - _GAIN_BLOCK, 0)
        G00, G01, G10, G11 = _rts_gains(*filt[lo:hi, 2:].transpose(1, 0, 2), *pred[lo + 1:hi + 1, 2:].transpose(1, 0, 2))
        for t in range(hi - 1, lo - 1, -1):
            i = t - lo
            dx, dv = sx - xp[t + 1], sv - vp[t + 1]
            sx, sv = x[t] + G00[i] * dx + G01[i] * dv, v[t] + G10[i] * dx + G11[i] * dv
            out[t] = sx
    return out, None


def _rts_gains(a, b, c, pa, pb, pc):
    """The RTS smoother's gain P_t F^T P_{t+1|t}^-1 (its four entries) from the filtered covariance
    at t (a, b, c) and the predicted one at t+1 (pa, pb, pc), elementwise."""
    det = np.maximum(pa * pc - pb * pb, 1e-30)
    ia, ib, ic = pc / det, -pb / det, pa / det  # inverse of the predicted covariance
    m00, m01, m10, m11 = a + b, b, b + c, c  # P_t F^T
    return m00 * ia + m01 * ib, m00 * ib + m01 * ic, m10 * ia + m11 * ib, m10 * ib + m11 * ic


def _likeliest(loglik: np.ndarray, G: int, C: int, pool: int) -> np.ndarray:
    """Per channel, the index (0..G-1) of the grid figure whose filter's innovations were likeliest,
    pooled over consecutive groups of ``pool`` channels (loglik: G blocks of C)."""
    return np.repeat(np.argmax(loglik.reshape(G, C // pool, pool).sum(axis=2), axis=0), pool)


def fit_accel(z: np.ndarray, noise, grid, pool: int = 1) -> np.ndarray:
    """Per channel of ``z`` (T, C), the process noise (std of the change of velocity per
    frame) among ``grid`` under which the data is most likely, given the measurement noise
    ``noise`` (scalar or per channel): how fast the motion really changes, so a run is not
    smoothed like a walk.  Channels are pooled in consecutive groups of ``pool``."""
    z = np.asarray(z, dtype=np.float64)
    T, C = z.shape
    grid = np.asarray(grid, dtype=np.float64)
    G = len(grid)
    _, _, ll = _forward(np.tile(z, (1, G)), np.ones((T, C * G), dtype=bool),
                        np.tile(np.broadcast_to(noise, (C,)), G), np.repeat(grid, C), states=False)
    return grid[_likeliest(ll, G, C, pool)]


def rts_smooth(z: np.ndarray, ok: np.ndarray, noise, accel, std: bool = True):
    """RTS smoother of a constant-velocity model on each channel of ``z`` (T, C).

    ``ok`` (T, C) marks measured samples (others are predicted through);
    ``noise``: measurement std (scalar or per channel); ``accel``: std of the
    change of velocity per frame (scalar or per channel).  Returns (smoothed values, their std, or
    None without ``std``)."""
    z = np.asarray(z, dtype=np.float64)
    ok = np.asarray(ok, dtype=bool) & np.isfinite(z)
    filt, pred, _ = _forward(np.nan_to_num(z), ok, noise, accel)
    out, var = _backward(filt, pred, variance=std)
    return out, (np.sqrt(np.maximum(var, 0.0)) if std else None)


class FixedLagPoseSmoother:
    """Live smoothing of synthesized poses with a fixed lag of ``lag`` frames.

    The forward filter runs once per frame; the exact smoothed estimate of
    the frame ``lag`` frames back (given everything seen so far) is the RTS
    pass over just those frames, so each frame costs O(lag).  Same model and
    settings as :func:`smooth_poses`; ``lag=0`` is the causal filter."""

    def __init__(self, n_joints: int = 29, lag: int = 2, accel_deg: float = 0.6, accel_cm: float = 0.5,
                 noise_deg: float = 2.0, noise_cm: float = 0.7):
        self.lag = int(lag)
        self.J = n_joints
        nq = n_joints * 4  # channels: the joints' quaternion components, then the root position
        noise = np.r_[np.full(nq, np.radians(noise_deg) / 2.0), np.full(3, noise_cm / 100.0)]
        accel = np.r_[np.full(nq, np.radians(accel_deg) / 2.0), np.full(3, accel_cm / 100.0)]
        self.kf = _CV(nq + 3, noise, accel)
        self.ok = np.ones(nq + 3, dtype=bool)
        self.hist = []  # (frame payload, filtered state, predicted state) of the last lag + 1 frames
        self.q_last = None

    def push(self, root, rotvecs, payload=None):
        """Add a frame; returns (root, rotvecs, payload) of the frame ``lag`` back, or None at the start."""
        q = rotvec_to_quat(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3))
        if self.q_last is not None:
            q = q * np.where(np.einsum("ij,ij->i", q, self.q_last) < 0, -1.0, 1.0)[:, None]
        self.q_last = q
        pred = self.kf.predict() if self.hist else None
        filt = self.kf.update(np.r_[q.reshape(-1), np.asarray(root, dtype=np.float64)], self.ok)
        self.hist = (self.hist + [(payload, filt, pred)])[-(self.lag + 1):]
        if len(self.hist) < self.lag + 1:
            return None
        return self._estimate(0)

    def flush(self):
        """The frames still held back (at the end of a take), oldest first."""
        first = 0 if len(self.hist) <= self.lag else 1  # hist[0] was already given out once it was full
        out = [self._estimate(i) for i in range(first, len(self.hist))]
        self.hist = []
        return out

    def _estimate(self, i):
        sm = self.hist[-1][1]
        for j in range(len(self.hist) - 2, i - 1, -1):
            sm = _rts_back(self.hist[j][1], self.hist[j + 1][2], sm)
        x = sm[0]
        q = x[:self.J * 4].reshape(self.J, 4)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        return x[self.J * 4:].copy(), quat_to_rotvec(q), self.hist[i][0]


def smooth_signal(seq: SkeletonSequence, accel_cm: float = 0.5, bypass_cm: float = 0.3, max_gap: int = 15,
                  gap_confidence: float = 0.3) -> SkeletonSequence:
    """Zero-phase smoothing of a whole recording's joints (see module doc).

    Joints missing for at most ``max_gap`` frames between two sightings are
    bridged with ``gap_confidence``; a clean signal (estimated noise below
    ``bypass_cm``) is returned unchanged."""
    P = np.asarray(seq.positions, dtype=np.float64)
    conf = np.asarray(seq.confidence, dtype=np.float64)
    T, J, _ = P.shape
    ok = (conf > 0) & np.all(np.isfinite(P), axis=2)
    z = P.reshape(T, J * 3)
    okc = np.repeat(ok, 3, axis=1)
    s = float(noise_level(z, okc))
    if s <= bypass_cm / 100.0 or T < 4:
        return seq
    sm, _ = rts_smooth(z, okc, s, accel_cm / 100.0, std=False)
    sm = sm.reshape(T, J, 3)
    bridge = _short_gaps(ok, max_gap)
    out_pos = np.where(ok[..., None], sm, P)
    out_pos = np.where(bridge[..., None], sm, out_pos)
    out_conf = np.where(bridge, gap_confidence, conf)
    return replace(seq, positions=out_pos, confidence=out_conf, meta=dict(seq.meta, smoothed_noise_cm=s * 100.0))


def _short_gaps(ok: np.ndarray, max_gap: int) -> np.ndarray:
    """(T, J) True where a joint is missing for at most ``max_gap`` frames between two sightings."""
    T, J = ok.shape
    out = np.zeros_like(ok)
    for j in range(J):
        idx = np.flatnonzero(ok[:, j])
        if len(idx) < 2:
            continue
        gaps = np.diff(idx) - 1
        for s, g in zip(idx[:-1], gaps):
            if 0 < g <= max_gap:
                out[s + 1:s + 1 + g, j] = True
    return out


def smooth_poses(root: np.ndarray, rotvecs: np.ndarray, accel_deg: float = 0.6, accel_cm: float = 0.5,
                 bypass_deg: float = 0.05, noise_deg: float | None = None,
                 noise_cm: float | None = None, accel_grid_deg=None) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase smoothing of synthesized poses: root (T, 3) metres, rotvecs (T, J, 3).

    Rotations are smoothed as sign-aligned unit quaternions (re-normalised),
    with the noise estimated per joint (or ``noise_deg``), and the process noise ``accel_deg``
    or, with ``accel_grid_deg``, per joint the likeliest of those figures (:func:`fit_accel`);
    returns (root, rotvecs)."""
    root = np.asarray(root, dtype=np.float64)
    rv = np.asarray(rotvecs, dtype=np.float64)
    T, J, _ = rv.shape
    if T < 4:
        return root.copy(), rv.copy()
    q = continuous_quats(rotvec_to_quat(rv.reshape(-1, 3)).reshape(T, J, 4), axis=0)
    z = q.reshape(T, J * 4)
    okz = np.ones_like(z, dtype=bool)
    # noise per joint (pooled over its 4 components), in radians ~ 2x quaternion units
    s = noise_level(z, okz, axis_pool=False).reshape(J, 4).mean(axis=1)
    s = np.where(s * 2 < np.radians(bypass_deg), 0.0, s)
    if noise_deg is not None:
        s = np.full(J, np.radians(noise_deg) / 2.0)
    sr = float(noise_level(root, np.ones_like(root, dtype=bool))) if noise_cm is None else noise_cm / 100.0
    # per joint, the likeliest figure of the grid (as fit_accel does: a filter pass under each, keeping
    # only the likelihoods), then the filter pass of the figures picked and the root, and the RTS pass
    # back.  Each channel's filter is its own, so this is the grid's pass cut to the channels kept; the
    # two passes keep the states of 4J + 3 channels, not of G x 4J + 3 (a long take's memory)
    C = 4 * J
    grid = np.radians(np.asarray(accel_grid_deg if accel_grid_deg is not None else [accel_deg], dtype=np.float64)) / 2
    G = len(grid)
    qnoise = np.repeat(np.maximum(s, 1e-9), 4)
    if G > 1:
        _, _, ll = _forward(np.tile(z, (1, G)), np.ones((T, G * C), dtype=bool), np.tile(qnoise, G),
                            np.repeat(grid, C), states=False)
        qaccel = grid[_likeliest(ll, G, C, 4)]
    else:
        qaccel = np.full(C, grid[0])
    zz = np.concatenate([z, root], axis=1)
    noise = np.concatenate([qnoise, np.full(3, max(sr, 1e-9))])
    accel = np.concatenate([qaccel, np.full(3, accel_cm / 100.0)])
    filt, pred, _ = _forward(zz, np.ones(zz.shape, dtype=bool), noise, accel)
    out, _ = _backward(filt, pred, variance=False)
    sm = out[:, :C].reshape(T, J, 4)
    keep = s == 0.0
    sm[:, keep] = q[:, keep]
    sm /= np.linalg.norm(sm, axis=2, keepdims=True)
    out_rv = quat_to_rotvec(sm.reshape(-1, 4)).reshape(T, J, 3)
    out_root = out[:, C:]
    return out_root, out_rv
