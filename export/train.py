"""Train a WDR model: ``flightpose train --config FILE [--resume] [--out DIR] [--set KEY=VALUE ...]``
(or ``python -m export.train``; ``torchrun --nproc-per-node N -m export.train ...`` for many GPUs);
``flightpose train --recipe FILE [--out DIR] [--from-stage NAME] [--dry-run]`` runs a chain of such runs,
each from the one before (export/recipe.py; configs/recipes/cube.toml is the shipped weights' chain).

One loop, top to bottom: config → data cache → model → optimiser → (resume) → iterate: batch,
loss, backward, clip, step, log, validate, checkpoint. The config is a TOML file of the keys of
``TrainConfig`` (export/train_config.py); every default is the paper's (docs/method.md, "Training").
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from export import checkpoint, recipe
from export.data import CachedSplit, JoinedSplit, TrainBatches, build_cache, load_objects
from export.losses import pixel_loss, range_loss, ray_projection_loss, sigmoid_focal_loss
from export.network import WDRNet, normalize_bgr_uint8
from export.train_config import Run, TrainConfig, load_config
from export.train_log import TrainLog
from flightpose.core.camera import project
from flightpose.estimate.fusion import LevelPrediction, fuse
from flightpose.measure.metrics import DEPTH_BIN_NAMES, depth_bins_equal_thirds, sample_vertices
from flightpose.measure.scoring import frame_errors, summarize


def build_model(cfg: TrainConfig, num_classes: int) -> WDRNet:
    return WDRNet(
        cfg.backbone,
        num_classes,
        cfg.levels,
        cfg.backbone_width,
        cfg.fpn_channels,
        cfg.head_channels,
        cfg.head_depth,
        cfg.gn_groups,
        pretrained=cfg.pretrained,
        reference_scale=cfg.keypoint_scale,
    )


def learning_rate(cfg: TrainConfig, it: int) -> float:
    """Linear warm-up, then ×lr_gamma at each fraction of lr_steps (the base lr scaled by batch / 8)."""
    lr = cfg.lr * cfg.batch_size / 8.0
    if it < cfg.warmup_iters:
        a = it / cfg.warmup_iters
        lr *= cfg.warmup_factor * (1 - a) + a
    return lr * cfg.lr_gamma ** sum(it >= int(f * cfg.max_iters) for f in cfg.lr_steps)


def compute_loss(net, batch, cfg: TrainConfig, diameters: torch.Tensor):
    """Objectness focal loss + pose loss over positive cells, each summed, then averaged over images."""
    images = batch["image"]
    outputs = net(normalize_bgr_uint8(images))
    model = net.module if hasattr(net, "module") else net
    decoded = model.decode_all(outputs, cfg.input_size)
    logits = torch.cat([lg for lg, _ in decoded], 1)  # (B, N, C)
    corners = torch.cat([c for _, c in decoded], 1)  # (B, N, C, 8, 2)
    labels = batch["labels"]
    cls = sigmoid_focal_loss(logits.flatten(0, 1), labels.flatten(), cfg.focal_alpha, cfg.focal_gamma)
    b, n = torch.nonzero(labels > 0, as_tuple=True)
    c = labels[b, n] - 1
    pred = corners[b, n, c]
    if cfg.pose_loss == "3d":
        K = batch["K"][b]  # each image's own camera (internal or a fovea view's)
        true_cam = batch["corners_cam"][b, n]
        reg = ray_projection_loss(pred, true_cam, K, diameters[c], cfg.smooth_l1_beta)
        if cfg.range_loss_weight:
            ranged, true_px = pred, batch["corners_px"][b, n]
            depth_d = true_cam[..., 2].mean(-1) / diameters[c]
            if cfg.range_loss_views == "fovea":
                keep = batch["fovea"][b] > 0
                ranged, true_px, depth_d = ranged[keep], true_px[keep], depth_d[keep]
            reg = reg + cfg.range_loss_weight * range_loss(ranged, true_px, depth_d, cfg.smooth_l1_beta)
    else:
        reg = pixel_loss(pred, batch["corners_px"][b, n])
    count = images.shape[0]
    return (cfg.cls_weight * cls + cfg.reg_weight * reg) / count, cls.detach() / count, reg.detach() / count


def best_cell_corner_errors(
    scores: np.ndarray, corners: np.ndarray, true: np.ndarray
) -> tuple[float, float, float]:
    """The collapse diagnostic for one image: the most confident cell's corners (scores (N,), corners
    (N, 8, 2), all levels concatenated) against the true ones (8, 2). Returns the spread ratio
    (predicted / true extent; ~0 when every corner sits on the centre), the mean corner error and the
    error of the collapsed prediction (every corner at the true centroid), in pixels."""
    pred = corners[int(np.argmax(scores))]
    return (
        float(np.ptp(pred, 0).mean() / np.ptp(true, 0).mean()),
        float(np.abs(pred - true).mean()),
        float(np.abs(true - true.mean(0)).mean()),
    )


def _instance_record(
    levels: list[LevelPrediction], obj, R_true, t_true, K_e: np.ndarray, points: np.ndarray, reference_sizes
) -> dict:
    """One instance of one entry: the fused pose's ``frame_errors`` (``levels``: the network's scores and
    corners of the instance's class per level), with its status, true depth and the collapse diagnostic."""
    _, corner_err, collapsed = best_cell_corner_errors(
        np.concatenate([lv.scores for lv in levels]),
        np.concatenate([lv.corners for lv in levels]),
        project(obj.keypoints, R_true, t_true, K_e),
    )
    est = fuse(levels, obj.keypoints, K_e, reference_sizes)
    record = frame_errors(est.R if est.ok else None, est.t if est.ok else None, R_true, t_true, K_e, points)
    record.update(status=est.status, depth_mm=float(t_true[2]), corner_px=corner_err, collapsed_px=collapsed)
    return record


