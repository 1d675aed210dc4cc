"""``data.history_frames``: the k frames before each clip condition text-to-flow, from prepare to the planner.

Prepare stores them, dit-small's text-to-flow trains on them, and a planner's buffer of observations gives it
the same frames at deployment (closed loop, scoring, goal cache). k = 0 is what there was before: no field
in configs and manifests, no new array, no new argument in a saved model.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cogrobot import checkpoint
from cogrobot.assembler import NO_FLOW, Assembler, build_generator
from cogrobot.config import BARE_CONFIG, ClosedLoopConfig, ComponentSpec, DataConfig, load_config
from cogrobot.control.closed_loop import rollout
from cogrobot.control.goal_cache import build_goal_cache
from cogrobot.control.planner import FrameHistory, video_planner
from cogrobot.core import Observation
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.data.clips import clip_starts, clip_steps, history_indices, resize_frames
from cogrobot.data.dataset import PreparedDataset, to_uint8
from cogrobot.data.episodes import read_episode
from cogrobot.data.prepare import prepare_dataset
from cogrobot.data.store import open_split, read_manifest
from cogrobot.experiment.ablate import dry_check
from cogrobot.experiment.scoring import score_flow_run, score_video_run
from cogrobot.models.dit_small import DitSmall
from cogrobot.rundir import RunDir

K = 2  # frames of history in these tests
INTERVAL = 2  # data.interval's default: the history's spacing


@pytest.fixture(scope="module")
def history_data(tiny, tmp_path_factory):
    """The tiny dataset's episodes prepared with K frames of history."""
    return tiny.prepare(tmp_path_factory.mktemp("history-data"), history_frames=K)


@pytest.fixture(scope="module")
def history_run(tiny, history_data, tmp_path_factory):
    """A tiny run whose text-to-flow sees K frames of history (autoencoder, text-to-flow, flow-to-video: 2 steps)."""
    run_dir = tmp_path_factory.mktemp("history-run")
    config = tiny.video_config(f"data.history_frames={K}")
    for task in ("autoencoder", "text-to-flow", "flow-to-video"):
        tiny.train(task, config, run_dir, history_data)
    return run_dir


@pytest.fixture
def histories(monkeypatch):
    """Every history a dit-small is sampled with, as (k, H, W, 3) uint8, in call order."""
    seen, sample = [], DitSmall.sample

    def spy(self, *args, history=None, **kw):
        if history is not None:
            seen.append(to_uint8(history))
        return sample(self, *args, history=history, **kw)

    monkeypatch.setattr(DitSmall, "sample", spy)
    return seen


def _frames(path) -> np.ndarray:
    """The raw frames of an episode file's first camera."""
    ep = read_episode(path)
    return ep.images[ep.cameras[0]]


def _episode_frames(data_dir, split: str, index: int) -> np.ndarray:
    """The raw frames of episode ``index`` of ``split`` (the tiny recipe writes its episodes beside the data)."""
    return _frames(data_dir.parent / "eps" / f"{read_manifest(data_dir)['splits'][split]['episodes'][index]}.hdf5")


# ---------------------------------------------------------------------------------------- indices and config
def test_history_indices_are_interval_apart_and_repeat_frame_0():
    assert history_indices(0, 2, 2).tolist() == [0, 0]
    assert history_indices(3, 2, 2).tolist() == [0, 1]
    assert history_indices(8, 3, 2).tolist() == [2, 4, 6]
    assert history_indices(np.array([0, 4]), 2, 2).tolist() == [[0, 0], [0, 2]]
    assert history_indices(5, 0, 2).shape == (0,)
    starts = clip_starts(30, 5, 4, 1)
    plain = clip_steps(starts, 5, 4)
    assert plain.tolist() == np.unique(np.add.outer(starts, 4 * np.arange(5))).tolist()  # history 0: as before
    steps = set(clip_steps(starts, 5, 4, history=3).tolist())
    assert set(plain.tolist()) <= steps and set(history_indices(np.array(starts), 3, 4).ravel().tolist()) <= steps


