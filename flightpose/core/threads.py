"""The compute-thread budget of a process: OpenCV's and BLAS's pools (ORT's is its session option).

The flight service and the detector process beside it (``flightpose.loop.detector``) each bound their own
pools, so the two together use the cores they were given and no more.
"""

from __future__ import annotations

import ctypes
import glob
import os
from typing import Any

import numpy as np


def limit_threads(n: int) -> dict[str, Any]:
    """Bound OpenCV's and BLAS's pools to ``n`` (ORT's is bounded by the session options).

    The estimator calls OpenCV, numpy and ORT one after the other from one thread, so with each pool at
    ``n`` (the calling thread included) at most ``n`` threads compute at any moment.
    """
    import cv2

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)  # for libraries loaded from here on
    cv2.setNumThreads(n)
    # OpenCV's own log lines are plain text on stderr (the log is JSON lines); decoder messages are
    # captured around each decode (protocol.imdecode_quiet) and become DECODER_MESSAGE events
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    blas = "unchanged"
    # numpy is already loaded, so its bundled OpenBLAS must be told directly.
    libs = glob.glob(
        os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*")
    )
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
            for name in (
                "scipy_openblas_set_num_threads64_",
                "scipy_openblas_set_num_threads",
                "openblas_set_num_threads",
            ):
                if hasattr(lib, name):
                    getattr(lib, name)(ctypes.c_int(n))
                    blas = f"openblas={n}"
                    break
        except OSError:
            continue
    return {"onnxruntime_intra_op": n, "opencv": cv2.getNumThreads(), "blas": blas}
