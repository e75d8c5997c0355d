"""Keep BLAS to one thread for the engine's many small solves.

The solve works on 90x90 systems every frame; a multi-threaded OpenBLAS
spends far longer waking its threads than computing (measured here: 1.2 ms
per 90x90 solve with the default threads on a busy 2-core machine, 0.06 ms
with one).  Scripts set ``OPENBLAS_NUM_THREADS=1`` before numpy loads; inside
Blender numpy is already loaded, so :func:`limit_blas_threads` asks the
loaded OpenBLAS directly (best effort: a no-op where it cannot find it).
"""

from __future__ import annotations

import ctypes
import glob
import os

_SYMBOLS = ("openblas_set_num_threads", "scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_")


def _candidate_libs():
    """The OpenBLAS files beside numpy and beside scipy: in Blender they are in different site-packages
    (Blender's numpy, the extension's scipy wheel), and scipy's LAPACK (the solve's ``dposv``) is scipy's own."""
    import numpy
    import scipy

    out = []
    for base in dict.fromkeys(os.path.dirname(os.path.dirname(mod.__file__)) for mod in (numpy, scipy)):
        for pat in ("numpy.libs/*openblas*", "scipy.libs/*openblas*", "numpy/.dylibs/*openblas*",
                    "scipy/.dylibs/*openblas*", "numpy.libs/*.dll", "scipy.libs/*.dll"):
            out += glob.glob(os.path.join(base, pat))
    return out


def limit_blas_threads(n: int = 1) -> bool:
    """Set the loaded OpenBLAS libraries' thread count; True if any was set."""
    done = False
    for path in _candidate_libs():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in _SYMBOLS:
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(int(n))
                done = True
    return done


def single_thread_env() -> None:
    """Before numpy is imported (scripts, tests): one BLAS/OpenMP thread."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
