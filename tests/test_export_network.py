"""Backbone registry, FPN levels, head initialisation and the decoding formula."""

import math

import numpy as np
import pytest
import torch

from export.augment import AugmentConfig, photometric, random_affine, refit_pose
from export.backbones import create_backbone, list_backbones
from export.network import WDRNet, cell_centres, decode
from flightpose.core.camera import project, warp_points
from flightpose.core.geometry import bbox_corners, random_rotation
from flightpose.core.intrinsics import SWISSCUBE_K_INT


@pytest.mark.parametrize("name", ["darknet_lite", "mobilenetv2"])
def test_backbones_hand_back_c3_c5_at_strides_8_16_32(name):
    bb = create_backbone(name, width=0.5).eval()
    feats = bb(torch.zeros(1, 3, 64, 96))
    assert [tuple(f.shape[2:]) for f in feats] == [(8, 12), (4, 6), (2, 3)]
    assert tuple(f.shape[1] for f in feats) == bb.out_channels


def test_registry_names_and_unknown_backbone():
    assert {"darknet53", "darknet_lite", "mobilenetv2"} <= set(list_backbones())
    with pytest.raises(KeyError, match="darknet53"):
        create_backbone("resnet9000")


def test_darknet53_is_the_papers_size():
    n = sum(p.numel() for p in WDRNet("darknet53").parameters())
    assert 49e6 < n < 52e6  # docs/method.md: about 51.5 M


