"""Pose-filter cost per frame (a benchmark, not a test): ``Tracker.update`` and ``predict``.

    python benchmarks/track_bench.py [--frames 3000]

Uses the synthetic stream of tests/test_track.py (5°/s tumble, approach from 10 d, 5 Hz, noise drawn
from each measurement's stated covariance, 10 % of the poses flipped by 90°/180° so that the gate's
rejection path is timed too) and prints median / p90 / p99 / max per call. Budget: 0.2 ms a step.
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from flightpose.track.filter import Tracker  # noqa: E402
from flightpose.track.inputs import Measurement
from sim_link.synthetic import flip as _flip  # noqa: E402
from sim_link.synthetic import measurement_stream as _stream  # noqa: E402


def _report(name: str, seconds: list[float]) -> None:
    ms = 1e3 * np.asarray(seconds)
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    print(
        f"{name:28s} median {p50:.3f}  p90 {p90:.3f}  p99 {p99:.3f}  max {ms.max():.3f} ms  ({len(ms)} calls)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--frames", type=int, default=3000, help="steps of the synthetic stream (default: %(default)s)"
    )
    args = ap.parse_args()
    stamps, _, _, meas, _, rng = _stream(0, n=args.frames)
    flips = rng.random(args.frames) < 0.1
    flips[:5] = False
    meas = [
        Measurement(_flip(m.R, rng), m.t, m.covariance) if f else m for m, f in zip(meas, flips, strict=True)
    ]
    tracker = Tracker()
    update, predict = [], []
    for s, m in zip(stamps, meas, strict=True):
        t0 = time.perf_counter()
        tracker.predict(s + 0.1)
        t1 = time.perf_counter()
        tracker.update(s, m)
        t2 = time.perf_counter()
        predict.append(t1 - t0)
        update.append(t2 - t1)
    _report("update (predict + gate + fuse)", update[10:])
    _report("predict (the fovea's window)", predict[10:])
    st = tracker.stats
    print(
        f"gated out {st.gated_out} ({int(flips.sum())} flips injected); tracks started {st.reacquisitions}; "
        f"max gated distance {st.max_gated_mahalanobis:.0f} (gate {math.sqrt(tracker.config.gate_chi2):.2f})"
    )


if __name__ == "__main__":
    main()
