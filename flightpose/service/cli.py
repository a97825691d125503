"""``flightpose serve``'s command line: the options, their defaults and the start-up that builds the
model, the estimator, the detector process and the :class:`~flightpose.service.service.Service` from them.

Held apart from ``flightpose.service.service`` so that the service module holds the running loop alone: this
module imports it, never the other way (``python -m flightpose.service.cli`` and ``flightpose serve`` run
the same command).
"""

from __future__ import annotations

import argparse
import signal
import sys

import zmq

from flightpose.core.threads import limit_threads
from flightpose.service.config import ServiceConfig
from flightpose.service.messages import log_event
from flightpose.service.service import Service


def parse_stage_budgets(text: str) -> dict[str, float]:
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected STAGE=MS, found {item!r}") from None
    return out


DEFAULTS = ServiceConfig()  # the command's defaults are the configuration's


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flightpose serve",
        description="Serve poses over ZeroMQ: frames in on a SUB socket, pose/event/health "
        "out on one PUB socket (docs/protocol.md).",
    )
    _add_endpoint_options(p)
    _add_estimator_options(p)
    _add_budget_options(p)
    _add_curve_options(p)
    _add_loop_options(p)
    return p


def _add_endpoint_options(p: argparse.ArgumentParser) -> None:
    """The model the service runs and the two sockets it binds or connects."""
    p.add_argument("--model", required=True, help="the ONNX artifact, e.g. models/cube.onnx (required)")
    p.add_argument(
        "--frames",
        default=DEFAULTS.frames,
        help="frame endpoint, bound; prefix '>' to connect instead, '@' to bind explicitly (default: %(default)s)",
    )
    p.add_argument(
        "--out",
        default=DEFAULTS.out,
        help="pose/event/health PUB endpoint, bound; '>' and '@' as for --frames (default: %(default)s)",
    )


def _add_estimator_options(p: argparse.ArgumentParser) -> None:
    """What the estimator does per frame: refinement and the final fovea pass's views."""
    from flightpose.estimate.fovea import ROTATION_VIEWS

    p.add_argument(
        "--refine",
        choices=("on", "off"),
        help="refine the network's pose against the full frame with the target's mesh (default: what "
        "the artifact says; 'on' needs an artifact that carries the mesh)",
    )
    p.add_argument(
        "--fovea-rotations",
        type=int,
        choices=ROTATION_VIEWS,
        help="quarter-turn views of the final fovea pass, one session each: fewer for a tighter frame "
        "budget (default: the artifact's, chosen on validation)",
    )


def _add_budget_options(p: argparse.ArgumentParser) -> None:
    """The frame's deadline and per-stage budgets, the compute threads and the health period."""
    p.add_argument(
        "--budget-ms",
        type=float,
        default=DEFAULTS.budget_ms,
        help="end-to-end deadline per frame from receipt, unless the header sets one (default: %(default)s)",
    )
    p.add_argument(
        "--stage-budgets",
        type=parse_stage_budgets,
        default={},
        help="per-stage budgets, e.g. session=120,fusion=40 (default: shares of --budget-ms)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=DEFAULTS.threads,
        help="compute threads for ORT, OpenCV and BLAS; with 2 or more, a worker process also fits the "
        "refinement's further starts of a network pose (default: %(default)s)",
    )
    p.add_argument(
        "--health-period",
        type=float,
        default=DEFAULTS.health_period_s,
        help="seconds between health messages (default: %(default)s)",
    )


def _add_curve_options(p: argparse.ArgumentParser) -> None:
    """CURVE authentication on both sockets."""
    p.add_argument(
        "--curve-key",
        metavar="SECRET",
        help="CURVE on both sockets: the service's secret key file, from flightpose keys (default: no CURVE)",
    )
    p.add_argument(
        "--curve-clients",
        metavar="DIR",
        help="with --curve-key: the directory of the client public keys (*.key) allowed to connect",
    )


