"""Retarget tracked hands to joint commands: ``T_arm = T1 . T_hand . T2``, IK seeded with the current joints.

Per arm and sample: the wrist pose becomes a tool target, IK seeded with the arm's current joints
gives joints; they are executed only if IK converged and no joint moves more than ``max_step`` from
the current joints, otherwise the arm holds the current joints and the rejection is counted. The
"current joints" are the last command (default) or the measured joints (``reference: measured``).
Because only a solution near them is used, every sample after the first is solved from them alone
within ``ik_iterations`` (``Embodiment.ik_near``): a hand out of reach costs that much, not restarts.
The thumb-index distance, normalised with the calibrated ``grip_closed``/``grip_open`` distances,
is the gripper command in [0, 1]. An untracked hand holds its arm and gripper.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cogrobot.core import Embodiment
from cogrobot.teleop.config import TeleopConfig
from cogrobot.teleop.recording import HandSample, Sample

ARMS = ("left", "right")


def _per_arm(value=0):
    return field(default_factory=lambda: {a: value for a in ARMS})


@dataclass
class RetargetStats:
    """Counts per arm; ``max_rejected_step`` is the largest joint change (rad) that was refused."""

    samples: int = 0
    executed: dict[str, int] = _per_arm()
    rejected_step: dict[str, int] = _per_arm()
    ik_failed: dict[str, int] = _per_arm()
    untracked: dict[str, int] = _per_arm()
    max_rejected_step: dict[str, float] = _per_arm(0.0)

    def as_dict(self) -> dict:
        return {
            "samples": self.samples,
            "executed": dict(self.executed),
            "rejected_step": dict(self.rejected_step),
            "ik_failed": dict(self.ik_failed),
            "untracked": dict(self.untracked),
            "max_rejected_step": {k: round(v, 6) for k, v in self.max_rejected_step.items()},
        }

    def summary(self) -> str:
        parts = [
            f"{a}: {self.executed[a]} executed, {self.rejected_step[a]} rejected (step), "
            f"{self.ik_failed[a]} IK failed, {self.untracked[a]} untracked"
            for a in ARMS
        ]
        return f"{self.samples} samples; " + "; ".join(parts)


class Retargeter:
    """Turns :class:`Sample` s into (D,) joint-position actions of ``embodiment``'s layout."""

    def __init__(self, embodiment: Embodiment, config: TeleopConfig | None = None):
        self.emb = embodiment
        self.config = config or TeleopConfig()
        self.slices = embodiment.layout.slices()
        self._t1 = {a: self.config.mapping(a).t1.matrix() for a in ARMS}
        self._t2 = {a: self.config.mapping(a).t2.matrix() for a in ARMS}
        self.stats = RetargetStats()
        self.command: np.ndarray | None = None  # the last (D,) command

    # -- the two mappings ---------------------------------------------------------------------
    def arm_target(self, arm: str, hand: HandSample) -> np.ndarray:
        """(4, 4) robot-frame tool target ``T1 . T_hand . T2``."""
        return self._t1[arm] @ hand.wrist @ self._t2[arm]

    def gripper(self, hand: HandSample) -> float:
        """Thumb-index distance normalised to [0, 1] with the calibrated closed/open distances."""
        c = self.config
        return float(np.clip((hand.pinch - c.grip_closed) / (c.grip_open - c.grip_closed), 0.0, 1.0))

    # -- commands -----------------------------------------------------------------------------
    def _solve(self, sample: Sample, qpos: np.ndarray, near: bool) -> dict[str, tuple[np.ndarray | None, bool]]:
        """Per arm (joints, converged); ``near``: only a solution close to ``qpos`` will be used (bounded IK)."""
        out = {}
        for arm in ARMS:
            hand = sample.hands.get(arm)
            if hand is None:
                out[arm] = (None, False)
                continue
            seed = torch.as_tensor(qpos[self.slices[f"{arm}_arm"]], dtype=torch.float32)[None]
            target = torch.as_tensor(self.arm_target(arm, hand), dtype=torch.float32)[None]
            if near:
                q, ok = self.emb.ik_near(arm, target, seed, self.config.ik_iterations)
            else:
                q, ok = self.emb.ik(arm, target, seed)
            out[arm] = (q[0].numpy().astype(np.float32), bool(ok[0]))
        return out

    def engage(self, sample: Sample, qpos: np.ndarray) -> np.ndarray:
        """First command: IK from the (D,) joints ``qpos`` without the step limit (the arms go to the hands)."""
        self.command = self._command(sample, np.asarray(qpos, dtype=np.float32), step_limit=False)
        return self.command

    def step(self, sample: Sample, measured: np.ndarray | None = None) -> np.ndarray:
        """Next (D,) command. The reference joints (IK seed, step-limit origin, what a rejected arm holds)
        are the previous command, or ``measured`` (D,) joints when ``config.reference`` is "measured"."""
        if self.command is None:
            raise RuntimeError("call engage() with the first sample before step()")
        ref = self.command
        if self.config.reference == "measured":
            if measured is None:
                raise ValueError("reference 'measured' needs the measured joints")
            ref = np.asarray(measured, dtype=np.float32)
        self.command = self._command(sample, ref, step_limit=True)
        return self.command

    def _command(self, sample: Sample, ref: np.ndarray, step_limit: bool) -> np.ndarray:
        action = ref.copy()
        self.stats.samples += 1
        for arm, (q, ok) in self._solve(sample, ref, near=step_limit).items():
            arm_sl, grip_sl = self.slices[f"{arm}_arm"], self.slices[f"{arm}_gripper"]
            hand = sample.hands.get(arm)
            if hand is None:
                self.stats.untracked[arm] += 1
                continue
            action[grip_sl] = self.gripper(hand)
            if not ok:
                self.stats.ik_failed[arm] += 1
                continue
            jump = float(np.abs(q - ref[arm_sl]).max())
            if step_limit and jump > self.config.max_step:
                self.stats.rejected_step[arm] += 1
                self.stats.max_rejected_step[arm] = max(self.stats.max_rejected_step[arm], jump)
                continue
            action[arm_sl] = q
            self.stats.executed[arm] += 1
        return self.emb.clamp(action)
