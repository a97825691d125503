"""Authenticated links: ZeroMQ CURVE on the frame and output sockets, with a ZAP allow-list of client keys.

Keys are ZeroMQ certificate files (``zmq.auth``): ``NAME.key`` holds a public key, ``NAME.key_secret``
the pair. The service is the CURVE *server* on both of its sockets (whether it binds or connects); each
camera and each consumer is a *client* that knows the service's public key and owns a pair whose public
half is in the service's allow-list directory. A peer without CURVE, with another server key, or with
a key not in the list is refused during the handshake (libzmq reports it on the socket monitor, the
service counts it as ``peers_refused``).

    flightpose keys --out keys service           # keys/service.key, keys/service.key_secret
    flightpose keys --out keys/clients camera    # a client pair; its .key is what the service allows
    flightpose serve --model M --curve-key keys/service.key_secret --curve-clients keys/clients

Off by default (loopback HIL needs none): without ``--curve-key`` the links are plain ZMTP (NULL).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth


class AuthError(ValueError):
    """A key file or allow-list directory that cannot be used, with the path and what was expected."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path, self.problem = str(path), problem
        super().__init__(f"{path}: {problem}")


@dataclass(frozen=True)
class CurveKeys:
    """The service's key pair and the public keys of the clients it allows (Z85 bytes)."""

    public: bytes
    secret: bytes
    clients_dir: Path
    clients: tuple[bytes, ...]


def load_public(path: str | os.PathLike) -> bytes:
    """The public key of a certificate file (``NAME.key`` or ``NAME.key_secret``)."""
    public, _ = _load(path)
    return public


def load_pair(path: str | os.PathLike) -> tuple[bytes, bytes]:
    """(public, secret) of a secret certificate file (``NAME.key_secret``)."""
    public, secret = _load(path)
    if secret is None:
        raise AuthError(path, "expected a secret key file (NAME.key_secret), found a public key only")
    return public, secret


def _load(path: str | os.PathLike) -> tuple[bytes, bytes | None]:
    p = Path(path)
    if not p.is_file():
        raise AuthError(p, "key file not found")
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise AuthError(p, f"not a ZeroMQ certificate file ({exc})") from None
    if public is None or len(public) != 40:
        raise AuthError(p, f"expected a 40-character Z85 public key, found {public!r}")
    return public, secret


def load_curve_keys(secret_file: str | os.PathLike, clients_dir: str | os.PathLike) -> CurveKeys:
    """The service's pair and its allow-list; raises :class:`AuthError` naming the file."""
    public, secret = load_pair(secret_file)
    d = Path(clients_dir)
    if not d.is_dir():
        raise AuthError(d, "client key directory not found")
    files = sorted(d.glob("*.key"))
    if not files:
        raise AuthError(d, "expected one or more client public keys (*.key), found none")
    return CurveKeys(public, secret, d, tuple(load_public(f) for f in files))


def curve_server(sock: zmq.Socket, keys: CurveKeys) -> None:
    """Make ``sock`` a CURVE server (before it binds or connects)."""
    sock.curve_secretkey = keys.secret
    sock.curve_publickey = keys.public
    sock.curve_server = True


def curve_client(
    sock: zmq.Socket, server_public_file: str | os.PathLike, secret_file: str | os.PathLike
) -> None:
    """Make ``sock`` a CURVE client of the service (before it binds or connects)."""
    server = load_public(server_public_file)
    public, secret = load_pair(secret_file)
    sock.curve_serverkey = server
    sock.curve_publickey = public
    sock.curve_secretkey = secret


def start_authenticator(context: zmq.Context, keys: CurveKeys):
    """A ZAP handler on ``context`` that lets in the clients of ``keys.clients_dir`` only (every domain).

    Without a ZAP handler libzmq lets any CURVE client in, whatever its key; so this runs before the
    sockets bind or connect, and stops after they close."""
    from zmq.auth.thread import ThreadAuthenticator

    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve(domain="*", location=str(keys.clients_dir))
    return auth


def keys_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="flightpose keys",
        description="Make a CURVE key pair: DIR/NAME.key (public: give it out) and DIR/NAME.key_secret "
        "(keep it; mode 0600). The service takes --curve-key SECRET --curve-clients DIR_OF_CLIENT_KEYS.",
    )
    p.add_argument("name", help="the key's name, e.g. service or camera")
    p.add_argument(
        "--out", required=True, metavar="DIR", help="directory for the two files, made if absent (required)"
    )
    args = p.parse_args(argv)
    out = Path(args.out)
    if not args.name or "/" in args.name or args.name.startswith("."):
        print(
            f"flightpose keys: error: name: expected a plain file name, found {args.name!r}", file=sys.stderr
        )
        return 2
    public, secret = out / f"{args.name}.key", out / f"{args.name}.key_secret"
    existing = [str(f) for f in (public, secret) if f.exists()]
    if existing:
        print(f"flightpose keys: error: {', '.join(existing)} exists; not overwritten", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    made_public, made_secret = zmq.auth.create_certificates(out, args.name)
    os.chmod(made_secret, 0o600)
    print(f"public {made_public}\nsecret {made_secret}")
    return 0


if __name__ == "__main__":
    sys.exit(keys_main())
