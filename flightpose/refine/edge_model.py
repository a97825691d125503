"""The target's edge model: its mesh as model-based refinement (``flightpose.refine.refiner``) sees it.

``EdgeModel`` is built once from the target's mesh — at export, where ``RefineSpec`` (the artifact's
``refine`` key) carries the mesh, and again at load from that key: the welded mesh, its
edges whose two faces meet at an angle (contour candidates), the face normals, per face the flat
region it belongs to (faces joined across non-crease edges: a box side and its panel grid, what the
shading test judges) and, per edge, the connected part it belongs to and that part's width (a thin
part — a tape antenna — is used only where it is wide enough on the image to have two separable
edges). It holds what does not change from frame to frame; the per-frame refinement lives beside it:
the samples, visibility and edge search in ``flightpose.refine.features``, the fit in
``flightpose.refine.solver``, their composition in ``flightpose.refine.refiner``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

REFINE_VERSION = 2


class RefineSpec(BaseModel):
    """The artifact's ``refine`` key: the target's mesh for model-based refinement, and
    what the shipping step measured of it. Absent: the runtime does not refine."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    version: int = REFINE_VERSION
    vertices_mm: list[tuple[float, float, float]]
    faces: list[tuple[int, int, int]]
    #: two faces meeting at more than this angle make a contour-candidate edge
    crease_deg: float = Field(20.0, gt=0.0, lt=180.0)
    #: the camera's response: stored value = 255·(linear)^(1/gamma); 1.0 for a linear camera
    response_gamma: float = Field(2.0, gt=0.0)
    #: the factors (rotation block, translation block) on the refined pose's covariance that make its
    #: NEES consistent, Σ_cal = D Σ D with D = diag(√a ×3, √b ×3) (fitted on validation poses)
    covariance_scales: tuple[float, float] = (1.0, 1.0)
    #: how the scales were fitted: data, poses, NEES before and after (documentation)
    covariance_fit: dict = Field(default_factory=dict)
    #: the image edge's offset outward of the silhouette at the pose (pixels of the level) against the
    #: target's apparent diameter (pixels of the level), measured on validation frames at their true
    #: poses: a narrow bright band at the edge (the frame's rails) under the optics blur moves the
    #: derivative's peak outward; empty: none
    edge_bias: list[tuple[float, float]] = Field(default_factory=list)
    #: the band of another material along the faces' edges (the frame's rails), mm, for the edge's
    #: profile model (``flightpose.refine.edge_search``; fitted on validation by ``export.refine_spec``); 0:
    #: the bare gradient peak
    edge_band_mm: float = Field(0.0, ge=0.0)
    #: whether the runtime refines by default (the shipping step's measured choice)
    enabled: bool = True
    fitted_on: dict = Field(default_factory=dict)


def _components(n: int, pairs) -> np.ndarray:
    """Labels 0..k−1 of the connected components of ``n`` nodes joined by ``pairs`` (union-find; each
    pair (x, y) hangs x's tree under y's root), numbered in the order of their roots."""
    parent = np.arange(n)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for x, y in pairs:
        parent[root(x)] = root(y)
    return np.unique([root(i) for i in range(n)], return_inverse=True)[1].reshape(-1)


