"""``rdt-small``: the multi-view RDT-style policy, its data (views, instructions), train/eval end to end."""

from __future__ import annotations

import json

# Before anything renders (the fixture below): what loads triton's LLVM segfaults on import once Mesa's llvmpipe
# has loaded its own (docs/simulation.md, Known limits: import order).
import diffusers  # noqa: F401
import numpy as np
import pytest
import torch
import torchvision  # noqa: F401
from click.testing import CliRunner

from cogrobot import checkpoint
from cogrobot.assembler import build_policy
from cogrobot.cli import main
from cogrobot.config import ComponentSpec
from cogrobot.core import Observation, PolicyBatch
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.data.episodes import BadEpisodes, write_episode
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.policy.data import collate, dataset_for
from cogrobot.registry import get_registry

DA, DS = 6, 5
TEXTS = ["lift the pot with both arms", "hand the cube over"]


def build(**overrides):
    reg = get_registry()
    params = {**reg.get("policy", "rdt-small").test_params, **overrides}
    policy = build_policy(reg, ComponentSpec(type="rdt-small", params=params), DA, DS)
    policy.set_normalizer(
        {
            "action_min": -torch.ones(DA),
            "action_max": torch.ones(DA),
            "state_min": -torch.ones(DS),
            "state_max": torch.ones(DS),
        }
    )
    return policy.eval()


def awake(policy):
    """Random weights where the policy starts at zero (adaLN-Zero gates, the output layer), so that every input
    reaches the chunk: an untrained policy predicts the same zero chunk whatever it sees."""
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for p in policy.denoiser.parameters():
            if not p.abs().sum():
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return policy


def inputs(policy, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    to, s, v = policy.obs_steps, policy.image_size, len(policy.extra_views)
    images = torch.rand(b, to, 3, s, s, generator=g)
    views = torch.rand(b, to, v, 3, s, s, generator=g)
    return images, views, torch.rand(b, to, DS, generator=g) * 2 - 1


def chunk(policy, images, views, state, instruction=TEXTS, seed=3):
    return policy.predict(
        images, state, views=views, instruction=instruction, generator=torch.Generator().manual_seed(seed)
    )


def test_rdt_samples_deterministically_and_round_trips_through_a_checkpoint(tmp_path):
    policy = awake(build())
    assert policy.extra_views == ("wrist",) and policy.uses_instruction and not policy.uses_goal
    images, views, state = inputs(policy)
    first = chunk(policy, images, views, state)
    assert first.shape == (2, policy.action_steps, DA) and torch.isfinite(first).all()
    torch.testing.assert_close(chunk(policy, images, views, state), first, rtol=0, atol=0)
    assert not torch.equal(chunk(policy, images, views, state, seed=4), first)
    checkpoint.save(policy, tmp_path / "model")
    back = checkpoint.load(tmp_path / "model", get_registry()).eval()
    assert back.name == "rdt-small" and back.config == policy.config and back.extra_views == ("wrist",)
    torch.testing.assert_close(chunk(back, images, views, state), first)
    # the text encoder is rebuilt by name, not saved: the weights file holds the policy's own tensors only
    assert back.text_encoder.name == "minilm" and back.text_encoder is not policy.text_encoder
    assert not any(k.startswith("text_encoder") for k in back.state_dict())
    desc = json.loads((tmp_path / "model" / "config.json").read_text())
    assert desc["init"]["text_encoder"]["type"] == "minilm"
    with pytest.raises(ConfigError, match="is built with its text encoder 'minilm' .*got none: build it with"):
        get_registry().build("policy", "rdt-small", policy.config)


@pytest.mark.parametrize("alternate", [True, False])
def test_every_view_the_state_and_the_instruction_reach_the_chunk(alternate):
    policy = awake(build(alternate_conditions=alternate))
    images, views, state = inputs(policy)
    first = chunk(policy, images, views, state)
    changed = {
        "main image": chunk(policy, images.flip(-1), views, state),
        "extra view": chunk(policy, images, views.flip(-1), state),
        "state": chunk(policy, images, views, -state),
        "instruction": chunk(policy, images, views, state, instruction=TEXTS[::-1]),
    }
    for what, other in changed.items():
        assert (other - first).abs().amax() > 1e-4, f"the {what} does not change the predicted chunk"
    # one row's inputs do not leak into another's
    torch.testing.assert_close(chunk(policy, images[:1], views[:1], state[:1], instruction=TEXTS[:1]), first[:1])


def test_alternating_conditions_start_with_the_text_as_rdt_does():
    """RDT's ACI: blocks 0, 2, ... cross-attend to the language tokens, blocks 1, 3, ... to the image tokens."""
    policy = build(depth=4)
    images, views, state = inputs(policy)
    cond = policy.condition(images, views, state, TEXTS)
    contexts = policy.denoiser.contexts(cond)
    assert [ctx is cond.text for ctx, _ in contexts] == [True, False, True, False]
    assert [ctx is cond.image for ctx, _ in contexts] == [False, True, False, True]
    assert all(mask is cond.text_mask for _, mask in contexts[0::2]) and all(m is None for _, m in contexts[1::2])


def test_training_after_predicting_with_the_same_instruction_works():
    policy = awake(build())
    images, views, state = inputs(policy)
    chunk(policy, images, views, state)  # the instruction embedding is cached while predicting (inference mode)
    policy.train()
    actions = torch.rand(2, policy.action_steps, DA) * 2 - 1
    loss = policy.loss(PolicyBatch(images, state, actions, views=views, instruction=TEXTS))
    loss.backward()
    assert torch.isfinite(loss) and policy.obs_encoder.net.conv1.weight.grad.abs().sum() > 0
    assert policy.text_adaptor[0].weight.grad.abs().sum() > 0 and policy.view_embed.grad.abs().sum() > 0


def test_bad_shapes_missing_views_and_instructions_are_one_line_errors():
    policy = build()
    images, views, state = inputs(policy)
    cases = [
        (
            dict(views=None),
            r"policy 'rdt-small' sees extra_views \['wrist'\]: views must be \(2, 2, 1, 3, H, W\), got None",
        ),
        (dict(views=views.repeat(1, 1, 2, 1, 1, 1)), r"views must be \(2, 2, 1, 3, H, W\), got \(2, 2, 2, 3, 16, 16\)"),
        (dict(images=images[:, :1]), r"images must be \(B, 2, 3, H, W\), got \(2, 1, 3, 16, 16\)"),
        (dict(state=state[..., :3]), r"state must be \(2, 2, 5\), got \(2, 2, 3\)"),
        (dict(instruction=None), r"reads the instruction: give a list of 2 strings, got None"),
        (dict(instruction=TEXTS[:1]), r"give a list of 2 strings, got list of length 1"),
        (dict(instruction="lift"), r"give a list of 2 strings, got str of length 4"),
    ]
    for kw, message in cases:
        kw = {"images": images, "views": views, "state": state, "instruction": TEXTS, **kw}
        with pytest.raises(ValueError, match=message) as err:
            policy.predict(kw["images"], kw["state"], views=kw["views"], instruction=kw["instruction"])
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"actions must be \(B, 8, 6\), got \(2, 8, 4\)"):
        policy.loss(PolicyBatch(images, state, torch.rand(2, 8, 4), views=views, instruction=TEXTS))
    bad = [
        (dict(heads=3), "heads \\(3\\) must divide hidden_size \\(32\\)"),
        (dict(depth=1), "alternate_conditions needs depth >= 2"),
        (dict(extra_views=["top", "top"]), "names camera 'top' more than once"),
        (dict(text_encoder={"type": "t5", "tiny_random": True}), "tiny_random draws new weights"),
        (dict(text_encoder={"type": "nope"}), "field 'text_encoder': unknown text encoder 'nope'; valid text encoders"),
        (dict(text_encoder={"max_tokens": 8}), "text_encoder needs a 'type'"),
    ]
    for kw, message in bad:
        with pytest.raises(ConfigError, match=message) as err:
            build(**kw)
        assert "\n" not in str(err.value)


