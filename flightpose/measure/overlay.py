"""Pictures of poses: the target's box projected on its frame (the estimate, and the truth where it is
known), the frame's status and errors written on it, and a contact sheet of the frames near → far.

``flightpose eval --overlay DIR``, ``flightpose replay --overlay DIR`` and ``flightpose demo --overlay
DIR`` write them. The box is the tight axis-aligned box of the target's mesh in the model frame (the
network's eight keypoints are the same box), projected with the frame's K in the protocol's
convention: pixel-edge coordinates, pixel k covering [k, k + 1), so OpenCV's pixel-centre drawing is
half a pixel off it (``_to_cv``).

Each picture is the full frame with, where the target is small on it, a zoomed inset of the target
(top right); the contact sheet shows each frame's crop around the target, labelled, nearest first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

ESTIMATE_OK = (80, 220, 60)  # BGR: the estimate within ADD-0.1d of the truth (or no truth known)
ESTIMATE_OFF = (40, 140, 255)  # ... outside it
TRUTH = (255, 255, 255)
TEXT = (255, 255, 255)
INSET_BELOW_PX = 200  # a target smaller than this on the frame gets a zoomed inset
THUMB_PX = 256  # contact-sheet cell side


def box_corners(vertices_mm: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of the tight axis-aligned box of ``vertices_mm`` (N, 3), model frame."""
    v = np.asarray(vertices_mm, np.float64).reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    return np.array(
        [[(lo, hi)[i >> 2 & 1][0], (lo, hi)[i >> 1 & 1][1], (lo, hi)[i & 1][2]] for i in range(8)]
    )


def box_edges(corners: np.ndarray) -> list[tuple[int, int]]:
    """The 12 edges of a box given by its corners: the pairs that differ along one axis only."""
    c = np.asarray(corners, np.float64)
    span = np.ptp(c, axis=0)
    tol = 1e-6 * max(float(span.max()), 1e-9)
    edges = []
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            if int(np.sum(np.abs(c[i] - c[j]) > tol)) == 1:
                edges.append((i, j))
    return edges


def project(points_mm: np.ndarray, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray) -> np.ndarray | None:
    """Pixels (N, 2, pixel-edge coordinates) of model points at pose (R, t); None when any point lies
    at or behind the camera's plane."""
    X = np.asarray(points_mm, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t_mm, np.float64)
    if np.any(X[:, 2] <= 1e-6):
        return None
    K = np.asarray(K, np.float64).reshape(3, 3)
    return X[:, :2] / X[:, 2:3] * np.diag(K)[:2] + K[:2, 2]


def _to_cv(uv: np.ndarray, shift: int = 4) -> np.ndarray:
    """Pixel-edge coordinates → OpenCV's fixed-point pixel-centre coordinates (``shift`` fraction bits)."""
    return np.round((uv - 0.5) * (1 << shift)).astype(np.int64)


def draw_box(image: np.ndarray, uv: np.ndarray, edges, color, thickness: int = 2) -> None:
    """Draw the projected box (corners ``uv``) on ``image`` in place, anti-aliased, sub-pixel."""
    q = _to_cv(uv)
    for i, j in edges:
        p0, p1 = (int(q[i, 0]), int(q[i, 1])), (int(q[j, 0]), int(q[j, 1]))
        cv2.line(image, p0, p1, color, thickness, cv2.LINE_AA, shift=4)


