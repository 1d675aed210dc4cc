"""Policy samples from episodes: history padding, chunk padding, goal draws, resizing, statistics, loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cogrobot.core import DataError, Episode, PolicyBatch
from cogrobot.policy.data import PolicyDataset, collate, dataset_for, resize_frames


def episode(steps: int, seed: int = 0, h: int = 24, w: int = 40, da: int = 3, ds: int = 4) -> Episode:
    """Frame t is filled with the value t (so a resized frame still says which step it came from)."""
    frames = np.broadcast_to(np.arange(steps, dtype=np.uint8)[:, None, None, None] * 5, (steps, h, w, 3)).copy()
    rng = np.random.default_rng(seed)
    return Episode(
        images={"top": frames},
        qpos=rng.normal(size=(steps, ds)).astype(np.float32),
        action=(np.arange(steps)[:, None] + np.zeros((1, da))).astype(np.float32) + 100 * seed,
        instruction="lift",
    )


def step_of(frames: torch.Tensor) -> np.ndarray:
    """(..., 3, S, S) in [0, 1] -> the step each frame shows."""
    return np.rint(frames.mean(dim=(-3, -2, -1)).numpy() * 255 / 5).astype(int)


def make(**kw) -> PolicyDataset:
    args = dict(n_obs_steps=2, horizon=4, image_size=16, goal_horizon=5, seed=0)
    args.update(kw)
    return PolicyDataset([episode(10, 0), episode(7, 1)], **args)


def test_sample_layout_and_padding():
    ds = make()
    assert len(ds) == 17 and ds.locate(10) == (1, 0) and ds.action_dim == 3 and ds.state_dim == 4
    first = ds[0]
    assert first["images"].shape == (2, 3, 16, 16) and first["state"].shape == (2, 4)
    assert first["actions"].shape == (4, 3) and first["goal"].shape == (3, 16, 16)
    assert list(step_of(first["images"])) == [0, 0]  # history before step 0 repeats frame 0
    torch.testing.assert_close(first["state"][0], first["state"][1])
    s = ds[5]
    assert list(step_of(s["images"])) == [4, 5] and list(s["actions"][:, 0].numpy()) == [5, 6, 7, 8]
    torch.testing.assert_close(s["state"], torch.from_numpy(ds.qpos[0][[4, 5]]))
    last = ds[16]  # step 6 of the 7-step episode: chunk and goal clamp at the end
    assert list(last["actions"][:, 0].numpy()) == [106] * 4
    assert step_of(last["goal"]) == 6 and int(last["goal_step"]) == 6


def test_goal_steps_are_uniform_in_the_window_and_clamped():
    ds = make(goal_horizon=5)
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ep, t = ds.locate(i)
            n = ds.goal_offset(i)
            assert 1 <= n <= 5
            goal = ds[i]["goal"]
            assert step_of(goal) == min(t + n, len(ds.actions[ep]) - 1)
    offsets = [make(seed=s).goal_offset(i) for s in range(40) for i in range(3)]
    assert set(offsets) == {1, 2, 3, 4, 5}  # every n in U{1..n_max} is drawn


def test_goal_draws_are_deterministic_under_a_seed():
    a, b, c = make(seed=3), make(seed=3), make(seed=4)
    draws = [a.goal_offset(i) for i in range(len(a))]
    assert draws == [b.goal_offset(i) for i in range(len(b))]
    assert draws != [c.goal_offset(i) for i in range(len(c))]
    a.set_epoch(1)
    assert draws != [a.goal_offset(i) for i in range(len(a))]  # fresh goals each epoch
    a.set_epoch(0)
    assert draws == [a.goal_offset(i) for i in range(len(a))]
    torch.testing.assert_close(a[4]["goal"], b[4]["goal"])


def test_frames_are_resized_to_the_policy_size():
    frames = episode(3, h=48, w=30).images["top"]
    small = resize_frames(frames, 16)
    assert small.shape == (3, 16, 16, 3) and small.dtype == np.uint8
    assert list(small[:, 5, 5, 0]) == [0, 5, 10]
    assert resize_frames(small, 16) is not small or np.shares_memory(resize_frames(small, 16), small)


def test_stats_match_the_data():
    ds = make()
    stats = ds.stats()
    acts = np.concatenate([episode(10, 0).action, episode(7, 1).action])
    qpos = np.concatenate([episode(10, 0).qpos, episode(7, 1).qpos])
    np.testing.assert_allclose(stats["action_min"], acts.min(0))
    np.testing.assert_allclose(stats["action_max"], acts.max(0))
    np.testing.assert_allclose(stats["state_min"], qpos.min(0))
    np.testing.assert_allclose(stats["state_max"], qpos.max(0))


def test_collate_builds_a_policy_batch():
    ds = make()
    batch = collate([ds[i] for i in range(3)])
    assert isinstance(batch, PolicyBatch) and batch.images.shape == (3, 2, 3, 16, 16)
    assert batch.actions.shape == (3, 4, 3) and batch.goal.shape == (3, 3, 16, 16)
    no_goal = collate([make(with_goal=False)[i] for i in range(3)])
    assert no_goal.goal is None


def test_dataset_takes_its_shape_from_the_policy():
    from cogrobot.policy.model import TINY
    from cogrobot.registry import get_registry

    policy = get_registry().build("policy", "diffusion-policy", TINY, action_dim=3, state_dim=4)
    ds = dataset_for(policy, [episode(10)], goal_horizon=3)
    s = ds[0]
    assert s["images"].shape == (policy.obs_steps, 3, policy.image_size, policy.image_size)
    assert s["actions"].shape == (policy.action_steps, 3) and "goal" not in s


def test_bad_input_is_a_data_error():
    with pytest.raises(DataError, match="no episodes"):
        PolicyDataset([])
    with pytest.raises(DataError, match="differ from the first episode"):
        PolicyDataset([episode(5), episode(5, da=2)])
    with pytest.raises(DataError, match="unknown camera 'wrist'; valid cameras: top"):
        PolicyDataset([episode(5)], camera="wrist")


def test_reads_episode_files(tmp_path):
    from cogrobot.data.episodes import write_episode

    paths = []
    for i, n in enumerate((6, 9)):
        paths.append(tmp_path / f"ep{i}.hdf5")
        write_episode(paths[-1], episode(n, i))
    ds = PolicyDataset.from_files(paths, camera="top", n_obs_steps=2, horizon=4, image_size=16, goal_horizon=2)
    assert len(ds) == 15 and ds.locate(6) == (1, 0)
    assert list(step_of(ds[8]["images"])) == [1, 2]
    with pytest.raises(DataError, match="not found"):
        PolicyDataset.from_files([tmp_path / "missing.hdf5"])


def test_loader_factory_redraws_goals_per_epoch_and_repeats_under_a_seed():
    from cogrobot.policy.data import PolicyLoaderFactory

    ds = make(goal_horizon=5)
    factory = PolicyLoaderFactory(ds, 4, seed=0)
    assert len(factory) == 4  # 17 samples, global batch 4, the last partial batch dropped

    def goals(epoch: int, start: int = 0) -> list:
        return [step_of(b.goal).tolist() for b in factory(epoch, start)]

    first = goals(0)
    assert len(first) == 4 and all(len(g) == 4 for g in first)
    assert goals(0) == first and goals(0, start=2) == first[2:]  # a resume at step 2 sees the same batches
    assert goals(1) != first
