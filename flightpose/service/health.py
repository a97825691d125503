"""``flightpose health``: print the service's latest health message (the Docker HEALTHCHECK).

Exit 0 with the message as one JSON line on stdout, 1 when none arrives within ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import msgpack
import zmq

from flightpose.wire.protocol import HEALTH_TOPIC


def wait_for_health(
    endpoint: str,
    timeout_s: float,
    context: zmq.Context | None = None,
    curve: tuple[str, str] | None = None,
) -> dict | None:
    """The first health message published after connecting (that is the latest), or None. ``curve``:
    (the service's public key file, this client's secret key file) when the service runs CURVE."""
    ctx = context or zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    if curve is not None:
        from flightpose.wire.auth import curve_client

        try:
            curve_client(sock, *curve)
        except ValueError:
            sock.close(linger=0)
            raise
    sock.setsockopt(zmq.SUBSCRIBE, HEALTH_TOPIC)
    sock.setsockopt(zmq.MAXMSGSIZE, 1 << 20)
    try:
        sock.connect(endpoint)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if not sock.poll(int(left * 1000) + 1):
                break
            parts = sock.recv_multipart()
            if len(parts) == 2 and parts[0] == HEALTH_TOPIC:
                try:
                    msg = msgpack.unpackb(parts[1], raw=False)
                except Exception:  # a malformed body is no proof of health; keep waiting
                    continue
                if isinstance(msg, dict):
                    return msg
        return None
    finally:
        sock.close(linger=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="flightpose health", description=__doc__.splitlines()[0])
    p.add_argument(
        "--connect", default="tcp://127.0.0.1:5556", help="the service's PUB endpoint (default: %(default)s)"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        help="seconds to wait for a health message (default: %(default)s)",
    )
    p.add_argument(
        "--curve-server-key",
        metavar="PUBLIC",
        help="CURVE: the service's public key file (default: no CURVE)",
    )
    p.add_argument(
        "--curve-key", metavar="SECRET", help="CURVE: this client's secret key file (with --curve-server-key)"
    )
    args = p.parse_args(argv)
    if (args.curve_server_key is None) != (args.curve_key is None):
        print("flightpose health: error: --curve-server-key and --curve-key go together", file=sys.stderr)
        return 2
    curve = (args.curve_server_key, args.curve_key) if args.curve_key else None
    try:
        msg = wait_for_health(args.connect, args.timeout, curve=curve)
    except ValueError as exc:  # auth.AuthError: a key file that cannot be used
        print(f"flightpose health: error: {exc}", file=sys.stderr)
        return 2
    if msg is None:
        print(
            f"flightpose health: no health message from {args.connect} within {args.timeout:g} s",
            file=sys.stderr,
        )
        return 1
    print(json.dumps(msg, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
