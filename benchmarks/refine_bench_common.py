"""What the refinement benchmarks share (imported by the scripts beside it): the frames and their network
starts, and the line each prints of a set of per-frame times."""

import argparse
import sys

import cv2
import numpy as np

from flightpose.estimate.model import load_model
from flightpose.estimate.pipeline import Estimator
from flightpose.measure.bench_frames import spread


def frame_options(ap: argparse.ArgumentParser) -> None:
    """The artifact and the frames: ``--model``, ``--data``, ``--split``, ``--images``."""
    ap.add_argument("--model", default="models/cube.onnx", help="the artifact (default: %(default)s)")
    ap.add_argument("--data", default="data/cube1024", help="a BOP set (default: %(default)s)")
    ap.add_argument("--split", default="testing", help="its list file (default: %(default)s)")
    ap.add_argument("--images", type=int, default=60, help="frames spread over it (default: %(default)s)")


def network_starts(args, threads: int, name: str):
    """The artifact's refinement key and, for each of ``--images`` frames spread over the split whose
    network pose is ok (the refinement off: as ``serve --no-track`` starts it), (image, K, R, t,
    covariance); exits naming ``name`` for an artifact without a refinement mesh."""
    cv2.setNumThreads(1)
    model = load_model(args.model, threads=threads)
    spec = model.metadata.refine
    if spec is None:
        sys.exit(f"{name}: {args.model} carries no refinement mesh")
    network = Estimator(model, refine=False)
    jobs = []
    for payload, K, _lens in spread(args.data, args.split, args.images).frames:
        image = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
        est, _ = network.estimate(image, K)
        if est.ok:
            jobs.append((image, K, est.R, est.t, est.covariance))
    return spec, jobs


def report_times(name: str, ms: np.ndarray, many: np.ndarray, width: int = 24) -> None:
    """One line: ``name``'s median / p90 / p99 / max / mean of ``ms`` and the mean over the frames ``many``
    marks (those that took four starts)."""
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    tail = f"{ms[many].mean():.1f}" if many.any() else "-"
    print(
        f"{name:{width}s} median {p50:6.1f}  p90 {p90:6.1f}  p99 {p99:6.1f}  max {ms.max():6.1f}  mean {ms.mean():6.1f} ms"
        f"  (4+ starts: mean {tail} ms over {int(many.sum())} frames)"
    )
