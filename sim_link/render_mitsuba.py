"""The target path-traced by Mitsuba 3 (``flightpose synth --renderer mitsuba``), over the numpy backdrop.

The numpy rasterizer (``sim_link.render``) stays the ground truth: it gives the visible mask, the crop
box and the poses; this module replaces only the target's *shading and coverage* in that crop. The frame
is then composited exactly as the numpy backend composites its own layer (``L = L_bg·(1 − α) + C``,
``C`` premultiplied by α) over the backdrop the numpy backend draws for the same frame (Earth, stars,
Sun glare), and goes through the one sensor model (``sim_link.sensor``).

The scene, in the project's camera frame (x right, y down, z forward, mm):

- geometry: the target's mesh at (R, t), one Mitsuba mesh per material. A panel's material map
  (``sim_link.target.Panel``, 0.5 mm texels) becomes geometry: each run of equal texels along a row (and
  equal rows stacked) is a quad of that material, cut exactly at the texel edges the numpy lookup uses,
  so every texel keeps its material and colour;
- materials: the numpy model's (``sim_link.render``), each a Lambert term of the material's albedo plus
  its white Blinn-Phong lobe, as a ``blendbsdf`` of ``diffuse`` and a rough mirror (a ``roughconductor``
  without Fresnel) of Beckmann roughness α = sqrt(2 / (s + 2)) for the Blinn-Phong exponent s (Walter
  et al. 2007), the lobe's reflectance from the specular coefficient (:func:`lobe_reflectance`). Off the
  lobes a face has the numpy radiance; at a glint the lobes agree where the mirror incidence θ has
  cos²θ = :data:`LOBE_COS2` (a Blinn-Phong lobe times cos θ_i has no microfacet equivalent). What
  differs is the light transport: the path tracer casts shadows and interreflects, and the Earth's
  light and the ambient term reach the lobe too (the numpy model gives them a Lambert term only);
- lights: the Sun and the Earth's reflected light as directional emitters from the scene plan's
  directions, and the ambient term as a constant environment hidden from the camera. Irradiances are
  multiplied by π: ``Lights``' units make a white Lambertian face under irradiance 1 have radiance 1,
  Mitsuba's make it 1/π;
- camera: a pinhole with the frame's K. Mitsuba's camera looks along +z with +y up and +x to the left,
  so its to-world transform is diag(−1, −1, 1). Both sides use the pixel-edge convention (pixel k covers
  [k, k+1)): the horizontal field of view is 2·atan(W / 2 f_x) and the principal point offsets are
  ((W/2 − c_x) / W, (H/2 − c_y) / H), Mitsuba's sign (checked by the tests with an off-centre K);
- film: only the numpy crop is rendered (``crop_offset``, border samples included), with a tent filter
  of radius 1 px, the numpy anti-aliasing's filter, so the alpha channel is the same coverage measure.

``mitsuba`` is imported lazily, by :func:`mitsuba`, with the ``scalar_rgb`` variant (deterministic for
a seed; the LLVM variants need a JIT these CPUs do not run reliably). The onboard runtime never imports
this module (tests/test_layering.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .render import NEAR_MM, Lights, TargetLayer
from .target import PANEL_TEXEL_MM, TargetModel

VARIANT = "scalar_rgb"
#: cos²θ of the mirror incidence at which the Mitsuba lobe matches the numpy one (:func:`lobe_reflectance`)
LOBE_COS2 = 0.65


def mitsuba():
    """The ``mitsuba`` module with the scalar_rgb variant set; raises ImportError naming the extra."""
    try:
        import mitsuba as mi
    except ImportError as exc:
        raise ImportError(
            "--renderer mitsuba: expected the mitsuba package (pip install -c constraints.txt -e '.[render]'), "
            f"found none ({exc})"
        ) from exc
    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)
    return mi


def beckmann_alpha(shininess: float) -> float:
    """Beckmann roughness of the Blinn-Phong exponent s: α = sqrt(2 / (s + 2))."""
    return math.sqrt(2.0 / (float(shininess) + 2.0))


def _panel_quads(model: TargetModel, p_index: int) -> dict[int, list[np.ndarray]]:
    """The panel's material map as quads (4 model-frame corners each, counter-clockwise seen from
    outside), keyed by material: runs of equal texels along each row, consecutive equal rows merged."""
    p = model.panels[p_index]
    corners = model.vertices[model.faces[model.face_panel == p_index]].reshape(-1, 3)
    plane = float(np.median(corners[:, p.axis]))
    a_lo, a_hi = corners[:, p.a_axis].min(), corners[:, p.a_axis].max()
    b_lo, b_hi = corners[:, p.b_axis].min(), corners[:, p.b_axis].max()
    m = p.material_map
    rows, cols = m.shape

    # Texel (r, c) covers a in [origin_a + c·texel, + texel) (the last one clipped to the face), the
    # numpy lookup's floor((X_a − origin_a) / texel) clipped to the map.
    def a_edge(c):
        return float(np.clip(p.origin[0] + c * PANEL_TEXEL_MM, a_lo, a_hi))

    def b_edge(r):
        return float(np.clip(p.origin[1] + r * PANEL_TEXEL_MM, b_lo, b_hi))

    e_a, e_b = np.eye(3)[p.a_axis], np.eye(3)[p.b_axis]
    flip = float(np.cross(e_a, e_b) @ (p.sign * np.eye(3)[p.axis])) < 0
    out: dict[int, list[np.ndarray]] = {}
    r0 = 0
    while r0 < rows:
        r1 = r0 + 1
        while r1 < rows and np.array_equal(m[r1], m[r0]):
            r1 += 1
        row = m[r0]
        starts = np.concatenate([[0], np.flatnonzero(row[1:] != row[:-1]) + 1])
        ends = np.concatenate([starts[1:], [cols]])
        for c0, c1 in zip(starts, ends, strict=True):
            q = np.zeros((4, 3))
            q[:, p.axis] = plane
            q[:, p.a_axis] = [a_edge(c0), a_edge(c1), a_edge(c1), a_edge(c0)]
            q[:, p.b_axis] = [b_edge(r0), b_edge(r0), b_edge(r1), b_edge(r1)]
            out.setdefault(int(row[c0]), []).append(q[::-1] if flip else q)
        r0 = r1
    return out


_MESHES: list[tuple[TargetModel, dict]] = []  # the last model's meshes (a model holds arrays: no hash)


def material_meshes(model: TargetModel) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The target as one triangle mesh per material index: {material: (vertices (N, 3), faces (M, 3))},
    model frame, mm (cached for the last model: a model is immutable)."""
    if _MESHES and _MESHES[0][0] is model:
        return _MESHES[0][1]
    meshes = _material_meshes(model)
    _MESHES[:] = [(model, meshes)]
    return meshes