def _view_table(recs: list[dict], diameter: float) -> dict:
    """``summarize`` of one object's records in one view, plus the best cell's corner error and the
    collapsed prediction's, per depth bin and over all."""
    table = summarize(recs, diameter)
    labels, _ = depth_bins_equal_thirds(np.array([r["depth_mm"] for r in recs]))
    for key, col in (("corner_error_px", "corner_px"), ("collapsed_error_px", "collapsed_px")):
        values = np.array([r[col] for r in recs], np.float64)
        table[key] = {
            name: (float(values[labels == b].mean()) if (labels == b).any() else None)
            for b, name in enumerate(DEPTH_BIN_NAMES)
        } | {"all": float(values.mean())}
    return table


@torch.no_grad()
def evaluate(
    net: WDRNet,
    split: CachedSplit,
    objects,
    cfg: TrainConfig,
    device,
    max_images: int = 200,
    batch_size: int = 8,
) -> dict:
    """Validation on a cached split through the runtime's own path: the fusion (flightpose.estimate.fusion.fuse)
    makes each pose, flightpose.measure.scoring scores it (``frame_errors`` per frame, ``summarize`` per
    object and view: the same tables `flightpose eval` prints), plus the collapse diagnostic."""
    was_training = net.training
    net.eval()
    n = min(len(split), max_images) if max_images else len(split)
    # an even spread over the split's entries (a cache with fovea views interleaves them per image)
    order = np.unique(np.linspace(0, len(split) - 1, n).round().astype(np.int64))
    frames: dict[tuple[int, int], list[dict]] = {}  # per (class, view): evaluate's per-frame records
    class_of = {o.obj_id: c for c, o in enumerate(objects)}
    points = [sample_vertices(o.vertices, 1000, 0) for o in objects]  # as flightpose eval samples
    for start in range(0, len(order), batch_size):
        rows = order[start : start + batch_size]
        images = torch.from_numpy(np.array(split.images[rows])).to(device)
        decoded = net.decode_all(net(normalize_bgr_uint8(images)), cfg.input_size)
        probs = [(torch.sigmoid(lg).cpu().numpy(), c.cpu().numpy()) for lg, c in decoded]
        for i, e in enumerate(rows):
            K_e, view = split.K[e], int(split.view[e])
            for g in range(split.obj_id.shape[1]):
                c = class_of.get(int(split.obj_id[e, g]))
                if c is None:
                    continue
                levels = [LevelPrediction(p[i, :, c], k[i, :, c]) for p, k in probs]
                record = _instance_record(
                    levels, objects[c], split.R[e, g], split.t[e, g], K_e, points[c], net.reference_sizes
                )
                frames.setdefault((c, view), []).append(record)
    net.train(was_training)
    result = {}
    for (c, view), recs in sorted(frames.items()):
        # wide entries under the object's name (as before fovea views existed), fovea views beside them
        result[f"obj_{objects[c].obj_id:06d}" + ("" if view == 0 else "/fovea")] = _view_table(
            recs, objects[c].diameter
        )
    return result


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, TrainConfig]:
    ap = argparse.ArgumentParser(prog="flightpose train", description=__doc__.splitlines()[0])
    ap.add_argument(
        "--recipe",
        metavar="TOML",
        help="run a chain of stages (configs/recipes/*.toml: each stage's config, overrides, data and "
        "init) instead of one run; with --out DIR, --from-stage NAME, --dry-run",
    )
    ap.add_argument("--from-stage", metavar="NAME", help="with --recipe: start at this stage")
    ap.add_argument(
        "--dry-run", action="store_true", help="with --recipe: print each stage's command line, run nothing"
    )
    ap.add_argument("--config", help="TOML file of TrainConfig keys (defaults: the paper's)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt")
    ap.add_argument(
        "--init",
        metavar="WEIGHTS",
        help="start from these weights (a checkpoint or models/cube.pt; the architecture must match) with "
        "a fresh optimiser and schedule",
    )
    ap.add_argument("--out", help="run folder (default: the config's out_dir)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)"
    )
    args = ap.parse_args(argv)
    if args.recipe:
        alone = [f for f in ("config", "init", "set", "resume") if getattr(args, f)]
        if alone:
            ap.error(f"--recipe: the stages give config, init, overrides; found also --{alone[0]}")
    elif args.from_stage or args.dry_run:
        ap.error("--from-stage and --dry-run go with --recipe")
    cfg = load_config(args.config, args.set + ([f"out_dir={json.dumps(args.out)}"] if args.out else []))
    return args, cfg


