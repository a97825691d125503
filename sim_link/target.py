"""The simulated target: a 1U CubeSat modelled on SwissCube, as a triangle mesh with materials.

Model frame (mm): origin at the body centre, z along the long (113.5 mm) axis. The body is a box whose
six faces are *panels*: flat faces whose material varies over the face through a material map
(aluminium frame rails, solar cells with busbars, PCB, markings), looked up from the model-frame
point at render time. Everything else (four deployed tape antennas, the payload lens, a connector)
is geometry with one material per triangle. The markings, the off-centre lens, the connector and the
unequal antenna lengths make the object asymmetric, so a pose is recoverable from any view.

``write_models`` writes the BOP model files: ``models/obj_000001.ply`` (mm, binary little-endian,
vertex colours), ``models/models_info.json`` and ``swisscube_bbox.json`` (the 8 corners of the mesh's
axis-aligned box, in the order of ``flightpose.core.geometry.bbox_corners``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from flightpose.core.geometry import bbox_corners

#: Body size (mm). 97.4 × 97.4 × 113.5: body diagonal 178.48 mm, SwissCube's published d = 178.46 (docs/method.md).
BODY_SIZE_MM = (97.4, 97.4, 113.5)
OBJ_ID = 1
#: Material-map resolution on the panels (mm per texel).
PANEL_TEXEL_MM = 0.5
#: Body-face grid of the written PLY (denser vertices for ADD; same surface as the rendered mesh).
PLY_SUBDIVISIONS = 4


@dataclass(frozen=True)
class Material:
    """Lambert + Blinn-Phong parameters. albedo is linear BGR in [0, 1]."""

    name: str
    albedo: tuple[float, float, float]
    specular: float
    shininess: float


MATERIALS: tuple[Material, ...] = (
    Material("aluminium_frame", (0.52, 0.53, 0.55), 0.45, 40.0),  # 0 bare rails
    Material("solar_cell", (0.16, 0.05, 0.03), 0.85, 180.0),  # 1 cover glass over GaAs
    Material("busbar", (0.60, 0.62, 0.65), 0.6, 60.0),  # 2 silver cell contacts
    Material("pcb", (0.06, 0.12, 0.05), 0.15, 20.0),  # 3 green solder mask
    Material("marking_yellow", (0.05, 0.70, 0.85), 0.10, 10.0),  # 4
    Material("marking_white", (0.85, 0.85, 0.85), 0.10, 10.0),  # 5
    Material("marking_red", (0.06, 0.08, 0.75), 0.10, 10.0),  # 6
    Material("kapton_gold", (0.05, 0.35, 0.70), 0.70, 50.0),  # 7 kapton / gold foil
    Material("tape_antenna", (0.62, 0.62, 0.60), 0.55, 70.0),  # 8 steel measuring tape
    Material("lens_glass", (0.03, 0.02, 0.02), 1.00, 400.0),  # 9 payload optics
    Material("anodised_black", (0.04, 0.04, 0.04), 0.30, 30.0),  # 10 lens barrel
    Material("connector_gold", (0.10, 0.45, 0.75), 0.80, 80.0),  # 11
)
_M = {m.name: i for i, m in enumerate(MATERIALS)}


@dataclass(frozen=True)
class Panel:
    """A body face: axis-aligned plane ``X[axis] = sign·half`` with a material map over (a, b)."""

    axis: int
    sign: float
    a_axis: int
    b_axis: int
    origin: tuple[float, float]  # model coords (a, b) of texel (0, 0)
    material_map: np.ndarray = field(repr=False)  # (rows along b, cols along a) uint8 material index


@dataclass(frozen=True)
class TargetModel:
    """A triangle mesh (mm) with, per triangle, a material index or a panel index (>= 0 wins)."""

    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) int64, counter-clockwise seen from outside
    face_material: np.ndarray  # (M,) int, index into MATERIALS (used where face_panel < 0)
    face_panel: np.ndarray  # (M,) int, index into panels or -1
    panels: tuple[Panel, ...]
    materials: tuple[Material, ...]
    diameter: float  # body diagonal (mm), the d of the paper

    @property
    def face_normals(self) -> np.ndarray:
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @property
    def corners(self) -> np.ndarray:
        """The 8 keypoints: corners of the mesh's axis-aligned box (geometry.bbox_corners order)."""
        return bbox_corners(self.vertices)


