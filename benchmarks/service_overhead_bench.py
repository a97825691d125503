"""The service's own cost per frame (a benchmark, not a test): receipt → publication against the bare
network session + fusion.

    python benchmarks/service_overhead_bench.py [--runs 3] [--frames 70]

A random model at the flight input size (256², ``export.onnx_export.build_test_model``) served by ``flightpose
serve``'s ``Service`` on loopback (the suite's ``tests/test_service.py`` harness), 2 threads; each frame's bare
session + fusion timed beside it, interleaved, so that load on the machine hits both alike. Budget: the
service's own cost (receive, hand-over, parse, decode, message, publish) at most 25 % of session + fusion, and
end to end at most 1.5× it (the warp included), in the best of ``--runs`` runs; exit 1 when no run meets it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from flightpose.core.intrinsics import scale_intrinsics  # noqa: E402
from flightpose.estimate.fusion import fuse  # noqa: E402
from tests.test_service import TIMEOUT, Running, header  # noqa: E402


def latency_run(model_path: Path, n: int = 70, warm: int = 10) -> tuple[float, float, float]:
    """One measured run of ``n`` frames (the first ``warm`` not counted): (the service's own overhead, the bare
    session + fusion, end to end) medians in ms."""
    with Running(model_path, threads=2) as r:
        est = r.service.estimator
        K = scale_intrinsics(r.model.metadata.K_int, 2.0)
        img = np.random.default_rng(3).integers(0, 255, (256, 256, 3), dtype=np.uint8)
        internal, _ = est.warp(img, K)
        inner, bare, stages = [], [], []
        for fid in range(n):  # bare and served runs interleaved, so both see the same machine load
            t0 = time.perf_counter()
            preds = r.model.levels_for_class(r.model.run(internal), 0)
            fuse(preds, est.keypoints, est.K_int, est.reference_sizes, est.config)
            bare.append((time.perf_counter() - t0) * 1e3)
            r.client.send(header(fid, K=K.tolist()), img)
            msg = r.client.next(b"pose")
            assert msg["frame_id"] == fid and msg["status"] != "rejected"
            inner.append(msg["timings_ms"]["session"] + msg["timings_ms"]["fusion"])
            stages.append(msg["timings_ms"])
            end = time.monotonic() + TIMEOUT  # the service stamps publication after send returns: let it,
            while len(r.service.latencies) <= fid and time.monotonic() < end:  # before the next bare run
                time.sleep(0.0005)
        e2e_all = np.asarray(r.service.latencies)[warm:]  # receipt → after the pose is sent, per frame
    e2e, bare_p50, in_service = (float(np.median(x)) for x in (e2e_all, bare[warm:], inner[warm:]))
    # the service's own cost per frame (receive, hand-over, parse, decode, message, publish): paired per
    # frame, so that load from other processes on the machine cancels out
    own = float(
        np.median(
            [
                e - (t["warp"] + t["session"] + t["fusion"])
                for e, t in zip(e2e_all, stages[warm:], strict=True)
            ]
        )
    )
    warp = float(np.median([t["warp"] for t in stages[warm:]]))
    print(
        f"\nlatency p50 over {n - warm} frames, 2 threads: end-to-end {e2e:.3f} ms (p90 "
        f"{np.percentile(e2e_all, 90):.3f}); session+fusion in service {in_service:.3f} ms; "
        f"bare session+fusion "
        f"{bare_p50:.3f} ms; ratio e2e/bare {e2e / bare_p50:.3f}; service's own overhead {own:.3f} ms "
        f"({own / bare_p50:.1%}), warp {warp:.3f} ms; stage p50 ms "
        + ", ".join(f"{k} {np.median([t[k] for t in stages[warm:]]):.3f}" for k in stages[0])
    )
    return own, bare_p50, e2e


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--runs",
        type=int,
        default=3,
        help="measured runs; the best must meet the budget (default: %(default)s)",
    )
    ap.add_argument(
        "--frames", type=int, default=70, help="frames a run, the first 10 not counted (default: %(default)s)"
    )
    args = ap.parse_args()
    from export.onnx_export import build_test_model

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        model = build_test_model(Path(tmp) / "light.onnx", input_size=(256, 256))
        for _ in range(args.runs):
            own, bare_p50, e2e = latency_run(model, n=args.frames)
            runs.append((round(own, 3), round(bare_p50, 3), round(e2e, 3)))
            if own <= 0.25 * bare_p50 and e2e <= 1.5 * bare_p50:  # the second bound includes the warp stage
                print(f"met: own {own:.3f} ms <= 25 % of {bare_p50:.3f} ms, end to end {e2e:.3f} ms <= 1.5x")
                return 0
    print(
        f"not met: the service's overhead above 25 % of session + fusion in {args.runs} runs (own, bare, e2e ms): {runs}"
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())
