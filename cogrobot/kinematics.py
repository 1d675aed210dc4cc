"""Serial-chain kinematics over pytorch-kinematics: batched FK and seeded, retried, limit-clamped IK.

Every embodiment builds one :class:`KinematicChain` per arm from URDF or MJCF text, from a base
link to an end-effector link (URDF) or body/site (MJCF). Shapes: ``q`` is (B, n) float32 joint
positions, poses are (B, 4, 4) float32 homogeneous transforms in the chain's base frame (metres).

IK is :class:`pytorch_kinematics.PseudoInverseIK` (damped least squares) in two stages. First every
problem is solved from its own seed alone (the current joints, e.g. during teleoperation), projecting
onto the joint limits after each step; the problems that do not converge are solved again from the
seed plus ``num_retries - 1`` random configurations drawn uniformly inside the limits, with the
library's limit enforcement. Among the retries that converge the one closest to the seed is returned,
so a solution does not jump to another IK branch when the seed already works. Solutions are always
clamped to the joint limits; ``converged`` says whether both tolerances were met.

``ik(..., max_iterations=k)`` is the first stage alone with at most k iterations: for callers that only
use a solution near the seed (teleoperation's step limit), it bounds what an unreachable target costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from pydantic import Field

from cogrobot.core.component import ComponentConfig
from cogrobot.core.embodiment import Embodiment
from cogrobot.core.errors import ConfigError, choices
from cogrobot.core.types import ActionLayout

#: Range used to draw random retries for joints without finite limits (continuous joints).
UNBOUNDED_RANGE = math.pi


@dataclass(frozen=True)
class IKSettings:
    """Solver settings; see :class:`pytorch_kinematics.InverseKinematics` for their meaning."""

    pos_tolerance: float = 1e-3  # metres
    rot_tolerance: float = 1e-2  # radians
    num_retries: int = 10  # seed + (num_retries - 1) random configurations
    max_iterations: int = 60
    lr: float = 0.5
    seed: int = 0  # random retries are drawn from a generator seeded with this: IK is deterministic


def _as_tensor(x, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def _frame_names(chain) -> list[str]:
    return list(chain.get_frame_names(exclude_fixed=False))


class KinematicChain:
    """One arm: joint names and float32 limits, batched FK, batched seeded IK and clamping."""

    def __init__(self, serial_chain, settings: IKSettings | None = None):
        import pytorch_kinematics as pk

        self.settings = settings or IKSettings()
        if self.settings.num_retries < 1:
            raise ConfigError(f"IK num_retries must be >= 1, got {self.settings.num_retries}")
        self.chain = serial_chain.to(dtype=torch.float32)
        self.joint_names: list[str] = list(self.chain.get_joint_parameter_names(exclude_fixed=True))
        # Limits come from the model file (often float64 through numpy/mujoco): cast to float32 once,
        # on the chain too, because the IK solver clamps with chain.low/chain.high.
        self.chain.low = self.chain.low.to(torch.float32)
        self.chain.high = self.chain.high.to(torch.float32)
        self.lower = self.chain.low.clone()
        self.upper = self.chain.high.clone()
        lo = torch.where(torch.isfinite(self.lower), self.lower, torch.full_like(self.lower, -UNBOUNDED_RANGE))
        hi = torch.where(torch.isfinite(self.upper), self.upper, torch.full_like(self.upper, UNBOUNDED_RANGE))
        self._sample_lo, self._sample_hi = lo, hi
        self._generator = torch.Generator().manual_seed(self.settings.seed)
        # From the seed: project onto the limits after every step (cheap). From random restarts: the library's
        # limit enforcement (wrap revolute joints by 2 pi, clamp, refine), which rescues more far targets.
        self._seed_solver = self._make_solver(pk, lo, hi, 1, enforce=False)
        self._solver = self._make_solver(pk, lo, hi, self.settings.num_retries, enforce=True)
        self._local_solvers: dict[int, object] = {}  # seed-only solvers by iteration budget

    def _make_solver(self, pk, lo, hi, retries: int, enforce: bool, iterations: int | None = None):
        s = self.settings
        return pk.PseudoInverseIK(
            self.chain,
            pos_tolerance=s.pos_tolerance,
            rot_tolerance=s.rot_tolerance,
            retry_configs=torch.zeros(retries, self.dof),  # replaced per call with per-problem initial configs
            joint_limits=torch.stack([lo, hi], dim=1),
            max_iterations=iterations or s.max_iterations,
            lr=s.lr,
            early_stopping_any_converged=True,
            early_stopping_no_improvement="all",
            enforce_joint_limits=enforce,
            clamp_to_limits=not enforce,
        )

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_urdf(cls, text: str, end_link: str, base_link: str = "", settings: IKSettings | None = None):
        """Chain from URDF text between ``base_link`` (default: the root) and ``end_link``."""
        import pytorch_kinematics as pk

        full = pk.build_chain_from_urdf(text.encode() if isinstance(text, str) else text)
        return cls(_serial(pk, full, end_link, base_link, "URDF"), settings)

    @classmethod
    def from_mjcf(
        cls,
        text: str,
        end_link: str,
        base_link: str = "",
        assets: dict[str, bytes] | None = None,
        settings: IKSettings | None = None,
    ):
        """Chain from MJCF text; ``end_link`` is a body or site name; ``assets`` maps file names to bytes."""
        import pytorch_kinematics as pk

        full = pk.build_chain_from_mjcf(text, assets=assets)
        return cls(_serial(pk, full, end_link, base_link, "MJCF"), settings)

    # -- queries -----------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each (n,) float32 (infinite for continuous joints)."""
        return self.lower.numpy().copy(), self.upper.numpy().copy()

    def clamp(self, q) -> torch.Tensor:
        """(..., n) joint positions clipped to the limits, float32."""
        return torch.clamp(_as_tensor(q), self.lower, self.upper)

    def fk(self, q) -> torch.Tensor:
        """(B, n) or (n,) joint positions -> (B, 4, 4) or (4, 4) end-effector poses, float32."""
        q = _as_tensor(q)
        single = q.ndim == 1
        q2 = q.reshape(1, -1) if single else q
        if q2.shape[-1] != self.dof:
            raise ValueError(f"expected {self.dof} joint values ({', '.join(self.joint_names)}), got {q2.shape[-1]}")
        with torch.no_grad():
            m = self.chain.forward_kinematics(q2).get_matrix()
        return m[0] if single else m

    def frame_positions(self, q) -> torch.Tensor:
        """(B, n) joints -> (B, F, 3) origins of every frame from the base to the end effector (for drawing)."""
        q = _as_tensor(q).reshape(-1, self.dof)
        with torch.no_grad():
            frames = self.chain.forward_kinematics(q, end_only=False)
        names = [f.name for f in self.chain._serial_frames]
        return torch.stack([frames[n].get_matrix()[:, :3, 3] for n in names], dim=1)

    def ik(self, target, seed, max_iterations: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 4, 4) target poses, (B, n) seeds -> (B, n) solutions within limits and (B,) bool converged.

        Where no retry converges the lowest-error retry is returned (clamped) with ``converged`` False.
        ``max_iterations``: solve from the seed alone (no random restarts) in at most that many iterations.
        """

        target = _as_tensor(target)
        seed = _as_tensor(seed)
        if target.ndim == 2:
            target = target[None]
        if seed.ndim == 1:
            seed = seed[None].expand(target.shape[0], -1)
        b, r, n = target.shape[0], self.settings.num_retries, self.dof
        if seed.shape != (b, n):
            raise ValueError(f"seed must be ({b}, {n}), got {tuple(seed.shape)}")
        seed = self.clamp(seed)
        # Stage 1: from the seed alone (cheap; near seeds, as in teleoperation, converge in a few steps).
        q, ok = self._solve(
            self._seed_solver if max_iterations is None else self._local(max_iterations), target, seed[:, None], seed
        )
        todo = (~ok).nonzero().flatten()
        if len(todo) and r > 1 and max_iterations is None:
            # Stage 2: the problems the seed did not solve, from the seed plus random configurations.
            rand = torch.rand(len(todo), r - 1, n, generator=self._generator)
            rand = self._sample_lo + rand * (self._sample_hi - self._sample_lo)
            init = torch.cat([seed[todo, None], rand], dim=1)  # (b', R, n)
            q2, ok2 = self._solve(self._solver, target[todo], init, seed[todo])
            q[todo], ok[todo] = q2, ok2
        return self.clamp(q), ok

    def _local(self, iterations: int):
        """The seed-only solver with an iteration budget (one per budget, made on first use)."""
        if iterations < 1:
            raise ConfigError(f"IK max_iterations must be >= 1, got {iterations}")
        if iterations not in self._local_solvers:
            import pytorch_kinematics as pk

            lo, hi = self._sample_lo, self._sample_hi
            self._local_solvers[iterations] = self._make_solver(pk, lo, hi, 1, enforce=False, iterations=iterations)
        return self._local_solvers[iterations]

    @staticmethod
    def _solve(solver, target, init, seed) -> tuple[torch.Tensor, torch.Tensor]:
        """Run ``solver`` from (B, R, n) ``init``; pick per problem the converged retry closest to ``seed``."""
        import pytorch_kinematics as pk

        solver.initial_config = init
        with torch.no_grad():
            sol = solver.solve(pk.Transform3d(matrix=target))
        q, converged = sol.solutions, sol.converged  # (B, R, n), (B, R)
        dist = (q - seed[:, None]).abs().amax(dim=-1)
        score = torch.where(converged, dist, dist.new_full((), float("inf")))
        any_conv = converged.any(dim=1)
        best = torch.where(any_conv, score.argmin(dim=1), (sol.err_pos + sol.err_rot).argmin(dim=1))
        return q[torch.arange(len(q)), best].clone(), any_conv.clone()


def _serial(pk, full, end_link: str, base_link: str, kind: str):
    names = _frame_names(full)
    for role, name in (("end-effector", end_link), ("base", base_link)):
        if name and name not in names:
            raise ConfigError(f"{kind} has no {role} link '{name}'; valid links: {choices(names)}")
    return pk.SerialChain(full, end_link, base_link)


def pose_error(a, b) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error (metres) and rotation angle (radians) between (..., 4, 4) poses ``a`` and ``b``."""
    a, b = _as_tensor(a), _as_tensor(b)
    pos = (a[..., :3, 3] - b[..., :3, 3]).norm(dim=-1)
    rel = a[..., :3, :3].transpose(-1, -2) @ b[..., :3, :3]
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], -1
    )
    return pos, torch.atan2(skew.norm(dim=-1) / 2, cos)  # atan2 stays accurate near 0 where arccos does not


