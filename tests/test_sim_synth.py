"""sim_link.synth: a generated tree is a BOP dataset the runtime reads; deterministic; resumable."""

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from flightpose.bop.reader import BopDataset
from flightpose.core.camera import project
from flightpose.core.intrinsics import intrinsics_from_fov
from sim_link.synth import SynthConfigError, generate, main, parse_shard, write_preview
from tests.test_sim_render import projected_silhouette

ARGS = dict(train_scenes=2, test_scenes=1, val_scenes=1, frames=4, size=96, seed=7, progress=False)


def _digest(root):
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "set"
    generate(root, workers=1, **ARGS)
    return root


def test_bop_reader_loads_the_tree(tree):
    ds = BopDataset(tree)
    for split, n in (("training", 8), ("validation", 4), ("testing", 4)):
        records = ds.split(split)
        assert len(records) == n
        assert records[0].image_path.as_posix().endswith(f"{split}/seq_000000/000000/rgb/000000.jpg")
    assert (tree / "training.txt").read_text().splitlines()[0] == "training/seq_000000/000000/rgb/000000.jpg"
    mesh = ds.load_mesh(1)
    assert abs(ds.diameter(1) - 178.46) < 0.1
    d = ds.diameter(1)
    K = intrinsics_from_fov(96, 96, 100.0)
    checked = 0
    for r in ds.split("training") + ds.split("testing"):
        np.testing.assert_allclose(r.K, K)
        assert 1.0 * d - 1e-6 <= r.depth_mm <= 10.0 * d + 1e-6
        mask = r.load_mask()
        ref = projected_silhouette(mesh.vertices, mesh.faces, r.R, r.t_mm, r.K, 96, 96)
        uv = project(ds.bbox_corners()[0], r.R, r.t_mm, r.K)
        ys, xs = np.nonzero(mask)
        assert len(xs) == r.visib.px_count_visib > 0
        # The mask lies inside the projected box corners.
        assert (xs + 0.5 >= uv[:, 0].min()).all() and (xs + 0.5 <= uv[:, 0].max()).all()
        assert (ys + 0.5 >= uv[:, 1].min()).all() and (ys + 0.5 <= uv[:, 1].max()).all()
        x, y, w, h = r.visib.bbox_visib
        assert (x, y, x + w - 1, y + h - 1) == (xs.min(), ys.min(), xs.max(), ys.max())
        truncated = uv[:, 0].min() < 0 or uv[:, 1].min() < 0 or uv[:, 0].max() > 96 or uv[:, 1].max() > 96
        if not truncated:
            assert (mask & ref).sum() / (mask | ref).sum() >= 0.98
            checked += 1
    assert checked >= 4
    gt = json.loads((tree / "training/seq_000001/000000/scene_gt.json").read_text())
    assert sorted(gt, key=int) == ["0", "1", "2", "3"] and gt["0"][0]["obj_id"] == 1


def test_same_seed_same_files_whatever_the_workers(tree, tmp_path):
    other = tmp_path / "set"
    generate(other, workers=2, **ARGS)
    assert _digest(other) == _digest(tree)
    images = [p for p in _digest(tree) if p.endswith(".jpg")]
    assert len(images) == 16


def test_interrupted_run_resumes(tree, tmp_path):
    part = tmp_path / "set"
    generate(part, workers=1, **ARGS)
    seq0 = part / "training/seq_000000/000000"
    seq1 = part / "training/seq_000001/000000"
    untouched = (seq0 / "rgb/000000.jpg").stat().st_mtime_ns
    # What a kill mid-sequence leaves: no marker, a truncated image, a temp file, no scene json.
    (part / ".synth/done/training_seq_000001").unlink()
    (seq1 / "rgb/000002.jpg").write_bytes(b"\xff\xd8 truncated")
    (seq1 / "rgb/.000003.jpg.tmp").write_bytes(b"partial")
    (seq1 / "scene_gt.json").unlink()
    (part / "testing.txt").unlink()
    summary = generate(part, workers=1, **ARGS)
    assert summary["rendered"] == 1 and summary["skipped"] == 3
    assert _digest(part) == _digest(tree)
    assert (seq0 / "rgb/000000.jpg").stat().st_mtime_ns == untouched


