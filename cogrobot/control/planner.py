"""Planners: current frame + instruction -> a predicted clip whose frames serve as policy goals.

- :class:`VideoPlanner` is the paper's loop: text-to-flow predicts a flow video, flow-to-video
  predicts the RGB clip from it (or, for the SFT baseline, one generator predicts the clip from
  frame + text directly).
- :class:`OraclePlanner` takes the "prediction" from the scripted expert's real future frames
  from the same initial state, to tell planner errors from policy errors.

A plan's frames are (F, H, W, 3) uint8 at the generator's size; frame 0 is the observation, and
frame j lies j * ``frame_interval`` control steps in the future (the clip's down-sample interval).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from cogrobot.core import Simulator, TextEncoder, VideoGenerator
from cogrobot.core.errors import ConfigError
from cogrobot.data.clips import resize_frames
from cogrobot.data.dataset import to_uint8, to_unit
from cogrobot.data.flowviz import keep_static, moving_mask
from cogrobot.data.store import FlowNormalizer
from cogrobot.rundir import RunDir, VideoModels


@dataclass
class Plan:
    frames: np.ndarray  # (F, H, W, 3) uint8 predicted RGB clip
    flow_video: np.ndarray | None = None  # (F, H, W, 3) uint8 predicted flow video, if the planner makes one
    seconds: dict[str, float] = field(default_factory=dict)  # time per part: "flow", "video"
    generated: np.ndarray | None = None  # the video generator's own frames when ``frames`` were composited

    def goal(self, index: int) -> np.ndarray:
        """The goal frame: ``frames[index]`` (negative counts from the end)."""
        return self.frames[index]

    def goal_flow(self, index: int) -> np.ndarray:
        """The flow-video frame at the goal's index, ``flow_video[index]``, for policies that see the flow."""
        if self.flow_video is None:
            raise ValueError("the planner predicted no flow video (an oracle or SFT planner); the policy needs one")
        return self.flow_video[index]


class Planner(ABC):
    #: Whether its plans hold a predicted flow video (``Plan.flow_video``), which flow-aware policies read.
    predicts_flow: bool = False

    @abstractmethod
    def reset(self, seed: int, sim: Simulator) -> None:
        """Start an episode from ``sim.reset(seed)``'s state. May use ``sim``, must leave it reset to ``seed``."""

    @abstractmethod
    def plan(self, frame: np.ndarray, instruction: str, step: int) -> Plan:
        """(H, W, 3) uint8 current frame at control step ``step`` -> a predicted clip."""