def setup_run(cfg: TrainConfig) -> Run:
    """torchrun's environment (one process when absent), the device, threads and seeds."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    if world > 1:
        # DDP's constructor imports torch._dynamo, which imports torch.distributed.nn.functional, whose
        # collectives take `group=group.WORLD` as a default argument, evaluated at import: imported
        # after init_process_group, those defaults hold the default group for good, and
        # destroy_process_group cannot free it (see the end of main). Imported before, they hold None.
        importlib.import_module("torch._dynamo")
        torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    torch.manual_seed(cfg.seed + rank)
    if cfg.batch_size % world:
        raise ValueError(f"batch_size: expected a multiple of WORLD_SIZE={world}, found {cfg.batch_size}")
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return Run(world, rank, device, use_cuda, out)


def prepare_data(cfg: TrainConfig, run: Run) -> tuple[CachedSplit, CachedSplit | None, list]:
    """The one-time caches of the splits (rank 0 builds them, the others wait and open them)."""

    def cache(split: str, workers: int = 2, root: str = cfg.data) -> Path:
        return build_cache(
            root, split, cfg.input_size, cfg.K_int(), cfg.cache_dir, workers, fovea=cfg.fovea()
        )

    def train_caches(workers: int = 2) -> list[Path]:  # data's training split, then each extra root's
        return [cache(cfg.train_split, workers, root) for root in (cfg.data, *cfg.extra_data)]

    val_path = None
    if run.master:
        train_paths = train_caches(cfg.threads or 2)
        if (Path(cfg.data) / f"{cfg.val_split}.txt").is_file():
            val_path = cache(cfg.val_split)
    if run.world > 1:
        torch.distributed.barrier()
        if not run.master:  # complete now: this only opens them
            train_paths = train_caches()
    parts = [CachedSplit(p) for p in train_paths]
    train_split = parts[0] if len(parts) == 1 else JoinedSplit(parts)
    val_split = CachedSplit(val_path) if val_path else None
    objects = load_objects(cfg.data, train_split.meta["obj_ids"], cfg.keypoint_scale)
    return train_split, val_split, objects


def build_optimizer(cfg: TrainConfig, net: torch.nn.Module) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(
            net.parameters(),
            lr=learning_rate(cfg, 0),
            momentum=cfg.momentum,
            nesterov=cfg.nesterov,
            weight_decay=cfg.weight_decay,
        )
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(net.parameters(), lr=learning_rate(cfg, 0), weight_decay=cfg.weight_decay)
    raise ValueError(f"optimizer: expected 'sgd' or 'adamw', found {cfg.optimizer!r}")


def restore(args, run: Run, net, optimizer, objects) -> int:
    """--init (weights, fresh schedule) or --resume (everything, from OUT/ckpt.pt); the start iteration."""
    if args.resume:
        path = run.out / "ckpt.pt"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: --resume needs a checkpoint here; found none")
        state = checkpoint.Checkpoint.load(path, run.device)
        if state.optimizer is None:
            raise checkpoint.CheckpointError(
                path, "optimizer", "the optimiser state --resume continues with", "none (a shipped copy?)"
            )
        net.load_state_dict(state.model)
        optimizer.load_state_dict(state.optimizer)
        return state.iteration
    if args.init:
        checkpoint.warm_start(net, args.init, run.device, [o.keypoints for o in objects])
    return 0


def make_loader(cfg: TrainConfig, run: Run, batches: TrainBatches, start: int):
    """Batch ``it`` for it = start, …: in worker processes, or in this one (workers = 0)."""
    if cfg.workers <= 0:
        return (batches[it] for it in range(start, cfg.max_iters))
    return iter(
        torch.utils.data.DataLoader(
            batches,
            batch_size=None,
            sampler=range(start, cfg.max_iters),
            num_workers=cfg.workers,
            pin_memory=run.use_cuda,
            prefetch_factor=4,
            persistent_workers=False,
        )
    )


def checkpoint_state(cfg, model, optimizer, it: int, objects, train_split) -> checkpoint.Checkpoint:
    return checkpoint.Checkpoint.of_training(cfg, model, optimizer, it, objects, len(train_split))


def time_is_up(cfg: TrainConfig, run: Run, elapsed_s: float, done: int) -> bool:
    """time_limit_min reached; under DDP rank 0's clock decides, so every rank stops at the same iteration."""
    if cfg.time_limit_min <= 0 or done >= cfg.max_iters or done % cfg.log_interval:
        return False
    stop = torch.tensor(float(elapsed_s > 60.0 * cfg.time_limit_min), device=run.device)
    if run.world > 1:
        torch.distributed.broadcast(stop, 0)
    return bool(stop.item())


