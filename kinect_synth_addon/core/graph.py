"""The neighbour graph over database poses (method step 3).

Node = database frame; an edge i-j when the L1 distance of their poses is
below ``eps``, plus the next frames of the same clip (motion goes on).  At
run time the candidates for a frame are the graph neighbourhood of the
frames that matched the last two synthesized frames, so search cost does not
grow with the database.

Built without O(n^2) memory: candidate pairs come from k nearest neighbours
in a PCA projection of the poses (a cKDTree), then the exact L1 distance on
the full 87-D poses keeps those under ``eps``; each node keeps at most
``max_degree`` neighbours.  Stored as CSR arrays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .deps import from_scipy

(cKDTree,) = from_scipy("scipy.spatial", "cKDTree")  # a scipy that does not load: see core.deps


@dataclass
class NeighbourGraph:
    indptr: np.ndarray  # (N + 1,) int64
    indices: np.ndarray  # (E,) int32
    eps: float
    meta: dict

    def __len__(self):
        return len(self.indptr) - 1

    def neighbours(self, i: int) -> np.ndarray:
        return self.indices[self.indptr[i]:self.indptr[i + 1]]

    def neighbourhood(self, nodes) -> np.ndarray:
        """Union of the nodes and their neighbours."""
        nodes = np.asarray(nodes, dtype=np.int64)
        parts = [nodes] + [self.indices[self.indptr[i]:self.indptr[i + 1]] for i in nodes]
        return np.unique(np.concatenate(parts))

    def mean_degree(self) -> float:
        return float(len(self.indices) / max(len(self), 1))

    @classmethod
    def build(cls, poses: np.ndarray, clip_stops: np.ndarray, eps: float = 2.0, max_degree: int = 24,
              candidates: int = 48, pca_dims: int = 16, temporal: int = 3, progress=None, workers: int = 1):
        """``poses`` (N, 87) float; ``eps`` in radians summed over the 87 DOF."""
        t0 = time.perf_counter()
        X = np.asarray(poses, dtype=np.float32).reshape(len(poses), -1)
        N = len(X)
        # PCA projection for candidate pairs
        rng = np.random.default_rng(0)
        sample = X[rng.choice(N, size=min(N, 20000), replace=False)]
        mean = sample.mean(axis=0)
        _, _, Vt = np.linalg.svd(sample - mean, full_matrices=False)
        B = Vt[:pca_dims].T.astype(np.float32)
        Y = (X - mean) @ B
        tree = cKDTree(Y)
        k = min(candidates + 1, N)
        rows = np.full((N, max_degree + temporal), -1, dtype=np.int64)
        chunk = 20000
        for a in range(0, N, chunk):
            b = min(a + chunk, N)
            _, idx = tree.query(Y[a:b], k=k, workers=workers)
            idx = np.asarray(idx, dtype=np.int64).reshape(b - a, k)
            d = np.abs(X[idx] - X[a:b, None, :]).sum(axis=2)  # exact L1 on full poses
            d[idx == np.arange(a, b)[:, None]] = np.inf
            d[d >= eps] = np.inf
            order = np.argsort(d, axis=1)[:, :max_degree]
            dd = np.take_along_axis(d, order, axis=1)
            ii = np.take_along_axis(idx, order, axis=1)
            ii[~np.isfinite(dd)] = -1
            rows[a:b, :ii.shape[1]] = ii
            if progress:
                progress(b / N, f"neighbour graph {b}/{N}")
        # temporal successors within each clip: motion goes on
        clip_of = np.searchsorted(clip_stops, np.arange(N), side="right")
        stops = np.asarray(clip_stops)[clip_of]
        succ = np.arange(N)[:, None] + np.arange(1, temporal + 1)[None]
        rows[:, max_degree:] = np.where(succ < stops[:, None], succ, -1)
        # CSR without duplicates, vectorised
        rows.sort(axis=1)
        keep = rows >= 0
        keep[:, 1:] &= rows[:, 1:] != rows[:, :-1]
        indptr = np.zeros(N + 1, dtype=np.int64)
        np.cumsum(keep.sum(axis=1), out=indptr[1:])
        indices = rows[keep].astype(np.int32)
        meta = {"build_seconds": time.perf_counter() - t0, "eps": eps, "max_degree": max_degree,
                "bytes": int(indptr.nbytes + indices.nbytes)}
        return cls(indptr, indices, eps, meta)

    def save(self, path):
        np.savez(path, indptr=self.indptr, indices=self.indices, eps=self.eps)

    @classmethod
    def load(cls, path):
        with np.load(path) as z:
            return cls(z["indptr"], z["indices"], float(z["eps"]), {})
