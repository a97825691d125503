"""``flightpose serve``'s settings: endpoints, the frame budget and its share per stage, the socket limits,
CURVE, and whether frames form a tracked stream. One frozen dataclass whose defaults docs/protocol.md states
(``flightpose.service.protocol_doc`` reads them); the service (``flightpose.service.service``) runs with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flightpose.wire import protocol as P
from flightpose.wire import telemetry as T


@dataclass(frozen=True)
class ServiceConfig:
    frames: str = "tcp://*:5555"
    out: str = "tcp://*:5556"
    budget_ms: float = 200.0
    threads: int = 2
    health_period_s: float = 1.0
    rcvhwm: int = 4
    sndhwm: int = 1000
    stage_budget_ms: dict[str, float] = field(default_factory=dict)  # overrides of budget_share × budget
    #: a part over it is answered message_too_large; ZMQ_MAXMSGSIZE is twice it (beyond, libzmq drops)
    max_message_bytes: int = P.MAX_MESSAGE_BYTES
    curve_key: str | None = None  # the service's secret key file: CURVE on both sockets
    curve_clients: str | None = None  # directory of the allowed clients' public keys (*.key)
    # a camera stream's loop (flightpose.loop.flight_loop: acquisition, then tracking from the pose filter's
    # prediction with the network beside it; without a mesh, the prediction places each frame's fovea
    # pass); each pose message gains the filter's fields. False: every
    # frame through the single-frame path on its own (frames that do not form a stream). None: the loop
    # when the artifact carries a refinement mesh (what tracking refines with), else False
    track: bool | None = None
    #: the loop's coast time (s): how long after the last frame that supported the track a frame that
    #: supports no pose is answered ``predicted`` (the filter's prediction); past it, ``lost``
    coast_s: float = 0.5
    #: the loop: a tracked frame whose refinement loses the target runs the single-frame path on itself
    #: where the frame's budget and the camera's period afford it (flightpose.loop.flight_loop); False: it is
    #: answered from the prediction and the detector beside re-acquires (a computer too slow for both)
    reacquire: bool = True
    #: the loop: a tracked frame's refinement that holds with a middling score tries the alternative starts
    #: within a quarter of the camera's frame period (flightpose.loop.flight_loop); False: one start
    track_alternatives: bool = True

    def tracks(self, estimator) -> bool:
        """Whether this service runs the pose filter with ``estimator``'s artifact."""
        if self.track is None:
            return getattr(estimator, "refiner", None) is not None
        return bool(self.track)

    def __post_init__(self):
        if not self.budget_ms > 0:
            raise ValueError(f"budget_ms: expected > 0, found {self.budget_ms}")
        if self.threads < 1:
            raise ValueError(f"threads: expected ≥ 1, found {self.threads}")
        if not self.health_period_s > 0:
            raise ValueError(f"health_period_s: expected > 0, found {self.health_period_s}")
        unknown = set(self.stage_budget_ms) - set(T.STAGE_NAMES)
        if unknown:
            raise ValueError(f"stage_budget_ms: unknown stages {sorted(unknown)}, expected {T.STAGE_NAMES}")
        if not (math.isfinite(self.coast_s) and self.coast_s >= 0):
            raise ValueError(f"coast_s: expected a finite number of seconds ≥ 0, found {self.coast_s}")
        if self.max_message_bytes < 1:
            raise ValueError(f"max_message_bytes: expected ≥ 1, found {self.max_message_bytes}")
        if (self.curve_key is None) != (self.curve_clients is None):
            raise ValueError(
                "curve_key, curve_clients: expected both (CURVE on) or neither (off), found "
                f"{self.curve_key!r} and {self.curve_clients!r}"
            )

    @property
    def max_transport_bytes(self) -> int:
        """ZMQ_MAXMSGSIZE: a part over it is dropped by libzmq with the sender's connection."""
        return 2 * self.max_message_bytes

    def stage_budgets(self) -> dict[str, float]:
        return {
            s.name: float(self.stage_budget_ms.get(s.name, s.budget_share * self.budget_ms)) for s in T.STAGES
        }
