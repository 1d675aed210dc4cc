"""``dp3``: the 3D Diffusion Policy baseline (Ze et al. 2024), point clouds instead of images.

pi(a_t:t+Ta | P_t-To+1:t, q_t-To+1:t): each step's point cloud goes through DP3's light encoder (a
per-point MLP, every layer Linear-LayerNorm-ReLU, max-pooled over the points, then Linear + LayerNorm to
a compact feature, 64 by default), the normalised joint state through a small MLP; the features of the
To steps are concatenated into the condition c of the same FiLM 1-D temporal U-Net diffusion head the
other policies use (:class:`cogrobot.policy.model.ActionDiffusionPolicy`). No goal, no images.

Shapes (B batch, To = n_obs_steps, N = num_points, C = 3 (xyz) or 6 (``color``: xyz + rgb in [0, 1])):
    points (B, To, N, C) world metres   state (B, To, Ds)   -> actions (B, Ta, Da) in raw units
    c = [point features (B, To*point_feature_dim) | state features (B, To*Ds')]

The clouds are made by :mod:`cogrobot.data.pointcloud` as :attr:`DP3Policy.point_cloud` says (the
workspace box, N, colour), once per step when the training data loads and from the simulator's depth in
closed loop. Inside the encoder xyz is mapped from the workspace box to [-1, 1] (a fixed affine map from
the config, nothing fitted).
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, field_validator
from torch import nn

from cogrobot.core import PolicyBatch
from cogrobot.data.pointcloud import DEFAULT_WORKSPACE, PointCloudSpec
from cogrobot.policy.model import TINY, ActionDiffusionPolicy, DiffusionHeadConfig


class DP3Config(DiffusionHeadConfig):
    num_points: int = Field(512, ge=1, description="N: points per step after farthest-point sampling (DP3: 512).")
    workspace: list[float] = Field(
        list(DEFAULT_WORKSPACE),
        description="Crop box of the point clouds in world metres: [x_min, y_min, z_min, x_max, y_max, z_max]. The "
        "default is the ALOHA scene's table (top at z = 0, cropped away) and the space above it; set it per scene "
        "(robosuite's two-arm tasks: [-0.45, -0.7, 0.81, 0.45, 0.7, 1.6], their table top is z = 0.8).",
    )
    color: bool = Field(
        False, description="Points carry their pixel's RGB (xyzrgb, 'point cloud w/ colour'); else xyz."
    )
    encoder_dims: list[int] = Field(
        [64, 128, 256], min_length=1, description="Widths of the per-point MLP (each Linear-LayerNorm-ReLU)."
    )
    point_feature_dim: int = Field(64, ge=1, description="The max-pooled cloud's feature size after the projection.")
    state_mlp_dims: list[int] = Field(
        [64, 64],
        description="MLP over the normalised joint state (ReLU between layers, DP3's 64-64); [] = the state as is.",
    )
    prediction_type: Literal["epsilon", "sample"] = Field(
        "sample",
        description="What the U-Net predicts: the clean chunk ('sample', DP3's choice) or the noise ('epsilon').",
    )

    @field_validator("workspace")
    @classmethod
    def _box(cls, v: list[float]) -> list[float]:
        PointCloudSpec(workspace=tuple(v))  # raises with the expected layout
        return [float(x) for x in v]


def _mlp(dims: list[int], norm: bool, last_plain: bool) -> nn.Sequential:
    """Linear layers dims[0] -> ... -> dims[-1], each followed by [LayerNorm (``norm``) and] ReLU; not the last one
    when ``last_plain``."""
    layers: list[nn.Module] = []
    for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(cin, cout))
        if last_plain and i == len(dims) - 2:
            break
        layers += [nn.LayerNorm(cout), nn.ReLU()] if norm else [nn.ReLU()]
    return nn.Sequential(*layers)


class PointCloudEncoder(nn.Module):
    """DP3's encoder (B, N, C) -> (B, D): per-point MLP (Linear-LayerNorm-ReLU), max over points, Linear-LayerNorm."""

    def __init__(self, channels: int, dims: list[int], out_dim: int, workspace: tuple[float, ...]):
        super().__init__()
        self.point_mlp = _mlp([channels, *dims], norm=True, last_plain=False)
        self.project = nn.Sequential(nn.Linear(dims[-1], out_dim), nn.LayerNorm(out_dim))
        lo, hi = torch.tensor(workspace[:3]), torch.tensor(workspace[3:])
        self.register_buffer("centre", (lo + hi) / 2, persistent=False)  # from the config, not saved
        self.register_buffer("half_size", (hi - lo) / 2, persistent=False)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = (points[..., :3] - self.centre) / self.half_size  # the workspace box -> [-1, 1]^3
        h = self.point_mlp(torch.cat([xyz, points[..., 3:]], dim=-1))  # (B, N, dims[-1])
        return self.project(h.amax(dim=-2))  # (B, D)


