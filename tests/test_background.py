"""The sky behind the target: the ring classifier (flightpose.measure.background), its split of
`flightpose eval`'s accuracy, and `flightpose synth --earth` (the sky chosen, the poses kept)."""

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from flightpose.measure import metrics
from flightpose.measure.background import (
    BACKGROUNDS,
    UNKNOWN,
    Background,
    RingConfig,
    background_ring,
    background_table,
    classify_background,
    label_frames,
    target_size_px,
)
from flightpose.measure.eval_cli import main as eval_main
from flightpose.measure.evaluate import evaluate
from sim_link import synth
from sim_link.scene import EARTH_RADIUS_KM, SceneConfig, SceneSampler

try:
    from tests.bop_fixture import tiny_tree_and_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import tiny_tree_and_model


def _disk(size=200, centre=(100, 100), radius=30) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    return (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius**2


def _sky(mask: np.ndarray, level_left: int, level_right: int, seed: int = 0) -> np.ndarray:
    """A grey frame: the target (mask) bright, the sky at one level left of the mask's centre column and
    another right of it, with sensor-like noise."""
    h, w = mask.shape
    cx = int(np.nonzero(mask)[1].mean())
    sky = np.where(np.arange(w)[None, :] < cx, level_left, level_right).astype(np.float64)
    sky = np.broadcast_to(sky, (h, w)) + np.random.default_rng(seed).normal(0, 3, (h, w))
    return np.clip(np.where(mask, 200, sky), 0, 255).astype(np.uint8)


def test_the_ring_surrounds_the_mask_past_a_gap():
    mask = _disk()
    ring = background_ring(mask)
    s = target_size_px(mask)
    assert s == pytest.approx(61 * math.sqrt(2))
    assert not (ring & mask).any() and ring.any()
    yy, xx = np.nonzero(ring)
    r = np.hypot(xx - 100, yy - 100)
    config = RingConfig()
    gap, width = max(config.min_gap_px, config.gap * s), max(config.min_width_px, config.width * s)
    assert r.min() > 30 + gap - 1.5 and r.max() <= 30 + gap + width + 1.5
    assert not background_ring(np.zeros((50, 50), bool)).any()


@pytest.mark.parametrize(
    ("left", "right", "label", "fraction"),
    [(4, 4, "black", 0.0), (90, 90, "earth", 1.0), (90, 4, "limb", 0.5), (4, 90, "limb", 0.5)],
)
def test_dark_ring_is_black_lit_is_earth_half_is_limb(left, right, label, fraction):
    mask = _disk()
    b = classify_background(_sky(mask, left, right), mask)
    assert b.label == label
    assert b.lit_fraction == pytest.approx(fraction, abs=0.05)
    assert b.ring_px == int(background_ring(mask).sum())


def test_the_target_glow_past_its_edge_stays_out_of_the_ring_and_colour_frames_read_grey():
    mask = _disk()
    image = _sky(mask, 4, 4)
    halo = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # 1 px of blur
    image[halo] = 200
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    assert classify_background(bgr, mask).label == "black"
    # the thresholds are the config's: a ring a fifth lit is limb by default, black below a higher cut
    lit = _sky(mask, 4, 4)
    lit[:, :75] = np.where(mask[:, :75], 200, 90)
    b = classify_background(lit, mask)
    assert b.label == "limb" and 0.1 < b.lit_fraction < 0.3
    assert classify_background(lit, mask, RingConfig(black_below=b.lit_fraction + 0.01)).label == "black"
    assert classify_background(lit, np.zeros_like(mask)).label == UNKNOWN
    with pytest.raises(ValueError, match="differ in size"):
        classify_background(lit[:100], mask)


def test_the_split_table_bins_by_the_whole_sets_depths():
    diameter = 100.0
    depths = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0]
    adds = [1.0, 50.0, 1.0, 1.0, None, 1.0, 50.0]
    classes = ["black", "earth", "black", "earth", "limb", "earth", "black"]
    frames = [{"depth_mm": z, "add_mm": a} for z, a in zip(depths, adds, strict=True)]
    label_frames(frames, [Background(c, None, 0) for c in classes])
    table = background_table(frames, diameter)
    # equal thirds of 100-700 mm, the whole set's: near [100, 300), medium [300, 500), far [500, 700]
    labels, _ = metrics.depth_bins_equal_thirds(depths)
    assert labels.tolist() == [0, 0, 1, 1, 2, 2, 2]
    assert table["black"]["n"] == 3 and table["black"]["n_per_bin"] == {"near": 1, "medium": 1, "far": 1}
    assert table["black"]["add_0.1d"] == pytest.approx(
        {"near": 100.0, "medium": 100.0, "far": 0.0, "all": 200 / 3}
    )
    assert table["earth"]["add_0.1d"] == pytest.approx(
        {"near": 0.0, "medium": 100.0, "far": 100.0, "all": 200 / 3}
    )
    assert table["limb"]["add_0.1d"] == {"near": None, "medium": None, "far": 0.0, "all": 0.0}
    assert table[UNKNOWN] == 0 and table["ring"]["lit_level"] == RingConfig().lit_level


