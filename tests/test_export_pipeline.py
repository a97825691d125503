"""Train → checkpoint → resume → export → runtime loader, on a tiny generated BOP tree (real files,
real torch steps, real onnxruntime sessions)."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export import onnx_export, train, train_config, train_log
from flightpose.bop.layout import BopMissingFileError
from flightpose.core.camera import project
from flightpose.core.geometry import bbox_corners
from flightpose.core.grid import level_grid
from flightpose.estimate.artifact import MetadataError
from flightpose.estimate.model import ModelError, load_model
from tests.bop_fixture import write_bop_tree

TINY = [
    "input_size=[64, 64]",
    'backbone="darknet_lite"',
    "backbone_width=0.5",
    "fpn_channels=16",
    "head_channels=16",
    "head_depth=1",
    "gn_groups=8",
    "warmup_iters=3",
    "lr=0.04",
    "lr_steps=[]",
    "threads=1",
    "log_interval=1",
    "eval_interval=1000",
    "eval_max_images=4",
    "checkpoint_interval=10",
    "augment_photometric=false",
    "rotation_deg=20.0",
]


def _log(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    write_bop_tree(
        root,
        n_scenes=3,
        frames_per_scene=4,
        size_wh=(128, 128),
        splits=("training", "training", "validation"),
        depth_range_d=(1.5, 4.0),
    )
    return root


def _settings(tree, tmp):
    return TINY + [f'data="{tree}"', f'cache_dir="{tmp / "cache"}"']


@pytest.fixture(scope="module")
def run(tree, tmp_path_factory):
    """30 iterations in one go, and the same run as 10 + resume to 30."""
    tmp = tmp_path_factory.mktemp("runs")
    base = _settings(tree, tmp)

    def args(out, n):
        return [a for s in base + [f"max_iters={n}"] for a in ("--set", s)] + ["--out", str(out)]

    assert train.main(args(tmp / "full", 30)) == 0
    assert train.main(args(tmp / "split", 10)) == 0
    assert train.main(args(tmp / "split", 30) + ["--resume"]) == 0
    return tmp


def test_training_lowers_the_loss(run):
    losses = [r["loss"] for r in _log(run / "full") if "loss" in r]
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_resume_continues_the_same_run(run):
    full = {r["iter"]: r["loss"] for r in _log(run / "full") if "loss" in r}
    split_log = _log(run / "split")
    starts = [r["iter"] for r in split_log if r.get("event") == "start"]
    assert starts == [0, 10]
    resumed = {r["iter"]: r["loss"] for r in split_log if "loss" in r and r["iter"] >= 10}
    assert sorted(resumed) == list(range(10, 30))
    # same batches (seeded by iteration), same weights and optimiser state: the same losses
    np.testing.assert_allclose(
        [resumed[i] for i in range(10, 13)], [full[i] for i in range(10, 13)], rtol=1e-3
    )
    assert torch.load(run / "split" / "ckpt.pt", weights_only=False)["iter"] == 30


def test_validation_reports_add_by_depth(run):
    evals = [r["eval"] for r in _log(run / "full") if "eval" in r]
    assert evals and set(evals[-1]["obj_000001"]["add_0.1d"]) == {"near", "medium", "far", "all"}
    table = evals[-1]["obj_000001"]
    # the collapse diagnostic: the best cell's corner error next to the all-at-centre prediction's
    assert (
        set(table["corner_error_px"]) == set(table["collapsed_error_px"]) == {"near", "medium", "far", "all"}
    )
    assert table["collapsed_error_px"]["all"] > 1.0 and np.isfinite(table["corner_error_px"]["all"])
    assert "corner error / collapsed px" in train_log.format_eval(evals[-1])


@pytest.fixture(scope="module")
def artifact(run, tree):
    out = run / "model.onnx"
    assert (
        onnx_export.main(
            [str(run / "full" / "ckpt.pt"), "--out", str(out), "--data", str(tree), "--parity-images", "3"]
        )
        == 0
    )
    return out


def test_exported_artifact_loads_in_the_runtime(artifact, tree):
    onnx.checker.check_model(onnx.load(str(artifact)), full_check=True)
    model = load_model(artifact, threads=2)
    meta = model.metadata
    assert model.input_size == (64, 64) and meta.levels == ["P3", "P4", "P5", "P6", "P7"]
    assert meta.strides == [8, 16, 32, 64, 128] and meta.reference_sizes == [32, 64, 128, 256, 512]
    assert meta.backbone == "darknet_lite" and meta.train_config["max_iters"] == 30
    assert meta.diameter_mm == pytest.approx(np.linalg.norm([100, 100, 100]))
    outs = model.run(np.full((64, 64, 3), 128, np.uint8))
    assert [o.scores.shape for o in outs] == [(64, 1), (16, 1), (4, 1), (1, 1), (1, 1)]
    assert outs[0].corners.shape == (64, 1, 8, 2)


def test_artifact_without_a_key_is_refused_naming_it(artifact, tmp_path):
    m = onnx.load(str(artifact))
    kept = [p for p in m.metadata_props if p.key != "flightpose.diameter_mm"]
    del m.metadata_props[:]
    m.metadata_props.extend(kept)
    broken = tmp_path / "broken.onnx"
    onnx.save(m, str(broken))
    with pytest.raises((MetadataError, ModelError), match="diameter_mm"):
        load_model(broken, threads=1)


def test_parity_check_fails_on_a_different_network(run, artifact):
    net, cfg, _ = onnx_export.load_checkpoint(run / "full" / "ckpt.pt")
    with torch.no_grad():
        net.head.scales.mul_(1.01)  # every corner moves by ~1 % of its offset
    images = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
    with pytest.raises(onnx_export.ExportError, match="parity"):
        onnx_export.parity_check(artifact, net, cfg.input_size, images)


def test_int8_artifact_keeps_the_contract(run, artifact, tree):
    from export.quantize import quantize_artifact

    _, cfg, _ = onnx_export.load_checkpoint(run / "full" / "ckpt.pt")
    q = quantize_artifact(artifact, run / "model_int8.onnx", tree, "training", cfg, count=4)
    model = load_model(q, threads=2)
    assert model.metadata == load_model(artifact, threads=2).metadata
    assert any(n.op_type == "QuantizeLinear" for n in onnx.load(str(q)).graph.node)
    # the percentile calibration (a choice export.ship makes on validation) keeps it too
    qp = quantize_artifact(
        artifact, run / "model_int8_p.onnx", tree, "training", cfg, count=4, method="percentile"
    )
    assert load_model(qp, threads=1).metadata == model.metadata
    # ... and so does quantizing the operators between the convolutions (OP_TYPES_ALL): fewer Q/DQ
    # pairs, the outputs' convolutions still float
    from export.quantize import OP_TYPES_ALL

    qa = quantize_artifact(
        artifact, run / "model_int8_all.onnx", tree, "training", cfg, count=4, op_types=OP_TYPES_ALL
    )
    qa_model = load_model(qa, threads=1)
    assert qa_model.metadata == model.metadata
    n_q = sum(n.op_type == "QuantizeLinear" for n in onnx.load(str(qa)).graph.node)
    assert n_q > 0
    out = qa_model.run(np.zeros((*cfg.input_size[::-1], 3), np.uint8))
    assert all(np.isfinite(o.corners).all() for o in out)
    with pytest.raises(ValueError, match="method"):
        quantize_artifact(artifact, run / "bad.onnx", tree, "training", cfg, count=4, method="entropy")


def test_run_many_on_lanes_gives_the_sequential_outputs(tmp_path):
    path = onnx_export.build_test_model(tmp_path / "t.onnx", input_size=(64, 64))
    model = load_model(path, threads=2)
    images = [np.random.default_rng(k).integers(0, 256, (64, 64, 3), dtype=np.uint8) for k in range(5)]
    sequential = [model.run(im) for im in images]
    model.prepare_lanes()
    assert model._lanes is not None and len(model._lanes) == 2
    side_by_side = model.run_many(images)
    assert len(side_by_side) == len(images)
    for seq, par in zip(sequential, side_by_side, strict=True):
        for a, b in zip(seq, par, strict=True):
            assert a.name == b.name
            np.testing.assert_allclose(a.corners, b.corners, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(a.scores, b.scores, rtol=1e-5, atol=1e-6)
    assert not np.allclose(sequential[0][0].corners, sequential[1][0].corners)  # the images differ
    with pytest.raises(ValueError, match="image"):
        model.run_many([images[0], np.zeros((8, 8, 3), np.uint8)])
    one = load_model(path, threads=1)
    one.prepare_lanes()  # one thread: nothing to put side by side
    assert one._lanes is None and len(one.run_many(images[:2])) == 2


def test_build_test_model_is_a_valid_artifact(tmp_path):
    path = onnx_export.build_test_model(tmp_path / "t.onnx", input_size=(96, 64))
    model = load_model(path, threads=1)
    assert model.input_size == (96, 64)
    assert model.run(np.zeros((64, 96, 3), np.uint8))[0].corners.shape == (96, 1, 8, 2)


def _training_split(tree, tmp_path):
    """The fixture's training split cached at 64², its objects, each entry's target depth and the median depth."""
    from export.data import CachedSplit, build_cache, load_objects
    from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics

    split = CachedSplit(
        build_cache(tree, "training", (64, 64), scale_intrinsics(SWISSCUBE_K_INT, 0.125), tmp_path)
    )
    depth = split.t[:, 0, 2]
    return split, load_objects(tree, split.meta["obj_ids"]), depth, float(np.median(depth))


def test_curriculum_draws_near_unaugmented_images_first(tree, tmp_path):
    from export.augment import AugmentConfig
    from export.data import TrainBatches

    split, objects, depth, cut = _training_split(tree, tmp_path)
    batches = TrainBatches(
        split, objects, 4, (8, 16), (32, 64), AugmentConfig(), curriculum_iters=3, curriculum_max_depth_mm=cut
    )
    near = {i for i in range(len(split)) if depth[i] < cut}
    assert near and batches.curriculum_pool.tolist() == sorted(near)
    cached = np.asarray(split.images)
    for it in range(3):  # warm phase: exact cached images of near targets only
        for image in batches[it]["image"].numpy():
            hits = [i for i in range(len(split)) if np.array_equal(cached[i], image)]
            assert hits and set(hits) <= near
    augmented = batches[3]["image"].numpy()
    assert not any(np.array_equal(cached[i], im) for im in augmented for i in range(len(split)))


def test_near_weighting_draws_near_entries_that_many_times_as_often(tree, tmp_path):
    from export.augment import AugmentConfig
    from export.data import TrainBatches

    split, objects, depth, cut = _training_split(tree, tmp_path)
    near = depth < cut
    args = (split, objects, 4, (8, 16), (32, 64), AugmentConfig())
    uniform = TrainBatches(*args)
    # weight 1 is the uniform draw, generator call for generator call (earlier runs' batches unchanged)
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    assert uniform._draw(rng_a, None, 50).tolist() == rng_b.integers(0, len(split), 50).tolist()
    weighted = TrainBatches(*args, near_weight=3.0, near_depth_mm=cut)
    idx = weighted._draw(np.random.default_rng(0), None, 40000)
    share = near[idx].mean()
    expected = 3.0 * near.sum() / (3.0 * near.sum() + (~near).sum())
    assert share == pytest.approx(expected, abs=0.01), (share, expected)
    # within the near and the far entries each is drawn equally often
    counts = np.bincount(idx, minlength=len(split))
    for group in (near, ~near):
        c = counts[group]
        assert c.min() > 0.8 * c.mean() and c.max() < 1.2 * c.mean()
    with pytest.raises(ValueError, match="near_weight"):
        train_config.TrainConfig(near_weight=0.0)


def test_diagnose_reports_spread_and_collapsed_reference(run, capsys):
    from export import diagnose

    assert diagnose.main([str(run / "full" / "ckpt.pt"), "--split", "training", "--every", "1"]) == 0
    out = capsys.readouterr().out
    assert "spread ratio" in out and "collapsed" in out


def test_torchrun_two_processes_train_one_model(tree, tmp_path):
    """`torchrun --nproc-per-node 2` (gloo on CPU): the global batch is split over the ranks, rank 0
    alone writes the log and the checkpoint, the run resumes under DDP, and a time limit stops every
    rank at the same iteration with a resumable checkpoint. Each rank runs ``train.main`` as
    ``python -m export.train`` does, then names the gloo threads still running: none may be, or they
    outlive the interpreter, and a worker still releasing the last collective's tensors then aborts the
    exit now and then ("terminate called without an active exception", SIGABRT)."""
    import os
    import subprocess
    import sys

    base = [s for s in _settings(tree, tmp_path) if not s.startswith("threads")] + [
        "threads=1",
        "batch_size=4",
    ]
    rank_main = tmp_path / "rank_main.py"
    rank_main.write_text(
        "import os, sys\n"
        "from export import train\n"
        "rc = train.main(sys.argv[1:])\n"
        "names = []\n"
        "for t in os.listdir('/proc/self/task'):\n"
        "    try:\n"
        "        names.append(open(f'/proc/self/task/{t}/comm').read().strip())\n"
        "    except OSError:  # a thread that ended meanwhile\n"
        "        pass\n"
        "gloo = sorted(n for n in names if 'gloo' in n)\n"
        "print(f'rank {os.environ[\"RANK\"]}: gloo threads after main: {gloo}', file=sys.stderr)\n"
        "sys.exit(rc)\n"
    )

    def launch(n, *extra):
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            str(rank_main),
            "--out",
            str(tmp_path / "ddp"),
            *extra,
        ]
        cmd += [a for s in base + [f"max_iters={n}", "checkpoint_interval=4"] for a in ("--set", s)]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[1])}
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
        for rank in (0, 1):  # the process group was freed, its threads joined, before the exit
            assert f"rank {rank}: gloo threads after main: []" in done.stderr, done.stderr[-3000:]

    launch(4)
    launch(6, "--resume")
    launch(50, "--resume", "--set", "time_limit_min=1e-6")  # rank 0's clock stops both ranks at once
    log = _log(tmp_path / "ddp")
    starts = [r for r in log if r.get("event") == "start"]
    assert [r["iter"] for r in starts] == [0, 4, 6] and all(r["world"] == 2 for r in starts)
    iters = [r["iter"] for r in log if "loss" in r]
    assert iters == list(range(7))  # one line per iteration: only rank 0 logs
    assert all(np.isfinite(r["loss"]) for r in log if "loss" in r)
    assert [r["iter"] for r in log if r.get("event") == "time_limit"] == [7]
    ckpt = torch.load(tmp_path / "ddp" / "ckpt.pt", weights_only=False)
    assert ckpt["iter"] == 7 and not any(k.startswith("module.") for k in ckpt["model"])


def test_learning_curve_reads_a_resumed_run(run, tmp_path, capsys):
    from export import curve

    # the split run validated at 10 (end of the first leg) and at 30 (end of the resumed one)
    evals, lrs = curve.read_log([run / "split" / "log.jsonl"])
    rows = curve.curve_rows(evals)
    assert [r["iter"] for r in rows] == [10, 30]
    assert rows[-1]["collapsed_all"] > 1.0 and rows[-1]["add_0.1d"] is not None
    assert [i for i, _ in lrs] == list(range(30))
    png = tmp_path / "curve.png"
    assert curve.main([str(run / "split" / "log.jsonl"), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "| 30 |" in capsys.readouterr().out
    # a later log overrides the same iteration of an earlier one
    later = tmp_path / "later.jsonl"
    later.write_text(json.dumps({"iter": 30, "eval": {"obj_000001": {"add_0.1d": {"all": 77.0}}}}) + "\n")
    rows = curve.curve_rows(curve.read_log([run / "split" / "log.jsonl", later])[0])
    assert rows[-1]["add_0.1d"] == 77.0 and rows[0]["iter"] == 10
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"iter": 1}\nnot json\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: not a JSON line"):
        curve.read_log([bad])


def test_init_starts_from_shipped_weights_with_a_fresh_schedule(run, tree, tmp_path):
    """``--init models/cube.pt``: the weights of a finished run (without its optimiser state), iteration 0,
    and a first loss near the end of that run rather than a fresh model's."""
    full = torch.load(run / "full" / "ckpt.pt", weights_only=False)
    shipped = tmp_path / "cube.pt"
    torch.save({k: v for k, v in full.items() if k != "optimizer"}, shipped)
    settings = _settings(tree, tmp_path) + ["max_iters=2", "warmup_iters=0", "lr=0.0"]
    args = [a for s in settings for a in ("--set", s)]
    assert train.main(args + ["--out", str(tmp_path / "init"), "--init", str(shipped)]) == 0
    assert train.main(args + ["--out", str(tmp_path / "fresh")]) == 0
    start = [r for r in _log(tmp_path / "init") if r.get("event") == "start"][0]
    assert start["iter"] == 0
    first = lambda out: next(r["loss"] for r in _log(out) if "loss" in r)  # noqa: E731
    trained = [r["loss"] for r in _log(run / "full") if "loss" in r]
    assert first(tmp_path / "init") < 0.8 * first(tmp_path / "fresh")
    assert first(tmp_path / "init") < 2.0 * np.mean(trained[-5:])
    bad = tmp_path / "bad.pt"
    torch.save({"model": {"nope": torch.zeros(1)}}, bad)
    with pytest.raises(ValueError, match="do not fit"):
        train.main(args + ["--out", str(tmp_path / "bad"), "--init", str(bad)])


