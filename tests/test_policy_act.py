"""``act``: the CVAE transformer policy, ACT's temporal ensembling, and train/eval end to end."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cogrobot import checkpoint
from cogrobot.cli import main
from cogrobot.core import Observation, PolicyBatch
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.policy.control import (
    RecedingHorizon,
    TemporalEnsemble,
    controller_for,
    ensemble_setting,
    ensemble_weights,
)
from cogrobot.registry import get_registry

DA, DS = 6, 5


def build(action_dim=DA, state_dim=DS, name="act", **overrides):
    reg = get_registry()
    torch.manual_seed(0)
    params = {**reg.get("policy", name).test_params, **overrides}
    policy = reg.build("policy", name, params, action_dim=action_dim, state_dim=state_dim)
    policy.set_normalizer(
        {
            "action_min": -torch.ones(action_dim),
            "action_max": torch.ones(action_dim),
            "state_min": -torch.ones(state_dim),
            "state_max": torch.ones(state_dim),
        }
    )
    return policy.eval()


def inputs(policy, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    s, k = policy.image_size, policy.action_steps
    images = torch.rand(b, 1, 3, s, s, generator=g)
    state = torch.rand(b, 1, DS, generator=g) * 2 - 1
    actions = torch.rand(b, k, DA, generator=g) * 2 - 1
    return images, state, actions


def count_calls(module) -> list[int]:
    calls = [0]
    module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


def test_act_predicts_with_z_zero_deterministically_and_round_trips_through_a_checkpoint(tmp_path):
    policy = build()
    assert not policy.uses_goal and policy.obs_steps == 1 and policy.action_steps == 8 and policy.image_size == 32
    images, state, _ = inputs(policy)
    vae_calls = count_calls(policy.vae_encoder[0])
    first = policy.predict(images, state, generator=torch.Generator().manual_seed(1))
    assert first.shape == (2, 8, DA) and torch.isfinite(first).all()
    torch.testing.assert_close(policy.predict(images, state, generator=torch.Generator().manual_seed(2)), first)
    torch.testing.assert_close(policy.train().predict(images, state), first, rtol=0, atol=0)  # no dropout
    assert policy.training, "predict restores the module's mode"
    assert vae_calls == [0], "inference never runs the CVAE encoder"
    policy.eval()
    z0 = policy.decode(images[:, 0], policy.state_norm.normalize(state[:, 0]), torch.zeros(2, 4))
    torch.testing.assert_close(first, policy.action_norm.unnormalize(z0.detach()))  # predict is decode at z = 0
    assert not torch.allclose(policy.predict(*inputs(policy, seed=5)[:2]), first)  # it reads its inputs
    checkpoint.save(policy, tmp_path / "model")
    back = checkpoint.load(tmp_path / "model", get_registry()).eval()
    assert back.name == "act" and back.config == policy.config
    torch.testing.assert_close(back.predict(images, state), first)
    torch.testing.assert_close(back.action_norm.max, policy.action_norm.max)


def test_the_loss_is_l1_plus_kl_weight_times_kl_with_z_from_the_posterior():
    policy = build()
    images, state, actions = inputs(policy)
    batch = PolicyBatch(images, state, actions)
    vae_calls = count_calls(policy.vae_encoder[0])

    def terms(seed, p=policy):
        return p.loss_terms(batch, generator=torch.Generator().manual_seed(seed))

    t = terms(0)  # eval mode: no dropout, so z's draw is the only randomness
    assert vae_calls == [1] and t["kl"] > 0 and t["l1"] > 0
    torch.testing.assert_close(t["loss"], t["l1"] + 10.0 * t["kl"])
    torch.testing.assert_close(policy.loss(batch, generator=torch.Generator().manual_seed(0)), t["loss"])
    torch.testing.assert_close(terms(0)["loss"], t["loss"], rtol=0, atol=0)  # deterministic under a seed
    other = terms(1)
    assert not torch.equal(other["l1"], t["l1"]) and torch.equal(other["kl"], t["kl"])  # z is drawn, q(z|s,a) is not

    free = build(kl_weight=0.0)
    torch.testing.assert_close(terms(0, free)["loss"], terms(0, free)["l1"])
    with torch.no_grad():  # a posterior equal to the prior: mu = 0, log var = 0, so KL = 0 exactly
        policy.latent_out.weight.zero_()
        policy.latent_out.bias.zero_()
    assert terms(0)["kl"].item() == 0.0

    policy = build().train()
    policy.loss(batch).backward()
    assert policy.vae_encoder[0].ff[0].weight.grad.abs().sum() > 0  # the CVAE encoder trains through the loss
    assert policy.backbone.net.conv1.weight.grad.abs().sum() > 0


def test_bad_shapes_and_configs_are_one_line_errors():
    policy = build()
    images, state, actions = inputs(policy)
    cases = [
        (dict(images=None), r"policy 'act' needs images \(B, 1, 3, H, W\), got None"),
        (dict(images=images[:, 0]), r"images must be \(B, 1, 3, H, W\), got \(2, 3, 32, 32\)"),
        (dict(images=images.repeat(1, 2, 1, 1, 1)), r"images must be \(B, 1, 3, H, W\), got \(2, 2, 3, 32, 32\)"),
        (dict(state=state[..., :3]), r"state must be \(2, 1, 5\), got \(2, 1, 3\)"),
    ]
    for kw, message in cases:
        kw = {"images": images, "state": state, **kw}
        with pytest.raises(ValueError, match=message) as err:
            policy.predict(kw["images"], kw["state"])
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"actions must be \(B, 8, 6\), got \(2, 16, 6\)"):
        policy.loss(PolicyBatch(images, state, actions.repeat(1, 2, 1)))
    with pytest.raises(
        ConfigError, match=r"policy 'act': field 'nheads': .*nheads \(3\) must divide hidden_dim \(16\)"
    ):
        build(nheads=3)
    with pytest.raises(ConfigError, match=r"field 'n_action_steps': .*cannot exceed chunk_size \(8\)"):
        build(n_action_steps=9)
    # the default nheads (4) is checked too: before, this reached torch's bare "embed_dim must be divisible" assert
    with pytest.raises(ConfigError, match=r"policy 'act': field 'nheads': .*nheads \(4\) must divide hidden_dim \(6\)"):
        get_registry().get("policy", "act").parse_config({"hidden_dim": 6})
    with pytest.raises(ConfigError, match="policy 'act' has no field 'horizon'; valid fields: .*chunk_size"):
        build(horizon=8)
    frames = policy.predict(torch.rand(1, 1, 3, 48, 40), state[:1])  # other frame sizes are resized to 32
    assert frames.shape == (1, 8, DA)


def test_temporal_ensembling_weights_and_actions_on_a_hand_checkable_case():
    np.testing.assert_allclose(
        ensemble_weights(3, 0.01), np.exp([0.0, -0.01, -0.02]) / np.exp([0.0, -0.01, -0.02]).sum()
    )
    np.testing.assert_allclose(ensemble_weights(4, 0.0), [0.25] * 4)
    np.testing.assert_allclose(ensemble_weights(3, math.log(2)), [4 / 7, 2 / 7, 1 / 7])  # 1, 1/2, 1/4, oldest first

    policy = build(action_dim=1, chunk_size=3)
    predicted = []

    def fake_predict(images, state, goal=None, **kw):  # the chunk made at step p is [100p, 100p + 1, 100p + 2]
        p = len(predicted)
        predicted.append(state[0, -1, 0].item())
        return torch.tensor([[[100.0 * p], [100.0 * p + 1], [100.0 * p + 2]]])

    policy.predict = fake_predict
    ctrl = TemporalEnsemble(policy, m=math.log(2), seed=0)
    frame = np.zeros((20, 20, 3), np.uint8)
    actions = []
    for t in range(5):
        assert ctrl.needs_plan
        actions.append(ctrl.act(Observation(frame, np.full(DS, t / 10, np.float32)))[0])
    # step 0: c0[0]; step 1: (2 c0[1] + c1[0]) / 3; from step 2 on: (4 oldest + 2 middle + 1 newest) / 7
    want = [
        0.0,
        (2 * 1 + 100) / 3,
        (4 * 2 + 2 * 101 + 200) / 7,
        (4 * 102 + 2 * 201 + 300) / 7,
        (4 * 202 + 2 * 301 + 400) / 7,
    ]
    np.testing.assert_allclose(actions, want, rtol=1e-6)
    assert ctrl.predictions == 5 and predicted == pytest.approx([0, 0.1, 0.2, 0.3, 0.4])  # a chunk from every step
    ctrl.reset()
    assert ctrl.act(Observation(frame, np.zeros(DS, np.float32)))[0] == 500.0  # a new episode forgets old chunks
    with pytest.raises(ValueError, match="m must be a finite number >= 0, got -1"):
        TemporalEnsemble(policy, m=-1)


def test_the_policy_or_the_caller_picks_ensembling_or_receding_horizon():
    policy = build()  # act's default: temporal ensembling with ACT's m = 0.01
    ctrl = controller_for(policy)
    assert isinstance(ctrl, TemporalEnsemble) and ctrl.m == 0.01 and ensemble_setting(policy) == 0.01
    assert controller_for(policy, 0.5).m == 0.5
    plain = controller_for(policy, "off")
    assert type(plain) is RecedingHorizon and plain.n_action_steps == 8  # n_action_steps null: the whole chunk
    frame, q = np.zeros((20, 20, 3), np.uint8), np.zeros(DS, np.float32)
    plans = []
    for _ in range(10):
        plans.append(plain.needs_plan)
        plain.act(Observation(frame, q))
    assert plans == [True] + [False] * 7 + [True, False] and plain.predictions == 2
    policy.config = type(policy.config)(
        **{**policy.config.model_dump(), "temporal_ensemble": None, "n_action_steps": 2}
    )
    assert ensemble_setting(policy) is None and type(controller_for(policy)) is RecedingHorizon
    assert controller_for(policy).n_action_steps == 2
    diffusion = SimpleNamespace(config=get_registry().get("policy", "diffusion-policy").Config())  # no such field
    assert ensemble_setting(diffusion) is None and ensemble_setting(diffusion, 0.01) == 0.01
    for bad in ("sometimes", -0.1, float("nan")):
        with pytest.raises(ConfigError, match="--temporal-ensemble: expected 'off' or a number m >= 0"):
            ensemble_setting(policy, bad)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """One synthetic 24-step episode at 32 px with ALOHA's 14 joints (training reads it; the eval is in ALOHA)."""
    from cogrobot.data.episodes import write_episode
    from cogrobot.data.synthetic import synthetic_episode

    out = tmp_path_factory.mktemp("act-episodes")
    write_episode(out / "ep0.hdf5", synthetic_episode(steps=24, size=32, dim=14))
    return out