def _weld(v: np.ndarray, f: np.ndarray, weld_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices within ``weld_mm`` made one (the body's panels are separate grids), faces re-indexed."""
    keys = np.round(v / weld_mm).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return v[first], inverse.reshape(-1)[f]


def _drop_degenerate(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces of non-zero area and their unit normals (outward by the winding)."""
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area2 = np.linalg.norm(nrm, axis=1)
    return f[area2 > 1e-9], nrm[area2 > 1e-9] / area2[area2 > 1e-9, None]


def _crease_edges(
    f: np.ndarray, nrm: np.ndarray, crease_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The contour-candidate edges — (edges, edge_faces, edge_opposite) — and the faces' flat regions.

    An edge is a candidate where its two faces meet at more than ``crease_deg`` or it borders one face."""
    # every directed half-edge (a, b) of face k, with the face's third vertex
    he = np.concatenate([f[:, [0, 1, 2]], f[:, [1, 2, 0]], f[:, [2, 0, 1]]])
    face_of = np.tile(np.arange(len(f)), 3)
    lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
    order = np.lexsort((face_of, hi, lo))
    lo, hi, face_of, third = lo[order], hi[order], face_of[order], he[order, 2]
    start = np.flatnonzero(np.r_[True, (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])])
    count = np.diff(np.r_[start, len(lo)])
    # an edge of one face (an open border) pairs the face with itself: a contour candidate whenever
    # that face is seen; an edge of more than two faces (parts touching) keeps its first two
    second = np.where(count >= 2, start + 1, start)
    f0, f1 = face_of[start], face_of[second]
    cos = np.einsum("ij,ij->i", nrm[f0], nrm[f1])
    keep = (count == 1) | (cos < math.cos(math.radians(crease_deg)))
    # flat regions (a box side and its panel grid): faces joined across the edges that are no crease
    face_region = _components(len(f), zip(f0[~keep], f1[~keep], strict=True))
    edges = np.stack([lo[start], hi[start]], 1)[keep]
    edge_faces = np.stack([f0, f1], 1)[keep]
    edge_opposite = np.stack([third[start], third[second]], 1)[keep]
    return edges, edge_faces, edge_opposite, face_region


def _parts(v: np.ndarray, f: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The connected part of each vertex (faces sharing a vertex), each vertex's part width (the
    part's second-smallest extent) and, per part, whether it is convex."""
    part = _components(len(v), ((x, a) for a, b, c in f for x in (b, c)))
    width = np.zeros(len(v))
    convex = np.zeros(part.max() + 1, bool)
    for p in range(part.max() + 1):
        ext = np.sort(np.ptp(v[part == p], axis=0))
        width[part == p] = ext[1]
        # convex: every vertex of the part on the inner side of each of its face planes
        pf = f[part[f[:, 0]] == p]
        pn = nrm[part[f[:, 0]] == p]
        off = np.einsum("fvk,fk->fv", v[part == p][None, :, :] - v[pf[:, 0]][:, None, :], pn)
        convex[p] = bool(np.all(off <= 1e-6 * max(ext[-1], 1.0)))
    return part, width, convex


@dataclass(frozen=True)
class EdgeModel:
    """The welded mesh and its contour-candidate edges (see the module docstring)."""

    vertices: np.ndarray  # (V, 3) mm
    faces: np.ndarray  # (F, 3)
    face_normals: np.ndarray  # (F, 3) unit, outward
    edges: np.ndarray  # (E, 2) vertex indices
    edge_faces: np.ndarray  # (E, 2) the two faces of each edge
    edge_opposite: np.ndarray  # (E, 2) per face of the edge, its vertex off the edge
    edge_width_mm: np.ndarray  # (E,) the width of the edge's connected part (second-smallest extent)
    vertex_part: np.ndarray  # (V,) connected part of each vertex, 0..P-1
    part_convex: np.ndarray  # (P,) bool: the part is convex (its silhouette is its vertices' hull)
    face_region: np.ndarray  # (F,) the flat region of each face: faces joined across non-crease edges
    response_gamma: float = 2.0

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(F, 3) each face's centroid (model frame): a pose moves them as it moves the vertices."""
        return self.vertices[self.faces].mean(1)

    @cached_property
    def part_vertices(self) -> tuple[np.ndarray, ...]:
        """Per connected part, its vertices' indices."""
        return tuple(np.flatnonzero(self.vertex_part == p) for p in range(len(self.part_convex)))

    @classmethod
    def from_mesh(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        crease_deg: float = 20.0,
        weld_mm: float = 1e-3,
        response_gamma: float = 2.0,
    ) -> EdgeModel:
        """The edge model of a triangle mesh (mm): welded, its zero-area faces dropped, its crease and
        border edges, flat regions and connected parts found."""
        v, f = _weld(np.asarray(vertices, np.float64), np.asarray(faces, np.int64).reshape(-1, 3), weld_mm)
        f, nrm = _drop_degenerate(v, f)
        edges, edge_faces, edge_opposite, face_region = _crease_edges(f, nrm, crease_deg)
        part, width, convex = _parts(v, f, nrm)
        return cls(
            v,
            f,
            nrm,
            edges,
            edge_faces,
            edge_opposite,
            width[edges[:, 0]],
            part,
            convex,
            face_region,
            float(response_gamma),
        )

    @classmethod
    def from_spec(cls, spec: RefineSpec) -> EdgeModel:
        return cls.from_mesh(
            np.asarray(spec.vertices_mm), np.asarray(spec.faces), spec.crease_deg, 1e-3, spec.response_gamma
        )

    def to_spec(self, **kwargs) -> RefineSpec:
        """This model as the artifact's refinement key (vertices to 1 µm)."""
        return RefineSpec(
            vertices_mm=np.round(self.vertices, 4).tolist(),
            faces=self.faces.tolist(),
            response_gamma=self.response_gamma,
            **kwargs,
        )
