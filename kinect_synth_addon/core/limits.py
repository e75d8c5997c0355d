"""Joint limits learnt from the database.

The soft solve may bend a joint along a DOF the database never uses (a knee
or foot twisted about its own axis, an elbow past straight) to reach a sensor
joint that does not sit where a mocap marker would.  Limits are the range of
each joint's canonical Euler angles (in its CMU bone axes, as the AMC dofs)
over the database, widened by a margin; a synthesized rotation outside them
is clamped back, per angle.  A DOF whose range wraps around (spans nearly
360 degrees) is left free.
"""

from __future__ import annotations

import numpy as np

from .metrics import canonical_euler, equivalent_euler, to_bone
from .rotations import euler_to_matrix, matrix_to_rotvec


class JointLimits:
    def __init__(self, rotvecs: np.ndarray, margin_deg: float = 5.0, sample: int = 60000):
        X = np.asarray(rotvecs, dtype=np.float64).reshape(-1, 29, 3)
        if len(X) > sample:
            X = X[np.random.default_rng(0).choice(len(X), sample, replace=False)]
        E = canonical_euler(X)
        self.lo = E.min(axis=0) - margin_deg
        self.hi = E.max(axis=0) + margin_deg
        free = (self.hi - self.lo) > 300.0
        self.lo[free] = -np.inf
        self.hi[free] = np.inf
        self.lo[0] = -np.inf  # the root's orientation is the performer's
        self.hi[0] = np.inf

    def excess(self, E: np.ndarray) -> np.ndarray:
        """Degrees beyond the limits, per angle (..., 29, 3)."""
        return np.maximum(E - self.hi, self.lo - E).clip(min=0.0)

    def violations(self, rotvecs: np.ndarray, tolerance_deg: float = 1e-6) -> np.ndarray:
        """(T, 29) joints outside the limits (neither equivalent Euler triple within them)."""
        e1 = canonical_euler(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 29, 3))
        x1 = self.excess(e1).max(axis=-1)
        x2 = self.excess(equivalent_euler(e1)).max(axis=-1)
        return np.minimum(x1, x2) > tolerance_deg

    def clamp(self, rv: np.ndarray):
        """(29, 3) rotvecs -> (clamped rotvecs, mask of joints changed)."""
        out, bad = self.clamp_many(rv[None])
        return out[0], bad[0]

    def clamp_many(self, rv: np.ndarray):
        """(T, 29, 3) rotvecs -> (clamped rotvecs, (T, 29) mask of joints changed): :meth:`clamp` on
        every frame at once."""
        e1 = canonical_euler(rv)
        e2 = equivalent_euler(e1)
        x1 = self.excess(e1).sum(axis=-1)
        x2 = self.excess(e2).sum(axis=-1)
        bad = (x1 > 0) & (x2 > 0)
        if not bad.any():
            return rv, bad
        _, j = np.nonzero(bad)
        e = np.where((x2 < x1)[..., None], e2, e1)[bad]
        e = np.clip(e, self.lo[j] + 1e-9, self.hi[j] - 1e-9)  # just inside: exact again after the round trip
        M = euler_to_matrix(e[:, ::-1], "ZYX")  # M = Rz Ry Rx from (rx, ry, rz)
        T = to_bone()[j]
        L = np.swapaxes(T, 1, 2) @ M @ T
        out = rv.copy()
        out[bad] = matrix_to_rotvec(L)
        return out, bad