# -- poses and model generation --------------------------------------------------------------
def pose_from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """(4, 4) float32 transform from a translation and URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    out = np.eye(4, dtype=np.float32)
    out[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    out[:3, 3] = [float(v) for v in xyz]
    return out


def rpy_from_matrix(rot) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a (3, 3) rotation (inverse of :func:`pose_from_xyz_rpy`)."""
    r = np.asarray(rot, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1 - 1e-9:
        return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])
    return math.atan2(-r[1, 2], r[1, 1]), pitch, 0.0  # gimbal lock: put all of the z rotation into roll


@dataclass(frozen=True)
class MDHJoint:
    """One revolute joint in modified (Craig) Denavit-Hartenberg form: T = Rx(alpha) Tx(a) Rz(theta + offset) Tz(d).

    Lengths in metres, angles in radians; ``lower``/``upper`` are the joint-angle limits.
    """

    a: float
    alpha: float
    d: float
    offset: float
    lower: float
    upper: float
    velocity: float


def mdh_to_urdf(robot: str, joints: list[MDHJoint], prefix: str = "", base: str = "base_link") -> str:
    """URDF text for a serial revolute chain in modified DH: links ``{prefix}link1..n``, joints ``{prefix}joint1..n``.

    Each joint's origin is Rx(alpha) Tx(a) Tz(d) Rz(offset) (a rotation about z commutes with Tz(d)):
    xyz = (a, -d sin(alpha), d cos(alpha)) and rpy of Rx(alpha) Rz(offset); its axis is z.
    The last link's frame is the flange.
    """
    lines = ['<?xml version="1.0"?>', f'<robot name="{robot}">', f'  <link name="{prefix}{base}"/>']
    parent = f"{prefix}{base}"
    for i, j in enumerate(joints, start=1):
        child = f"{prefix}link{i}"
        x, y, z = j.a, -j.d * math.sin(j.alpha), j.d * math.cos(j.alpha)
        xyz = " ".join(f"{v:.6g}" if abs(v) > 1e-12 else "0" for v in (x, y, z))
        rot = (
            pose_from_xyz_rpy((0, 0, 0), (j.alpha, 0, 0))[:3, :3]
            @ pose_from_xyz_rpy((0, 0, 0), (0, 0, j.offset))[:3, :3]
        )
        rpy = " ".join(f"{v:.9g}" if abs(v) > 1e-12 else "0" for v in rpy_from_matrix(rot))
        lines += [
            f'  <link name="{child}"/>',
            f'  <joint name="{prefix}joint{i}" type="revolute">',
            f'    <parent link="{parent}"/><child link="{child}"/>',
            f'    <origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="0 0 1"/>',
            f'    <limit lower="{j.lower:.6g}" upper="{j.upper:.6g}" effort="0" velocity="{j.velocity:.6g}"/>',
            "  </joint>",
        ]
        parent = child
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


