"""sim_link.render_mitsuba: the Mitsuba 3 backend sees the same target as the numpy rasterizer (its
silhouette is the ground-truth mask), through the same camera convention; its sets shard and resume as
the numpy backend's; the numpy backend never imports mitsuba."""

import hashlib
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from sim_link.render import Lights, render_target
from sim_link.scene import SceneConfig, SceneSampler, frame_lights, render_frame
from sim_link.target import MATERIALS, TargetModel, build_swisscube

mi = pytest.importorskip("mitsuba", reason="the mitsuba package is not installed (pip extra 'render')")

from sim_link.render_mitsuba import MitsubaRenderer, bsdf_dict, material_meshes  # noqa: E402
from sim_link.synth import generate  # noqa: E402


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _near_state(size: int, seed: int, index: int):
    cfg = replace(SceneConfig().with_size(size), depth_range_d=(1.0, 1.3))
    return cfg, SceneSampler(cfg, seed).sequence(1, 2, index)[0]


def _silhouettes(cfg, state, K=None, spp=16):
    model = build_swisscube()
    K = cfg.K if K is None else K
    lights = frame_lights(state)
    w, h = cfg.width, cfg.height
    layer = render_target(model, state.R, state.t_mm, K, w, h, lights)
    shaded = MitsubaRenderer(spp=spp).shade(model, state.R, state.t_mm, K, w, h, lights, layer.box, seed=3)
    assert shaded.box == layer.box and shaded.alpha.shape == layer.alpha.shape
    return layer, shaded


def test_silhouette_is_the_numpy_mask():
    """A near target at 160², 16 spp: the Mitsuba alpha ≥ 1/2 against the rasterizer's mask."""
    cfg, state = _near_state(160, 5, 1)
    layer, shaded = _silhouettes(cfg, state)
    assert layer.mask.sum() > 2000
    assert _iou(layer.mask, shaded.mask) >= 0.99
    # premultiplied colour: nothing outside the coverage
    assert float(np.abs(shaded.color[shaded.alpha == 0]).max(initial=0.0)) == 0.0


def test_off_centre_principal_point_keeps_the_silhouette():
    """The principal point offsets' sign: K with c = (0.35 W, 0.6 H) renders where the rasterizer draws."""
    cfg, state = _near_state(128, 5, 2)
    K = cfg.K.copy()
    K[0, 2], K[1, 2] = 0.35 * 128, 0.6 * 128
    layer, shaded = _silhouettes(cfg, state, K=K, spp=16)
    assert layer.mask.sum() > 1000
    assert _iou(layer.mask, shaded.mask) >= 0.98


def test_panels_keep_every_texel_material():
    """The quads of the panels cover, per material, exactly the area of that material's texels (each
    texel clipped to its face, as the numpy lookup clips), and the loose triangles keep theirs."""
    model = build_swisscube()

    def areas(V, F):
        tri = V[F]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    found = {mat: areas(V, F).sum() for mat, (V, F) in material_meshes(model).items()}
    want = np.zeros(len(model.materials))
    for i, p in enumerate(model.panels):
        corners = model.vertices[model.faces[model.face_panel == i]].reshape(-1, 3)
        rows, cols = p.material_map.shape
        a_hi, b_hi = corners[:, p.a_axis].max(), corners[:, p.b_axis].max()
        da = np.diff(np.clip(p.origin[0] + 0.5 * np.arange(cols + 1), p.origin[0], a_hi))
        db = np.diff(np.clip(p.origin[1] + 0.5 * np.arange(rows + 1), p.origin[1], b_hi))
        np.add.at(want, p.material_map, db[:, None] * da[None, :])
    loose = model.face_panel < 0
    np.add.at(want, model.face_material[loose], areas(model.vertices, model.faces[loose]))
    assert sorted(found) == list(np.flatnonzero(want > 0))
    np.testing.assert_allclose([found[m] for m in sorted(found)], want[want > 0], rtol=1e-9)