def test_range_term_applies_to_the_views_it_is_configured_for():
    """compute_loss: with range_loss_views="fovea" a batch of wide images costs exactly the ray loss;
    with "all" (or a fovea batch) the range term adds to it; an unknown choice is refused by name."""
    cfg = train_config.load_config(None, TINY + ["levels=['P3', 'P4', 'P5']"])
    torch.manual_seed(0)
    net = train.build_model(cfg, 1)
    w, h = cfg.input_size
    n = int(sum(np.prod(level_grid(cfg.input_size, s)) for s in net.strides))
    labels = torch.zeros(2, n, dtype=torch.int64)
    labels[:, :3] = 1
    K = torch.tensor(cfg.K_int(), dtype=torch.float32).expand(2, 3, 3).clone()
    R, t = np.eye(3), np.array([0.0, 0.0, 400.0])
    kp = bbox_corners(np.array([[-50.0] * 3, [50.0] * 3]))
    cam = kp @ R.T + t
    px = project(kp, R, t, cfg.K_int())
    batch = {
        "image": torch.randint(0, 255, (2, h, w, 3), dtype=torch.uint8),
        "K": K,
        "labels": labels,
        "corners_cam": torch.tensor(cam, dtype=torch.float32).expand(2, n, 8, 3).clone(),
        "corners_px": torch.tensor(px, dtype=torch.float32).expand(2, n, 8, 2).clone(),
        "fovea": torch.zeros(2, dtype=torch.int64),
    }
    d = torch.tensor([float(np.linalg.norm([100.0] * 3))])

    def reg(**overrides):
        from dataclasses import replace

        with torch.no_grad():
            return train.compute_loss(net, batch, replace(cfg, **overrides), d)[2].item()

    plain = reg()
    assert reg(range_loss_weight=0.1) == pytest.approx(plain)  # wide images: no range term
    assert reg(range_loss_weight=0.1, range_loss_views="all") > plain
    batch["fovea"][0] = 1
    assert plain < reg(range_loss_weight=0.1) < reg(range_loss_weight=0.1, range_loss_views="all")
    with pytest.raises(ValueError, match="range_loss_views"):
        train_config.load_config(None, ['range_loss_views="wide"'])