def _material_meshes(model: TargetModel) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    parts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for p_index in range(len(model.panels)):
        for mat, quads in _panel_quads(model, p_index).items():
            V = np.concatenate(quads)
            base = 4 * np.arange(len(quads))[:, None]
            F = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
            parts.setdefault(mat, []).append((V, F))
    loose = model.face_panel < 0
    for mat in np.unique(model.face_material[loose]):
        tri = model.faces[loose & (model.face_material == mat)]
        used, inverse = np.unique(tri.ravel(), return_inverse=True)
        parts.setdefault(int(mat), []).append((model.vertices[used], inverse.reshape(-1, 3)))
    out = {}
    for mat, items in sorted(parts.items()):
        offsets = np.cumsum([0] + [len(V) for V, _ in items[:-1]])
        out[mat] = (
            np.concatenate([V for V, _ in items]),
            np.concatenate([F + o for (_, F), o in zip(items, offsets, strict=True)]),
        )
    return out


def _rgb(bgr) -> list[float]:
    return [float(x) for x in np.asarray(bgr, float).reshape(3)[::-1]]


def lobe_reflectance(material) -> float:
    """The reflectance of the microfacet lobe that stands for the numpy model's Blinn-Phong term.

    The numpy term is the BRDF ``k_s (s + 8) / (8π²) · (n·h)^s`` (in Mitsuba's units, where a Lambertian
    face is ``albedo / π``); a Beckmann lobe of α = sqrt(2 / (s + 2)) and reflectance ``ρ`` is
    ``ρ (s + 2) / (8π) · (n·h)^s / (cos θ_i cos θ_o)`` near its peak. The two agree at the mirror
    incidence θ where ``ρ = k_s (s + 8) / (π (s + 2)) · cos²θ``; :data:`LOBE_COS2` is the geometric mean
    of cos²θ over the scene plan's glints (the Sun mostly behind the camera, ``sim_link.scene``), so a
    glint's lobe is LOBE_COS2 / cos²θ times the numpy one (×0.65 head-on, ×2.6 at 60°; with the Lambert
    term, a face at its glint measured 0.65–0.8× head-on and 2–2.6× at 60°)."""
    s = float(material.shininess)
    return LOBE_COS2 * float(material.specular) * (s + 8.0) / (math.pi * (s + 2.0))


