"""The service's receiving side: where a socket binds or connects, the one-slot buffer (newest frame
wins) and the receiver thread that drains the frame socket into it while watching the socket monitors.

Kept apart from the service's estimator loop (``flightpose.service.service``) because it runs on its own thread
and touches only the frame socket, the buffer and the counters it is given.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

from flightpose.wire import telemetry as T


def attach(sock: zmq.Socket, endpoint: str) -> str:
    """Bind (default, or ``@endpoint``) or connect (``>endpoint``); returns the endpoint in use."""
    if endpoint.startswith(">"):
        sock.connect(endpoint[1:])
        return endpoint[1:]
    sock.bind(endpoint.removeprefix("@"))
    return sock.getsockopt_string(zmq.LAST_ENDPOINT)


# ---- the one-slot buffer and the receiver -------------------------------------------------------


class LatestFrame:
    """A one-slot buffer: ``put`` replaces what is there (returns True if it replaced a frame)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item = None

    def put(self, item) -> bool:
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float):
        with self._cond:
            if self._item is None and timeout > 0:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


#: Socket-monitor events the receiver watches: a failed handshake (refused peer), a connection's end.
HANDSHAKE_FAILURES = (
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)
MONITORED = HANDSHAKE_FAILURES | zmq.EVENT_DISCONNECTED


class LinkWatch:
    """One socket's monitor: counts refused peers and (for the frame socket) dropped links.

    libzmq reports a failed handshake and then the connection's end (DISCONNECTED); a DISCONNECTED
    with no failure before it ends a connection that had been established."""

    def __init__(self, name: str, monitor: zmq.Socket, endpoint: str | None = None):
        self.name, self.monitor = name, monitor
        self.reconnect_to = endpoint  # a connecting frame socket: libzmq gives up after a protocol error
        self._failed = 0

    def read(self, counters: T.Counters, notes: deque, sock: zmq.Socket | None) -> None:
        while True:
            try:
                msg = parse_monitor_message(self.monitor.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                return
            event, value = int(msg["event"]), int(msg["value"])
            if event & HANDSHAKE_FAILURES:
                self._failed += 1
                counters.inc("peers_refused")
                notes.append(("PEER_REFUSED", {"socket": self.name, **_handshake_failure(event, value)}))
            elif event & zmq.EVENT_DISCONNECTED:
                if self._failed:
                    self._failed -= 1
                elif self.name == "frame":
                    counters.inc("frame_link_drops")
                    fields = {}
                    if self.reconnect_to and sock is not None:
                        # an oversized part is a protocol error, after which libzmq never reconnects
                        try:
                            sock.disconnect(self.reconnect_to)
                        except zmq.ZMQError:  # already gone
                            pass
                        sock.connect(self.reconnect_to)
                        fields["endpoint"] = self.reconnect_to
                    notes.append(("FRAME_LINK_DROPPED", fields))


def _handshake_failure(event: int, value: int) -> dict[str, Any]:
    """PEER_REFUSED's fields for a failed handshake: the ZAP status, the protocol error, or the cause."""
    if event & zmq.EVENT_HANDSHAKE_FAILED_AUTH:
        return {"status": value}
    if event & zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL:
        try:
            return {"error": zmq.Event(value).name}
        except ValueError:
            return {"error": f"0x{value:x}"}
    return {"cause": os.strerror(value) if value else "the peer broke off"}


class Receiver(threading.Thread):
    """Drains the frame socket, keeps the newest frame; counts received and superseded frames, and
    watches the sockets' monitors (``watches``) for refused peers and dropped links."""

    DRAIN_MAX = 256  # messages per drain round, so the stop flag is looked at regularly

    def __init__(
        self,
        sock: zmq.Socket,
        slot: LatestFrame,
        counters: T.Counters,
        stop: threading.Event,
        watches: tuple[LinkWatch, ...] = (),
    ):
        super().__init__(name="flightpose-receiver", daemon=True)
        self.sock, self.slot, self.counters, self.stop = sock, slot, counters, stop
        self.watches = watches
        self.notes: deque[tuple[str, dict]] = deque(maxlen=64)  # events (name, fields) for the estimator
        self.error: BaseException | None = None

    def run(self):
        try:
            poller = zmq.Poller()
            poller.register(self.sock, zmq.POLLIN)
            for w in self.watches:
                poller.register(w.monitor, zmq.POLLIN)
            while not self.stop.is_set():
                ready = dict(poller.poll(50))
                if not ready:
                    continue
                for w in self.watches:
                    if w.monitor in ready:
                        w.read(self.counters, self.notes, self.sock)
                if self.sock not in ready:
                    continue
                newest, n = None, 0
                while n < self.DRAIN_MAX:
                    try:
                        parts = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    newest = (time.monotonic_ns(), parts)
                    n += 1
                if newest is None:
                    continue
                self.counters.inc("frames_received", n)
                superseded = n - 1 + int(self.slot.put(newest))
                if superseded:
                    self.counters.inc("frames_superseded", superseded)
        except zmq.ContextTerminated:
            pass
        except BaseException as exc:  # surfaced by the estimator loop, which stops the service
            self.error = exc
        finally:
            for w in self.watches:
                w.monitor.close(linger=0)
            self.sock.close(linger=0)