def test_mixed_precision_keeps_the_sensitive_modules_float(run, artifact, tree):
    """The decoding tail is float in every INT8 artifact; a module named in float_modules keeps its
    convolutions' weights float; the sensitivity probe measures one shift per module."""
    from export.quantize import (
        cached_images,
        corner_shift,
        float_tail,
        module_groups,
        quantize_images,
        sensitivity,
    )

    _, cfg, _ = onnx_export.load_checkpoint(run / "full" / "ckpt.pt")
    model = onnx.load(str(artifact))
    tail = set(float_tail(model))
    convs = {n.name for n in model.graph.node if n.op_type == "Conv"}
    # the output convolutions (objectness, offsets) and nothing upstream of them
    assert {n for n in tail if n in convs} == {
        n.name
        for n in model.graph.node
        if n.op_type == "Conv" and n.output[0] in _conv_outputs_to_heads(model)
    }
    assert any(n.op_type == "Sigmoid" for n in model.graph.node if n.name in tail)
    groups = module_groups(model)
    assert groups and all(m and not any(n in tail for n in names) for m, names in groups.items())

    images = cached_images(tree, "training", cfg, 4)
    keep = sorted(groups)[0]
    q = quantize_images(artifact, run / "mixed.onnx", images, op_types=("Conv",), float_modules=(keep,))
    qm = onnx.load(str(q))
    dq_out = {n.output[0] for n in qm.graph.node if n.op_type == "DequantizeLinear"}
    kept = [n for n in qm.graph.node if n.op_type == "Conv" and n.name in groups[keep]]
    assert kept and all(n.input[1] not in dq_out for n in kept)  # float weights
    quantized = [n for n in qm.graph.node if n.op_type == "Conv" and n.input[1] in dq_out]
    assert quantized and not any(n.name in tail for n in quantized)
    assert load_model(q, threads=1).metadata == load_model(artifact, threads=1).metadata

    same = corner_shift(artifact, artifact, images)
    assert same["all"]["median_px"] == 0.0 and same["all"]["cells"] > 0
    shifts = sensitivity(artifact, images, images[:2], op_types=("Conv",), progress=False)
    assert sorted(shifts) == sorted(groups) and all(np.isfinite(v) and v >= 0 for v in shifts.values())
    with pytest.raises(ValueError, match="not modules"):
        quantize_images(artifact, run / "bad.onnx", images, float_modules=("net/nowhere",))


