"""The refinement with and without its start pool, side by side (a benchmark, not a test).

    python benchmarks/start_pool_bench.py [--model models/cube.onnx] [--data data/cube1024] [--split testing]
                                          [--images 60]

Each of ``--images`` frames spread evenly over the split is run once through the network (the refinement
off: its pose and covariance are the refinement's start, as in ``serve --no-track``), then refined from that
start twice in one process — by a refiner that fits every start itself and by one whose network start
shares its further starts with a ``flightpose.refine.pool.StartPool`` worker — in alternating order frame
by frame. Prints each one's refinement time (median / p90 / p99 / max / mean, and the mean over the frames
that took four starts or more) and how many frames the two answered alike to the bit (pose, score,
starts, covariance): the pool changes the time, never the answer. Run it on an idle 2-core machine.
"""

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from flightpose.estimate.model import load_model  # noqa: E402
from flightpose.estimate.pipeline import Estimator  # noqa: E402
from flightpose.measure.bench_frames import spread  # noqa: E402
from flightpose.refine.pool import StartPool  # noqa: E402
from flightpose.refine.refiner import Refiner  # noqa: E402


def _report(name: str, ms: np.ndarray, many: np.ndarray) -> None:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    tail = f"{ms[many].mean():.1f}" if many.any() else "-"
    print(
        f"{name:24s} median {p50:6.1f}  p90 {p90:6.1f}  p99 {p99:6.1f}  max {ms.max():6.1f}  mean {ms.mean():6.1f} ms"
        f"  (4+ starts: mean {tail} ms over {int(many.sum())} frames)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/cube.onnx", help="the artifact (default: %(default)s)")
    ap.add_argument("--data", default="data/cube1024", help="a BOP set (default: %(default)s)")
    ap.add_argument("--split", default="testing", help="its list file (default: %(default)s)")
    ap.add_argument("--images", type=int, default=60, help="frames spread over it (default: %(default)s)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    model = load_model(args.model, threads=2)
    network = Estimator(model, refine=False)
    spec = model.metadata.refine
    if spec is None:
        sys.exit(f"start_pool_bench: {args.model} carries no refinement mesh")
    alone, pooled = Refiner.from_spec(spec), Refiner.from_spec(spec)
    pooled.pool = StartPool(pooled)
    if not pooled.pool.alive:
        sys.exit("start_pool_bench: the start pool's worker did not come up")
    times = {False: [], True: []}
    starts, alike = [], 0
    try:
        for i, (payload, K, _lens) in enumerate(spread(args.data, args.split, args.images).frames):
            image = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
            est, _ = network.estimate(image, K)
            if not est.ok:
                continue
            got = {}
            for use in (False, True) if i % 2 == 0 else (True, False):
                refiner = pooled if use else alone
                t0 = time.perf_counter()
                got[use] = refiner.refine(image, K, est.R, est.t, est.covariance)
                times[use].append((time.perf_counter() - t0) * 1e3)
            starts.append(got[False].starts)
            alike += got[False].same_answer(got[True])
    finally:
        pooled.pool.close()
    many = np.asarray(starts) >= 4
    print(f"{len(starts)} frames of {args.data}/{args.split}.txt refined both ways, one process, alternating")
    _report("every start here", np.asarray(times[False]), many)
    _report("with the start pool", np.asarray(times[True]), many)
    print(f"answered alike to the bit: {alike} of {len(starts)}")


if __name__ == "__main__":
    main()