def bsdf_dict(material) -> dict:
    """The Mitsuba BSDF of a sim_link.target.Material (module docstring): the numpy model's Lambert
    term plus its specular lobe (white), as a blend of ``diffuse`` and a rough mirror whose weight is
    the lobe's share, each component scaled by the inverse of its weight so the blend is their sum."""
    albedo = np.asarray(material.albedo, float)
    rho = lobe_reflectance(material)
    lambert = {"type": "diffuse", "reflectance": {"type": "rgb", "value": _rgb(albedo)}}
    if rho <= 0.0:
        return lambert
    w = rho / (rho + float(albedo.max()))
    lambert["reflectance"]["value"] = _rgb(albedo / (1.0 - w))
    return {
        "type": "blendbsdf",
        "weight": w,
        "lambert": lambert,
        "lobe": {
            "type": "roughconductor",
            "material": "none",
            "distribution": "beckmann",
            "alpha": beckmann_alpha(material.shininess),
            "specular_reflectance": {"type": "rgb", "value": [rho / w] * 3},
        },
    }


_BSDFS: dict = {}  # Material → Mitsuba BSDF, loaded once


def _bsdf(material):
    if material not in _BSDFS:
        _BSDFS[material] = mitsuba().load_dict(bsdf_dict(material))
    return _BSDFS[material]