def _conv_outputs_to_heads(model):
    """Outputs of the Conv nodes that reach a graph output through non-Conv data nodes only."""
    consumers = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in model.graph.output}

    def reaches(tensor, seen=()):
        if tensor in outputs:
            return True
        return any(
            c.op_type not in ("Conv", "Shape") and any(reaches(o, (*seen, tensor)) for o in c.output)
            for c in consumers.get(tensor, [])
            if tensor not in seen
        )

    return {n.output[0] for n in model.graph.node if n.op_type == "Conv" and reaches(n.output[0])}


def test_model_card_names_the_sensitive_modules_and_the_float_ones():
    from export.card import _int8_choice_line

    choice = {
        "scores": {
            "minmax": {"add_0.1d": 10.0, "add_0.5d": 50.0},
            "minmax+all+mixed": {"add_0.1d": 45.0, "add_0.5d": 94.0},
        },
        "chosen": "minmax+all+mixed",
        "frames": 200,
        "sensitivity_px": {
            "net/backbone/blocks.0": 1.2,
            "net/head/pose_tower": 0.7,
            "net/fpn/lateral.0": 0.07,
        },
        "sensitive_px": 0.3,
        "float_modules": ["net/backbone/blocks.0", "net/head/pose_tower"],
    }
    text = "\n".join(_int8_choice_line(choice))
    assert "**minmax+all+mixed**" in text
    assert "net/backbone/blocks.0 1.20, net/head/pose_tower 0.70, net/fpn/lateral.0 0.07" in text
    assert "Float in the shipped INT8: net/backbone/blocks.0, net/head/pose_tower." in text
    # a card written before the sensitivity probe existed reads as before
    old = {k: choice[k] for k in ("scores", "chosen", "frames")}
    assert "Sensitivity" not in "\n".join(_int8_choice_line(old))