class ArmPair:
    """Two arms placed in one robot frame: what an :class:`~cogrobot.core.Embodiment` needs for FK/IK.

    ``base[arm]`` is the (4, 4) pose of that arm's chain base in the robot frame, ``tool[arm]`` the
    (4, 4) flange -> tool-centre-point transform. ``fk``/``ik`` speak robot-frame tool poses (B, 4, 4).
    """

    def __init__(self, chains: dict[str, KinematicChain], base: dict[str, np.ndarray], tool: dict[str, np.ndarray]):
        self.chains = chains
        self.base = {k: _as_tensor(v) for k, v in base.items()}
        self.tool = {k: _as_tensor(v) for k, v in tool.items()}
        self._base_inv = {k: torch.linalg.inv(v) for k, v in self.base.items()}
        self._tool_inv = {k: torch.linalg.inv(v) for k, v in self.tool.items()}

    def chain(self, arm: str) -> KinematicChain:
        if arm not in self.chains:
            raise ValueError(f"unknown arm '{arm}'; valid arms: {', '.join(self.chains)}")
        return self.chains[arm]

    def fk(self, arm: str, q) -> torch.Tensor:
        """(B, n) joints -> (B, 4, 4) tool poses in the robot frame."""
        chain = self.chain(arm)
        return self.base[arm] @ chain.fk(q) @ self.tool[arm]

    def frame_positions(self, arm: str, q) -> torch.Tensor:
        """(B, n) joints -> (B, F + 1, 3) robot-frame origins of the base, every link and the tool point."""
        chain = self.chain(arm)
        pts = chain.frame_positions(q)
        tcp = self.fk(arm, q)[..., :3, 3].reshape(-1, 1, 3)
        base = self.base[arm]
        pts = pts @ base[:3, :3].T + base[:3, 3]
        return torch.cat([pts, tcp], dim=1)

    def ik(self, arm: str, target, seed, max_iterations: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 4, 4) robot-frame tool targets, (B, n) seeds -> (B, n) joints within limits, (B,) converged.

        ``max_iterations``: see :meth:`KinematicChain.ik`."""
        chain = self.chain(arm)
        local = self._base_inv[arm] @ _as_tensor(target) @ self._tool_inv[arm]
        return chain.ik(local, seed, max_iterations)


class Placement(ComponentConfig):
    """Pose of one arm's base in the robot frame."""

    xyz: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="Base position in the robot frame, metres.")
    rpy: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Base orientation as URDF roll, pitch, yaw in radians (R = Rz Ry Rx)."
    )

    def matrix(self) -> np.ndarray:
        return pose_from_xyz_rpy(self.xyz, self.rpy)


