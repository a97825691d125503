"""Frames on the wire: a frame message's parts and its header, bytes <-> :mod:`flightpose.wire.protocol`.

:func:`encode_frame` builds the parts a client sends (multipart ``[b"frame", header, pixels]`` or one
``header ‖ pixels`` part), :func:`split_frame` takes a received message apart without copying pixels,
and :func:`decode_header` validates a header into a :class:`~flightpose.wire.protocol.FrameHeader`, naming
the reject reason when it cannot (a pydantic error turned into "field: expected X, found Y").

The pixels themselves are :mod:`flightpose.wire.pixels`' business. Both build on the models of
:mod:`flightpose.wire.protocol`.
"""

from __future__ import annotations

import re
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from flightpose.wire.protocol import (
    FRAME_TOPIC,
    MAX_HEADER_BYTES,
    PROTOCOL_VERSION,
    FrameHeader,
    ProtocolError,
    RejectReason,
    Stamp,
    pack,
)


def encode_frame(
    header: FrameHeader, pixels: bytes | memoryview | np.ndarray, single_part: bool = False
) -> list[bytes | memoryview]:
    """The parts of a frame message; numpy pixels are sent without a copy."""
    if isinstance(pixels, np.ndarray):
        pixels = memoryview(np.ascontiguousarray(pixels)).cast("B")
    head = pack(header)
    if single_part:
        return [head + bytes(pixels)]
    return [FRAME_TOPIC, head, pixels]


def split_frame(parts: list) -> tuple[memoryview, memoryview]:
    """(header bytes, pixel bytes) of a received frame message, either form, without copying pixels."""
    views = [memoryview(p.buffer if hasattr(p, "buffer") else p) for p in parts]
    if len(views) == 3 and bytes(views[0]) == FRAME_TOPIC:
        return views[1], views[2]
    if len(views) == 1:
        blob = views[0]
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(blob) or 1)
        fed = min(len(blob), MAX_HEADER_BYTES + 16)  # a header just over the limit is measured, then refused
        unpacker.feed(blob[:fed])
        try:
            unpacker.skip()
        except msgpack.OutOfData:
            if fed < len(blob):  # the map goes on past what any valid header may take
                raise ProtocolError(
                    RejectReason.header_too_large,
                    f"header: expected at most {MAX_HEADER_BYTES} bytes, found a msgpack map that does not "
                    f"end within the first {fed} bytes of the {len(blob)}-byte single-part frame",
                ) from None
            raise ProtocolError(
                RejectReason.header_not_msgpack,
                f"header: expected a msgpack map followed by the pixels, found one truncated at {fed} bytes",
            ) from None
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
            raise ProtocolError(
                RejectReason.header_not_msgpack,
                f"header: expected a msgpack map followed by the pixels, found {type(exc).__name__}: {exc}",
            ) from None
        n = unpacker.tell()
        return blob[:n], blob[n:]
    topic = bytes(views[0][:16]) if views else b""
    raise ProtocolError(
        RejectReason.multipart,
        f"expected [b'frame', header, pixels] or one part, found {len(views)} parts (first {topic!r})",
    )


_REASON_BY_PREFIX = {r.value + ":": r for r in RejectReason}
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def _reason_of(err: dict[str, Any]) -> tuple[RejectReason, str]:
    """The reject reason of pydantic's first error and its message: a validator's own ``reason: …``
    prefix, else by field and kind (out-of-range sides, an unknown encoding, bad K or distortion), else
    header_invalid (missing, unknown, wrongly typed or out-of-range fields)."""
    msg = err["msg"].removeprefix("Value error, ")
    for prefix, reason in _REASON_BY_PREFIX.items():
        if msg.startswith(prefix):
            return reason, msg[len(prefix) :].strip()
    field = str(err["loc"][0]) if err["loc"] else ""
    kind = err["type"]
    if field in ("width", "height") and kind in _RANGE_ERRORS:
        return RejectReason.absurd_size, msg
    if field == "encoding" and kind == "enum":
        return RejectReason.unknown_encoding, msg
    if field == "K" and kind == "value_error":
        return RejectReason.bad_intrinsics, msg.removeprefix("intrinsics: ")
    if field == "distortion" and kind == "value_error":
        return RejectReason.bad_distortion, msg
    return RejectReason.header_invalid, msg