def test_extra_data_joins_the_training_splits_of_several_roots(tree, tmp_path):
    """`extra_data`: a second root's training split joins data's, entry for entry (image, mask, camera,
    pose), and a run trains on both and records the roots in its checkpoint."""
    from export.data import CachedSplit, JoinedSplit, build_cache
    from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics

    near = tmp_path / "near"
    write_bop_tree(
        near,
        n_scenes=2,
        frames_per_scene=3,
        size_wh=(96, 96),
        splits=("training",) * 2,
        depth_range_d=(1.0, 1.5),
        seed=7,
    )
    K_int = scale_intrinsics(SWISSCUBE_K_INT, 0.125)
    parts = [CachedSplit(build_cache(r, "training", (64, 64), K_int, tmp_path / "c")) for r in (tree, near)]
    joined = JoinedSplit(parts)
    assert len(joined) == len(parts[0]) + len(parts[1])
    n0 = len(parts[0])
    for part, k in [(0, 0), (0, n0 - 1), (1, 0), (1, len(parts[1]) - 1)]:
        e = k if part == 0 else n0 + k
        assert np.array_equal(joined.images[e], parts[part].images[k])
        assert np.array_equal(joined.masks[e], parts[part].masks[k])
        assert np.array_equal(joined.K[e], parts[part].K[k]) and np.array_equal(joined.t[e], parts[part].t[k])
    rows = np.array([1, n0, n0 + 1])
    expected = np.stack([parts[0].images[1], parts[1].images[0], parts[1].images[1]])
    assert np.array_equal(joined.images[rows], expected)
    assert joined.t[n0:, 0, 2].max() < joined.t[:n0, 0, 2].max()  # the near root's targets are nearer
    with pytest.raises(IndexError):
        joined.images[len(joined)]

    out = tmp_path / "run"
    settings = _settings(tree, tmp_path) + ["max_iters=3", f'extra_data=["{near}"]']
    assert train.main([a for s in settings for a in ("--set", s)] + ["--out", str(out)]) == 0
    ckpt = torch.load(out / "ckpt.pt", weights_only=False)
    assert ckpt["dataset"]["train_images"] == len(joined)
    assert ckpt["dataset"]["extra_roots"] == [str(near.resolve())]
    assert train_config.TrainConfig(extra_data=str(near)).extra_data == (str(near),)