SIDES = ("left", "right")


class IKConfig(ComponentConfig):
    """Settings of the batched pytorch-kinematics IK."""

    pos_tolerance: float = Field(1e-3, gt=0, description="IK position tolerance, metres.")
    rot_tolerance: float = Field(1e-2, gt=0, description="IK rotation tolerance, radians.")
    retries: int = Field(10, ge=1, description="IK attempts per target: the seed plus random configurations.")
    iterations: int = Field(60, ge=1, description="Maximum damped-least-squares iterations per IK solve.")

    def settings(self) -> IKSettings:
        return IKSettings(self.pos_tolerance, self.rot_tolerance, self.retries, self.iterations)


class TwoArmEmbodiment(Embodiment):
    """An Embodiment of two arms with one gripper each: ``self.arms`` is an :class:`ArmPair`, ``arm_joints``
    names one arm's joints (joint names are ``<side>_<joint>`` and ``<side>_gripper``; grippers 0..1)."""

    _interface = True
    arm_joints: tuple[str, ...] = ()

    @property
    def layout(self) -> ActionLayout:
        return ActionLayout(left_arm=len(self.arm_joints), right_arm=len(self.arm_joints))

    @cached_property
    def _names(self) -> list[str]:
        return [f"{s}_{j}" for s in SIDES for j in (*self.arm_joints, "gripper")]

    @property
    def joint_names(self) -> list[str]:
        return list(self._names)

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        lo_l, hi_l = self.arms.chain("left").limits()
        lo_r, hi_r = self.arms.chain("right").limits()
        return self.layout.join(lo_l, [0.0], lo_r, [0.0]), self.layout.join(hi_l, [1.0], hi_r, [1.0])

    def fk(self, arm, q):
        return self.arms.fk(arm, q)

    def ik(self, arm, target, seed):
        return self.arms.ik(arm, target, seed)

    def ik_near(self, arm, target, seed, max_iterations):
        return self.arms.ik(arm, target, seed, max_iterations)
