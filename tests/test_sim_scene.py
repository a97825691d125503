"""sim_link.scene: pose statistics of the sampler (no rendering), eclipse handling, the approach script."""

import numpy as np

from flightpose.core.intrinsics import SWISSCUBE_SENSOR, intrinsics_from_fov
from sim_link.scene import SceneConfig, SceneSampler, approach_sequence, in_earth_shadow, render_frame
from sim_link.target import BODY_SIZE_MM, build_swisscube

D = SceneConfig().diameter_mm


def test_depths_of_1000_frames_cover_1d_to_10d():
    sampler = SceneSampler(SceneConfig(), seed=0)
    z = np.array([t[2] for i in range(10) for _, t in sampler.poses(100, 0, i)])
    assert len(z) == 1000
    assert z.min() >= 1.0 * D - 1e-6 and z.max() <= 10.0 * D + 1e-6
    tenths = np.histogram(z / D, bins=10, range=(1, 10))[0]
    assert tenths.min() > 0, tenths


def test_motion_is_smooth_and_attitudes_spread():
    sampler = SceneSampler(SceneConfig(), seed=1)
    for i in range(8):
        poses = sampler.poses(30, 0, i)
        for (Ra, ta), (Rb, tb) in zip(poses, poses[1:], strict=False):
            angle = np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))
            assert angle < 5.0
            assert np.linalg.norm(tb - ta) < 0.1 * ta[2]
    # Uniform on SO(3): the mean rotation matrix of many sequences' first frames is near zero.
    Rs = [sampler.poses(1, 1, i)[0][0] for i in range(60)]
    assert np.abs(np.mean(Rs, axis=0)).max() < 0.3


def test_frames_in_earth_shadow_are_dropped():
    assert in_earth_shadow(np.array([0, 0, 7000.0]), np.array([0, 0, 1.0]))  # the Sun behind the Earth
    assert not in_earth_shadow(np.array([0, 0, 7000.0]), np.array([0, 0, -1.0]))  # the Sun behind us
    for s in SceneSampler(SceneConfig(), seed=2).sequence(50, 0, 0):
        assert not in_earth_shadow(s.earth_center_cam_km, s.sun_dir_cam)


def test_approach_goes_from_10d_to_1d_and_renders():
    cfg = SceneConfig().with_size(128)
    states = approach_sequence(12, seed=3, config=cfg)
    z = np.array([s.t_mm[2] for s in states])
    np.testing.assert_allclose([z[0], z[-1]], [10 * D, 1 * D])
    assert np.all(np.diff(z) < 0)
    image, mask, R, t, K = render_frame(states[-1], cfg)
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8 and mask.shape == (128, 128)
    np.testing.assert_allclose(K, intrinsics_from_fov(128, 128, 100.0))
    assert mask.sum() > 0 and image[mask].mean() > image[~mask].mean()


def test_an_approach_to_a_hold_comes_to_rest_at_both_ends():
    """``hold``: the same path from 10 d to 1 d, eased, so range rate, drift and spin vanish at both ends
    (a forwards-then-backwards play of it reverses no velocity within a frame); the constant-rate
    approach's first step is the path's mean step."""
    cfg = SceneConfig().with_size(128)
    held = approach_sequence(21, seed=3, config=cfg, hold=True)
    steady = approach_sequence(21, seed=3, config=cfg)
    z = np.array([s.t_mm[2] for s in held])
    np.testing.assert_allclose([z[0], z[-1]], [10 * D, 1 * D])
    assert np.all(np.diff(z) < 0)
    dz, mean_step = np.abs(np.diff(z)), 9 * D / 20
    assert dz[0] < 0.15 * mean_step and dz[-1] < 0.15 * mean_step and dz[10] > 1.5 * mean_step
    np.testing.assert_allclose(abs(steady[1].t_mm[2] - steady[0].t_mm[2]), mean_step)

    def turn_deg(a, b):  # the target's rotation between two frames
        c = (np.trace(np.asarray(b.R) @ np.asarray(a.R).T) - 1.0) / 2.0
        return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))

    spin = [turn_deg(a, b) for a, b in zip(held[:-1], held[1:], strict=True)]
    steady_spin = turn_deg(steady[0], steady[1])
    assert spin[0] < 0.15 * steady_spin and spin[-1] < 0.15 * steady_spin and spin[10] > steady_spin
    np.testing.assert_allclose(held[0].R, steady[0].R)


def test_the_scene_uses_the_swisscube_sensor_and_target():
    """The default scene's camera is SWISSCUBE_SENSOR's unrounded lens, to the bit the 1024², 100° K
    it always rendered with; its depth unit is the target model's diameter, not a copy of it."""
    cfg = SceneConfig()
    assert (cfg.width, cfg.height, cfg.diagonal_fov_deg) == (1024, 1024, 100.0)
    assert cfg.K.tolist() == SWISSCUBE_SENSOR.K.tolist() == intrinsics_from_fov(1024, 1024, 100.0).tolist()
    assert cfg.with_size(256).K.tolist() == intrinsics_from_fov(256, 256, 100.0).tolist()
    assert D == build_swisscube().diameter == float(np.linalg.norm(BODY_SIZE_MM))


def test_a_faster_camera_samples_the_same_motion_more_often():
    """frame_rate_hz 60: the same seed draws the same motion, sampled 12× as often (the scene's rates are
    per 5 Hz frame), so frame 12·k at 60 Hz is frame k at 5 Hz; the default rate is the reference."""
    from dataclasses import replace

    cfg5 = SceneConfig(width=160, height=160)
    cfg60 = replace(cfg5, frame_rate_hz=60.0)
    slow = SceneSampler(cfg5, seed=3).sequence(4, 0, 1)
    fast = SceneSampler(cfg60, seed=3).sequence(37, 0, 1)
    for k in range(4):
        np.testing.assert_allclose(fast[12 * k].R, slow[k].R, atol=1e-9)
        np.testing.assert_allclose(fast[12 * k].t_mm, slow[k].t_mm, atol=1e-6)
    step = np.degrees(np.arccos(np.clip((np.trace(fast[1].R.T @ fast[0].R) - 1) / 2, -1, 1)))
    assert 0.5 / 12 - 1e-6 <= step <= 3.0 / 12 + 1e-6  # SceneConfig.rotation_rate_deg per 5 Hz frame
    try:
        SceneSampler(replace(cfg5, frame_rate_hz=0.0), seed=3).sequence(2, 0, 0)
    except ValueError as exc:
        assert "frame_rate_hz" in str(exc) and "0.0" in str(exc)
    else:
        raise AssertionError("a frame rate of 0 was accepted")