class _MeshBuilder:
    def __init__(self):
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.material: list[np.ndarray] = []
        self.panel: list[np.ndarray] = []
        self._n = 0

    def add(self, vertices, faces, material: int = 0, panel: int = -1) -> None:
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        self.vertices.append(vertices)
        self.faces.append(faces + self._n)
        self.material.append(np.full(len(faces), material, np.int64))
        self.panel.append(np.full(len(faces), panel, np.int64))
        self._n += len(vertices)

    def build(self):
        return (
            np.concatenate(self.vertices),
            np.concatenate(self.faces),
            np.concatenate(self.material),
            np.concatenate(self.panel),
        )


def _grid_face(axis: int, sign: float, half: np.ndarray, n: int):
    """A subdivided box face (n × n quads), wound counter-clockwise seen from outside."""
    a, b = [i for i in range(3) if i != axis]
    # (a, b, axis) must be right-handed for +sign to face outwards with CCW winding.
    if np.linalg.det(np.eye(3)[[a, b, axis]]) * sign < 0:
        a, b = b, a
    g = np.linspace(-1.0, 1.0, n + 1)
    uu, vv = np.meshgrid(g, g, indexing="ij")
    p = np.zeros(((n + 1) ** 2, 3))
    p[:, axis] = sign
    p[:, a] = uu.ravel()
    p[:, b] = vv.ravel()
    faces = []
    for i in range(n):
        for j in range(n):
            q = i * (n + 1) + j
            faces += [(q, q + n + 1, q + n + 2), (q, q + n + 2, q + 1)]
    return p * half, np.asarray(faces)


def box(center, size) -> tuple[np.ndarray, np.ndarray]:
    """A closed box: 8 vertices, 12 outward counter-clockwise triangles."""
    c, h = np.asarray(center, float), np.asarray(size, float) / 2
    v = (
        np.array(
            [
                [(-1) ** (1 - (i >> 2 & 1)), (-1) ** (1 - (i >> 1 & 1)), (-1) ** (1 - (i & 1))]
                for i in range(8)
            ],
            float,
        )
        * h
        + c
    )
    # vertex i = 4 bx + 2 by + bz
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for q in quads:
        f += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
    return v, np.asarray(f)


def cylinder(center, radius: float, height: float, segments: int = 16):
    """A closed cylinder along +z from ``center`` (its base), ``height`` tall: (v, side faces, top cap)."""
    c = np.asarray(center, float)
    ang = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(segments)], 1)
    v = np.concatenate([ring + c, ring + c + [0, 0, height], [c, c + [0, 0, height]]])
    bot, top = 2 * segments, 2 * segments + 1
    side, caps = [], []
    for k in range(segments):
        k1 = (k + 1) % segments
        side += [(k, k1, segments + k1), (k, segments + k1, segments + k)]
        caps += [(top, segments + k, segments + k1)]
        side += [(bot, k1, k)]  # bottom cap sits on the body, hidden: give it the barrel material
    return v, np.asarray(side), np.asarray(caps)


