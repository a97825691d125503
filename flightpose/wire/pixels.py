"""Pixels on the wire: a frame payload (raw mono8/mono16/rgb8/bgr8, or a JPEG/PNG stream) -> an image.

:func:`decode_pixels` checks a payload against its :class:`~flightpose.wire.protocol.FrameHeader` and the
camera modes the model accepts, and returns the image (raw 8-bit payloads as a zero-copy view).
A raw sensor's linear samples (``mono16`` or a 16-bit PNG, ``bit_depth`` significant bits) are put on the
tone curve of the frames the model was made for (:func:`wide_to_8bit`: ``round(255·(v / (2^b − 1))^(1/γ))``,
γ the camera response the refinement undoes), so that the network and the refinement read them as they read
an 8-bit camera's frame.
A JPEG/PNG is measured by its own SOF / IHDR first (:func:`stream_geometry`, a few bytes read), so a
small file that declares a huge image is refused before any decode; :func:`imdecode_quiet` keeps what
the decoders print on stderr out of the service's log.
"""

from __future__ import annotations

import os
import struct
import threading
from collections.abc import Callable, Collection
from typing import TYPE_CHECKING

import numpy as np

from flightpose.core.tone import DEFAULT_RESPONSE_GAMMA, wide_to_8bit
from flightpose.wire.protocol import (
    MAX_PIXELS,
    MAX_SIDE,
    RAW_CHANNELS,
    SAMPLE_BYTES,
    Encoding,
    ProtocolError,
    RejectReason,
)

if TYPE_CHECKING:
    from flightpose.wire.protocol import FrameHeader

#: Camera modes (artifact ``input_modes``) and the encodings of each; a JPEG/PNG is mono or colour by
#: the channels its own header declares.
RAW_MODE = {Encoding.mono8: "mono", Encoding.mono16: "mono", Encoding.rgb8: "colour", Encoding.bgr8: "colour"}
COLOUR_ONLY = ("colour",)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}  # colour type → channels decoded (alpha dropped)
#: JPEG markers with a length but no SOF before it (APPn, DQT, DHT, COM, DRI …) that are looked at; a
#: stream whose SOF comes later is refused (real encoders write it within the first ten).
JPEG_MAX_SEGMENTS = 64
_JPEG_SOF = {m for m in range(0xC0, 0xD0) if m not in (0xC4, 0xC8, 0xCC)}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}


def stream_geometry(encoding: Encoding, payload: memoryview | bytes) -> tuple[int, int, int]:
    """(width, height, channels) a JPEG or PNG stream declares in its own header (the SOF segment, the
    IHDR chunk): a few bytes read, nothing decoded. Raises :class:`ProtocolError` (decode_failed)."""
    b = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
    n = len(b)

    def fail(text: str) -> ProtocolError:
        return ProtocolError(RejectReason.decode_failed, f"{encoding.value}: {text}")

    if encoding is Encoding.png:
        if n < 8 or bytes(b[:8]) != _PNG_MAGIC:
            raise fail(f"not a PNG stream (starts with {bytes(b[:8])!r})")
        if n < 26:
            raise fail(f"truncated before the IHDR chunk ({n} bytes)")
        length, kind, w, h, _depth, colour = struct.unpack_from(">I4sIIBB", b, 8)
        if kind != b"IHDR" or length != 13:
            raise fail(f"expected the IHDR chunk first, found {kind!r} of {length} bytes")
        if colour not in _PNG_CHANNELS:
            raise fail(f"IHDR colour type {colour} is not one of {sorted(_PNG_CHANNELS)}")
        return w, h, _PNG_CHANNELS[colour]
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        raise fail(f"not a JPEG stream (starts with {bytes(b[:4])!r})")
    i = 2
    for _ in range(JPEG_MAX_SEGMENTS):
        if i + 1 >= n:
            break
        if b[i] != 0xFF:
            raise fail(f"expected a marker at byte {i}, found 0x{b[i]:02x}")
        fill = i
        while i < n and b[i] == 0xFF and i - fill < 16:  # fill bytes before a marker
            i += 1
        if i >= n:
            break
        marker = b[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD9, 0xDA, 0xFF):
            raise fail(f"no SOF segment before marker 0x{marker:02x} at byte {i - 1}")
        if i + 2 > n:
            break
        (length,) = struct.unpack_from(">H", b, i)
        if length < 2:
            raise fail(f"segment 0x{marker:02x} at byte {i - 2} has length {length}")
        if marker in _JPEG_SOF:
            if i + 8 > n or length < 8:
                break
            _precision, h, w, components = struct.unpack_from(">BHHB", b, i + 2)
            if w == 0 or h == 0:
                raise fail(f"SOF declares {w}x{h} (a height defined later by DNL is not supported)")
            if components not in (1, 3, 4):
                raise fail(f"SOF declares {components} components, expected 1, 3 or 4")
            return w, h, 1 if components == 1 else 3
        i += length
    raise fail(f"no SOF segment within the first {JPEG_MAX_SEGMENTS} segments and {min(i, n)} bytes")