def _text_block(image: np.ndarray, lines: Sequence[str], origin=(8, 8), scale: float | None = None) -> None:
    """White lines of text on a dark band, top left."""
    if not lines:
        return
    h = image.shape[0]
    scale = scale or max(0.4, h / 1400.0)
    thick = max(1, int(round(scale * 2)))
    sizes = [cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0] for s in lines]
    lh = int(max(s[1] for s in sizes) * 1.7)
    x0, y0 = origin
    w = max(s[0] for s in sizes) + 12
    sub = image[y0 : y0 + lh * len(lines) + 8, x0 : x0 + w]
    sub[:] = (sub * 0.35).astype(image.dtype)
    for k, s in enumerate(lines):
        y = y0 + 4 + lh * (k + 1) - lh // 4
        cv2.putText(image, s, (x0 + 6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT, thick, cv2.LINE_AA)


@dataclass
class Shot:
    """One frame to picture: the image (BGR or grey uint8), its K, the estimate and the truth (each
    (R, t_mm) or None), the text lines, the true or estimated depth along the optical axis (orders the
    sheet, in the file names and labels in target diameters, as eval's depth bins) and a name."""

    image: np.ndarray
    K: np.ndarray
    estimate: tuple[np.ndarray, np.ndarray] | None
    truth: tuple[np.ndarray, np.ndarray] | None = None
    lines: list[str] = field(default_factory=list)
    depth_mm: float = float("nan")
    name: str = "frame"
    good: bool | None = None  # within ADD-0.1d of the truth (None: unknown)


def target_window(uv_sets: Sequence[np.ndarray | None], shape_hw, min_px: int = 48) -> tuple[int, int, int]:
    """A square (x0, y0, side) around the projected boxes, twice their extent, inside the frame."""
    h, w = shape_hw
    pts = [u for u in uv_sets if u is not None]
    if not pts:
        side = min(h, w)
        return (w - side) // 2, (h - side) // 2, side
    P = np.concatenate(pts)
    lo, hi = P.min(0), P.max(0)
    centre = 0.5 * (lo + hi)
    side = int(min(min(h, w), max(min_px, 2.0 * float(np.max(hi - lo)))))
    x0 = int(np.clip(round(centre[0] - side / 2), 0, w - side))
    y0 = int(np.clip(round(centre[1] - side / 2), 0, h - side))
    return x0, y0, side


def render(shot: Shot, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The annotated full frame and the target's crop (``THUMB_PX`` square), both BGR uint8."""
    img = shot.image if shot.image.ndim == 3 else cv2.cvtColor(shot.image, cv2.COLOR_GRAY2BGR)
    img = np.ascontiguousarray(img).copy()
    edges = box_edges(corners)
    uv_true = project(corners, shot.K, *shot.truth) if shot.truth is not None else None
    uv_est = project(corners, shot.K, *shot.estimate) if shot.estimate is not None else None
    thick = max(1, int(round(img.shape[0] / 512)))
    x0, y0, side = target_window([uv_true, uv_est], img.shape[:2])
    clean = img[y0 : y0 + side, x0 : x0 + side].copy()
    colour = ESTIMATE_OFF if shot.good is False else ESTIMATE_OK
    if uv_true is not None:
        draw_box(img, uv_true, edges, TRUTH, 1)
    if uv_est is not None:
        draw_box(img, uv_est, edges, colour, thick)
    # the crop, drawn at its own scale so the lines stay thin on a small target
    zoom = THUMB_PX / side
    crop = cv2.resize(
        clean, (THUMB_PX, THUMB_PX), interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR
    )
    for uv, c, k in ((uv_true, TRUTH, 1), (uv_est, colour, 2)):
        if uv is not None:
            draw_box(crop, (uv - (x0, y0)) * zoom, edges, c, k)
    if side * 0.5 < INSET_BELOW_PX and img.shape[0] >= 2 * THUMB_PX:  # a small target: zoomed inset
        H, W = img.shape[:2]
        img[8 : 8 + THUMB_PX, W - 8 - THUMB_PX : W - 8] = crop
        cv2.rectangle(img, (W - 9 - THUMB_PX, 7), (W - 8, 8 + THUMB_PX), TEXT, 1)
    _text_block(img, shot.lines)
    return img, crop


def contact_sheet(crops: Sequence[np.ndarray], labels: Sequence[str], columns: int = 6) -> np.ndarray:
    """The crops in a grid, row by row, each labelled below."""
    n = len(crops)
    columns = max(1, min(columns, n))
    rows = math.ceil(n / columns)
    band = 22
    sheet = np.zeros((rows * (THUMB_PX + band), columns * THUMB_PX, 3), np.uint8)
    for k, (crop, label) in enumerate(zip(crops, labels, strict=True)):
        r, c = divmod(k, columns)
        y, x = r * (THUMB_PX + band), c * THUMB_PX
        sheet[y : y + THUMB_PX, x : x + THUMB_PX] = crop
        cv2.putText(
            sheet, label, (x + 4, y + THUMB_PX + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, TEXT, 1, cv2.LINE_AA
        )
    return sheet


def pick(depths_mm: Sequence[float], count: int) -> list[int]:
    """``count`` indices spread evenly over the frames ordered by depth, nearest first (all when fewer)."""
    order = [i for i in np.argsort(np.asarray(depths_mm, np.float64), kind="stable")]
    if count >= len(order):
        return order
    at = np.linspace(0, len(order) - 1, count).round().astype(int)
    return [order[i] for i in at]


def write(
    directory: str | Path, shots: Sequence[Shot], corners: np.ndarray, diameter_mm: float
) -> list[Path]:
    """Write each shot as ``NNN_<depth>d_<name>.jpg`` (nearest first) and ``contact_sheet.png`` into
    ``directory`` (made if missing); returns the paths written, the sheet last."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    shots = sorted(shots, key=lambda s: (math.isnan(s.depth_mm), s.depth_mm))
    paths, crops, labels = [], [], []
    for k, s in enumerate(shots):
        frame, crop = render(s, corners)
        d = s.depth_mm / diameter_mm if diameter_mm > 0 else float("nan")
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in s.name)[-60:]
        path = out / f"{k:03d}_{d:04.1f}d_{stem}.jpg"
        cv2.imwrite(str(path), frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
        paths.append(path)
        crops.append(crop)
        labels.append(f"{d:.1f} d  " + (s.lines[0] if s.lines else ""))
    if crops:
        sheet = out / "contact_sheet.png"
        cv2.imwrite(str(sheet), contact_sheet(crops, labels))
        paths.append(sheet)
    return paths


def error_lines(status: str, path: str, errors: dict | None, diameter_mm: float) -> list[str]:
    """The text on a frame: its status and path, then (with the truth) ADD in diameters, the rotation
    error and the range error."""
    head = f"{status}" + (f" ({path})" if path else "")
    if not errors or errors.get("add_mm") is None:
        return [head]
    add_d = errors["add_mm"] / diameter_mm
    lines = [head, f"ADD {add_d:.3f} d  rot {errors['rot_deg']:.2f} deg"]
    if errors.get("range_err") is not None:
        lines.append(f"range {100 * errors['range_err']:+.2f} %")
    return lines


def add_arguments(parser, whose: str = "the estimated box") -> None:
    """``--overlay DIR`` and ``--overlay-count N`` on a command's parser (eval, replay, demo)."""
    parser.add_argument(
        "--overlay",
        metavar="DIR",
        help=f"write frames with {whose} (green within ADD-0.1d, orange outside, the true one white), "
        "their status and errors, and DIR/contact_sheet.png near → far",
    )
    parser.add_argument(
        "--overlay-count",
        type=int,
        default=24,
        metavar="N",
        help="frames pictured with --overlay, spread evenly over the depths (default: %(default)s)",
    )


def range_error(t_mm, t_true_mm) -> float | None:
    """Relative range error of an estimate (None without one)."""
    if t_mm is None:
        return None
    return float(np.linalg.norm(t_mm) / np.linalg.norm(t_true_mm) - 1.0)
