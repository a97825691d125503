"""Fusion time per frame for ~10 kept cells / 80 correspondences (a benchmark, not a test).

    python benchmarks/fusion_bench.py [--frames 300]

Uses the same simulated multi-level predictions as tests/test_fusion.py (1–10 d, 1–2 px noise,
30 % outlier cells) and prints median / p90 / max per frame for the paper's RANSAC-EPnP alone, for both hypothesis
sources, and for the default (cell hypotheses + LM refinement + covariance).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from flightpose.core.intrinsics import SWISSCUBE_K_INT  # noqa: E402
from flightpose.estimate.fusion import FusionConfig, fuse  # noqa: E402
from sim_link.synthetic import CORNERS, REFS, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="simulated frames (default: %(default)s)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cases = [simulate(rng, rng.uniform(1, 10), rng.uniform(1, 2))[0] for _ in range(args.frames)]
    configs = {
        "paper (RANSAC-EPnP only)": FusionConfig(hypotheses="ransac", refine=False),
        "both hypotheses, LM, covariance": FusionConfig(hypotheses="both"),
        "default (cell hypotheses, LM, covariance)": FusionConfig(),
    }
    for levels in cases[:10]:  # warm-up
        fuse(levels, CORNERS, SWISSCUBE_K_INT, REFS)
    for name, cfg in configs.items():
        times, corr = [], []
        for levels in cases:
            t0 = time.perf_counter()
            est = fuse(levels, CORNERS, SWISSCUBE_K_INT, REFS, cfg)
            times.append((time.perf_counter() - t0) * 1e3)
            corr.append(est.correspondences)
        print(
            f"{name:45s} median {statistics.median(times):.3f} ms  p90 {np.percentile(times, 90):.3f} ms  "
            f"max {max(times):.3f} ms  ({statistics.median(corr):.0f} correspondences)"
        )


if __name__ == "__main__":
    main()