@pytest.fixture(scope="module")
def skies(tmp_path_factory):
    """The tiny tree (a constant model right on frame 0 only), its sky repainted: frames 1 and 4 lit
    all around the target (earth), frame 2 lit on the left half (limb), the others dark (black)."""
    tree, model = tiny_tree_and_model(tmp_path_factory.mktemp("sky"))
    for i, (left, right) in {1: (120, 120), 2: (120, 12), 4: (120, 120)}.items():
        f = tree.frames[i]
        mask = cv2.imread(str(f["mask_path"]), cv2.IMREAD_GRAYSCALE) > 127
        image = cv2.imread(str(f["image_path"]))
        sky = _sky(mask, left, right, seed=i)
        image[~mask] = sky[~mask][:, None]
        assert cv2.imwrite(str(f["image_path"]), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return tree, model


def test_eval_splits_raw_and_tracked_accuracy_by_background(skies, tmp_path, capsys):
    tree, model = skies
    result = evaluate(model, tree.root, "testing", track=True, threads=1)
    by_image = {f["image"]: f["background"] for f in result["frames"]}
    names = [p["image_path"].relative_to(tree.root).as_posix() for p in tree.frames]
    assert [by_image[n] for n in names] == ["black", "earth", "limb", "black", "earth", "black"]
    for table, frames in ((result["background"], result["frames"]), (result["tracked"]["background"], None)):
        assert {k: table[k]["n"] for k in BACKGROUNDS} == {"black": 3, "limb": 1, "earth": 2}
        if frames is not None:  # the classes' accuracy, counted by hand from the per-frame errors
            for name in BACKGROUNDS:
                rows = [f for f in frames if f["background"] == name]
                good = [f["add_mm"] is not None and f["add_mm"] < 0.1 * result["diameter_mm"] for f in rows]
                assert table[name]["add_0.1d"]["all"] == pytest.approx(100.0 * sum(good) / len(rows))
    assert result["background"]["black"]["add_0.1d"]["all"] == pytest.approx(100 / 3)  # frame 0 only
    assert all("background" in f for f in result["tracked_frames"])

    out = tmp_path / "eval.json"
    assert eval_main(["--model", str(model), "--data", str(tree.root), "--track", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("background, ADD-0.1d %") == 2  # raw and tracked
    assert all(f"\n{name} " in text for name in BACKGROUNDS)
    data = json.loads(out.read_text())
    assert data["background"]["earth"]["n"] == 2 and "background" in data["tracked"]


# ------------------------------------------------------------------------------------ synth --earth


def _earth_in_view(state, cfg: SceneConfig) -> bool:
    """Whether the Earth's disk reaches the image (within the half diagonal field of view)."""
    e = np.asarray(state.earth_center_cam_km, float)
    dist = float(np.linalg.norm(e))
    angle = math.acos(e[2] / dist)
    return angle < math.asin(EARTH_RADIUS_KM / dist) + math.radians(cfg.diagonal_fov_deg) / 2


def test_the_sky_is_chosen_and_the_poses_stay():
    base = SceneConfig().with_size(128)
    mixed = SceneSampler(base, 5)
    seen = {}
    for p in (1.0, 0.0, 0.3):
        sampler = SceneSampler(replace(base, p_earth_in_view=p), 5)
        seqs = [sampler.sequence(3, 2, i) for i in range(24)]
        seen[p] = [_earth_in_view(s[0], base) for s in seqs]
        for i, seq in enumerate(seqs):
            for a, b in zip(mixed.sequence(3, 2, i), seq, strict=True):
                assert np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm)
                assert a.exposure == b.exposure and a.noise_offset == b.noise_offset
    assert all(seen[1.0]) and not any(seen[0.0]) and 0 < sum(seen[0.3]) < 24
    in_mixed = [_earth_in_view(mixed.sequence(3, 2, i)[0], base) for i in range(24)]
    assert 0 < sum(in_mixed) < 24
    # where the coin already agrees, the sequence is the mixed one's, Earth and all
    for i in range(24):
        if in_mixed[i]:
            a = mixed.sequence(3, 2, i)[0]
            b = SceneSampler(replace(base, p_earth_in_view=1.0), 5).sequence(3, 2, i)[0]
            assert np.array_equal(a.earth_center_cam_km, b.earth_center_cam_km)


@pytest.mark.parametrize(("text", "p"), [("always", 1.0), ("never", 0.0), ("mixed", None), ("0.25", 0.25)])
def test_earth_flag_values(text, p):
    assert synth.parse_earth(text) == p


@pytest.mark.parametrize("text", ["sometimes", "1.5", "-0.1", "nan"])
def test_earth_flag_is_checked(text, tmp_path, capsys):
    with pytest.raises(SystemExit):
        synth.main(["--out", str(tmp_path / "x"), "--test-scenes", "1", "--earth", text])
    assert "--earth" in capsys.readouterr().err


def test_synth_earth_records_the_sky_and_keeps_the_ground_truth(tmp_path):
    args = [
        "--test-scenes",
        "4",
        "--frames",
        "2",
        "--size",
        "64",
        "--seed",
        "9",
        "--workers",
        "1",
        "--no-progress",
    ]
    for name, earth in (("mixed", []), ("half", ["--earth", "0.5"]), ("always", ["--earth", "always"])):
        assert synth.main(["--out", str(tmp_path / name), *args, *earth]) == 0
    config = json.loads((tmp_path / "always" / ".synth" / "config.json").read_text())
    assert config["p_earth_in_view"] == 1.0
    assert "p_earth_in_view" not in json.loads((tmp_path / "mixed" / ".synth" / "config.json").read_text())
    files = sorted(p.relative_to(tmp_path / "mixed") for p in (tmp_path / "mixed").rglob("*") if p.is_file())
    changed = []
    for rel in files:
        assert (tmp_path / "half" / rel).read_bytes() == (tmp_path / "mixed" / rel).read_bytes(), rel
        if (tmp_path / "always" / rel).read_bytes() != (tmp_path / "mixed" / rel).read_bytes():
            changed.append(rel)
    assert all(rel.suffix == ".jpg" or rel.name == "config.json" for rel in changed), changed
    assert any(rel.suffix == ".jpg" for rel in changed)
    # resuming with another sky is refused
    assert synth.main(["--out", str(tmp_path / "always"), *args, "--earth", "never"]) == 2