class DP3Policy(ActionDiffusionPolicy):
    """3D Diffusion Policy: point-cloud encoder (MLP + max-pool) and state MLP conditioning the FiLM 1-D U-Net."""

    name = "dp3"
    Config = DP3Config
    test_params = {
        **{k: v for k, v in TINY.items() if k != "image_size"},
        "num_points": 32,
        "encoder_dims": [16, 32],
        "point_feature_dim": 16,
        "state_mlp_dims": [16],
    }

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        cfg = self.config
        spec = self.point_cloud
        self.point_encoder = PointCloudEncoder(spec.channels, cfg.encoder_dims, cfg.point_feature_dim, spec.workspace)
        self.state_mlp = _mlp([state_dim, *cfg.state_mlp_dims], norm=False, last_plain=True)
        state_feats = cfg.state_mlp_dims[-1] if cfg.state_mlp_dims else state_dim
        self.init_head(cfg.n_obs_steps * (cfg.point_feature_dim + state_feats))

    @property
    def uses_goal(self) -> bool:
        return False

    @property
    def uses_point_cloud(self) -> bool:
        return True

    @property
    def point_cloud(self) -> PointCloudSpec:
        """How this policy's clouds are made (training data and closed loop alike)."""
        cfg = self.config
        return PointCloudSpec(num_points=cfg.num_points, workspace=tuple(cfg.workspace), color=cfg.color)

    @property
    def image_size(self) -> None:
        return None

    def condition(self, points: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """(B, To, N, C) points, (B, To, Ds) state -> c (B, Dc)."""
        to, n, c = self.config.n_obs_steps, self.config.num_points, self.point_cloud.channels
        if points is None:
            raise ValueError(f"policy '{self.name}' needs point clouds (B, {to}, {n}, {c}), got None")
        if points.ndim != 4 or points.shape[1:] != (to, n, c):
            kind = "xyz + rgb" if self.config.color else "xyz"
            raise ValueError(f"points must be (B, {to}, {n}, {c}) ({kind}), got {tuple(points.shape)}")
        if state.shape != (points.shape[0], to, self.state_dim):
            raise ValueError(f"state must be ({points.shape[0]}, {to}, {self.state_dim}), got {tuple(state.shape)}")
        b = points.shape[0]
        feats = self.point_encoder(points.flatten(0, 1)).view(b, -1)  # (B, To*D)
        return torch.cat([feats, self.state_mlp(self.state_norm.normalize(state)).flatten(1)], dim=-1)

    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        self.check_actions(batch.actions)
        return self.diffusion_loss(self.condition(batch.points, batch.state), batch.actions, generator)

    @torch.inference_mode()
    def predict(
        self,
        images: torch.Tensor | None,
        state: torch.Tensor,
        goal: torch.Tensor | None = None,
        *,
        goal_flow: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """``points`` (B, To, N, C), state (B, To, Ds) -> (B, Ta, Da); images, goal and goal_flow are ignored."""
        cond = self.condition(points, state)
        return self.sample(cond, (points, state), generator)
