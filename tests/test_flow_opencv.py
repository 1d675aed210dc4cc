"""OpenCV flow estimators recover a known translation with the project's (u, v) convention."""

import numpy as np
import pytest

from cogrobot.core import ConfigError
from cogrobot.registry import get_registry


def _textured(size=64, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (size // 4, size // 4, 3)).astype(np.uint8)
    return cv2.GaussianBlur(cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC), (3, 3), 0)


@pytest.mark.parametrize("name", ["dis", "farneback"])
def test_recovers_translation(name):
    est = get_registry().build("flow", name, {})
    src = _textured()
    du, dv = 3, -2
    dst = np.roll(src, (dv, du), axis=(0, 1))  # dst[y + dv, x + du] = src[y, x]
    flow = est.estimate(src[None], dst[None])
    assert flow.shape == (1, 64, 64, 2) and flow.dtype == np.float32
    inner = flow[0, 12:-12, 12:-12].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), [du, dv], atol=0.3)


def test_from_first_batches_all_frames():
    est = get_registry().build("flow", "dis", {"preset": "fast"})
    src = _textured(32)
    frames = np.stack([np.roll(src, (0, i), axis=(0, 1)) for i in range(5)])
    flow = est.from_first(frames)
    assert flow.shape == (4, 32, 32, 2)
    med = np.median(flow[:, 8:-8, 8:-8, 0].reshape(4, -1), axis=1)
    np.testing.assert_allclose(med, [1, 2, 3, 4], atol=0.4)


def test_bad_preset_and_shapes():
    with pytest.raises(ConfigError, match="preset"):
        get_registry().build("flow", "dis", {"preset": "slow"})
    est = get_registry().build("flow", "farneback", {})
    with pytest.raises(ValueError, match="uint8"):
        est.estimate(np.zeros((1, 8, 8, 3), np.float32), np.zeros((1, 8, 8, 3), np.float32))


def test_dis_gives_the_same_flow_at_a_size_whatever_size_it_saw_first():
    from cogrobot.data.synthetic import moving_square_frames
    from cogrobot.plugins.flow_opencv import DISFlow

    small, large = moving_square_frames(2, 64), moving_square_frames(2, 128, velocity=(2.0, 1.0))
    for preset in ("ultrafast", "fast", "medium"):
        fresh = DISFlow({"preset": preset}).estimate(large[:1], large[1:])
        used = DISFlow({"preset": preset})
        used.estimate(small[:1], small[1:])  # first at 64 px
        np.testing.assert_array_equal(used.estimate(large[:1], large[1:]), fresh)
