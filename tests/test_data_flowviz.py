"""Flow <-> flow video round trip: EPE under 0.5 px inside the normaliser's range."""

import numpy as np
import pytest
import torch

from cogrobot.data.flowviz import end_point_error, flow_to_video, flow_to_video_tensor, video_to_flow

MAX = 12.0


def _const(u, v, size=8):
    f = np.zeros((1, size, size, 2), np.float32)
    f[..., 0], f[..., 1] = u, v
    return f


def test_zero_flow_is_white_and_decodes_to_zero():
    video = flow_to_video(np.zeros((3, 8, 8, 2), np.float32), MAX)
    assert video.shape == (4, 8, 8, 3) and (video == 255).all()
    assert np.abs(video_to_flow(video, MAX)).max() == 0


@pytest.mark.parametrize("angle", np.arange(8) * 45)
@pytest.mark.parametrize("mag", [0.3, 4.0, 11.5])
def test_compass_directions(angle, mag):
    a = np.deg2rad(angle)
    flow = _const(mag * np.cos(a), mag * np.sin(a))
    back = video_to_flow(flow_to_video(flow, MAX), MAX)
    assert end_point_error(back, flow) < 0.5


def test_direction_convention():
    """theta = atan2(-v, -u) on the Middlebury wheel: motion to the right (u > 0) is theta = pi, pure red."""
    right = flow_to_video(_const(MAX, 0), MAX, gamma=1.0)[1, 0, 0]
    assert tuple(right) == (255, 0, 0)
    left = flow_to_video(_const(-MAX, 0), MAX, gamma=1.0)[1, 0, 0]  # theta = 0: half way, cyan-blue
    assert left[0] == 0 and left[2] == 255
    down = flow_to_video(_const(0, MAX), MAX, gamma=1.0)[1, 0, 0]  # theta = -90 deg: red-yellow segment
    assert down[0] == 255 and down[2] == 0 and 0 < down[1] < 255
    half = flow_to_video(_const(MAX / 4, 0), MAX, gamma=0.5)[1, 0, 0]  # gamma 0.5: saturation sqrt(1/4)
    assert tuple(half) == (255, 128, 128)


def test_random_flows_in_range_and_saturation():
    rng = np.random.default_rng(0)
    flow = rng.uniform(-MAX, MAX, (4, 16, 16, 2)).astype(np.float32)
    mag = np.linalg.norm(flow, axis=-1, keepdims=True)
    flow = flow * np.minimum(1, MAX / np.maximum(mag, 1e-6))
    for gamma in (1.0, 0.5):
        assert end_point_error(video_to_flow(flow_to_video(flow, MAX, gamma), MAX, gamma), flow) < 0.5
    big = _const(3 * MAX, 0)  # beyond range: clipped to max_mag in the same direction
    np.testing.assert_allclose(video_to_flow(flow_to_video(big, MAX), MAX)[0, 0, 0], [MAX, 0], atol=0.2)


def test_torch_path_matches_numpy_and_batches():
    rng = np.random.default_rng(1)
    flow = rng.uniform(-5, 5, (2, 3, 8, 8, 2)).astype(np.float32)  # (B, N, H, W, 2)
    t = torch.from_numpy(flow).movedim(-1, -3)  # (B, N, 2, H, W)
    video = flow_to_video_tensor(t, MAX)
    assert video.shape == (2, 4, 3, 8, 8) and float(video[:, 0].min()) == 1.0
    back = video_to_flow(video, MAX)
    assert torch.allclose(back, t, atol=1e-3)
    per_clip = torch.tensor([MAX, 2 * MAX]).view(2, 1, 1, 1, 1)
    back2 = video_to_flow(flow_to_video_tensor(t, per_clip), per_clip)
    assert torch.allclose(back2, t, atol=1e-3)
    u8 = flow_to_video(flow[0], MAX)
    np.testing.assert_allclose(u8[1:] / 255.0, ((video[0, 1:].movedim(1, -1) + 1) / 2).numpy(), atol=1 / 255)


def test_encode_into_rows_from_int16_matches_float_encoding():
    """What prepare's stage 2 does: int16 flow in 1/32 px, encoded straight into a preallocated row."""
    from cogrobot.data.flowviz import encode_flow_video

    rng = np.random.default_rng(2)
    q = np.rint(rng.uniform(-MAX, MAX, (3, 8, 8, 2)) * 32).astype(np.int16)
    out = np.zeros((4, 8, 8, 3), np.uint8)
    encode_flow_video(q, MAX, 0.5, out=out, unit=1 / 32)
    np.testing.assert_array_equal(out, flow_to_video(q / 32, MAX))
    with pytest.raises(ValueError, match="C-contiguous"):
        encode_flow_video(q, MAX, 0.5, out=np.zeros((8, 8, 4, 3), np.uint8).transpose(2, 0, 1, 3))


def test_keep_static_copies_the_first_frame_where_the_flow_is_still():
    from cogrobot.data.flowviz import flow_to_video, keep_static

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    flow = np.zeros((2, 16, 16, 2), np.float32)
    flow[0, 4:8, 4:8] = (3.0, 0.0)  # a 4x4 patch moves 3 px in frame 1; frame 2 is still
    flow[1, 0:2, 0:2] = (0.2, 0.0)  # below the threshold
    video = flow_to_video(flow, max_mag=6.0)
    out = keep_static(frames, video, threshold=1.0, max_mag=6.0, gamma=0.5, dilate=1)
    moving = np.zeros((16, 16), bool)
    moving[3:9, 3:9] = True  # the patch, dilated by one pixel
    assert (out[1][moving] == frames[1][moving]).all() and (out[1][~moving] == frames[0][~moving]).all()
    assert (out[2] == frames[0]).all() and (out[0] == frames[0]).all()
    assert (keep_static(frames, video, 0.0, 6.0, 0.5) == frames).all()  # off: the frames as they are
    small = keep_static(frames, video[:, ::2, ::2], threshold=1.0, max_mag=6.0, gamma=0.5, dilate=0)  # 8x8 flow
    assert (small[1][4:8, 4:8] == frames[1][4:8, 4:8]).all() and (small[2] == frames[0]).all()