def test_train_policy_act_then_eval_with_and_without_temporal_ensembling(episodes, tmp_path, tiny):
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "2"]
    result = CliRunner().invoke(main, [*args, *tiny.args("train.warmup_steps=0", policy="act")])
    assert result.exit_code == 0, result.output
    assert "[policy] act: 1 episodes, 24 samples" in result.output
    out = run / "train" / "policy"
    assert np.isfinite(json.loads((out / "open_loop.json").read_text())["open_loop_mse"])
    assert json.loads((out / "model" / "config.json").read_text())["type"] == "act"

    ev = ["eval", "--sim", "aloha", "--task", "transfer-cube", "--policy", str(run), "--seeds", "1", "--runs", "1"]
    ev += ["--max-steps", "4", "--set", "image_size=32", "--animations", "0"]
    for flag, m in (([], 0.01), (["--temporal-ensemble", "off"], None)):
        result = CliRunner().invoke(main, [*ev, *flag, "--out", str(tmp_path / f"eval{m}")])
        assert result.exit_code == 0, result.output
        summary = json.loads((tmp_path / f"eval{m}" / "eval.json").read_text())
        (episode,) = summary["episodes_detail"]
        assert summary["temporal_ensemble"] == m and summary["policy_type"] == "act", summary
        assert episode["steps"] == 4 and episode["reason"] == "no success within 4 steps", episode
    result = CliRunner().invoke(main, [*ev, "--temporal-ensemble", "-1"])
    assert result.exit_code == 2 and "expected 'off' or a number m >= 0" in result.output
    table = CliRunner().invoke(main, ["eval-table", str(tmp_path / "eval0.01"), str(tmp_path / "evalNone")])
    assert table.exit_code == 0 and "| act / none | 0.0 ± 0.0 (0/1;" in table.output, table.output