def _resized(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8, cropped and resized as the training clips were."""
    h, w = size
    if frame.shape[:2] == (h, w):
        return frame
    if h == w:
        return resize_frames(frame[None], h)[0]
    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)


def _to_model(frame: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, h, w) float in [-1, 1], cropped and resized as the training clips were."""
    pixels = np.require(_resized(frame, size), requirements="W")  # a read-only (memory-mapped) frame is copied
    return torch.from_numpy(pixels).permute(2, 0, 1)[None].float().div(127.5).sub(1).to(device)


class VideoPlanner(Planner):
    """text-to-flow -> flow-to-video, or one SFT generator when ``flow_generator`` is None.

    ``steps``: DDIM steps of the video generator, ``flow_steps`` of text-to-flow (None: ``steps``).
    ``static_px`` > 0: flow-guided compositing (:func:`~cogrobot.data.flowviz.keep_static`): where the
    predicted flow moves less than ``static_px`` pixels the plan shows the observed frame, elsewhere the
    generated one; needs the flow model and ``normalizer`` (its training data's normaliser dict, with the wheel).
    """

    def __init__(
        self,
        text_encoder: TextEncoder,
        video_generator: VideoGenerator,
        flow_generator: VideoGenerator | None = None,
        *,
        steps: int = 10,
        flow_steps: int | None = None,
        static_px: float = 0.0,
        normalizer: dict | None = None,
        device: str = "cpu",
    ):
        if video_generator.uses_flow and flow_generator is None:
            raise ValueError("the video generator is conditioned on flow: give the text-to-flow generator too")
        if static_px > 0 and (flow_generator is None or normalizer is None):
            raise ValueError("flow-guided compositing (static_px > 0) needs the text-to-flow model and its normalizer")
        self.text_encoder, self.video, self.flow = text_encoder, video_generator.eval(), flow_generator
        if self.flow is not None:
            self.flow.eval()
        self.steps, self.device = steps, device
        self.flow_steps = steps if flow_steps is None else flow_steps
        self.static_px, self.normalizer = float(static_px), normalizer
        self.generator = torch.Generator(device="cpu")
        self.predicts_flow = self.flow is not None

    def reset(self, seed: int, sim: Simulator) -> None:
        self.generator.manual_seed(int(seed))

    @torch.no_grad()
    def plan(self, frame: np.ndarray, instruction: str, step: int) -> Plan:
        _, h, w = self.video.video_shape
        x = _to_model(frame, (h, w), self.device)
        text, mask = self.text_encoder.encode([instruction])
        text, mask = text.to(self.device), mask.to(self.device)
        seconds, flow_video = {}, None
        cond = None
        if self.flow is not None:
            t0 = time.perf_counter()
            fx = x if self.flow.video_shape[1:] == (h, w) else _to_model(frame, self.flow.video_shape[1:], self.device)
            flow_video = self.flow.sample(fx, text, mask, None, steps=self.flow_steps, generator=self.generator)
            seconds["flow"] = time.perf_counter() - t0
            cond = flow_video if self.video.uses_flow else None
        t0 = time.perf_counter()
        video = self.video.sample(x, text, mask, cond, steps=self.steps, generator=self.generator)
        seconds["video"] = time.perf_counter() - t0
        frames, flow = to_uint8(video), to_uint8(flow_video) if flow_video is not None else None
        if self.static_px <= 0:
            return Plan(frames, flow, seconds)
        return Plan(self.composite(frames, frame, flow), flow, seconds, generated=frames)

    def composite(self, frames: np.ndarray, frame: np.ndarray, flow_video: np.ndarray) -> np.ndarray:
        """``frames`` with the observed ``frame`` wherever ``flow_video`` moves less than ``static_px``
        (:func:`~cogrobot.data.flowviz.keep_static`); frame 0 becomes the observation itself."""
        shown = frames.copy()
        if self.static_px <= 0:
            return shown
        shown[0] = _resized(frame, shown.shape[1:3])  # the observation itself, not its decoding
        n = FlowNormalizer.from_dict(self.normalizer)
        return keep_static(shown, flow_video, self.static_px, n.max_mag, n.gamma, wheel=n.wheel)

    def static_flow(self, flow_video: np.ndarray) -> np.ndarray:
        """``flow_video`` with the pixels compositing treats as static set to white (zero flow): the motion
        the composited plan shows. ``static_px`` <= 0: unchanged."""
        if self.static_px <= 0:
            return flow_video
        n = FlowNormalizer.from_dict(self.normalizer)
        moving = moving_mask(flow_video, self.static_px, n.max_mag, n.gamma, wheel=n.wheel)
        out = flow_video.copy()
        out[1:][~moving] = 255
        return out

    @torch.no_grad()
    def video_from_flow(self, frame: np.ndarray, instruction: str, flow_video: np.ndarray) -> np.ndarray:
        """The flow-to-video model's clip from a given flow video (F, H, W, 3) uint8, e.g. the ground truth's."""
        if not self.video.uses_flow:
            raise ValueError(f"generator '{self.video.name}' is not conditioned on flow")
        _, h, w = self.video.video_shape
        x = _to_model(frame, (h, w), self.device)
        text, mask = self.text_encoder.encode([instruction])
        cond = to_unit(flow_video)[None].to(self.device)  # the inverse of to_uint8, as the dataset reads clips
        video = self.video.sample(
            x, text.to(self.device), mask.to(self.device), cond, steps=self.steps, generator=self.generator
        )
        return to_uint8(video)


class OraclePlanner(Planner):
    """Goals from the expert's own rollout from the same seed: what a perfect video model would predict."""

    def __init__(self, frames: int = 17, frame_interval: int = 1, max_steps: int = 400):
        self.frames, self.interval, self.max_steps = frames, frame_interval, max_steps
        self.demo: np.ndarray | None = None

    def reset(self, seed: int, sim: Simulator) -> None:
        obs = sim.reset(seed)
        expert = sim.expert()
        expert.reset(sim)
        images = [obs.image]
        for _ in range(self.max_steps):
            action = expert.act(obs)
            if action is None:
                break
            obs = sim.step(action)
            images.append(obs.image)
        self.demo = np.stack(images)
        sim.reset(seed)

    def plan(self, frame: np.ndarray, instruction: str, step: int) -> Plan:
        if self.demo is None:
            raise RuntimeError("OraclePlanner.plan called before reset")
        idx = np.minimum(step + np.arange(self.frames) * self.interval, len(self.demo) - 1)
        frames = self.demo[idx].copy()
        frames[0] = frame
        return Plan(frames, None, {})


def load_planner(
    spec: str | None, registry, *, steps: int = 10, frame_interval: int = 2, device: str = "cpu"
) -> Planner | None:
    """``None``/``"none"``: no planner; ``"oracle"``: expert goals; else a video run directory's models."""
    if spec in (None, "", "none"):
        return None
    if spec == "oracle":
        return OraclePlanner(frames=17, frame_interval=frame_interval)
    return video_planner(spec, registry, steps=steps, device=device)[0]


def video_planner(run, registry, *, steps: int = 10, device: str = "cpu") -> tuple[VideoPlanner, VideoModels]:
    """The :class:`VideoPlanner` of video run directory ``run`` and the models it was made of.

    ``steps`` DDIM steps for the video generator; text-to-flow's steps and flow-guided compositing
    come from the run's ``sampling`` section (see :func:`planner_of`, :meth:`RunDir.sampling`).
    """
    models = RunDir(run).load_video_models(registry, device=device)
    if models.video is None:
        raise ConfigError(f"{run}: no trained video model (flow-to-video or sft) to plan with")
    return planner_of(models, steps=steps, device=device), models


def planner_of(models: VideoModels, *, steps: int | None = None, device: str = "cpu", sampling=None) -> VideoPlanner:
    """The :class:`VideoPlanner` of loaded ``models``, sampled as ``sampling`` (default: ``models.sampling``).

    ``steps`` overrides ``sampling.steps``. Compositing (``sampling.static_px``) applies to flow-guided
    runs only: an SFT run has no flow to composite with and plans as it is.
    """
    sampling = models.sampling if sampling is None else sampling
    flow_guided = models.flow is not None and models.video is not None and models.video.uses_flow
    return VideoPlanner(
        models.text_encoder,
        models.video,
        models.flow,
        steps=sampling.steps if steps is None else steps,
        flow_steps=sampling.flow_steps,
        static_px=sampling.static_px if flow_guided else 0.0,
        normalizer=models.normalizer,
        device=device,
    )


def predicts_flow(spec: str | None) -> bool:
    """Whether :func:`load_planner` ``(spec)`` makes plans with a flow video, known without loading a model.

    A video run's planner does when the run has a trained text-to-flow model (the SFT baseline has none);
    the oracle and no planner never do.
    """
    if spec in (None, "", "none", "oracle"):
        return False
    return RunDir(spec).training("text-to-flow").has_model()
