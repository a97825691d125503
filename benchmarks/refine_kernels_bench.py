"""The refinement with its compiled kernels and with the numpy versions they replace, side by side (a
benchmark, not a test).

    python benchmarks/refine_kernels_bench.py [--model models/cube.onnx] [--data data/cube1024]
                                              [--split testing] [--images 60] [--rounds 2]

Each of ``--images`` frames spread evenly over the split is run once through the network (the refinement
off: its pose and covariance are the refinement's start, as in ``serve --no-track``), then refined from
that start by one refiner (no start pool, one thread) twice a round — with ``flightpose.refine.edge_kernels``
and with every kernel swapped for the numpy version its tests hold it to — in alternating order frame by
frame. Prints each side's refinement time (median / p90 / p99 / max / mean, and the mean over the frames
that took four starts) and how many frames the two answered alike (pose within 1e-6 rad / 1e-3 mm, the
same starts and convergence): the kernels change the time, not the answer (the peak search's float64 sums
differ from numpy's float32 ones in the last bits, so a rare frame may differ by a rounding). Run it on an
idle machine; ``--rounds`` repeats the alternation to see the host's spread.
"""

import argparse
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # refine_bench_common.py, beside this script

from refine_bench_common import frame_options, network_starts, report_times  # noqa: E402

from flightpose.refine import edge_search, features, refiner, region, solver  # noqa: E402
from flightpose.refine.refiner import Refiner  # noqa: E402


def _peaks(prof, s, prior, weights, edge_of, n_edges, floor):
    return edge_search.peaks_numpy(prof, s, prior, None if weights.shape[0] == 0 else weights, edge_of, floor)


def _line_weights(self, colour, p, n, offsets, temperature):
    return region.contour_weights(self.profiles(colour, p, n, offsets), temperature)


#: (owner, attribute, its numpy version): every name the refinement reaches a kernel by (the projection
#: is imported by name into the solver and the refiner)
NUMPY_VERSIONS = (
    (edge_search, "step_positions", edge_search.step_positions_numpy),
    (edge_search, "peak_search", _peaks),
    (region.RegionModel, "line_weights", _line_weights),
    (features, "project_samples", features.project_samples_numpy),
    (solver, "project_samples", features.project_samples_numpy),
    (refiner, "project_samples", features.project_samples_numpy),
    (features.SilhouetteFeatures, "_edge_samples", features.SilhouetteFeatures._edge_samples_numpy),
)


@contextmanager
def numpy_versions():
    """The refinement's kernels swapped for their numpy versions while inside (the region histograms
    stay compiled: ``np.bincount``'s counts, a small share of a level's time)."""
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in NUMPY_VERSIONS]
    for owner, name, version in NUMPY_VERSIONS:
        setattr(owner, name, version)
    try:
        yield
    finally:
        for owner, name, value in saved:
            setattr(owner, name, value)


def _alike(a, b) -> bool:
    return bool(
        np.allclose(a.R, b.R, atol=1e-6)
        and np.allclose(a.t, b.t, atol=1e-3)
        and a.starts == b.starts
        and a.converged == b.converged
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    frame_options(ap)
    ap.add_argument(
        "--rounds", type=int, default=2, help="alternations over the frames (default: %(default)s)"
    )
    args = ap.parse_args()
    spec, jobs = network_starts(args, 1, "refine_kernels_bench")
    fitter = Refiner.from_spec(spec)
    times = {True: [], False: []}
    starts, alike = [], 0
    for r in range(args.rounds):
        for i, job in enumerate(jobs):
            got = {}
            for compiled in (True, False) if (i + r) % 2 == 0 else (False, True):
                t0 = time.perf_counter()
                if compiled:
                    got[True] = fitter.refine(*job)
                else:
                    with numpy_versions():
                        got[False] = fitter.refine(*job)
                times[compiled].append((time.perf_counter() - t0) * 1e3)
            starts.append(got[True].starts)
            alike += _alike(got[True], got[False])
    many = np.asarray(starts) >= 4
    print(
        f"{len(jobs)} frames of {args.data}/{args.split}.txt × {args.rounds} rounds, one process, alternating"
    )
    numpy_ms, compiled_ms = np.asarray(times[False]), np.asarray(times[True])
    report_times("numpy versions", numpy_ms, many, 16)
    report_times("compiled", compiled_ms, many, 16)
    print(f"compiled ÷ numpy, mean: {compiled_ms.mean() / numpy_ms.mean():.2f}×")
    print(f"answered alike: {alike} of {len(starts)}")


if __name__ == "__main__":
    main()