def test_resume_with_other_content_is_refused(tree):
    with pytest.raises(SynthConfigError, match="seed"):
        generate(tree, **{**ARGS, "seed": 8})


def test_cli_and_preview(tmp_path):
    assert (
        main(
            [
                "--out",
                str(tmp_path / "cli"),
                "--train-scenes",
                "1",
                "--frames",
                "2",
                "--size",
                "64",
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert len(BopDataset(tmp_path / "cli").split("training")) == 2
    import cv2

    sheet = cv2.imread(str(write_preview(tmp_path / "sheet.png", size=64, tile=32)))
    assert sheet.shape == (128, 128, 3) and sheet.mean() > 1


def test_shards_into_one_folder_write_the_files_of_one_run(tree, tmp_path):
    """Shard 0/2 then 1/2 into one folder: the same bytes as the unsharded run, list files included.
    Plan order is training 0, 1, validation 0, testing 0, so shard 0 renders training 0 + validation 0."""
    part = tmp_path / "set"
    first = generate(part, workers=1, shard=(0, 2), **ARGS)
    assert (first["rendered"], first["shard_frames"], first["frames"]) == (2, 8, 16)
    assert first["listed"] == ["validation"]  # the one split that shard completes
    assert not (part / "training.txt").exists() and not (part / "testing.txt").exists()
    assert (part / "validation/seq_000000").is_dir() and not (part / "training/seq_000001").exists()
    second = generate(part, workers=1, shard=(1, 2), **ARGS)
    assert second["rendered"] == 2 and second["listed"] == ["training", "validation", "testing"]
    assert _digest(part) == _digest(tree)


def test_three_shards_at_once_from_the_command_line(tree, tmp_path):
    """Three `--shard K/3` processes racing into one --out (a Slurm array, a Kubernetes indexed Job)."""
    out = tmp_path / "set"
    flags = ["--train-scenes", "2", "--val-scenes", "1", "--test-scenes", "1", "--frames", "4"]
    flags += ["--size", "96", "--seed", "7", "--workers", "1", "--no-progress", "--out", str(out)]
    shards = [
        subprocess.Popen(
            [sys.executable, "-m", "sim_link.synth", *flags, "--shard", f"{k}/3"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(3)
    ]
    results = [p.communicate(timeout=300) for p in shards]
    assert [p.returncode for p in shards] == [0, 0, 0], [err for _, err in results]
    assert any("list files written: training, validation, testing" in out_ for out_, _ in results)
    assert _digest(out) == _digest(tree)


@pytest.mark.parametrize("text", ["2/2", "-1/2", "0/0", "1", "a/3", "1/2/3", ""])
def test_shard_flag_is_checked(text, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"--shard: expected K/N with integers 0 <= K < N"):
        parse_shard(text)
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "x"), f"--shard={text}"])  # "=": "-1/2" is not an option
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "argument --shard" in err and f"found {text!r}" in err
    assert not (tmp_path / "x").exists()


def test_shard_values():
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4)
    with pytest.raises(ValueError, match=r"shard: expected \(K, N\) with 0 <= K < N, found \(4, 4\)"):
        generate("unused", shard=(4, 4), **ARGS)


def test_depth_range_renders_a_near_supplement_and_is_part_of_the_config(tree, tmp_path):
    """`--depth-range 1 2.5`: every target inside that range, spread over it; the range is in config.json,
    so the folder refuses a rerun with another range; the default range keeps the sets made before."""
    near = tmp_path / "near"
    assert (
        main(
            [
                "--out",
                str(near),
                "--train-scenes",
                "4",
                "--frames",
                "3",
                "--size",
                "96",
                "--seed",
                "3",
                "--depth-range",
                "1",
                "2.5",
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    ds = BopDataset(near)
    d = ds.diameter(1)
    z = np.array([r.depth_mm for r in ds.split("training")]) / d
    assert len(z) == 12 and z.min() >= 1.0 - 1e-9 and z.max() <= 2.5 + 1e-9
    assert z.max() - z.min() > 0.5  # spread over the range, not one depth
    config = json.loads((near / ".synth/config.json").read_text())
    assert config["depth_range_d"] == [1.0, 2.5]
    with pytest.raises(SynthConfigError, match="depth_range_d"):
        generate(near, 4, 0, frames=3, size=96, seed=3, progress=False)
    assert "depth_range_d" not in json.loads((tree / ".synth/config.json").read_text())
    assert generate(tree, workers=1, depth_range_d=(1.0, 10.0), **ARGS)["rendered"] == 0
    with pytest.raises(ValueError, match="near < far"):
        generate(tmp_path / "bad", 1, 0, frames=1, size=96, depth_range_d=(3.0, 2.0), progress=False)


def test_noise_scale_keeps_the_poses_and_scales_the_sensor_noise(tree, tmp_path):
    """`--noise-scale S`: the same seed draws the same scenes (poses, cameras) at every S; S = 0 renders
    noise-free frames, S = 3 noisier ones; S is in config.json (S = 1 keeps the sets made before)."""
    import cv2

    sets = {}
    for s in (0.0, 1.0, 3.0):
        out = tmp_path / f"noise{s:g}"
        generate(out, 0, 1, frames=2, size=96, seed=5, workers=1, progress=False, noise_scale=s)
        sets[s] = out
    recs = {s: BopDataset(out).split("testing") for s, out in sets.items()}
    for s in (0.0, 3.0):
        for a, b in zip(recs[1.0], recs[s], strict=True):
            assert np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm) and np.array_equal(a.K, b.K)
    grey = {s: cv2.imread(str(r[0].image_path), cv2.IMREAD_GRAYSCALE).astype(float) for s, r in recs.items()}
    mask = cv2.imread(str(recs[1.0][0].mask_path), cv2.IMREAD_GRAYSCALE) == 0  # the sky around the target
    rough = {s: float(np.std(np.diff(g, axis=1)[mask[:, 1:]])) for s, g in grey.items()}
    assert rough[0.0] < rough[1.0] < rough[3.0], rough
    assert json.loads((sets[0.0] / ".synth/config.json").read_text())["noise_scale"] == 0.0
    assert "noise_scale" not in json.loads((sets[1.0] / ".synth/config.json").read_text())
    with pytest.raises(ValueError, match="noise_scale"):
        generate(tmp_path / "bad", 0, 1, frames=1, size=96, noise_scale=-1.0, progress=False)


def test_the_frame_rate_is_recorded_where_eval_and_bench_read_it(tmp_path):
    """--frame-rate 60 goes into the set's config.json (the default 5 Hz writes nothing, so the sets made
    before the key keep their config) and ``bop_layout.recorded_frame_rate_hz`` reads it back: eval
    --track stamps the frames at it."""
    from flightpose.bop.layout import BopFormatError, recorded_frame_rate_hz
    from sim_link.synth import generate

    generate(tmp_path / "fast", 0, 1, frames=2, size=64, seed=5, progress=False, frame_rate_hz=60)
    assert json.loads((tmp_path / "fast" / ".synth" / "config.json").read_text())["frame_rate_hz"] == 60.0
    assert recorded_frame_rate_hz(tmp_path / "fast") == 60.0
    generate(tmp_path / "ref", 0, 1, frames=1, size=64, seed=5, progress=False, frame_rate_hz=5)
    assert "frame_rate_hz" not in json.loads((tmp_path / "ref" / ".synth" / "config.json").read_text())
    assert recorded_frame_rate_hz(tmp_path / "ref") == 5.0
    assert recorded_frame_rate_hz(tmp_path / "nothing") == 5.0  # a BOP set of its own: no config
    bad = tmp_path / "bad" / ".synth"
    bad.mkdir(parents=True)
    (bad / "config.json").write_text('{"frame_rate_hz": -1}')
    with pytest.raises(BopFormatError, match="frame_rate_hz"):
        recorded_frame_rate_hz(tmp_path / "bad")
