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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # refine_bench_common.py, beside this script

from refine_bench_common import frame_options, network_starts, report_times  # noqa: E402

from flightpose.refine.pool import StartPool  # noqa: E402
from flightpose.refine.refiner import Refiner  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    frame_options(ap)
    args = ap.parse_args()
    spec, jobs = network_starts(args, 2, "start_pool_bench")
    alone, pooled = Refiner.from_spec(spec), Refiner.from_spec(spec)
    pooled.pool = StartPool(pooled)
    if not pooled.pool.alive:
        sys.exit("start_pool_bench: the start pool's worker did not come up")
    times = {False: [], True: []}
    starts, alike = [], 0
    try:
        for i, job in enumerate(jobs):
            got = {}
            for use in (False, True) if i % 2 == 0 else (True, False):
                refiner = pooled if use else alone
                t0 = time.perf_counter()
                got[use] = refiner.refine(*job)
                times[use].append((time.perf_counter() - t0) * 1e3)
            starts.append(got[False].starts)
            alike += got[False].same_answer(got[True])
    finally:
        pooled.pool.close()
    many = np.asarray(starts) >= 4
    print(f"{len(starts)} frames of {args.data}/{args.split}.txt refined both ways, one process, alternating")
    report_times("every start here", np.asarray(times[False]), many)
    report_times("with the start pool", np.asarray(times[True]), many)
    print(f"answered alike to the bit: {alike} of {len(starts)}")


if __name__ == "__main__":
    main()
