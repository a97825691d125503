"""sim_link.sensor: one sensor model after either renderer; the numpy backend's bytes are those it had
before the sensor was its own module; deterministic for a seed."""

import hashlib
import math
from dataclasses import replace

import cv2
import numpy as np

from sim_link.scene import SceneConfig, SceneSampler, render_frame
from sim_link.sensor import SensorConfig, SensorState, _noise_bank, apply_sensor, encode_jpeg

#: Frames 0 and 1 of testing sequence 1, seed 5, 64² (the target at 4.2 d, blurred): sha256 of the
#: uint8 image, its JPEG and the packed mask, as rendered by scene.apply_sensor before sim_link.sensor.
FRAMES_64 = (
    (
        "19e42a6a9124f6611617991f93e046c78cedc40e0c455725a513dc2240f41d2a",
        "9880ad0bcc3d7b5252b4a60d137324ce569039e3123381e76028d6a4b239b45a",
        "b4bc2661001442e38402df9e307901b63df2d3a5418cb5e7e2e544c614d795f2",
    ),
    (
        "39d41a5e3f269e7b5e6662ee69a576580fa395445f2c533d0579c54d5c0d9820",
        "badb774b68e33cc4ec0f2d192504fcfa5fd6b2df32ec63d00ef673faf81f774f",
        "acfe2ffd44f6ccc37fb539617791536522ad788686a6ac9f9e68930d45a47869",
    ),
)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_numpy_backend_frames_keep_their_bytes():
    cfg = SceneConfig().with_size(64)
    states = SceneSampler(cfg, 5).sequence(2, 2, 1)
    assert states[0].blur_sigma_px > 0.05  # the blur path is exercised
    for state, want in zip(states, FRAMES_64, strict=True):
        frame = render_frame(state, cfg)
        found = (
            _sha(frame.image.tobytes()),
            _sha(encode_jpeg(frame.image)),
            _sha(np.packbits(frame.mask).tobytes()),
        )
        assert found == want


def _sensor_before(radiance, state, blur_box=None):
    """scene.apply_sensor as it was written before sim_link.sensor (the reference of the refactoring)."""
    h, w = radiance.shape[:2]
    s = radiance
    s *= np.float32(state.exposure)
    if state.blur_sigma_px > 0.05:
        if blur_box is None:
            s = cv2.GaussianBlur(s, (0, 0), state.blur_sigma_px)
        else:
            m = int(math.ceil(3 * state.blur_sigma_px)) + 1
            x0, y0, x1, y1 = blur_box
            x0, y0, x1, y1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
            if x1 > x0 and y1 > y0:
                s[y0:y1, x0:x1] = cv2.GaussianBlur(s[y0:y1, x0:x1], (0, 0), state.blur_sigma_px)
    sigma = cv2.sqrt(cv2.addWeighted(s, float(state.shot_noise), s, 0.0, float(state.read_noise) ** 2))
    oy, ox = state.noise_offset
    s = cv2.add(s, cv2.multiply(sigma, _noise_bank(h, w)[oy : oy + h, ox : ox + w]))
    s = cv2.sqrt(cv2.max(s, 0.0))
    return cv2.convertScaleAbs(s, alpha=255.0)


def test_sensor_matches_the_function_it_replaces_on_fixed_inputs():
    rng = np.random.default_rng(1)
    radiance = (rng.random((40, 56, 3), dtype=np.float32) ** 3) * 1.6  # some pixels over-expose
    for blur, box in ((0.0, None), (0.7, None), (0.7, (10, 5, 30, 25)), (1.3, (0, 0, 56, 40))):
        state = SensorState(1.3, blur, 0.002, 0.0012, (7, 3))
        assert np.array_equal(
            apply_sensor(radiance.copy(), state, box), _sensor_before(radiance.copy(), state, box)
        )


def test_sensor_is_deterministic_for_a_seed():
    radiance = np.random.default_rng(2).random((32, 48, 3), dtype=np.float32)
    images = []
    for _ in range(2):
        state = SensorConfig().draw(np.random.default_rng(42))
        images.append(encode_jpeg(apply_sensor(radiance.copy(), state)))
    assert images[0] == images[1]
    other = SensorConfig().draw(np.random.default_rng(43))
    assert encode_jpeg(apply_sensor(radiance.copy(), other)) != images[0]


def test_draw_follows_the_generator_order_and_the_noise_scale():
    a = SensorConfig().draw(np.random.default_rng(9))
    rng = np.random.default_rng(9)
    exposure = 0.9 * 2.0 ** rng.uniform(-1.0, 0.6)
    blur = rng.uniform(0.0, 0.9) if rng.random() < 0.7 else 0.0
    read, shot = rng.uniform(0.0004, 0.002), rng.uniform(0.0002, 0.0015)
    assert a == (exposure, blur, read, shot, (int(rng.integers(0, 64)), int(rng.integers(0, 64))))
    b = replace(SensorConfig(), noise_scale=0.0).draw(np.random.default_rng(9))
    assert (b.exposure, b.blur_sigma_px, b.read_noise, b.shot_noise) == (exposure, blur, 0.0, 0.0)


def test_config_entries_name_only_what_differs_from_the_defaults():
    assert SensorConfig().config_entries() == {}
    assert replace(SensorConfig(), noise_scale=0.5).config_entries() == {"noise_scale": 0.5}
    assert replace(SensorConfig(), read_noise_range=(0.0, 0.01)).config_entries() == {
        "read_noise_range": [0.0, 0.01]
    }
