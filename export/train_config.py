"""What a training run is given: ``TrainConfig`` (the keys of a training TOML file, every default the
paper's: docs/method.md, "Training"), ``load_config`` (a file plus ``--set KEY=VALUE`` overrides) and
``Run`` (where this process trains).

The floor below ``export.train`` (the loop), ``export.train_log`` (its log) and ``export.recipe`` (chains
of runs, whose stages' configs are checked here before anything trains): each imports these names from
here, so the imports run one way (train → recipe, train → train_log, all three → train_config).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from export.augment import AugmentConfig
from export.data import FoveaViews
from flightpose.core.intrinsics import SWISSCUBE_INTERNAL_SIZE, SWISSCUBE_K_INT, scale_intrinsics
from flightpose.estimate.fusion import FusionConfig


@dataclass(frozen=True)
class TrainConfig:
    # data
    data: str = "data/swisscube"  # BOP root
    # further BOP roots whose training split joins data's (e.g. a near-range supplement rendered with
    # `flightpose synth --depth-range 1 2.5`); data's validation split stays the one validated on
    extra_data: tuple[str, ...] = ()
    train_split: str = "training"
    val_split: str = "validation"
    cache_dir: str = "cache"
    input_size: tuple[int, int] = SWISSCUBE_INTERNAL_SIZE  # (w, h) of the internal camera
    internal_K: tuple | None = None  # default: SwissCube's K_int scaled to input_size
    # fovea views ("detect wide, estimate close"): per training image, this many virtual-camera views
    # that make the target's diameter span `fovea_fill` of the input width, centred and zoomed with the
    # errors of a wide pass (normal centre offset × width, log-normal zoom); `fovea_fraction` of each
    # batch is drawn from them (None: uniformly over all entries). 0 views: the single wide pass.
    fovea_views: int = 0
    fovea_fill: float = 0.6
    fovea_centre_jitter: float | tuple[float, ...] = 0.06  # a list: one value per view (cycled)
    fovea_zoom_jitter: float | tuple[float, ...] = 0.15
    fovea_fraction: float | None = None
    # the runtime's perspective rule for the views' fill nearer than this many diameters
    # (flightpose.core.camera.perspective_fill; the runtime's default is 4.0); None: a constant fill
    fovea_perspective_depth_d: float | None = None
    # model
    backbone: str = "darknet53"
    pretrained: bool = False  # ImageNet weights shipped in a package (efficientnet_lite0)
    backbone_width: float = 1.0
    levels: tuple[str, ...] = ("P3", "P4", "P5", "P6", "P7")
    fpn_channels: int = 256
    head_channels: int = 256
    head_depth: int = 4
    gn_groups: int = 32
    # The keypoints: the mesh's box corners moved towards the box centre, c + keypoint_scale·(p − c);
    # 1 = the paper's corners. The reference sizes scale with them, so the ensemble-aware quotas see the
    # same corner spread. Why: SwissCube's panels make the box corners lie 0.89 d from the centre, in
    # empty space; at 1–1.5 d the nearest ones are 0.1–0.6 d from the camera (magnified 2–10×), and
    # there the shipped weights fail (ADD-0.1d 9–16 %, rotation error 17–23°). A warm start from weights
    # of another scale re-expresses the head (export.network.rescale_keypoint_offsets).
    keypoint_scale: float = 1.0
    # targets and losses
    quota_alpha: float = FusionConfig().alpha
    quota_lam: float = FusionConfig().lam
    pose_loss: str = "3d"  # "3d" (paper) or "2d" (ablation)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cls_weight: float = 0.01
    reg_weight: float = 0.1
    smooth_l1_beta: float = 0.02
    # weight of `losses.range_loss` (the range each positive cell's corners imply, in diameters) added
    # to the 3D pose loss; 0 = the paper's loss. The ray loss is nearly blind to range at far depths.
    range_loss_weight: float = 0.0
    # which entries it applies to: "fovea" views only, or "all" (the wide images too). Measured
    # (models/candidates/README.md, "a range term in the loss"): on "all" the wide pass lost far targets
    # (too few inliers in 29 of 112 far validation frames, vs 2-3): a far target spans ~8 px of the 128²
    # wide image, where the log of the corners' spread is noise times the depth in diameters. The wide
    # pass only has to find and bound the target; the fovea pass measures the range.
    range_loss_views: str = "fovea"
    # optimiser and schedule
    optimizer: str = "sgd"  # "sgd" (paper: Nesterov) or "adamw" (from-scratch training on a small budget)
    lr: float = 0.01  # for a batch of 8; scaled linearly with batch_size
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 1e-4
    warmup_iters: int = 1000
    warmup_factor: float = 1.0 / 3.0
    lr_steps: tuple[float, ...] = (2.0 / 3.0, 0.9)  # fractions of max_iters
    lr_gamma: float = 0.1
    clip_grad_norm: float = 5.0
    max_iters: int = 300_000
    batch_size: int = 8  # global (split over ranks)
    # augmentation
    # Curriculum: for the first `curriculum_iters` iterations train only on images whose target is
    # nearer than `curriculum_max_depth_d` diameters, without augmentation. Measured here (models/cube.md):
    # from scratch, on the full 1–10 d range, the corner regression stays collapsed on the object
    # centre for thousands of iterations; on near targets alone the loss falls within ~100 iterations,
    # but by fitting the training images: held-out sequences stay at (or above) the collapsed error.
    curriculum_iters: int = 0
    curriculum_max_depth_d: float = 4.0
    # Near weighting: entries whose target is nearer than `near_depth_d` diameters are drawn
    # `near_weight` times as often (within the wide and the fovea pool alike; 1 = uniform). On validation
    # the fovea pass fails most below 2 d, where the target overflows the frame (600 trackval frames:
    # ADD-0.1d 6 % at 1-1.5 d, 36 % at 1.5-2 d, against 50-90 % at 2-4 d), and such entries are ~11 % of
    # the data.
    near_weight: float = 1.0
    near_depth_d: float = 2.0
    augment_geometric: bool = True
    shift: float = 0.1
    scale: float = 0.1
    rotation_deg: float = 180.0
    augment_photometric: bool = True
    exposure: bool = True
    gamma: bool = True
    noise: bool = True
    blur: bool = True
    grayscale_probability: float = 0.0  # share of samples converted to grey (mono cameras)
    # run
    out_dir: str = "runs/paper"
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # torch intra-op threads; 0 = all cores
    workers: int = 0  # loader processes; 0 = in the training process
    log_interval: int = 20
    eval_interval: int = 5000
    eval_max_images: int = 200
    checkpoint_interval: int = 1000
    # Stop cleanly (checkpoint, exit 0, resumable with --resume) once this process has trained this many
    # minutes; 0 = no limit. The lr schedule still follows max_iters.
    time_limit_min: float = 0.0
    # Stop cleanly (checkpoint, exit 0, resumable with --resume) once this many iterations are done;
    # 0 = max_iters. The lr schedule still follows max_iters, so a run split in two at a config change
    # (a recipe's stage that changes the fovea jitter mid-schedule) trains as the one run it was.
    stop_iter: int = 0

    def __post_init__(self):
        if isinstance(self.extra_data, str):  # `--set extra_data=ROOT`: one root
            object.__setattr__(self, "extra_data", (self.extra_data,))
        if self.range_loss_views not in ("fovea", "all"):
            raise ValueError(f"range_loss_views: expected 'fovea' or 'all', found {self.range_loss_views!r}")
        if not 0.1 <= self.keypoint_scale <= 1.5:
            raise ValueError(f"keypoint_scale: expected a factor in [0.1, 1.5], found {self.keypoint_scale}")
        if not self.near_weight > 0.0:
            raise ValueError(f"near_weight: expected a sampling weight > 0, found {self.near_weight}")
        if not self.near_depth_d > 0.0:
            raise ValueError(f"near_depth_d: expected a depth > 0 diameters, found {self.near_depth_d}")
        if not 0 <= self.stop_iter <= self.max_iters:
            raise ValueError(f"stop_iter: expected 0 to max_iters ({self.max_iters}), found {self.stop_iter}")

    def K_int(self) -> np.ndarray:
        if self.internal_K is not None:
            return np.asarray(self.internal_K, np.float64).reshape(3, 3)
        return scale_intrinsics(SWISSCUBE_K_INT, self.input_size[0] / SWISSCUBE_INTERNAL_SIZE[0])

    def fovea(self) -> FoveaViews:
        return FoveaViews(
            self.fovea_views,
            self.fovea_fill,
            self.fovea_centre_jitter,
            self.fovea_zoom_jitter,
            self.seed,
            self.fovea_perspective_depth_d,
        )

    def augment(self) -> AugmentConfig:
        return AugmentConfig(
            geometric=self.augment_geometric,
            shift=self.shift,
            scale=self.scale,
            rotation_deg=self.rotation_deg,
            exposure=self.exposure and self.augment_photometric,
            gamma=self.gamma and self.augment_photometric,
            noise=self.noise and self.augment_photometric,
            blur=self.blur and self.augment_photometric,
            grayscale_probability=self.grayscale_probability if self.augment_photometric else 0.0,
        )


def load_config(path: str | Path | None, overrides: list[str] = ()) -> TrainConfig:
    """TOML file (flat keys of TrainConfig) plus ``KEY=VALUE`` overrides (VALUE in TOML syntax)."""
    values = tomllib.loads(Path(path).read_text()) if path else {}
    for item in overrides:
        key, _, text = item.partition("=")
        try:
            values[key.strip()] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            values[key.strip()] = text  # a bare string
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for key, value in values.items():
        if key not in fields:
            raise ValueError(f"{path}: unknown key {key!r}; expected one of {sorted(fields)}")
        if isinstance(value, list):
            values[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
    return TrainConfig(**values)


@dataclass
class Run:
    """Where this process trains: rank, world, device, and the run folder."""

    world: int
    rank: int
    device: torch.device
    use_cuda: bool
    out: Path

    @property
    def master(self) -> bool:
        return self.rank == 0