def _panel_maps(half: np.ndarray) -> tuple[Panel, ...]:
    """Six faces: rails along the edges, two solar cells with busbars, and a per-face marking."""
    panels = []
    for axis in (0, 1, 2):
        for sign in (1.0, -1.0):
            a, b = [i for i in range(3) if i != axis]
            wa, wb = 2 * half[a], 2 * half[b]
            cols, rows = int(math.ceil(wa / PANEL_TEXEL_MM)), int(math.ceil(wb / PANEL_TEXEL_MM))
            xa = -half[a] + (np.arange(cols) + 0.5) * PANEL_TEXEL_MM  # model coord per column
            xb = -half[b] + (np.arange(rows) + 0.5) * PANEL_TEXEL_MM  # per row
            A, B = np.meshgrid(xa, xb)
            m = np.full((rows, cols), _M["pcb"], np.uint8)
            rail = 5.5
            edge = (np.abs(A) > half[a] - rail) | (np.abs(B) > half[b] - rail)
            if axis != 2:
                # Side faces: two cells stacked along z, 38 mm tall, with a 4 mm gap.
                cell = (np.abs(A) < half[a] - rail - 3) & (np.abs(np.abs(B) - 22.0) < 19.0)
                bus = cell & ((np.abs(np.abs(B) - 22.0) > 17.5) | (np.mod(A + 100, 12.0) < 0.6))
            else:
                # Top/bottom: one square cell.
                cell = (np.abs(A) < half[a] - rail - 3) & (np.abs(B) < half[b] - rail - 3)
                bus = cell & (np.abs(np.abs(A) - (half[a] - rail - 4.0)) < 0.6)
            m[cell] = _M["solar_cell"]
            m[bus] = _M["busbar"]
            m[edge] = _M["aluminium_frame"]
            # Distinct markings: each face is recognisable and none is mirror-symmetric.
            key = (axis, sign)
            if key == (0, 1.0):  # +X: yellow square, upper left, and a small white dot
                m[(np.abs(A + 25) < 8) & (np.abs(B - 44) < 6)] = _M["marking_yellow"]
                m[(A - 30) ** 2 + (B + 46) ** 2 < 16] = _M["marking_white"]
            elif key == (0, -1.0):  # -X: white "L"
                lshape = ((np.abs(A - 15) < 3) & (np.abs(B - 40) < 10)) | (
                    (np.abs(A - 22) < 10) & (np.abs(B - 32) < 3)
                )
                m[lshape] = _M["marking_white"]
            elif key == (1, 1.0):  # +Y: red triangle
                m[(B > -50) & (B < -38) & (np.abs(A - 20) < (B + 50) * 0.8)] = _M["marking_red"]
            elif key == (1, -1.0):  # -Y: kapton strip along one side (connector sits here too)
                m[(np.abs(A + 30) < 6) & (np.abs(B) < 45)] = _M["kapton_gold"]
            elif key == (2, 1.0):  # +Z (payload face): orange corner flag
                m[(A > 20) & (B > 20) & (A + B < 62) & ~edge] = _M["marking_yellow"]
            else:  # -Z (antenna face): gold foil disc, off centre
                m[(A + 12) ** 2 + (B - 10) ** 2 < 22**2] = _M["kapton_gold"]
            panels.append(Panel(axis, sign, a, b, (-half[a], -half[b]), m))
    return tuple(panels)