_quiet_lock = threading.Lock()
_quiet_pipe: tuple[int, int] | None = None


def imdecode_quiet(buf: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode with what libjpeg, libpng and OpenCV print on stderr during the call captured and
    returned (they write to file descriptor 2 directly, bypassing any logging): (image or None, text).

    File descriptor 2 points at a non-blocking pipe for the duration of the call (microseconds), so a
    decoder that prints a lot loses the excess instead of blocking; nothing else of the service writes
    to stderr from another thread meanwhile (the receiver thread never logs)."""
    import cv2

    global _quiet_pipe
    with _quiet_lock:
        if _quiet_pipe is None:
            r, w = os.pipe()
            os.set_blocking(r, False)
            os.set_blocking(w, False)
            _quiet_pipe = (r, w)
        r, w = _quiet_pipe
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all (a daemon with fd 2 closed): nothing to keep clean
            return cv2.imdecode(buf, flags), ""
        try:
            os.dup2(w, 2)
            image = cv2.imdecode(buf, flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        chunks = []
        while True:
            try:
                chunk = os.read(r, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            chunks.append(chunk)
    return image, b"".join(chunks).decode("utf-8", "replace").strip()


#: what libjpeg and libpng print when a stream's data is damaged (they still return an image, its damaged
#: part filled in); a warning outside these (an sRGB profile note, say) leaves the frame decoded
CORRUPTION_MARKERS = (
    "Corrupt JPEG data",
    "Premature end of JPEG file",
    "Invalid SOS parameters",
    "Invalid JPEG file structure",
    "Bogus",
    "Huffman",
    "libpng error",
    "CRC error",
    "Read Error",
    "Not enough image data",
    "IDAT",
)


def corruption_report(chatter: str) -> str:
    """The first line of the decoder's ``chatter`` that reports damaged data; "" when none does."""
    for line in chatter.splitlines():
        if any(m in line for m in CORRUPTION_MARKERS):
            return line.strip()
    return ""


def png_bit_depth(payload: memoryview | bytes) -> int:
    """The sample depth (bits) a PNG stream's IHDR declares (the stream checked by ``stream_geometry``)."""
    return int(memoryview(payload).cast("B")[24])


def _checked_range(header: FrameHeader, samples: np.ndarray) -> None:
    """A ``ProtocolError`` (sample_range) when a 16-bit sample exceeds the header's bit depth."""
    top = (1 << header.significant_bits) - 1
    peak = int(samples.max()) if samples.size else 0
    if peak > top:
        raise ProtocolError(
            RejectReason.sample_range,
            f"bit_depth: {header.significant_bits} bits hold at most {top}, the frame holds {peak}",
            header.frame_id,
        )


def decode_pixels(
    header: FrameHeader,
    payload: memoryview | bytes,
    modes: Collection[str] = COLOUR_ONLY,
    on_message: Callable[[str], None] | None = None,
    grey: bool = False,
    response_gamma: float = DEFAULT_RESPONSE_GAMMA,
) -> np.ndarray:
    """The image as uint8, H×W (mono) or H×W×3 (BGR). Raw payloads are a read-only view, no copy except
    rgb8 → BGR. A JPEG/PNG is checked against the header by its own SOF / IHDR before it is decoded (so a
    small file that declares a huge image costs microseconds, not a decode), then goes through
    cv2.imdecode; what the decoder prints on stderr goes to ``on_message`` instead. ``modes``: the camera
    modes the model accepts (artifact ``input_modes``). ``grey``: a colour JPEG/PNG decoded straight to
    grey (no chroma: ~2× faster at 1024²) for the tracking loop's refinement; raw payloads unaffected.
    ``response_gamma``: the model's camera response, what 16-bit linear samples are put on
    (:func:`wide_to_8bit`). Raises :class:`ProtocolError`."""
    if header.encoding in RAW_CHANNELS:
        return _decode_raw(header, payload, modes, response_gamma)
    return _decode_stream(header, payload, modes, on_message, grey, response_gamma)


def _decode_raw(
    header: FrameHeader, payload: memoryview | bytes, modes: Collection[str], gamma: float
) -> np.ndarray:
    """A mono8/mono16/rgb8/bgr8 payload: its camera mode and size checked, a read-only view (rgb8: to BGR;
    mono16: its samples' range checked, then on the 8-bit tone curve)."""
    import cv2

    w, h, enc = header.width, header.height, header.encoding
    if RAW_MODE[enc] not in modes:
        raise ProtocolError(
            RejectReason.mode_not_supported,
            f"encoding: {enc.value} is {RAW_MODE[enc]}, the model takes {', '.join(modes)}",
            header.frame_id,
        )
    c, size = RAW_CHANNELS[enc], SAMPLE_BYTES[enc]
    expected = w * h * c * size
    if len(payload) != expected:
        raise ProtocolError(
            RejectReason.payload_size,
            f"{enc.value} {w}x{h}x{c}"
            + (f" of {size} bytes" if size > 1 else "")
            + f" needs {expected} bytes, found {len(payload)}",
            header.frame_id,
        )
    if enc is Encoding.mono16:
        samples = np.frombuffer(payload, dtype="<u2").reshape(h, w)
        _checked_range(header, samples)
        return wide_to_8bit(samples, header.significant_bits, gamma)
    image = np.frombuffer(payload, dtype=np.uint8)
    if c == 1:
        return image.reshape(h, w)
    image = image.reshape(h, w, 3)
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if enc is Encoding.rgb8 else image


def _decode_stream(
    header: FrameHeader,
    payload: memoryview | bytes,
    modes: Collection[str],
    on_message: Callable[[str], None] | None,
    grey: bool,
    gamma: float,
) -> np.ndarray:
    """A JPEG/PNG payload: its own geometry checked against the header, then its camera mode, then
    decoded (a 16-bit PNG: its samples' range checked, then on the 8-bit tone curve)."""
    import cv2

    channels = _stream_channels(header, payload)
    enc, mode = header.encoding, "mono" if channels == 1 else "colour"
    if mode not in modes:
        raise ProtocolError(
            RejectReason.mode_not_supported,
            f"the {enc.value} stream has {channels} channel(s), {mode}; the model takes {', '.join(modes)}",
            header.frame_id,
        )
    wide = enc is Encoding.png and png_bit_depth(payload) == 16
    if enc is Encoding.png and not wide and header.significant_bits != 16 and header.bit_depth != 8:
        raise ProtocolError(
            RejectReason.sample_range,
            f"bit_depth: {header.bit_depth} for a PNG whose IHDR declares {png_bit_depth(payload)} bits",
            header.frame_id,
        )
    if not wide:
        flags = cv2.IMREAD_GRAYSCALE if channels == 1 or grey else cv2.IMREAD_COLOR
        return _imdecode_checked(header, payload, flags, on_message)
    flags = cv2.IMREAD_UNCHANGED if channels == 1 else cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR
    samples = _imdecode_checked(header, payload, flags, on_message)
    _checked_range(header, samples)
    image = wide_to_8bit(samples, header.significant_bits, gamma)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if grey and image.ndim == 3 else image


def _stream_channels(header: FrameHeader, payload: memoryview | bytes) -> int:
    """The channels a JPEG/PNG stream declares, once its SOF / IHDR size is the header's."""
    w, h, enc = header.width, header.height, header.encoding
    if len(payload) == 0:
        raise ProtocolError(RejectReason.decode_failed, f"empty {enc.value} payload", header.frame_id)
    try:
        sw, sh, channels = stream_geometry(enc, payload)
    except ProtocolError as err:
        raise ProtocolError(err.reason, err.text, header.frame_id) from None
    if (sw, sh) != (w, h):
        over = (
            f", over the limit of {MAX_SIDE} px a side and {MAX_PIXELS} pixels"
            if max(sw, sh) > MAX_SIDE or sw * sh > MAX_PIXELS
            else ""
        )
        own = "IHDR" if enc is Encoding.png else "SOF"
        raise ProtocolError(
            RejectReason.size_mismatch,
            f"header says {w}x{h}, the {enc.value} stream's {own} says {sw}x{sh}{over}; not decoded",
            header.frame_id,
        )
    return channels


def _imdecode_checked(
    header: FrameHeader, payload: memoryview | bytes, flags: int, on_message: Callable[[str], None] | None
) -> np.ndarray:
    """cv2.imdecode of the stream, its chatter to ``on_message``, the decoded size checked again."""
    w, h, enc = header.width, header.height, header.encoding
    image, chatter = imdecode_quiet(np.frombuffer(payload, dtype=np.uint8), flags)
    if chatter and on_message is not None:
        on_message(chatter)
    if image is None:
        raise ProtocolError(
            RejectReason.decode_failed,
            f"cv2.imdecode could not read {len(payload)} bytes as {enc.value}"
            + (f" ({chatter.splitlines()[-1][:120]})" if chatter else ""),
            header.frame_id,
        )
    corrupt = corruption_report(chatter)
    if corrupt:  # the decoder filled in what it could not read: pixels no pose may stand on
        raise ProtocolError(
            RejectReason.decode_failed,
            f"the decoder reports the {enc.value} stream corrupt ({corrupt[:120]}); not posed",
            header.frame_id,
        )
    if image.shape[:2] != (h, w):
        raise ProtocolError(
            RejectReason.size_mismatch,
            f"header says {w}x{h}, {enc.value} is {image.shape[1]}x{image.shape[0]}",
            header.frame_id,
        )
    return image