def test_the_field_is_written_only_when_set_and_bad_values_are_one_line_errors():
    assert "history_frames" not in DataConfig().model_dump()  # old configs and manifests keep their digests
    assert DataConfig(history_frames=2).model_dump()["history_frames"] == 2
    base = load_config(BARE_CONFIG)
    assert load_config(BARE_CONFIG, sets=["data.history_frames=0"]).digest() == base.digest()  # the same stage keys
    assert load_config(BARE_CONFIG, sets=["data.history_frames=2"]).digest("data") != base.digest("data")
    for bad, why in (("-1", "greater than or equal to 0"), ("17", "less than or equal to 16"), ("two", "integer")):
        item = f"data.history_frames={bad}"
        with pytest.raises(ConfigError, match=rf"^--set {item}: field 'data.history_frames': .*{why}"):
            load_config(BARE_CONFIG, sets=[item])


# ---------------------------------------------------------------------------------------- prepare
def test_prepare_stores_each_clips_history(tiny, history_data, tiny_data):
    m, size = read_manifest(history_data), tiny.data_section()["size"]
    assert m["params"]["data"]["history_frames"] == K and m["summary"]["history_frames"] == K
    assert "history_frames" not in read_manifest(tiny_data)["params"]["data"]  # k = 0: the manifest as before
    checked = 0
    for split in ("train", "val"):
        a = open_split(history_data, split)
        assert a["history"].shape == (len(a["start"]), K, size, size, 3)
        for i, (e, start) in enumerate(zip(a["episode_index"], a["start"])):
            frames = resize_frames(_episode_frames(history_data, split, int(e)), size)
            assert (a["history"][i] == frames[history_indices(int(start), K, INTERVAL)]).all()
            assert (a["first_frame"][i] == frames[start]).all()
            checked += 1
    assert checked == sum(m["summary"]["clips"].values()) and 0 in a["start"]  # a clip at the episode's start too
    old, new = open_split(tiny_data, "train"), open_split(history_data, "train")
    assert (old["frames"] == new["frames"]).all() and (old["flow_video"] == new["flow_video"]).all()  # same clips
    assert not (tiny_data / "train" / "history.npy").exists() and "history" not in PreparedDataset(tiny_data)[0]
    assert PreparedDataset(history_data)[0]["history"].shape == (K, 3, size, size)


def test_another_history_is_prepared_anew_and_zero_reuses_the_old_shards(tiny, tmp_path):
    data = tiny.prepare(tmp_path)  # k = 0
    before = read_manifest(data)
    params = {**before["params"]["data"], "workers": 1}
    two = prepare_dataset(tmp_path / "eps", data, {**params, "history_frames": 2}, tiny.build("flow", "dis"))
    assert not two["reused"] and two["reused_shards"] == 0 and (data / "train" / "history.npy").is_file()
    assert two["content_hash"] != before["content_hash"]
    zero = prepare_dataset(tmp_path / "eps", data, params, tiny.build("flow", "dis"), progress=False)
    assert not zero["reused"] and zero["reused_shards"] == 3  # the k = 0 shards of before, unchanged
    assert zero["content_hash"] == before["content_hash"] and not (data / "train" / "history.npy").exists()
    assert read_manifest(data)["params_hash"] == before["params_hash"]


# ---------------------------------------------------------------------------------------- the generator
def test_dit_small_conditions_on_the_history_pixels_and_checks_their_shape(tiny):
    registry, text_dim = tiny.registry, 16
    spec = ComponentSpec(type="dit-small", params=tiny.params("generator", "dit-small"))
    plain = build_generator(registry, spec, NO_FLOW, text_dim, seed=0)
    gen = build_generator(registry, spec, NO_FLOW, text_dim, seed=0, history_frames=K)
    s, (f, h, w) = gen.config.spatial_compression, gen.video_shape
    per_frame = 3 * s * s
    assert gen.dit.in_channels == plain.dit.in_channels + K * per_frame
    assert set(checkpoint.describe(plain)["init"]) == {"conditioner", "text_dim"}  # a k = 0 model saves as before
    assert checkpoint.describe(gen)["init"]["history_frames"] == K
    g = torch.Generator().manual_seed(0)
    first, history = torch.rand(1, 3, h, w, generator=g) * 2 - 1, torch.rand(1, K, 3, h, w, generator=g) * 2 - 1
    cond = gen._with_history(gen.first_frame_condition(first), history)
    assert cond.shape[1] == plain.first_frame_condition(first).shape[1] + K * per_frame
    for j in range(K):  # frame j's pixels, space-to-depth, on every latent frame, oldest first
        pix = cond[:, cond.shape[1] - (K - j) * per_frame :][:, :per_frame]
        assert all(torch.equal(pix[:, :, t], F.pixel_unshuffle(history[:, j], s)) for t in range(cond.shape[2]))
    text, mask = torch.zeros(1, 3, text_dim), torch.ones(1, 3, dtype=torch.bool)
    assert gen.sample(first, text, mask, steps=1, history=history).shape == (1, f, 3, h, w)
    needs = rf"conditioned on {K} frames of history \(data.history_frames\): it needs history of shape \(1, {K}, 3, {h}"
    with pytest.raises(ValueError, match=rf"{needs}, {w}\), got none$"):
        gen.sample(first, text, mask, steps=1)
    with pytest.raises(ValueError, match=rf"got shape \(1, 1, 3, {h}, {w}\)$"):
        gen.sample(first, text, mask, steps=1, history=history[:, :1])
    with pytest.raises(ValueError, match="built without a frame history"):
        plain.sample(first, text, mask, steps=1, history=history)
    cogvideox = ComponentSpec(type="cogvideox", params=tiny.params("generator", "cogvideox"))
    refused = r"^data.history_frames is 2 but generator 'cogvideox' takes no frame history; set data.history_frames"
    with pytest.raises(ConfigError, match=rf"{refused}: 0 or use a generator that does \(dit-small\)$"):
        build_generator(registry, cogvideox, NO_FLOW, text_dim, history_frames=K)


