"""The machine a measurement ran on: its CPU, cores, thread settings and the versions of the libraries that
compute a pose (a bench's or an evaluation's numbers are theirs).
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def library_versions() -> dict[str, str]:
    """The versions of what computes a pose (a bench's or an evaluation's numbers are theirs)."""
    import cv2
    import onnxruntime as ort

    return {
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }


def system_info(threads: int, thread_info: dict[str, Any]) -> dict[str, Any]:
    """A bench document's ``system``: the CPU, its cores, the thread settings (``threads`` requested,
    ``thread_info`` what ``limit_threads`` set) and the library versions."""
    from flightpose.estimate.model import available_cores

    return {
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "cores_usable": available_cores(),
        "threads": {
            "requested": threads,
            **thread_info,
            "onnxruntime_inter_op": 1,
            "spinning": False,
            "execution_mode": "sequential",
            "graph_optimization": "all",
        },
        "versions": library_versions(),
    }