def test_export_turns_a_checkpoint_into_a_run_the_policy_loads_from(episodes, tmp_path, tiny):
    """`cogrobot train export`: a training's latest checkpoint (EMA weights) as a new run's model, beside the
    training's data.json and run.yaml; never over an existing model; a folder that is no checkpoint is a
    one-line error."""
    from safetensors.torch import load_file

    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "3"]
    sets = tiny.args("train.warmup_steps=0", "train.checkpoint_every=2", "train.ema_decay=0.5", policy="act")
    assert (result := CliRunner().invoke(main, [*args, *sets])).exit_code == 0, result.output
    out = tmp_path / "last"
    result = CliRunner().invoke(main, ["train", "export", str(run / "train" / "policy"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    model = out / "train" / "policy" / "model"
    assert (model.parent / "data.json").is_file() and (model.parent / "run.yaml").is_file()
    ema = load_file(str(run / "train" / "policy" / "checkpoints" / "step-00000003" / "ema.safetensors"))
    loaded = checkpoint.load(model, get_registry()).state_dict()
    assert ema.keys() <= loaded.keys() and all(torch.equal(ema[k], loaded[k]) for k in ema)
    assert sorted(p.name for p in (out / "train").iterdir()) == ["policy"]  # no temporary folder left
    again = CliRunner().invoke(main, ["train", "export", str(run / "train" / "policy"), "--out", str(out)])
    assert again.exit_code != 0 and "already exists" in again.output
    bad = CliRunner().invoke(main, ["train", "export", str(tmp_path), "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0 and "not a training checkpoint" in bad.output
    assert len(bad.output.strip().splitlines()) == 1


def test_an_interrupted_export_leaves_no_run_behind(episodes, tmp_path, tiny, monkeypatch):
    """Export is all or nothing: a crash while copying data.json beside the model leaves no out/train/policy
    (a model without its data.json, or the data.json without a model, would load wrongly), and a retry works."""
    import shutil

    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "2"]
    sets = tiny.args("train.warmup_steps=0", "train.checkpoint_every=2", policy="act")
    assert (result := CliRunner().invoke(main, [*args, *sets])).exit_code == 0, result.output
    from cogrobot.train.state import export_checkpoint

    def crash(*a, **k):
        raise OSError("disk full")

    out = tmp_path / "last"
    monkeypatch.setattr(shutil, "copy2", crash)
    with pytest.raises(OSError, match="disk full"):
        export_checkpoint(run / "train" / "policy", out, get_registry())
    assert not (out / "train").exists() or not any((out / "train").iterdir())
    monkeypatch.undo()
    model = export_checkpoint(run / "train" / "policy", out, get_registry())
    assert (model / "model.safetensors").is_file() and (model.parent / "data.json").is_file()
    loose = tmp_path / "loose" / "checkpoints" / "step"  # a checkpoint copied out of its training folder
    shutil.copytree(run / "train" / "policy" / "checkpoints" / "step-00000002", loose)
    with pytest.raises(DataError, match="no data.json in .*loose: export a checkpoint inside its training folder"):
        export_checkpoint(loose, tmp_path / "x", get_registry())


# ------------------------------------------------------------------------------------------ goal-act
@pytest.mark.parametrize("backbone", ["shared", "own"])
def test_goal_act_reads_its_goal_rejects_a_missing_one_and_round_trips(backbone, tmp_path):
    policy = build(name="goal-act", goal_backbone=backbone)
    assert policy.uses_goal and not policy.uses_goal_flow and policy.action_steps == 8
    assert (policy.goal_backbone is None) == (backbone == "shared")
    images, state, actions = inputs(policy)
    goal = torch.rand(2, 3, 48, 48, generator=torch.Generator().manual_seed(3))  # another size: resized
    first = policy.predict(images, state, goal)
    assert first.shape == (2, 8, DA) and torch.isfinite(first).all()
    torch.testing.assert_close(policy.predict(images, state, goal), first, rtol=0, atol=0)
    assert not torch.allclose(policy.predict(images, state, 1 - goal), first)  # the goal matters
    with pytest.raises(ValueError, match="policy 'goal-act' needs a goal image"):
        policy.predict(images, state)
    with pytest.raises(ValueError, match=r"goal must be \(2, 3, H, W\), got \(1, 3, 48, 48\)"):
        policy.predict(images, state, goal[:1])
    loss = policy.train().loss(PolicyBatch(images=images, state=state, actions=actions, goal=goal))
    loss.backward()
    assert torch.isfinite(loss) and policy.goal_embed.weight.grad.abs().sum() > 0  # the goal tokens train
    checkpoint.save(policy.eval(), tmp_path / "model")
    back = checkpoint.load(tmp_path / "model", get_registry()).eval()
    assert back.name == "goal-act" and back.config == policy.config
    torch.testing.assert_close(back.predict(images, state, goal), first)


def test_goal_act_config_names_what_it_cannot_do():
    cls = get_registry().get("policy", "goal-act")
    with pytest.raises(ConfigError, match="field 'goal_flow'.*'none'"):
        cls.parse_config({"goal_flow": "channels"})
    with pytest.raises(ConfigError, match="field 'goal_cache'.*goal_source 'planner' needs goal_cache"):
        cls.parse_config({"goal_source": "planner"})
    with pytest.raises(ConfigError, match="field 'goal_backbone'"):
        cls.parse_config({"goal_backbone": "twin"})
    with pytest.raises(ConfigError, match="goal_encoder_weights needs goal_backbone 'own'"):
        cls.parse_config({"goal_encoder_weights": "resnet18.safetensors"})  # else silently unused
    assert cls.parse_config({"goal_encoder_weights": "r.safetensors", "goal_backbone": "own"}).goal_backbone == "own"
    with pytest.raises(ConfigError, match="has no field 'goal_backbone'"):
        get_registry().get("policy", "act").parse_config({"goal_backbone": "own"})


def test_goal_act_trains_from_an_act_run_and_evaluates_with_oracle_goals(episodes, tmp_path, tiny):
    """--init-from an act run: every act tensor loads (the shared backbone is trained from the first step), only
    the goal embedding is new; then train on the episode's own future frames and run closed loop with oracle goals."""
    act_run, run = tmp_path / "act", tmp_path / "goal"
    args = ["train", "policy", "--episodes", str(episodes), "--steps", "2"]
    result = CliRunner().invoke(
        main, [*args, "--run-dir", str(act_run), *tiny.args("train.warmup_steps=0", policy="act")]
    )
    assert result.exit_code == 0, result.output
    sets = tiny.args("train.warmup_steps=0", policy="goal-act")
    result = CliRunner().invoke(
        main, [*args, "--run-dir", str(run), "--init-from", str(act_run / "train" / "policy" / "model"), *sets]
    )
    assert result.exit_code == 0, result.output
    act_tensors = len(checkpoint.load(act_run / "train" / "policy" / "model", get_registry()).state_dict())
    assert f"{act_tensors}/{act_tensors + 1} " in result.output, result.output  # + goal_embed.weight
    ev = ["eval", "--sim", "aloha", "--task", "transfer-cube", "--policy", str(run), "--seeds", "1", "--runs", "1"]
    ev += ["--max-steps", "4", "--set", "image_size=32", "--animations", "0"]
    result = CliRunner().invoke(main, ev)
    assert result.exit_code != 0 and "policy 'goal-act' is goal-conditioned: give --planner" in result.output
    result = CliRunner().invoke(
        main, [*ev, "--planner", "oracle", "--out", str(tmp_path / "eval"), "--static-px", "0.5"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert summary["policy_type"] == "goal-act" and summary["episodes_detail"][0]["steps"] == 4, summary
    assert summary["static_px"] == 0.5  # recorded (a video planner composites with it; the oracle has no flow)