def train_batches(cfg: TrainConfig, run: Run, model, train_split, objects) -> TrainBatches:
    """This rank's share of the training batches, with the config's augmentation and quotas."""
    return TrainBatches(
        train_split,
        objects,
        cfg.batch_size // run.world,
        model.strides,
        model.reference_sizes,
        cfg.augment(),
        cfg.seed,
        run.rank,
        cfg.quota_alpha,
        cfg.quota_lam,
        curriculum_iters=cfg.curriculum_iters,
        curriculum_max_depth_mm=cfg.curriculum_max_depth_d * objects[0].diameter,
        fovea_fraction=cfg.fovea_fraction,
        near_weight=cfg.near_weight,
        near_depth_mm=cfg.near_depth_d * objects[0].diameter,
    )


def train_step(cfg: TrainConfig, run: Run, net, optimizer, batch, diameters, it: int):
    """One optimiser step at iteration ``it``; returns the learning rate, the losses and the gradient norm."""
    lr = learning_rate(cfg, it)
    for group in optimizer.param_groups:
        group["lr"] = lr
    loss, cls, reg = compute_loss(net, batch, cfg, diameters)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip_grad_norm)
    optimizer.step()
    if run.use_cuda:
        torch.cuda.synchronize()
    return lr, loss, cls, reg, grad_norm