@lru_cache(maxsize=1)
def build_swisscube(subdivisions: int = 1) -> TargetModel:
    """The SwissCube-like target (cached: the mesh is immutable).

    ``subdivisions`` splits each body face into a grid; it changes the vertex set (what ADD samples)
    but not the surface. The renderer uses 1 (fewest triangles); the PLY is written with 4.
    """
    half = np.asarray(BODY_SIZE_MM) / 2
    panels = _panel_maps(half)
    mb = _MeshBuilder()
    for p_index, p in enumerate(panels):
        v, f = _grid_face(p.axis, p.sign, half, subdivisions)
        mb.add(v, f, panel=p_index)
    # Four deployed tape antennas at the -Z end, unequal lengths (VHF long, UHF short), 5 mm wide,
    # 0.6 mm thick steel tape, leaving the body 6 mm above the bottom face.
    z = -half[2] + 6.0
    tape_w, tape_t = 5.0, 0.6
    for direction, length, offset in (
        ((1, 0), 78.0, 28.0),
        ((-1, 0), 78.0, -28.0),
        ((0, 1), 46.0, -28.0),
        ((0, -1), 46.0, 28.0),
    ):
        dx, dy = direction
        root = half[0] - 8.0  # starts inside the body, so there is no gap at the root
        mid = root + length / 2
        if dx:
            c, s = (dx * mid, offset, z), (length, tape_w, tape_t)
        else:
            c, s = (offset, dy * mid, z), (tape_w, length, tape_t)
        v, f = box(c, s)
        mb.add(v, f, material=_M["tape_antenna"])
    # Payload lens on +Z, off centre: barrel and glass.
    v, side, caps = cylinder((14.0, -12.0, half[2] - 1.0), 13.0, 7.0, segments=12)
    mb.add(v, side, material=_M["anodised_black"])
    mb.add(v, caps, material=_M["lens_glass"])
    # Umbilical connector on -Y.
    v, f = box((22.0, -half[1] - 2.0, -30.0), (22.0, 6.0, 9.0))
    mb.add(v, f, material=_M["connector_gold"])
    vertices, faces, material, panel = mb.build()
    diameter = float(np.linalg.norm(BODY_SIZE_MM))
    return TargetModel(vertices, faces, material, panel, panels, MATERIALS, diameter)


def face_colors_rgb(model: TargetModel) -> np.ndarray:
    """A representative sRGB colour per vertex (for the PLY): the mean albedo of its material."""
    albedo = np.array([m.albedo for m in model.materials])
    per_face = albedo[model.face_material].copy()
    for i, p in enumerate(model.panels):
        counts = np.bincount(p.material_map.ravel(), minlength=len(albedo))
        per_face[model.face_panel == i] = counts @ albedo / counts.sum()
    vcol = np.zeros((len(model.vertices), 3))
    vcol[model.faces.ravel()] = np.repeat(per_face, 3, axis=0)
    rgb = vcol[:, ::-1] ** (1 / 2.2) * 255
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def models_info(model: TargetModel) -> dict:
    """models_info.json content: {"1": {diameter, min_x..z, size_x..z}} (mm). diameter is the body's."""
    lo, hi = model.vertices.min(0), model.vertices.max(0)
    info = {"diameter": round(model.diameter, 6)}
    for k, ax in enumerate("xyz"):
        info[f"min_{ax}"] = round(float(lo[k]), 6)
    for k, ax in enumerate("xyz"):
        info[f"size_{ax}"] = round(float(hi[k] - lo[k]), 6)
    return {str(OBJ_ID): info}


def ply_bytes(model: TargetModel) -> bytes:
    """The mesh as a binary little-endian PLY: float x y z, uchar red green blue; int triangles."""
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment flightpose sim_link SwissCube-like target, mm",
            f"element vertex {len(model.vertices)}",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            f"element face {len(model.faces)}",
            "property list uchar int vertex_indices",
            "end_header",
            "",
        ]
    )
    v = np.zeros(
        len(model.vertices),
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )
    v["x"], v["y"], v["z"] = model.vertices.T
    v["red"], v["green"], v["blue"] = face_colors_rgb(model).T
    f = np.zeros(len(model.faces), [("n", "u1"), ("v", "<i4", (3,))])
    f["n"], f["v"] = 3, model.faces
    return header.encode("ascii") + v.tobytes() + f.tobytes()


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file so that it is either absent or complete (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def write_models(out_dir: str | Path, model: TargetModel | None = None) -> None:
    """Write models/obj_000001.ply, models/models_info.json and swisscube_bbox.json under out_dir."""
    model = model or build_swisscube(PLY_SUBDIVISIONS)
    out = Path(out_dir)
    write_atomic(out / "models" / f"obj_{OBJ_ID:06d}.ply", ply_bytes(model))
    info = json.dumps(models_info(model), indent=2) + "\n"
    write_atomic(out / "models" / "models_info.json", info.encode())
    corners = [[round(float(c), 6) for c in row] for row in model.corners]
    write_atomic(out / "swisscube_bbox.json", (json.dumps(corners) + "\n").encode())