@pytest.mark.parametrize("levels", [("P3", "P4", "P5"), ("P3", "P4", "P5", "P6", "P7"), ("P4", "P6")])
def test_levels_are_selectable_and_head_is_initialised(levels):
    net = WDRNet(
        "darknet_lite",
        num_classes=2,
        levels=levels,
        backbone_width=0.5,
        fpn_channels=16,
        head_channels=16,
        head_depth=2,
        gn_groups=8,
    ).eval()
    out = net(torch.zeros(1, 3, 256, 256))
    assert len(out) == len(levels)
    for (logits, off), name in zip(out, levels, strict=False):
        cells = (256 // {"P3": 8, "P4": 16, "P5": 32, "P6": 64, "P7": 128}[name]) ** 2
        assert logits.shape == (1, cells, 2) and off.shape == (1, cells, 2, 8, 2)
    assert net.head.objectness.bias.detach().numpy() == pytest.approx(-math.log(99), abs=1e-4)


def test_decode_is_offset_times_reference_size_plus_cell_centre():
    centres = cell_centres(2, 3, 16)
    assert centres[4].tolist() == [1 * 16 + 8, 1 * 16 + 8] and centres[2].tolist() == [40, 8]
    off = torch.zeros(1, 6, 1, 8, 2)
    off[0, 5, 0, 3] = torch.tensor([0.5, -0.25])
    px = decode(off, centres, 64.0)
    assert px[0, 5, 0, 3].tolist() == [40 + 32, 24 - 16]


def test_rotation_about_the_principal_point_refits_the_pose_exactly():
    rng = np.random.default_rng(0)
    kp = bbox_corners(np.array([[-50.0, -50.0, -50.0], [50.0, 50.0, 50.0]]))
    cfg = AugmentConfig(shift=0.0, scale=0.0)
    for _ in range(5):
        R, t = random_rotation(rng), np.array([40.0, -30.0, 600.0])
        M = random_affine(rng, (512, 512), (256.0, 256.0), cfg)
        target = warp_points(project(kp, R, t, SWISSCUBE_K_INT), M)
        R2, t2 = refit_pose(kp, target, SWISSCUBE_K_INT, R, t)
        assert np.abs(project(kp, R2, t2, SWISSCUBE_K_INT) - target).max() < 1e-3
        assert np.linalg.norm(t2) == pytest.approx(np.linalg.norm(t), rel=1e-4)  # a rotation about the axis


def test_photometric_switches():
    image = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    off = AugmentConfig(exposure=False, gamma=False, noise=False, blur=False)
    assert np.array_equal(photometric(np.random.default_rng(1), image, off), image)
    assert not np.array_equal(photometric(np.random.default_rng(1), image, AugmentConfig()), image)


def test_grayscale_augmentation_feeds_a_mono_frame_as_the_runtime_does():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    only_grey = AugmentConfig(exposure=False, gamma=False, noise=False, blur=False, grayscale_probability=1.0)
    out = photometric(np.random.default_rng(1), image, only_grey)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.array_equal(out[..., 0], out[..., 1]) and np.array_equal(out[..., 1], out[..., 2])
    luma = 0.299 * image[..., 0] + 0.587 * image[..., 1] + 0.114 * image[..., 2]
    assert np.abs(out[..., 0].astype(float) - luma).max() <= 1.0
    # off by default: the draw sequence of earlier configs is unchanged
    off = AugmentConfig(exposure=False, gamma=False, noise=False, blur=False)
    assert np.array_equal(photometric(np.random.default_rng(1), image, off), image)


def _small_net(reference_scale=1.0, seed=0):
    torch.manual_seed(seed)
    net = WDRNet(
        "darknet_lite",
        num_classes=2,
        levels=("P3", "P4"),
        backbone_width=0.25,
        fpn_channels=8,
        head_channels=8,
        head_depth=1,
        gn_groups=4,
        reference_scale=reference_scale,
    ).eval()
    with torch.no_grad():  # a head that predicts distinct corners (the init's is near zero)
        net.head.offsets.weight.normal_(0.0, 0.3)
        net.head.offsets.bias.normal_(0.0, 0.5)
    return net


def _corners(net, x):
    with torch.no_grad():
        return [c for _, c in net.decode_all(net(x), (64, 64))]


@pytest.mark.parametrize("scale", [0.6, 1.3])
def test_keypoint_rescale_moves_each_cells_corners_towards_their_mean(scale):
    from export.network import rescale_keypoint_offsets

    x = torch.randn(1, 3, 64, 64)
    old = _small_net()
    new = _small_net(reference_scale=scale)
    new.load_state_dict(old.state_dict())
    assert new.reference_sizes == pytest.approx([r * scale for r in old.reference_sizes])
    rescale_keypoint_offsets(new.head, scale)
    for a, b in zip(_corners(old, x), _corners(new, x), strict=True):
        mean = a.mean(dim=3, keepdim=True)  # per cell and class, over the 8 corners
        assert torch.allclose(b, mean + scale * (a - mean), atol=1e-3)
        assert not torch.allclose(a, b, atol=1e-2)


def test_warm_start_re_expresses_the_head_for_rescaled_keypoints_and_refuses_other_ones(tmp_path):
    from export import checkpoint
    from export.data import scaled_keypoints

    kp = bbox_corners(np.array([[-118.7, -86.7, -56.75], [118.7, 86.7, 62.75]]))
    old = _small_net()
    path = tmp_path / "w.pt"  # weights alone (read_weights), with the keypoints they were trained for
    torch.save({"model": old.state_dict(), "objects": [{"keypoints_mm": kp.tolist()}] * 2}, path)
    x = torch.randn(1, 3, 64, 64)
    new = _small_net(reference_scale=0.6, seed=1)
    checkpoint.warm_start(new, path, keypoints=[scaled_keypoints(kp, 0.6)] * 2)
    for a, b in zip(_corners(old, x), _corners(new, x), strict=True):
        mean = a.mean(dim=3, keepdim=True)
        assert torch.allclose(b, mean + 0.6 * (a - mean), atol=1e-3)
    same = _small_net(seed=2)  # the same keypoints: the weights as saved
    checkpoint.warm_start(same, path, keypoints=[kp] * 2)
    assert torch.equal(same.head.offsets.weight, old.head.offsets.weight)
    with pytest.raises(ValueError, match="not a rescaling"):
        checkpoint.warm_start(_small_net(), path, keypoints=[kp + [5.0, 0.0, 0.0]] * 2)