def _readable_stamp(data: dict[str, Any]) -> Stamp | None:
    """The header's stamp if it is valid on its own (echoed in a rejection), else None."""
    stamp = data.get("stamp")
    if not isinstance(stamp, dict):
        return None
    try:
        return Stamp.model_validate(stamp)
    except ValidationError:
        return None


_NAMED = re.compile(r"[\w.]+(?: × [\w.]+)?: expected ")


def _detail(err: dict[str, Any], msg: str) -> str:
    """A pydantic error as the detail "field: expected X, found Y" (``msg``: its message, less any reason
    prefix); a validator's own message already says "expected …, found …"."""
    if not err["loc"] and _NAMED.match(msg):  # a model validator's message names its own field(s)
        return msg
    loc = ".".join(str(p) for p in err["loc"]) or "header"
    kind, value = err["type"], err.get("input")
    if kind == "missing":
        return f"{loc}: expected a value (a required field), found absent"
    found = f"{repr(value)[:60]} ({type(value).__name__})"
    if kind == "extra_forbidden":
        return f"{loc}: expected only the fields of the protocol, found an unknown field = {found}"
    if ", found " in msg or msg.startswith("found "):
        return f"{loc}: {msg}"
    for lead in ("Input should be ", "String should have ", "List should have ", "Input should have "):
        if msg.startswith(lead):
            msg = msg[len(lead) :]
            if msg.startswith(("less", "greater")):
                msg = "a value " + msg
            break
    else:
        msg = msg[:1].lower() + msg[1:]
    return f"{loc}: expected {msg}, found {found}"


def _unpack_header(raw: bytes | memoryview) -> tuple[Any, tuple[str, int] | None]:
    """(the unpacked header, None) or, when a map in it names a key twice, (the header with the last of
    each, (the key as a path, "stamp.sec" in the stamp, and how often it occurs))."""
    twice: list[tuple[dict, str, int]] = []

    def pairs_hook(pairs: list[tuple[Any, Any]]) -> dict:
        d = dict(pairs)
        if len(d) != len(pairs) and not twice:  # linear: a 64 KiB header may hold ~20,000 keys
            seen: set = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))
            twice.append((d, key, sum(k == key for k, _ in pairs)))
        return d

    data = msgpack.unpackb(raw, raw=False, strict_map_key=True, object_pairs_hook=pairs_hook)
    if not twice:
        return data, None
    inner, key, n = twice[0]
    if isinstance(data, dict) and inner is not data:
        key = next((f"{k}.{key}" for k, v in data.items() if v is inner), key)
    return data, (str(key), n)


def decode_header(raw: bytes | memoryview) -> FrameHeader:
    """Validate a header; raise :class:`ProtocolError` naming the reason, and the frame id and stamp if
    they are readable. A key given twice in a map is refused (header_invalid), not silently last-wins."""
    if len(raw) > MAX_HEADER_BYTES:
        raise ProtocolError(
            RejectReason.header_too_large,
            f"header: expected at most {MAX_HEADER_BYTES} bytes, found {len(raw)}",
        )
    try:
        data, twice = _unpack_header(raw)
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, UnpackValueError…)
        raise ProtocolError(
            RejectReason.header_not_msgpack,
            f"header: expected a msgpack map, found {type(exc).__name__}: {exc or 'unreadable bytes'}",
        ) from None
    if not isinstance(data, dict):
        raise ProtocolError(
            RejectReason.header_not_msgpack, f"header: expected a msgpack map, found a {type(data).__name__}"
        )
    fid = data.get("frame_id")
    frame_id = fid if type(fid) is int and 0 <= fid < 2**63 else None
    version = data.get("protocol")
    if type(version) is not int or version != PROTOCOL_VERSION:  # 2.0 == 2 and True == 1 in Python
        found = "absent" if "protocol" not in data else f"{version!r} ({type(version).__name__})"
        raise ProtocolError(
            RejectReason.protocol_version,
            f"protocol: expected the int {PROTOCOL_VERSION}, found {found}",
            frame_id,
            _readable_stamp(data),
        )
    if twice is not None:  # after the version: another version's header is that first
        key, n = twice
        raise ProtocolError(
            RejectReason.header_invalid,
            f"{key}: expected each key once in a map, found it {n} times",
            None if key == "frame_id" else frame_id,
            None if key == "stamp" or key.startswith("stamp.") else _readable_stamp(data),
        )
    try:
        return FrameHeader.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        reason, msg = _reason_of(err)
        raise ProtocolError(reason, _detail(err, msg), frame_id, _readable_stamp(data)) from None