def camera_dict(K: np.ndarray, width: int, height: int, box: tuple[int, int, int, int], spp: int) -> dict:
    """Mitsuba's perspective sensor for the project's K (pixel-edge convention), rendering ``box`` only."""
    mi = mitsuba()
    K = np.asarray(K, float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not math.isclose(fx, fy, rel_tol=1e-9) or abs(K[0, 1]) > 0:
        raise ValueError(
            f"K: expected square pixels without skew (fx == fy, K[0, 1] == 0), found fx {fx}, fy {fy}, "
            f"skew {K[0, 1]}"
        )
    x0, y0, x1, y1 = box
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": math.degrees(2.0 * math.atan(0.5 * width / fx)),
        "principal_point_offset_x": (0.5 * width - cx) / width,
        "principal_point_offset_y": (0.5 * height - cy) / height,
        "near_clip": NEAR_MM,
        "far_clip": 1e7,
        "to_world": mi.ScalarTransform4f().scale([-1.0, -1.0, 1.0]),
        "film": {
            "type": "hdrfilm",
            "width": int(width),
            "height": int(height),
            "crop_offset_x": int(x0),
            "crop_offset_y": int(y0),
            "crop_width": int(x1 - x0),
            "crop_height": int(y1 - y0),
            "sample_border": True,
            "pixel_format": "rgba",
            "rfilter": {"type": "tent"},
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


@dataclass(frozen=True)
class MitsubaRenderer:
    """Shades the target with Mitsuba's path tracer: ``spp`` samples per pixel, paths of at most
    ``max_depth`` segments (the target is nearly convex: a few bounces carry all its interreflection),
    on ``threads`` threads (None: every core; one per process when several processes render)."""

    spp: int = 64
    max_depth: int = 6
    threads: int | None = None

    def __post_init__(self):
        if int(self.spp) < 1:
            raise ValueError(f"spp: expected an integer >= 1, found {self.spp}")
        if int(self.max_depth) < 2:
            raise ValueError(f"max_depth: expected an integer >= 2 (direct light), found {self.max_depth}")

    def scene_dict(
        self,
        model: TargetModel,
        R: np.ndarray,
        t_mm: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        lights: Lights,
        box: tuple[int, int, int, int],
    ) -> dict:
        mi = mitsuba()
        import drjit as dr

        R = np.asarray(R, np.float64)
        t = np.asarray(t_mm, np.float64).reshape(3)
        scene = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": int(self.max_depth), "hide_emitters": True},
            "camera": camera_dict(K, width, height, box, self.spp),
        }
        for mat, (V, F) in material_meshes(model).items():
            props = mi.Properties()
            props["bsdf"] = _bsdf(model.materials[mat])
            props["face_normals"] = True
            mesh = mi.Mesh(f"material_{mat}", len(V), len(F), props=props)
            params = mi.traverse(mesh)
            params["vertex_positions"] = dr.scalar.ArrayXf((V @ R.T + t).astype(np.float32).ravel())
            params["faces"] = dr.scalar.ArrayXu(F.astype(np.uint32).ravel())
            params.update()
            scene[f"material_{mat}"] = mesh
        for name, direction, irradiance in (
            ("sun", lights.sun_dir, lights.sun_irradiance),
            ("earth", lights.earth_dir, lights.earth_irradiance),
        ):
            E = np.asarray(irradiance, float)
            if E.max() > 0:
                d = -np.asarray(direction, float)  # Mitsuba's: the direction the light travels
                scene[name] = {
                    "type": "directional",
                    "direction": [float(x) for x in d / np.linalg.norm(d)],
                    "irradiance": {"type": "rgb", "value": _rgb(math.pi * E)},
                }
        if np.asarray(lights.ambient, float).max() > 0:
            scene["ambient"] = {
                "type": "constant",
                "radiance": {"type": "rgb", "value": _rgb(lights.ambient)},
            }
        return scene

    def shade(
        self,
        model: TargetModel,
        R: np.ndarray,
        t_mm: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        lights: Lights,
        box: tuple[int, int, int, int],
        seed: int = 0,
    ) -> TargetLayer:
        """The target in ``box`` (x0, y0, x1, y1): premultiplied linear BGR radiance and coverage α. The
        layer's ``mask`` is α ≥ 1/2 (the numpy layer's mask stays the ground truth)."""
        x0, y0, x1, y1 = box
        if x1 <= x0 or y1 <= y0:
            z = np.zeros((0, 0), np.float32)
            return TargetLayer(box, np.zeros((0, 0, 3), np.float32), z, z.astype(bool))
        mi = mitsuba()
        if self.threads is not None:
            import drjit as dr

            dr.set_thread_count(int(self.threads))
        scene = mi.load_dict(self.scene_dict(model, R, t_mm, K, width, height, lights, box))
        img = np.array(mi.render(scene, seed=int(seed) & 0xFFFFFFFF), np.float32)
        color = np.ascontiguousarray(img[..., 2::-1])
        alpha = np.ascontiguousarray(img[..., 3])
        return TargetLayer(box, color, alpha, alpha >= 0.5)
