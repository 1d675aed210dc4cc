"""Goal augmentation: identity at strength 0, bounded, and a function of (seed, epoch, sample) alone."""

from __future__ import annotations

import numpy as np
import torch

from cogrobot.core import Episode
from cogrobot.policy.augment import augment_goal
from cogrobot.policy.data import GoalSource, PolicyDataset


def picture(size: int = 16) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.random((size, size, 3)) * 255).astype(np.uint8)


def test_strength_zero_is_the_frame_and_strength_changes_it_within_range():
    frame = picture()
    np.testing.assert_array_equal(augment_goal(frame, 0.0, np.random.default_rng(1)), frame / np.float32(255))
    out = augment_goal(frame, 1.0, np.random.default_rng(1))
    assert out.shape == (16, 16, 3) and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
    weak = np.abs(augment_goal(frame, 0.1, np.random.default_rng(1)) - frame / 255).mean()
    strong = np.abs(out - frame / 255).mean()
    assert 0 < weak < strong


def test_the_same_seed_gives_the_same_augmentation():
    frame = picture()
    a = augment_goal(frame, 0.7, np.random.default_rng(5))
    np.testing.assert_array_equal(a, augment_goal(frame, 0.7, np.random.default_rng(5)))
    assert not np.array_equal(a, augment_goal(frame, 0.7, np.random.default_rng(6)))


def episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    frames = (rng.random((12, 20, 20, 3)) * 255).astype(np.uint8)
    qpos, action = rng.normal(size=(12, 4)).astype(np.float32), np.zeros((12, 3), np.float32)
    return [Episode(images={"top": frames}, qpos=qpos, action=action, instruction="lift")]


def make(seed: int, strength: float) -> PolicyDataset:
    return PolicyDataset(
        episodes(), horizon=4, image_size=16, goal_horizon=4, seed=seed, goals=GoalSource(augment=strength)
    )


def test_dataset_augmentation_is_deterministic_under_its_seed_and_fresh_per_epoch():
    a, b, other, plain = make(3, 0.5), make(3, 0.5), make(4, 0.5), make(3, 0.0)
    goals = [a[i]["goal"] for i in range(len(a))]
    for i, g in enumerate(goals):
        torch.testing.assert_close(g, b[i]["goal"], rtol=0, atol=0)
        assert g.shape == (3, 16, 16) and g.dtype == torch.float32
        assert int(a[i]["goal_step"]) == int(plain[i]["goal_step"])  # the same goal step, only its pixels change
        assert not torch.equal(g, plain[i]["goal"])
    assert any(not torch.equal(g, other[i]["goal"]) for i, g in enumerate(goals))
    a.set_epoch(1)
    assert any(not torch.equal(g, a[i]["goal"]) for i, g in enumerate(goals))
    a.set_epoch(0)
    torch.testing.assert_close(a[5]["goal"], goals[5], rtol=0, atol=0)
    assert torch.equal(a.view(augment=0.0)[5]["goal"], plain[5]["goal"])  # the validation view: no augmentation
