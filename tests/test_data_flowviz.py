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


# ------------------------------------------------------------------ the middlebury wheel (issue 16 item 17)
def _middlebury_by_hand():
    """The common visualiser's 55 entries, spelt out from its description: RY=15, YG=6, GC=4, CB=11, BM=13, MR=6."""
    rows = [(255, 255 * i // 15, 0) for i in range(15)]
    rows += [(255 - 255 * i // 6, 255, 0) for i in range(6)]
    rows += [(0, 255, 255 * i // 4) for i in range(4)]
    rows += [(0, 255 - 255 * i // 11, 255) for i in range(11)]
    rows += [(255 * i // 13, 0, 255) for i in range(13)]
    rows += [(255, 0, 255 - 255 * i // 6) for i in range(6)]
    return rows


def _by_hand(a, sat):
    """The uint8 colour of direction ``a = atan2(-v, -u) / pi`` (a Fraction) at saturation ``sat`` (a Fraction):
    fk = (a + 1) / 2 * (ncols - 1), k0 = floor(fk), linear to k0 + 1, desaturated towards white, floored."""
    import math
    from fractions import Fraction

    wheel = _middlebury_by_hand()
    fk = (a + 1) / 2 * (len(wheel) - 1)
    k0 = math.floor(fk)
    k1, f = (k0 + 1) % len(wheel), fk - k0
    col = [(1 - f) * Fraction(wheel[k0][c]) + f * wheel[k1][c] for c in range(3)]
    return tuple(math.floor(255 - sat * (255 - x)) for x in col)


#: (u, v) of a unit flow and a = atan2(-v, -u) / pi, chosen so that a is a fraction.
DIRECTIONS = [((-1, 0), (0, 1)), ((0, 1), (-1, 2)), ((0, -1), (1, 2)), ((-1, 1), (-1, 4)), ((1, 1), (-3, 4))]
DIRECTIONS += [((1, -1), (3, 4)), ((-1, -1), (1, 4))]


def test_middlebury_wheel_matches_its_description_by_hand():
    from fractions import Fraction

    from cogrobot.data.flowviz import MIDDLEBURY

    assert MIDDLEBURY.tolist() == [list(r) for r in _middlebury_by_hand()]
    for (u, v), (num, den) in DIRECTIONS:
        a = Fraction(num, den)
        flow = _const(4 * u / np.hypot(u, v), 4 * v / np.hypot(u, v))
        full = flow_to_video(flow, 2.0, gamma=1.0, wheel="middlebury")[1, 0, 0]  # |flow| 4 > max_mag: saturated
        assert tuple(full) == _by_hand(a, 1), (u, v)
        if u == 0 or v == 0:  # an exact magnitude: half saturation at max_mag 8
            half = flow_to_video(flow, 8.0, gamma=1.0, wheel="middlebury")[1, 0, 0]
            assert tuple(half) == _by_hand(a, Fraction(1, 2)), (u, v)
    assert _by_hand(Fraction(-1, 4), 1) == (32, 255, 0)  # the arithmetic by hand once: 3/4 * 43 + 1/4 * 0 = 32.25
    cog = flow_to_video(_const(-1, 1), 1.0, gamma=1.0)[1, 0, 0]
    assert tuple(cog) == (16, 255, 0), "the default wheel is unchanged: 16 levels away in this direction"


def test_middlebury_colours_decode_with_the_middlebury_wheel_only():
    """A flow video drawn as the common tool draws it decodes to its flow here when the wheel is named."""
    from fractions import Fraction

    video = np.full((2, len(DIRECTIONS), 1, 3), 255, np.uint8)
    want = np.zeros((1, len(DIRECTIONS), 1, 2), np.float32)
    for i, ((u, v), (num, den)) in enumerate(DIRECTIONS):
        video[1, i, 0] = _by_hand(Fraction(num, den), 1)
        want[0, i, 0] = np.array([u, v]) * 3.0 / np.hypot(u, v)
    assert end_point_error(video_to_flow(video, 3.0, 1.0, wheel="middlebury"), want) < 0.05
    assert end_point_error(video_to_flow(video, 3.0, 1.0), want) > 0.1  # read on the other wheel: off


@pytest.mark.parametrize("wheel", ["cogrobot", "middlebury"])
@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_each_wheel_round_trips(wheel, gamma):
    rng = np.random.default_rng(3)
    flow = rng.uniform(-MAX, MAX, (3, 16, 16, 2)).astype(np.float32)
    mag = np.linalg.norm(flow, axis=-1, keepdims=True)
    flow = flow * np.minimum(1, MAX / np.maximum(mag, 1e-6))
    video = flow_to_video(flow, MAX, gamma, wheel=wheel)
    assert (video[0] == 255).all()
    assert end_point_error(video_to_flow(video, MAX, gamma, wheel=wheel), flow) < 0.1
    t = torch.from_numpy(flow).movedim(-1, -3)
    tensor = flow_to_video_tensor(t, MAX, gamma, wheel=wheel)
    assert torch.allclose(video_to_flow(tensor, MAX, gamma, wheel=wheel), t, atol=1e-3)
    exact = ((tensor[1:].movedim(1, -1) + 1) / 2 * 255).numpy()  # the unquantised colours
    low, high = (-1.25, 0.25) if wheel == "middlebury" else (-0.75, 0.75)  # floored or rounded, + the table's grid
    assert low < (video[1:] - exact).min() and (video[1:] - exact).max() < high
    with pytest.raises(ValueError, match="unknown flow colour wheel 'flowvis'; valid: cogrobot, middlebury"):
        flow_to_video(flow, MAX, gamma, wheel="flowvis")


def test_the_normaliser_records_its_wheel_and_refuses_another(tmp_path):
    from cogrobot.config import DataConfig
    from cogrobot.core.errors import DataError
    from cogrobot.data.flowviz import WHEELS
    from cogrobot.data.store import FlowNormalizer

    old = FlowNormalizer.from_dict({"mode": "dataset", "max_mag": 4.0, "gamma": 0.5})  # recorded before the choice
    assert old.wheel == "cogrobot" and old.to_dict()["wheel"] == "cogrobot"
    mb = FlowNormalizer.from_dict({**old.to_dict(), "wheel": "middlebury"})
    flow = _const(0, 3)
    assert (mb.encode(flow) == flow_to_video(flow, 4.0, 0.5, wheel="middlebury")).all()
    assert end_point_error(mb.decode(mb.encode(flow)), flow) < 0.1
    with pytest.raises(DataError, match=r"m.json: unknown flow colour wheel 'x' \(normalizer.wheel\); valid: cog"):
        FlowNormalizer.from_dict({**old.to_dict(), "wheel": "x"}, "m.json")
    with pytest.raises(DataError, match="'middlebury' colour wheel, the model's the 'cogrobot' one"):
        old.require_same_wheel(mb, "DIR")
    assert DataConfig().flow_wheel == "cogrobot" and DataConfig(flow_wheel="middlebury").flow_wheel == "middlebury"
    assert DataConfig.model_fields["flow_wheel"].description and WHEELS == ("cogrobot", "middlebury")


def test_training_and_scoring_refuse_data_of_the_other_wheel(tmp_path, tiny, tiny_data):
    """A dataset drawn on one wheel is never decoded with the other: training under another data.flow_wheel and
    scoring a model on data of another wheel are one-line errors naming the field and the choices."""
    from types import SimpleNamespace

    from cogrobot.core.errors import ConfigError, DataError
    from cogrobot.experiment.scoring import _data_normalizer

    config = tiny.video_config("data.flow_wheel=middlebury")
    with pytest.raises(ConfigError, match="data.flow_wheel is 'middlebury' but .* 'cogrobot' colour wheel; valid: "):
        tiny.train("text-to-flow", config, tmp_path / "run", tiny_data)
    assert not (tmp_path / "run" / "train").exists()
    models = SimpleNamespace(normalizer={"mode": "dataset", "max_mag": 1.0, "gamma": 0.5, "wheel": "middlebury"})
    with pytest.raises(
        DataError, match="its flow videos use the 'cogrobot' colour wheel, the model's the 'middlebury'"
    ):
        _data_normalizer(models, tiny_data)


def test_prepare_draws_and_records_the_configured_wheel(tmp_path, tiny):
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.data.episodes import write_episode
    from cogrobot.data.prepare import prepare_dataset
    from cogrobot.data.store import load_normalizer, read_manifest
    from cogrobot.data.synthetic import synthetic_episode

    for i in range(2):
        write_episode(tmp_path / "eps" / f"ep{i}.hdf5", synthetic_episode(steps=30, size=32, seed=i))
    data = {**tiny.data_section(), "workers": 1, "val_fraction": 0.5, "min_motion": 0.0, "flow_wheel": "middlebury"}
    prepare_dataset(tmp_path / "eps", tmp_path / "data", data, tiny.build("flow", "dis"), progress=False)
    assert read_manifest(tmp_path / "data")["normalizer"]["wheel"] == "middlebury"
    norm = load_normalizer(tmp_path / "data")
    video = PreparedDataset(tmp_path / "data", "train").arrays["flow_video"][0]
    redrawn = norm.encode(norm.decode(video))  # decoded and drawn again on the recorded wheel: the same colours
    assert norm.wheel == "middlebury" and np.abs(redrawn.astype(int) - video).max() <= 2


def test_compositing_reads_a_middlebury_flow_video_with_its_wheel():
    """moving_mask / keep_static (flow-guided compositing) decode with the wheel they are given."""
    from cogrobot.data.flowviz import moving_mask

    flow = np.zeros((2, 16, 16, 2), np.float32)
    flow[0, 4:8, 4:8] = (-3.0, 0.0)
    flow[1, 8:12, 2:6] = (0.0, -2.0)
    want = moving_mask(flow_to_video(flow, 6.0, 1.0), 1.0, 6.0, 1.0)
    mb = flow_to_video(flow, 6.0, 1.0, wheel="middlebury")
    assert (moving_mask(mb, 1.0, 6.0, 1.0, wheel="middlebury") == want).all() and want.any()