def _add_loop_options(p: argparse.ArgumentParser) -> None:
    """The tracking loop or the single-frame path, and the hidden run limit."""
    p.add_argument(
        "--track",
        action=argparse.BooleanOptionalAction,
        default=DEFAULTS.track,
        help="a camera stream's loop: the first frame acquires (network → refinement), then each frame is "
        "refined from the pose filter's prediction while the network runs beside it in a detector process; "
        "each pose message gains mode, filtered pose and covariance, gated_out. --no-track: every frame "
        "through the single-frame path on its own, for frames that do not form a stream (default: --track "
        "when the artifact carries a refinement mesh, as models/cube.onnx does)",
    )
    p.add_argument(
        "--coast-s",
        type=float,
        default=DEFAULTS.coast_s,
        help="--track: how long (s) after the last frame that supported the track a frame that supports no "
        "pose is answered status predicted (the pose filter's prediction and its grown covariance); past "
        "it, status lost (no pose). Never ok: ok means the frame supports the pose (default: %(default)s)",
    )
    p.add_argument(
        "--reacquire",
        action=argparse.BooleanOptionalAction,
        default=DEFAULTS.reacquire,
        help="--track: a frame whose refinement from the prediction loses the target runs the single-frame "
        "path on itself where the frame's budget and the camera's frame period afford it, and a pose its "
        "refinement confirms answers the frame (restarting the track where it jumped); --no-reacquire: such "
        "a frame is answered predicted / lost and the detector beside re-acquires, for a computer whose "
        "latency tail cannot take a full acquisition inside a frame period (default: --reacquire)",
    )
    p.add_argument(
        "--track-alternatives",
        action=argparse.BooleanOptionalAction,
        default=DEFAULTS.track_alternatives,
        help="--track: a tracked frame's refinement that holds with a middling score is tried again from the "
        "refinement's alternative starts within a quarter of the camera's frame period (a box seen face-on fits "
        "its outline turned a few degrees at a longer range, and a track following that fit runs away in "
        "range); --no-track-alternatives: one start (default: --track-alternatives)",
    )
    p.add_argument("--max-seconds", type=float, default=None, help=argparse.SUPPRESS)  # tests and benches


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = _service_config(args)
    except ValueError as exc:
        print(f"flightpose serve: error: {exc}", file=sys.stderr)
        return 2
    thread_info = limit_threads(config.threads)
    try:
        model, estimator = _load_estimator(args, config.threads)
    except Exception as exc:  # one line naming the file and the problem; no service without a model
        log_event("MODEL_LOAD_FAILED", path=args.model, detail=str(exc), error=type(exc).__name__)
        return 2
    detector = _start_detector(args, config, estimator)
    service = _open_service(model, estimator, config, detector)
    if service is None:
        return _closing(detector, 2)
    service.thread_info = thread_info
    log_event(
        "ENDPOINTS",
        frames=service.frames_endpoint,
        out=service.out_endpoint,
        threads=thread_info,
        sha256=service.sha256,
    )
    _run_until_stopped(service, args.max_seconds)
    return 0


def _service_config(args: argparse.Namespace) -> ServiceConfig:
    """The service's configuration from the command line; raises ValueError on a bad combination."""
    return ServiceConfig(
        frames=args.frames,
        out=args.out,
        budget_ms=args.budget_ms,
        threads=args.threads,
        health_period_s=args.health_period,
        stage_budget_ms=args.stage_budgets,
        curve_key=args.curve_key,
        curve_clients=args.curve_clients,
        track=args.track,
        coast_s=args.coast_s,
        reacquire=args.reacquire,
        track_alternatives=args.track_alternatives,
    )


def _estimator_options(args: argparse.Namespace) -> dict:
    """The Estimator's keyword arguments from --fovea-rotations and --refine (unset: the artifact's)."""
    from flightpose.estimate.fovea import FoveaConfig

    return {
        "fovea_config": FoveaConfig(rotations=args.fovea_rotations),
        "refine": {"on": True, "off": False}.get(args.refine),
    }


def _load_estimator(args: argparse.Namespace, threads: int):
    """The model from --model and the estimator over it; raises whatever loading raises."""
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    model = load_model(args.model, threads=threads)
    # with two threads or more, a worker process fits a network start's alternative starts beside this one
    return model, Estimator(model, refine_pool=threads >= 2, **_estimator_options(args))


def _start_detector(args: argparse.Namespace, config: ServiceConfig, estimator):
    """The detector process beside the tracking loop, or None where the service does not track."""
    if not (config.tracks(estimator) and estimator.refiner is not None):
        return None
    from flightpose.loop.detector import ProcessDetector

    # the network beside the tracking loop: its own process, session and one thread, at a lower
    # priority than the frames' thread
    return ProcessDetector(args.model, threads=1, estimator_kwargs=_estimator_options(args))


def _open_service(model, estimator, config: ServiceConfig, detector) -> Service | None:
    """The service with its sockets bound; None, with the failure logged, where they cannot be."""
    from flightpose.wire.auth import AuthError

    try:
        return Service(model, estimator, config, detector=detector)
    except AuthError as exc:
        log_event("AUTH_SETUP_FAILED", detail=str(exc))
    except zmq.ZMQError as exc:
        log_event("ENDPOINT_FAILED", frames=config.frames, out=config.out, detail=str(exc))
    return None


def _run_until_stopped(service: Service, max_seconds: float | None) -> None:
    """Run the service until SIGINT/SIGTERM (or max_seconds), then restore the previous handlers."""

    def on_signal(signum, _frame):
        log_event("SIGNAL", signal=signal.Signals(signum).name)
        service.request_stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        service.run(max_seconds=max_seconds)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _closing(detector, code: int) -> int:
    if detector is not None:
        detector.close()
    return code


if __name__ == "__main__":
    sys.exit(main())