def _material_tiles(side=30.0, gap=6.0, cols=4):
    """One flat square tile per material (a grid in the model's z = 0 plane, normal +z)."""
    V, F = [], []
    for m in range(len(MATERIALS)):
        x, y = (m % cols - (cols - 1) / 2) * (side + gap), (m // cols - 1) * (side + gap)
        V.append([[x, y, 0], [x + side, y, 0], [x + side, y + side, 0], [x, y + side, 0]])
        F.append(4 * m + np.array([[0, 1, 2], [0, 2, 3]]))
    n = len(MATERIALS)
    mats = np.repeat(np.arange(n), 2)
    V, F = np.concatenate(V, dtype=float), np.concatenate(F)
    return TargetModel(V - [side / 2, side / 2, 0], F, mats, np.full(2 * n, -1), (), MATERIALS, 100.0)


def _rot_y(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@pytest.mark.parametrize(
    "view_deg, light_deg, tol",
    [(0.0, 60.0, 0.03), (30.0, 30.0, 0.08), (36.0, -36.0, 0.03)],
    ids=["lambert-60", "backscatter-30", "glint-36"],
)
def test_each_material_has_the_numpy_radiance(view_deg, light_deg, tol):
    """A tile of each material, seen from far (every pixel sees it at the same angles), lit by the Sun
    alone: the Mitsuba radiance over each tile is the numpy one within 3 % where the Lambert term
    dominates (light at 60° from the normal, seen head-on) and at a glint at 36° mirror incidence,
    where the lobes are matched (sim_link.render_mitsuba); within 8 % with light and view together
    at 30° from the normal, where the Beckmann lobe's tail is below the Blinn-Phong one (anodised
    black, whose lobe outshines its albedo there: -7 %)."""
    model = _material_tiles()
    W, f = 112, 3000.0
    K = np.array([[f, 0, W / 2], [0, f, W / 2], [0, 0, 1]])
    R = _rot_y(view_deg) @ np.diag([1.0, -1.0, -1.0])  # the tiles' normal towards the camera, tilted
    n = R[:, 2]
    sun = _rot_y(-light_deg) @ n
    z = np.zeros(3)
    lights = Lights(sun, np.array([0.93, 0.97, 1.0]), sun, z, z)
    t = np.array([0.0, 0.0, 4000.0])
    a = render_target(model, R, t, K, W, W, lights)
    b = MitsubaRenderer(spp=4, max_depth=2).shade(model, R, t, K, W, W, lights, a.box, seed=1)
    # the material under each pixel: the tiles' mask from a render with one colour per material
    ids = replace(
        model, materials=tuple(replace(m, albedo=(i + 1, 0, 0), specular=0) for i, m in enumerate(MATERIALS))
    )
    lab = render_target(ids, R, t, K, W, W, Lights(n, np.ones(3), n, z, z))
    inner = a.alpha >= 0.999
    label = np.rint(lab.color[..., 0] / max(float(n @ n), 1e-9)).astype(int) - 1
    ratios = {}
    for m, mat in enumerate(MATERIALS):
        sel = inner & (label == m)
        assert sel.sum() > 50, mat.name
        ratios[mat.name] = float(b.color[sel].sum() / a.color[sel].sum())
    assert all(abs(r - 1) < tol for r in ratios.values()), ratios


def test_a_material_without_a_lobe_is_lambertian():
    m = replace(MATERIALS[0], specular=0.0)
    assert bsdf_dict(m) == {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(m.albedo[::-1])}}
    assert bsdf_dict(MATERIALS[0])["type"] == "blendbsdf"


def test_mitsuba_sets_shard_into_the_files_of_one_run(tmp_path):
    """--renderer mitsuba: two shards into one folder write the unsharded run's bytes (deterministic
    for a seed), the ground truth is the numpy backend's, and config.json names renderer and spp."""
    args = dict(train_scenes=0, val_scenes=0, test_scenes=2, frames=1, size=48, seed=3, progress=False)
    one, parts, plain = tmp_path / "one", tmp_path / "parts", tmp_path / "numpy"
    generate(one, workers=1, renderer="mitsuba", spp=2, **args)
    first = generate(parts, workers=1, renderer="mitsuba", spp=2, shard=(0, 2), **args)
    assert (first["rendered"], first["shard_frames"]) == (1, 1) and "testing" not in first["listed"]
    generate(parts, workers=1, renderer="mitsuba", spp=2, shard=(1, 2), **args)
    generate(plain, workers=1, **args)

    def digest(root, pattern="*"):
        return {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob(pattern))
            if p.is_file()
        }

    assert digest(one) == digest(parts)
    config = json.loads((one / ".synth/config.json").read_text())
    assert (config["renderer"], config["spp"]) == ("mitsuba", 2)
    for pattern in ("*.json", "*.png", "*.txt"):  # poses, cameras, masks, list files: the numpy set's
        found = {k: v for k, v in digest(one, pattern).items() if not k.startswith(".synth")}
        assert found and found == {
            k: v for k, v in digest(plain, pattern).items() if not k.startswith(".synth")
        }
    assert digest(one, "*.jpg") != digest(plain, "*.jpg")


def test_render_frame_with_the_mitsuba_shader_uses_the_numpy_mask():
    cfg, state = _near_state(64, 5, 1)
    a = render_frame(state, cfg)
    b = render_frame(state, cfg, shader=MitsubaRenderer(spp=2), shader_seed=1)
    assert np.array_equal(a.mask, b.mask) and b.image.shape == a.image.shape


def test_spp_is_checked():
    with pytest.raises(ValueError, match="spp: expected an integer >= 1, found 0"):
        MitsubaRenderer(spp=0)


def test_numpy_backend_never_imports_mitsuba(tmp_path):
    code = (
        "import sys; from sim_link.synth import generate; "
        f"generate({str(tmp_path / 'x')!r}, 0, 1, frames=1, size=32, progress=False); "
        "assert 'mitsuba' not in sys.modules and 'drjit' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