def write_view_episodes(root, n=2, steps=8, cameras=("front", "wrist")):
    for i in range(n):
        ep = synthetic_episode(steps=steps, size=16, seed=i, dim=DA, cameras=cameras, instruction=TEXTS[i % 2])
        ep.qpos = ep.qpos[:, :DS].copy()
        write_episode(root / f"ep{i}.hdf5", ep)
    return sorted(root.glob("ep*.hdf5"))


def test_the_dataset_gives_the_views_and_the_instruction_and_lists_episodes_without_them(tmp_path):
    paths = write_view_episodes(tmp_path)
    policy = build()
    ds = dataset_for(policy, paths=paths)
    assert ds.views == ("wrist",) and len(ds) == 16
    sample = ds[8 + 3]  # episode 1, step 3
    assert sample["images"].shape == (2, 3, 16, 16) and sample["views"].shape == (2, 1, 3, 16, 16)
    assert sample["instruction"] == TEXTS[1]
    ep = synthetic_episode(steps=8, size=16, seed=1, dim=DA, cameras=("front", "wrist"))
    np.testing.assert_allclose(sample["views"][1, 0].permute(1, 2, 0).numpy() * 255, ep.images["wrist"][3], atol=1e-3)
    np.testing.assert_allclose(sample["images"][1].permute(1, 2, 0).numpy() * 255, ep.images["front"][3], atol=1e-3)
    batch = collate([ds[0], ds[9]])
    assert batch.views.shape == (2, 2, 1, 3, 16, 16) and batch.instruction == [TEXTS[0], TEXTS[1]]
    assert torch.isfinite(policy.train().loss(batch))

    (old,) = write_view_episodes(tmp_path / "old", n=1, cameras=("front",))  # recorded without the view
    with pytest.raises(
        DataError,
        match=r"old/ep0.hdf5: no camera 'wrist' for the policy's extra_views \['wrist'\]; "
        r"the episode has front \(record them with `cogrobot sim demos --extra-cameras`\)",
    ) as err:
        dataset_for(policy, paths=[old])
    assert "\n" not in str(err.value)
    bad = BadEpisodes()
    ds = dataset_for(policy, paths=[old, *paths], bad=bad)
    assert ds.names == ["ep0", "ep1"] and len(bad.bad) == 1 and "no camera 'wrist'" in bad.bad[0]["error"]
    one = dataset_for(build(extra_views=[]), paths=[old])  # a one-view rdt-small trains on it
    assert one.views == () and "views" not in one[0]


