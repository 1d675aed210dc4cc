"""Damaged checkpoints are one-line DataErrors naming the file, never tracebacks or silent garbage.

config.json records the digest of model.safetensors at save time; loading checks it (older
config.json files without one still load), and a truncated or zeroed file, tensors of another size
and NaN weights are refused whether or not a digest is there.
"""

from __future__ import annotations

import json
import os

import pytest
import torch

from cogrobot import checkpoint
from cogrobot.core import DataError
from cogrobot.policy.model import TINY
from cogrobot.registry import get_registry
from cogrobot.train import state as train_state

DA, DS = 5, 6


def tiny_policy():
    torch.manual_seed(0)
    return get_registry().build("policy", "goal-diffusion", dict(TINY), action_dim=DA, state_dim=DS).eval()


@pytest.fixture(scope="module")
def policy():
    return tiny_policy()


def drop_digest(folder):
    cfg = folder / "config.json"
    desc = json.loads(cfg.read_text())
    del desc["weights"]
    cfg.write_text(json.dumps(desc))


def truncate(path):
    os.truncate(path, path.stat().st_size // 2)


def zero_header(path):
    data = bytearray(path.read_bytes())
    data[:64] = bytes(64)
    path.write_bytes(bytes(data))


def overwrite_middle(path):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 256] = b"\x7f" * 256  # big finite float32s: loads, but not these weights
    path.write_bytes(bytes(data))


def one_line_error(folder) -> str:
    with pytest.raises(DataError) as info:
        checkpoint.load(folder, get_registry())
    msg = str(info.value)
    assert "\n" not in msg and str(folder / "model.safetensors") in msg
    return msg


def test_save_records_a_digest_and_round_trips(policy, tmp_path):
    checkpoint.save(policy, tmp_path / "ckpt")
    desc = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert desc["weights"]["model.safetensors"].startswith("xxh3_128:")
    loaded = checkpoint.load(tmp_path / "ckpt", get_registry())
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)


def test_old_config_without_digest_still_loads(policy, tmp_path):
    checkpoint.save(policy, tmp_path / "ckpt")
    drop_digest(tmp_path / "ckpt")
    loaded = checkpoint.load(tmp_path / "ckpt", get_registry())
    torch.testing.assert_close(loaded.state_dict()["action_norm.min"], policy.state_dict()["action_norm.min"])


@pytest.mark.parametrize("damage", [truncate, zero_header, overwrite_middle])
def test_damaged_weights_fail_the_digest(policy, tmp_path, damage):
    checkpoint.save(policy, tmp_path / "ckpt")
    damage(tmp_path / "ckpt" / "model.safetensors")
    assert "do not match the digest" in one_line_error(tmp_path / "ckpt")


@pytest.mark.parametrize("damage", [truncate, zero_header])
def test_unreadable_weights_without_digest_name_the_file(policy, tmp_path, damage):
    checkpoint.save(policy, tmp_path / "ckpt")
    drop_digest(tmp_path / "ckpt")
    damage(tmp_path / "ckpt" / "model.safetensors")
    assert "not a readable safetensors file" in one_line_error(tmp_path / "ckpt")


def test_nan_weights_are_refused(tmp_path):
    bad = tiny_policy()
    name, param = next(iter(bad.named_parameters()))
    with torch.no_grad():
        param.view(-1)[0] = float("nan")
    checkpoint.save(bad, tmp_path / "ckpt")  # the digest matches: the file is what was saved
    msg = one_line_error(tmp_path / "ckpt")
    assert "non-finite" in msg and name in msg


def test_tensors_of_another_size_name_the_file(policy, tmp_path):
    checkpoint.save(policy, tmp_path / "ckpt")
    cfg = tmp_path / "ckpt" / "config.json"
    desc = json.loads(cfg.read_text())
    desc["init"]["action_dim"] = DA + 2  # config.json and weights disagree
    cfg.write_text(json.dumps(desc))
    assert "does not fit" in one_line_error(tmp_path / "ckpt")


def test_training_checkpoint_records_and_checks_digests(policy, tmp_path):
    opt = torch.optim.AdamW(policy.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    folder = train_state.write_checkpoint(
        tmp_path, 1, model=policy, optimizer=opt, scheduler=sched, ema=None, meta={}, keep_last=2
    )
    state = json.loads((folder / "state.json").read_text())
    assert set(state["digests"]) == {"model.safetensors", "optimizer.safetensors"}
    train_state.read_checkpoint(folder)  # intact: reads
    overwrite_middle(folder / "model.safetensors")
    with pytest.raises(DataError, match="do not match the digest"):
        train_state.read_checkpoint(folder)
    with pytest.raises(DataError, match="do not match the digest"):
        train_state.load_weights_for_init(folder)