def test_ship_evaluates_a_second_heldout_set_and_the_card_shows_it(tmp_path):
    """`export.ship --heldout`: both artifacts on another set's testing split, its table in the card."""
    import argparse

    from export.card import _heldout_section
    from export.ship import evaluate_heldout

    root = tmp_path / "heldout"
    write_bop_tree(root, n_scenes=3, frames_per_scene=2, size_wh=(96, 96), splits=("testing",) * 3)
    fp32 = onnx_export.build_test_model(tmp_path / "cube.onnx", input_size=(64, 64))
    int8 = onnx_export.build_test_model(tmp_path / "cube_int8.onnx", input_size=(64, 64))
    args = argparse.Namespace(
        heldout=str(root), heldout_command="flightpose synth --seed 31", threads=1, limit=None
    )
    doc = evaluate_heldout(args, fp32, int8)
    assert doc["name"] == "heldout" and doc["n_sequences"] == 3
    assert doc["fp32"]["n_frames"] == doc["int8"]["n_frames"] == 6
    assert "frames" not in doc["fp32"]  # the tables, not the per-frame lists
    text = "\n".join(_heldout_section(doc))
    assert "`heldout` (`flightpose synth --seed 31`)" in text
    assert "6 frames in 3 sequences" in text
    assert "| INT8 | add_0.1d |" in text
    assert _heldout_section(None) == []
    with pytest.raises(BopMissingFileError, match="testing"):
        evaluate_heldout(argparse.Namespace(**{**vars(args), "heldout": str(tmp_path)}), fp32, int8)