def test_the_controller_passes_the_views_and_the_instruction():
    from cogrobot.policy.control import RecedingHorizon

    policy = awake(build())
    ctrl = RecedingHorizon(policy, seed=5)
    assert ctrl.uses_instruction
    ctrl.reset(5, TEXTS[0])
    frame = np.full((20, 20, 3), 90, np.uint8)
    views = {"wrist": np.full((20, 20, 3), 30, np.uint8), "top": np.zeros((20, 20, 3), np.uint8)}
    action = ctrl.act(Observation(frame, np.zeros(DS, np.float32), views=views))
    assert action.shape == (DA,) and np.isfinite(action).all() and ctrl.predictions == 1
    assert ctrl.history[-1][3].shape == (1, 16, 16, 3)  # the policy's one view, resized like the frame
    ctrl.reset(5, TEXTS[1])
    assert not np.allclose(ctrl.act(Observation(frame, np.zeros(DS, np.float32), views=views)), action)
    ctrl.reset(5)
    with pytest.raises(
        ValueError,
        match="policy 'rdt-small' sees camera 'wrist' beside the main one, but the "
        r"observation has views \['top'\] \(set the simulator's extra_cameras to \['wrist'\]\)",
    ):
        ctrl.act(Observation(frame, np.zeros(DS, np.float32), views={"top": views["top"]}))
    ctrl.reset(5)
    with pytest.raises(ValueError, match="reads the instruction: give it to reset"):
        ctrl.act(Observation(frame, np.zeros(DS, np.float32), views=views))


def test_eval_asks_the_simulator_for_the_policys_views_only(tmp_path):
    from cogrobot.control.closed_loop import EvalSpec
    from cogrobot.registry import BUILTIN_MODULES, Registry

    reg = get_registry()
    spec = EvalSpec("aloha", {"image_size": 16, "extra_cameras": ["angle"]}, "unused")
    assert spec.sim_params_for(build(extra_views=["top", "angle"]), reg)["extra_cameras"] == ["angle", "top"]
    one_view = reg.build("policy", "diffusion-policy", reg.get("policy", "diffusion-policy").test_params)
    assert spec.sim_params_for(one_view, reg) is spec.sim_params
    registry = Registry(builtins=(*BUILTIN_MODULES, "closed_loop_plugins"), entry_points=False)  # tests/: push-line
    with pytest.raises(
        ConfigError,
        match=r"sees cameras \['wrist'\] beside the main one, but simulator 'push-line' "
        "renders one camera only",
    ):
        EvalSpec("push-line", {}, "unused").sim_params_for(build(), registry)


@pytest.fixture(scope="module")
def aloha_view_demos(tmp_path_factory):
    """The first 40 steps of an ALOHA transfer-cube expert rollout at 16 px, the top and left-wrist cameras
    recorded too (a whole demonstration is 310 steps: half a minute on a busy 2-core machine)."""
    from cogrobot.plugins.sim_aloha import AlohaSim
    from cogrobot.sim.demos import run_expert

    out = tmp_path_factory.mktemp("rdt-demos")
    sim = AlohaSim({"image_size": 16, "horizon": 40, "extra_cameras": ["top", "left_wrist"]})
    try:
        write_episode(out / "episode_0000.hdf5", run_expert(sim, 4).episode)
    finally:
        sim.close()
    return out


def test_train_policy_rdt_on_multi_view_demos_then_eval_in_closed_loop(aloha_view_demos, tmp_path, tiny):
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(aloha_view_demos), "--run-dir", str(run), "--steps", "2"]
    sets = tiny.args("train.warmup_steps=0", 'policy.extra_views=["top","left_wrist"]', policy="rdt-small")
    result = CliRunner().invoke(main, [*args, *sets])
    assert result.exit_code == 0, result.output
    out = run / "train" / "policy"
    data = json.loads((out / "data.json").read_text())
    assert data["files"] == 1 and data["views"] == ["top", "left_wrist"] and data["goals"] is None
    assert np.isfinite(json.loads((out / "open_loop.json").read_text())["open_loop_mse"])

    ev = ["eval", "--sim", "aloha", "--task", "transfer-cube", "--policy", str(run), "--seeds", "1", "--runs", "1"]
    ev += ["--max-steps", "5", "--set", "image_size=16", "--out", str(tmp_path / "eval")]
    result = CliRunner().invoke(main, ev)
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "eval" / "eval.json").read_text())
    (episode,) = summary["episodes_detail"]
    assert episode["steps"] == 5 and episode["reason"] == "no success within 5 steps", episode
    assert summary["policy_type"] == "rdt-small" and summary["seconds_per_step"]["policy"] > 0