def test_only_text_to_flow_takes_it_and_sft_refuses(tiny):
    flow_run = Assembler(tiny.video_config(f"data.history_frames={K}"), tiny.registry)
    assert [flow_run.history_frames(t) for t in ("autoencoder", "text-to-flow", "flow-to-video")] == [0, K, 0]
    sft = tiny.video_config(f"data.history_frames={K}", conditioner="none")
    refused = rf"data.history_frames is {K} but sft \(the baseline without flow\) takes no frame history"
    with pytest.raises(ConfigError, match=rf"^{refused}, only text-to-flow does; set data.history_frames: 0$"):
        Assembler(sft, tiny.registry).generator("sft")
    with pytest.raises(ConfigError, match=rf"^--over x: {refused}"):  # an ablation fails before it trains
        dry_check(sft, tiny.registry, "--over x")


# ---------------------------------------------------------------------------------------- training
def test_text_to_flow_trains_on_the_history_and_its_flow_depends_on_it(tiny, history_run, history_data):
    desc = json.loads((history_run / "train" / "text-to-flow" / "model" / "config.json").read_text())
    assert desc["init"]["history_frames"] == K
    video = json.loads((history_run / "train" / "flow-to-video" / "model" / "config.json").read_text())
    assert "history_frames" not in video["init"]  # flow-to-video follows the predicted flow
    models = RunDir(history_run).load_video_models(tiny.registry)
    assert models.flow.history_frames == K and models.video.history_frames == 0
    item = PreparedDataset(history_data, "val")[0]
    text, mask = models.text_encoder.encode([item["instruction"]])
    g = torch.Generator().manual_seed(0)
    a = models.flow.sample(item["first_frame"][None], text, mask, steps=1, generator=g, history=item["history"][None])
    g.manual_seed(0)
    b = models.flow.sample(item["first_frame"][None], text, mask, steps=1, generator=g, history=-item["history"][None])
    assert not torch.equal(a, b)  # another history, another flow (same noise)


def test_cached_latents_and_pixels_train_on_the_same_history(tiny, history_run, history_data, tmp_path):
    target = RunDir(tmp_path).autoencoder_weights
    target.parent.mkdir(parents=True)
    target.write_bytes(RunDir(history_run).autoencoder_weights.read_bytes())
    config = tiny.video_config(f"data.history_frames={K}", "train.cache_latents=false")
    tiny.train("text-to-flow", config, tmp_path, history_data)

    def losses(run):
        log = run / "train" / "text-to-flow" / "log.jsonl"
        return [json.loads(ln)["loss"] for ln in log.read_text().splitlines()]

    assert losses(tmp_path) == pytest.approx(losses(history_run), rel=1e-4)


