"""The diffusion policies: shapes, config checks, normalisers through checkpoints, determinism, goal use, NaN guard."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from cogrobot import checkpoint
from cogrobot.core import ConfigError, PolicyBatch
from cogrobot.policy.model import TINY, DiffusionPolicy, GoalDiffusionPolicy, NonFiniteActionError
from cogrobot.registry import get_registry

DA, DS = 5, 6  # different sizes so a mix-up of action and state shows


def build(name: str, seed: int = 0, **params):
    torch.manual_seed(seed)
    return get_registry().build("policy", name, {**TINY, **params}, action_dim=DA, state_dim=DS)


def inputs(policy, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s, to = policy.image_size, policy.obs_steps
    return (
        torch.rand(batch, to, 3, s, s, generator=g),
        torch.rand(batch, to, DS, generator=g),
        torch.rand(batch, 3, s, s, generator=g),
    )


def predict(policy, images, state, goal, seed: int = 3):
    return policy.predict(images, state, goal, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def goal_policy():
    return build("goal-diffusion").eval()


@pytest.fixture(scope="module")
def dp_policy():
    return build("diffusion-policy").eval()


@pytest.mark.parametrize("name", ["goal-diffusion", "diffusion-policy"])
def test_shapes_of_loss_and_prediction(name, goal_policy, dp_policy):
    policy = goal_policy if name == "goal-diffusion" else dp_policy
    images, state, goal = inputs(policy, batch=3)
    actions = torch.rand(3, policy.action_steps, DA)
    loss = policy.loss(PolicyBatch(images, state, actions, goal if policy.uses_goal else None))
    assert loss.ndim == 0 and torch.isfinite(loss) and loss > 0
    chunk = predict(policy, images, state, goal)
    assert chunk.shape == (3, TINY["horizon"], DA)
    assert policy.obs_steps == 2 and policy.action_steps == TINY["horizon"] and policy.image_size == TINY["image_size"]
    # Frames of another size are resized, not rejected.
    big = torch.nn.functional.interpolate(images.flatten(0, 1), size=48).view(3, 2, 3, 48, 48)
    assert predict(policy, big, state, goal).shape == (3, TINY["horizon"], DA)
    with pytest.raises(ValueError, match=r"state must be \(B, 2, 6\)"):
        policy.predict(images, state[..., :DA], goal)


def test_diffusion_policy_is_the_same_network_without_goal_encoder(goal_policy, dp_policy):
    assert issubclass(DiffusionPolicy, GoalDiffusionPolicy) and not dp_policy.uses_goal and goal_policy.uses_goal
    goal_keys = {k for k in goal_policy.state_dict() if k.startswith("goal_encoder.")}
    assert goal_keys and set(dp_policy.state_dict()) == set(goal_policy.state_dict()) - goal_keys
    assert dp_policy.cond_dim == goal_policy.cond_dim - 512
    with pytest.raises(ConfigError, match="has no field 'goal_encoder_weights'"):
        build("diffusion-policy", goal_encoder_weights="x.safetensors")


@pytest.mark.parametrize(
    "params, field",
    [
        ({"horizon": 10, "down_dims": [16, 16, 32]}, "down_dims"),  # 10 is not divisible by 4
        ({"n_action_steps": 9}, "n_action_steps"),  # more than the 8-step chunk
        ({"groups": 3}, "groups"),
        ({"kernel_size": 4}, "kernel_size"),
        ({"image_size": 8}, "image_size"),
    ],
)
def test_bad_configs_name_the_field(params, field):
    with pytest.raises(ConfigError, match=f"field '{field}'"):
        GoalDiffusionPolicy.parse_config({**TINY, **params})


@pytest.mark.parametrize(
    "params, field",
    [
        ({"horizon": 4}, "n_action_steps"),  # the default 8 would not fit a 4-step chunk
        ({"horizon": 5, "n_action_steps": 4}, "down_dims"),  # the default two levels need an even horizon
        ({"down_dims": [12, 24]}, "groups"),  # the default 8 groups divide neither width
    ],
)
def test_bad_configs_name_the_field_when_the_other_field_is_left_at_its_default(params, field):
    for name in ("goal-diffusion", "dp3", "rdt-small"):
        if field != "n_action_steps" and name == "rdt-small":
            continue  # no U-Net
        with pytest.raises(ConfigError, match=f"policy '{name}': field '{field}'"):
            get_registry().get("policy", name).parse_config(params)


def test_normalisers_round_trip_through_checkpoint(tmp_path):
    policy = build("goal-diffusion").eval()
    stats = {
        "action_min": torch.arange(DA) - 3.0,
        "action_max": torch.arange(DA) * 2.0 + 1,
        "state_min": torch.full((DS,), -0.5),
        "state_max": torch.linspace(0.5, 3, DS),
    }
    stats["action_max"][0] = stats["action_min"][0]  # a constant dimension (a gripper that never moves)
    policy.set_normalizer(stats)
    x = torch.rand(4, DA) * 5 - 3
    x[:, 0] = -3.0  # the constant dimension only ever holds its constant
    z = policy.action_norm.normalize(x)
    torch.testing.assert_close(policy.action_norm.unnormalize(z), x)
    assert (z[:, 0] == 0).all() and (policy.action_norm.unnormalize(torch.ones(DA))[0] == -3.0)
    lo, hi = policy.action_norm.normalize(stats["action_min"]), policy.action_norm.normalize(stats["action_max"])
    torch.testing.assert_close(lo[1:], -torch.ones(DA - 1))
    torch.testing.assert_close(hi[1:], torch.ones(DA - 1))
    assert lo[0] == 0 and hi[0] == 0
    images, state, goal = inputs(policy)
    before = predict(policy, images, state, goal)
    checkpoint.save(policy, tmp_path / "ckpt")
    loaded = checkpoint.load(tmp_path / "ckpt", get_registry()).eval()
    assert type(loaded) is GoalDiffusionPolicy and (loaded.action_dim, loaded.state_dim) == (DA, DS)
    for key in ("action_norm.min", "action_norm.max", "state_norm.min", "state_norm.max"):
        torch.testing.assert_close(loaded.state_dict()[key], policy.state_dict()[key])
    torch.testing.assert_close(predict(loaded, images, state, goal), before)
    # The normaliser really maps into the raw range: clipped samples stay inside [min, max].
    assert (before >= stats["action_min"] - 1e-4).all() and (before <= stats["action_max"] + 1e-4).all()
    with pytest.raises(ValueError, match="normaliser of 5 dimensions"):
        policy.set_normalizer({**stats, "action_min": torch.zeros(DS)})


def test_prediction_is_deterministic_under_a_seed(goal_policy):
    images, state, goal = inputs(goal_policy)
    a, b = predict(goal_policy, images, state, goal, seed=1), predict(goal_policy, images, state, goal, seed=1)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, predict(goal_policy, images, state, goal, seed=2))
    torch.testing.assert_close(
        build("goal-diffusion", seed=5).state_dict()["denoiser.head.1.weight"],
        build("goal-diffusion", seed=5).state_dict()["denoiser.head.1.weight"],
    )


def test_goal_changes_goal_diffusion_but_not_diffusion_policy(goal_policy, dp_policy):
    images, state, goal = inputs(goal_policy)
    other = torch.rand(goal.shape, generator=torch.Generator().manual_seed(9))
    diff = (predict(goal_policy, images, state, goal) - predict(goal_policy, images, state, other)).abs().max()
    assert diff > 1e-3
    dp = predict(dp_policy, images, state, goal)
    torch.testing.assert_close(predict(dp_policy, images, state, other), dp, rtol=0, atol=0)
    torch.testing.assert_close(predict(dp_policy, images, state, None), dp, rtol=0, atol=0)
    with pytest.raises(ValueError, match="needs a goal image"):
        goal_policy.predict(images, state, None)


def test_nan_actions_raise_a_clear_error(monkeypatch):
    policy = build("goal-diffusion").eval()
    images, state, goal = inputs(policy)
    bad_state = state.clone()
    bad_state[0, 0, 0] = float("nan")
    with pytest.raises(NonFiniteActionError, match="inputs already contain NaN"):
        policy.predict(images, bad_state, goal)
    policy.trace_denoiser_after = None  # the patched eager step, never a trace of the real one
    monkeypatch.setattr(policy.denoiser, "denoise", lambda x, mods: torch.full_like(x, float("inf")))
    policy.config.clip_sample = False  # else clipping would hide the infinity
    policy.sample_scheduler.config["clip_sample"] = False
    with pytest.raises(NonFiniteActionError, match="inputs finite"):
        policy.predict(images, state, goal)


def test_encoder_weights_come_from_a_local_file(tmp_path):
    from torchvision.models import resnet18

    torch.manual_seed(11)
    ref = resnet18(weights=None)
    save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(tmp_path / "r18.safetensors"))
    policy = build("goal-diffusion", obs_encoder_weights=str(tmp_path / "r18.safetensors"), encoder_norm="batch")
    torch.testing.assert_close(policy.obs_encoder.net.conv1.weight, ref.conv1.weight)
    torch.testing.assert_close(policy.obs_encoder.net.bn1.running_var, ref.bn1.running_var)
    assert not torch.allclose(policy.goal_encoder.net.conv1.weight, ref.conv1.weight)  # goal encoder: random init
    grouped = build("goal-diffusion", goal_encoder_weights=str(tmp_path / "r18.safetensors"))
    assert isinstance(grouped.goal_encoder.net.bn1, torch.nn.GroupNorm)  # affine params copied over
    torch.testing.assert_close(grouped.goal_encoder.net.layer1[0].bn2.weight, ref.layer1[0].bn2.weight)
    with pytest.raises(ConfigError, match="obs_encoder_weights.*not found"):
        build("goal-diffusion", obs_encoder_weights=str(tmp_path / "missing.safetensors"))
    save_file({"foo": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ConfigError, match="not a resnet18 state dict"):
        build("goal-diffusion", goal_encoder_weights=str(tmp_path / "other.safetensors"))


def test_overfits_a_few_samples():
    """30 AdamW steps on 2 fixed samples cut the denoising loss markedly (encoders, FiLM and U-Net all learn).

    It predicts the clean chunk (``prediction_type: sample``): an epsilon-predicting U-Net needs
    hundreds of steps before its loss moves, too slow for the default test run.
    """
    policy = build("goal-diffusion", seed=0, image_size=16, prediction_type="sample")
    g = torch.Generator().manual_seed(0)
    images, state, goal = inputs(policy, batch=2)
    t = torch.linspace(0, 1, policy.action_steps)[None, :, None]
    actions = torch.sin(t * 6 + torch.arange(DA)) * torch.tensor([1.0, -1.0])[:, None, None]  # (2, Ta, Da)
    batch = PolicyBatch(images, state, actions, goal)

    def eval_loss() -> float:  # the same 4 noise draws before and after
        with torch.no_grad():
            return (
                sum(policy.loss(batch, generator=torch.Generator().manual_seed(100 + i)).item() for i in range(4)) / 4
            )

    before = eval_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    for _ in range(30):
        loss = policy.loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < 0.4 * before, (before, after)


def test_random_crop_in_training_centre_crop_at_inference(goal_policy):
    s = goal_policy.image_size
    c = round(goal_policy.config.crop_ratio * s)
    assert c < s
    frames = torch.arange(s * s, dtype=torch.float32).view(1, 1, s, s).expand(6, 3, s, s)
    centre = goal_policy._frames(frames)
    lo = (s - c) // 2
    assert centre.shape == (6, 3, c, c) and torch.equal(centre, frames[..., lo : lo + c, lo : lo + c])
    a = goal_policy._frames(frames, augment=True, generator=torch.Generator().manual_seed(0))
    b = goal_policy._frames(frames, augment=True, generator=torch.Generator().manual_seed(0))
    assert a.shape == (6, 3, c, c) and torch.equal(a, b)
    assert len({int(x[0, 0, 0]) for x in a}) > 1  # each frame its own crop
    # predict never augments: the same seed gives the same chunk in training mode too
    images, state, goal = inputs(goal_policy)
    goal_policy.train()
    try:
        torch.testing.assert_close(predict(goal_policy, images, state, goal), predict(goal_policy, images, state, goal))
    finally:
        goal_policy.eval()


@pytest.mark.slow
def test_sampled_chunks_fit_two_samples():
    """300 steps on 2 opposite chunks: DDIM samples (10 steps) come out near them, not near their mean.

    The 30-step test above only shows the loss falls (mostly at low noise, by reading x_t); this one
    shows the condition (frames, state, goal) decides the sampled chunk.
    """
    params = {"image_size": 16, "prediction_type": "sample", "train_timesteps": 100, "inference_steps": 10}
    policy = build("goal-diffusion", seed=0, **params)
    g = torch.Generator().manual_seed(0)
    images, state, goal = inputs(policy, batch=2)
    side = torch.tensor([-1.0, 1.0])  # sample 0: dark frames, state -1; sample 1: bright frames, state +1
    images = (images * 0.2 + 0.4 + 0.3 * side[:, None, None, None, None]).clamp(0, 1)
    goal = (goal * 0.2 + 0.4 + 0.3 * side[:, None, None, None]).clamp(0, 1)
    state = side[:, None, None].expand_as(state).clone()
    t = torch.linspace(0, 1, policy.action_steps)[None, :, None]
    actions = torch.sin(t * 6 + torch.arange(DA)) * -side[:, None, None]
    batch = PolicyBatch(images, state, actions, goal)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    for _ in range(300):
        loss = policy.loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    mse = ((predict(policy, images, state, goal, seed=0) - actions) ** 2).mean().item()
    assert mse < 0.2 * actions.var().item(), mse