def test_ship_pools_the_selection_roots_frame_weighted(monkeypatch):
    """`export.ship --select-data A B`: one score over both validation splits, each root's frames counted."""
    from export import card, ship

    tables = {  # root -> (frames, ADD-0.1d, ADD-0.5d, detected), as evaluate() reports them
        "a": (600, 70.0, 96.0, 99.0),
        "b": (200, 30.0, 80.0, 90.0),
    }
    calls = []

    def fake_evaluate(model, root, split, threads, limit, **kwargs):
        calls.append((root, split, limit, kwargs))
        n, a1, a5, det = tables[root]
        return {"n_frames": n, "add_0.1d": {"all": a1}, "add_0.5d": {"all": a5}, "detected": {"all": det}}

    monkeypatch.setattr(ship, "evaluate", fake_evaluate)
    pooled = ship.pooled_validation("m.onnx", ["a", "b"], threads=1, limit=600, fovea_config="cfg")
    assert pooled == pytest.approx({"add_0.1d": 60.0, "add_0.5d": 92.0, "detected": 96.75})
    assert calls == [
        ("a", "validation", 600, {"fovea_config": "cfg"}),
        ("b", "validation", 600, {"fovea_config": "cfg"}),
    ]
    assert ship.pooled_validation("m.onnx", "b", threads=1, limit=None)["add_0.1d"] == pytest.approx(30.0)
    assert card.data_names("a") == "`a`" and card.data_names(["a", "b"]) == "each of `a` + `b`"