def test_data_without_that_history_is_refused(tiny, history_run, tiny_data, tmp_path):
    target = RunDir(tmp_path).autoencoder_weights
    target.parent.mkdir(parents=True)
    target.write_bytes(RunDir(history_run).autoencoder_weights.read_bytes())
    refused = rf"prepared with data.history_frames 0 \(data.interval 2\), but .* takes {K} frames of history 2 steps"
    with pytest.raises(DataError, match=rf"{refused} apart; prepare it with data.history_frames={K}, data.interval=2$"):
        tiny.train("text-to-flow", tiny.video_config(f"data.history_frames={K}"), tmp_path, tiny_data)
    assert not (tmp_path / "train" / "text-to-flow" / "model").exists()
    with pytest.raises(DataError, match=refused):
        score_flow_run(RunDir(history_run), tiny_data, tiny.registry, clips=1, steps=1)


# ---------------------------------------------------------------------------------------- deployment
def test_the_buffer_gives_a_recorded_episode_the_frames_prepare_stored(tiny, history_data):
    a, size = open_split(history_data, "train"), tiny.data_section()["size"]
    buffer, checked = FrameHistory(K, INTERVAL, (size, size)), 0
    for e in range(len(read_manifest(history_data)["splits"]["train"]["episodes"])):
        rows = {int(a["start"][r]): r for r in np.flatnonzero(a["episode_index"] == e)}
        buffer.reset()
        for step, frame in enumerate(_episode_frames(history_data, "train", e)):  # raw frames, as a camera gives
            buffer.observe(frame, step)
            if step in rows:
                assert (buffer.before(step) == a["history"][rows[step]]).all()
                checked += 1
            assert len(buffer._seen) <= K * INTERVAL + 1  # a few frames, however long the episode
    assert checked == len(a["start"])
    with pytest.raises(ValueError, match=r"history of step 3 needs the observations of steps \[0, 1\], which"):
        FrameHistory(K, INTERVAL, (size, size)).before(3)


class CountingSim:
    """A frame whose brightness is the control step: each step's observation differs from every other's."""

    instruction = "task 0"

    def reset(self, seed):
        self.t, self.frames = 0, []
        return self._obs()

    def _obs(self):
        self.frames.append(np.full((16, 16, 3), 10 * self.t, np.uint8))
        return Observation(self.frames[-1], np.zeros(14, np.float32))

    def step(self, action):
        self.t += 1
        return self._obs()

    def success(self):
        return False


class HoldController:
    needs_plan = True

    def reset(self, seed, instruction=None):
        pass

    def act(self, obs, goal):
        return np.zeros(14, np.float32)


def test_the_closed_loop_shows_text_to_flow_its_earlier_observations(tiny, history_run, histories):
    planner, _ = video_planner(history_run, tiny.registry, steps=1)
    sim, cfg = CountingSim(), ClosedLoopConfig(seeds=1, runs=1, max_steps=10, replan_every=3, animations=0)
    out = rollout(sim, HoldController(), planner, cfg, 0, 0)
    assert out.reason == "no success within 10 steps"  # no stage raised
    planned = [0, 3, 6, 9]
    assert len(histories) == len(planned)
    for step, got in zip(planned, histories):  # the observations K * 2 and 2 steps before (step 0 before 0)
        assert (got == np.stack([sim.frames[s] for s in history_indices(step, K, INTERVAL)])).all()


def test_scoring_plans_each_clip_with_the_history_prepare_stored(tiny, history_run, history_data, histories):
    val = PreparedDataset(history_data, "val")
    score_video_run(RunDir(history_run), history_data, tiny.registry, clips=len(val), seed=0, steps=1)
    assert len(histories) == len(val)  # one text-to-flow sample per clip (the ground-truth-flow clip takes none)
    assert all((histories[i] == to_uint8(val[i]["history"][None])).all() for i in range(len(val)))


def test_the_goal_cache_shows_text_to_flow_each_episodes_earlier_frames(
    tiny, history_run, history_data, histories, tmp_path
):
    eps, every, size = history_data.parent / "eps", 16, tiny.data_section()["size"]
    summary = build_goal_cache(tiny.registry, history_run, eps, tmp_path / "goals", every=every, sample_steps=1)
    want = []
    for path in sorted(eps.glob("*.hdf5")):
        frames = _frames(path)
        want += [resize_frames(frames[history_indices(t, K, INTERVAL)], size) for t in range(0, len(frames), every)]
    assert summary["plans_now"] == len(want) == len(histories) == 6  # steps 0 and 16 of 3 episodes
    assert all((got == w).all() for got, w in zip(histories, want))