def stop_early(cfg: TrainConfig, run: Run, log: TrainLog, done: int, elapsed_s: float, state) -> bool:
    """Whether training ends at iteration ``done`` (time_limit_min, stop_iter); rank 0 then saves the
    checkpoint (``state()``, built only when it is saved) and says where it is."""
    ckpt_path = run.out / "ckpt.pt"
    if time_is_up(cfg, run, elapsed_s, done):
        if run.master:
            state().save(ckpt_path)
            log.event("time_limit", iter=done, minutes=cfg.time_limit_min)
            log.say(
                f"time limit of {cfg.time_limit_min:g} min reached at iteration {done}; "
                f"checkpoint {ckpt_path} (continue with --resume)"
            )
        return True
    if cfg.stop_iter and done >= cfg.stop_iter and done < cfg.max_iters:
        if run.master:
            if done % cfg.checkpoint_interval:
                state().save(ckpt_path)
            log.event("stop_iter", iter=done)
            log.say(f"stopped at iteration {done} of {cfg.max_iters}; checkpoint {ckpt_path} (--resume)")
        return True
    return False


def log_start(log: TrainLog, args, cfg: TrainConfig, run: Run, model, start: int, train_images: int) -> None:
    """The run's first record: where it starts, from which weights, its config, world and size."""
    log.event(
        "start",
        iter=start,
        init=args.init,  # the weights a warm start began from (None: resumed, or the config's backbone)
        config=dataclasses.asdict(cfg),
        world=run.world,
        device=str(run.device),
        params=sum(p.numel() for p in model.parameters()),
        train_images=train_images,
    )


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_args(argv)
    if args.recipe:
        return recipe.main(args.recipe, args.out, args.from_stage, args.dry_run, train=main)
    run = setup_run(cfg)
    train_split, val_split, objects = prepare_data(cfg, run)
    model = build_model(cfg, len(objects)).to(run.device)
    optimizer = build_optimizer(cfg, model)
    start = restore(args, run, model, optimizer, objects)
    net = model
    if run.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[run.device.index] if run.use_cuda else None
        )
    diameters = torch.tensor([o.diameter for o in objects], dtype=torch.float32, device=run.device)
    batches = train_batches(cfg, run, model, train_split, objects)
    loader = make_loader(cfg, run, batches, start)
    ckpt_path = run.out / "ckpt.pt"
    log = TrainLog(run, cfg, start)
    log_start(log, args, cfg, run, model, start, len(train_split))

    net.train()
    t_last = t_begin = time.perf_counter()
    for it in range(start, cfg.max_iters):
        batch = {k: v.to(run.device, non_blocking=True) for k, v in next(loader).items()}
        t_data = time.perf_counter()
        lr, loss, cls, reg, grad_norm = train_step(cfg, run, net, optimizer, batch, diameters, it)
        t_step = time.perf_counter()
        done = it + 1
        if run.master:
            log.step(it, loss, cls, reg, lr, grad_norm, t_data - t_last, t_step - t_data)
            if done % cfg.checkpoint_interval == 0 or done == cfg.max_iters:
                checkpoint_state(cfg, model, optimizer, done, objects, train_split).save(ckpt_path)
            if val_split is not None and (done % cfg.eval_interval == 0 or done == cfg.max_iters):
                log.validation(
                    done, evaluate(model, val_split, objects, cfg, run.device, cfg.eval_max_images)
                )
        t_last = time.perf_counter()
        state = functools.partial(checkpoint_state, cfg, model, optimizer, done, objects, train_split)
        if stop_early(cfg, run, log, done, t_last - t_begin, state):
            break
    log.close()
    if run.world > 1:
        # The process group must be freed here, its worker threads joined, before the interpreter
        # finalises: a gloo worker still releasing the last collective's tensors (the time limit's
        # broadcast) would need the GIL then and be ended inside a destructor, "terminate called
        # without an active exception" (SIGABRT). DDP's reducer holds the group: it goes first.
        del net
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