def test_card_shows_what_the_refinement_adds_and_the_goal_verdict():
    """The card's served-vs-network table per set, the paths line, the goal table's verdict per set and
    the reproducibility lines, all from the eval JSON's entries."""
    from export.card import _goal_section, _refine_section, _reproducibility_section

    def res(near, medium, far, all_, **extra):
        table = {"near": near, "medium": medium, "far": far, "all": all_}
        return {"add_0.1d": table, "add_0.05d": table, "add_0.5d": table, **extra}

    paths = {
        "pose_from": {"refined": 90, "fovea": 10},
        "refine_skipped": {"not_converged": 10},
        "refine_score": {"p10": 0.5, "p25": 0.8, "p50": 0.9, "p75": 0.95, "p90": 0.99},
        "made_better": {"frames": 20, "pct": 22.2},
        "made_worse": {"frames": 2, "pct": 2.2},
        "nees": {"refined": {"n": 90, "median": 5.1, "mean": 9.0, "inside_95_pct": 80.0}},
    }
    served = res(93.0, 87.0, 76.0, 85.0, paths=paths, versions={"onnxruntime": "1.0"}, data_sha256="ab12")
    network = res(60.0, 55.0, 40.0, 52.0)
    heldout = {"name": "b", "fp32": res(90.0, 80.0, 70.0, 80.0), "int8": res(89.0, 80.0, 70.0, 79.5)}
    heldout["fp32_network"] = res(61.0, 50.0, 41.0, 50.0)
    text = "\n".join(_refine_section(served, network, heldout, "cube"))
    assert "| `cube` (test split) | network alone | 60.0 | 55.0 | 40.0 | 52.0 |" in text
    assert "| `cube` (test split) | served: refined | 93.0 | 87.0 | 76.0 | 85.0 |" in text
    assert "| `b` | network alone | 61.0 | 50.0 | 41.0 | 50.0 |" in text
    assert "pose from refined 90, fovea 10" in text and "2.2 % worse" in text and "80.0 % inside" in text
    assert _refine_section(served, None, heldout, "cube") == []
    goal = "\n".join(_goal_section(served, served, heldout, "cube"))
    assert "`cube` FP32: met" in goal and "`b` FP32: missed in near, medium, far, all" in goal
    repro = "\n".join(_reproducibility_section(served, None))
    assert "onnxruntime 1.0" in repro and "sha256 `ab12`" in repro


def test_artifact_metadata_names_no_machine_path(tmp_path, monkeypatch):
    """``portable``: an absolute path in the training config or the dataset record becomes relative to
    the working directory (inside it) or its last two parts (outside it); other values are unchanged."""
    from export.onnx_export import portable

    monkeypatch.chdir(tmp_path)
    doc = {
        "data": str(tmp_path / "data" / "cube"),
        "cache_dir": "/elsewhere/machine/cache",
        "roots": ["/a/b/data/extra", "relative/x"],
        "lr": 0.001,
        "name": "/",
    }
    assert portable(doc) == {
        "data": "data/cube",
        "cache_dir": "machine/cache",
        "roots": ["data/extra", "relative/x"],
        "lr": 0.001,
        "name": "/",
    }
    models = Path(__file__).resolve().parents[1] / "models"

    def absolute(x):
        if isinstance(x, dict):
            return [p for v in x.values() for p in absolute(v)]
        if isinstance(x, list | tuple):
            return [p for v in x for p in absolute(v)]
        return [x] if isinstance(x, str) and x.startswith("/") and len(x) > 1 else []

    for name in ("cube.onnx", "cube_int8.onnx"):
        if (models / name).is_file():
            meta = load_model(models / name, threads=1, warmup=0).metadata
            assert not absolute([meta.train_config, meta.dataset]), name
    if (models / "cube.pt").is_file():
        from export import checkpoint

        state = checkpoint.load(models / "cube.pt")
        assert not absolute([state.get("config"), state.get("dataset")])
