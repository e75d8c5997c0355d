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


def rts_smooth(z: np.ndarray, ok: np.ndarray, noise, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """RTS smoother of a constant-velocity model on each channel of ``z`` (T, C).

    ``ok`` (T, C) marks measured samples (others are predicted through);
    ``noise``: measurement std (scalar or per channel); ``accel``: std of the
    change of velocity per frame.  Returns (smoothed values, their std)."""
    z = np.asarray(z, dtype=np.float64)
    T, C = z.shape
    ok = np.asarray(ok, dtype=bool) & np.isfinite(z)
    R = np.broadcast_to(np.asarray(noise, dtype=np.float64) ** 2, (C,)).copy()
    R = np.maximum(R, 1e-12)
    q = accel * accel
    q00, q01, q11 = 0.25 * q, 0.5 * q, q
    big = 1e8
    # forward filter: state (x, v), covariance (a, b, c) = [[a, b], [b, c]]
    xs = np.zeros((T, C)); vs = np.zeros((T, C))
    As = np.zeros((T, C)); Bs = np.zeros((T, C)); Cs = np.zeros((T, C))
    xp_s = np.zeros((T, C)); vp_s = np.zeros((T, C))
    Ap = np.zeros((T, C)); Bp = np.zeros((T, C)); Cp = np.zeros((T, C))
    x = np.where(ok[0], z[0], 0.0)
    v = np.zeros(C)
    a = np.where(ok[0], R, big)
    b = np.zeros(C)
    c = np.full(C, big)
    seen = ok[0].copy()
    for t in range(T):
        if t > 0:
            # predict
            x, v = x + v, v
            a, b, c = a + 2 * b + c + q00, b + c + q01, c + q11
            xp_s[t], vp_s[t], Ap[t], Bp[t], Cp[t] = x, v, a, b, c
            m = ok[t]
            first = m & ~seen
            if first.any():  # first sight of a channel: start it there
                x = np.where(first, z[t], x)
                v = np.where(first, 0.0, v)
                a = np.where(first, R, a)
                b = np.where(first, 0.0, b)
                c = np.where(first, big, c)
                seen |= first
            upd = m & ~first
            if upd.any():
                s = a + R
                k0, k1 = a / s, b / s
                r = np.where(upd, z[t] - x, 0.0)
                x = np.where(upd, x + k0 * r, x)
                v = np.where(upd, v + k1 * r, v)
                na, nb, nc = (1 - k0) * a, (1 - k0) * b, c - k1 * b
                a, b, c = np.where(upd, na, a), np.where(upd, nb, b), np.where(upd, nc, c)
        else:
            xp_s[0], vp_s[0], Ap[0], Bp[0], Cp[0] = x, v, a, b, c
        xs[t], vs[t], As[t], Bs[t], Cs[t] = x, v, a, b, c
    # backward pass (RTS)
    out = xs.copy()
    var = As.copy()
    sx, sv, sa, sb, sc = xs[-1], vs[-1], As[-1], Bs[-1], Cs[-1]
    for t in range(T - 2, -1, -1):
        a, b, c = As[t], Bs[t], Cs[t]
        # P_t F^T = [[a + b, b], [b + c, c]]
        pa, pb, pc = Ap[t + 1], Bp[t + 1], Cp[t + 1]
        det = np.maximum(pa * pc - pb * pb, 1e-30)
        ia, ib, ic = pc / det, -pb / det, pa / det  # inverse of the predicted covariance
        m00, m01 = a + b, b
        m10, m11 = b + c, c
        G00, G01 = m00 * ia + m01 * ib, m00 * ib + m01 * ic
        G10, G11 = m10 * ia + m11 * ib, m10 * ib + m11 * ic
        dx, dv = sx - xp_s[t + 1], sv - vp_s[t + 1]
        nx = xs[t] + G00 * dx + G01 * dv
        nv = vs[t] + G10 * dx + G11 * dv
        da, db, dc = sa - pa, sb - pb, sc - pc
        # P_s = P + G (Ps' - Pp) G^T
        na = a + G00 * (G00 * da + G01 * db) + G01 * (G00 * db + G01 * dc)
        nb = b + G00 * (G10 * da + G11 * db) + G01 * (G10 * db + G11 * dc)
        nc = c + G10 * (G10 * da + G11 * db) + G11 * (G10 * db + G11 * dc)
        sx, sv, sa, sb, sc = nx, nv, na, nb, nc
        out[t], var[t] = nx, na
    return out, np.sqrt(np.maximum(var, 0.0))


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
    sm, _ = rts_smooth(z, okc, s, accel_cm / 100.0)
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
                 noise_cm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase smoothing of synthesized poses: root (T, 3) metres, rotvecs (T, J, 3).

    Rotations are smoothed as sign-aligned unit quaternions (re-normalised),
    with the noise estimated per joint; returns (root, rotvecs)."""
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
    accel_q = np.radians(accel_deg) / 2.0
    sm, _ = rts_smooth(z, okz, np.repeat(np.maximum(s, 1e-9), 4), accel_q)
    sm = sm.reshape(T, J, 4)
    keep = s == 0.0
    sm[:, keep] = q[:, keep]
    sm /= np.linalg.norm(sm, axis=2, keepdims=True)
    out_rv = quat_to_rotvec(sm.reshape(-1, 4)).reshape(T, J, 3)
    sr = float(noise_level(root, np.ones_like(root, dtype=bool))) if noise_cm is None else noise_cm / 100.0
    out_root, _ = rts_smooth(root, np.ones_like(root, dtype=bool), max(sr, 1e-9), accel_cm / 100.0)
    return out_root, out_rv
