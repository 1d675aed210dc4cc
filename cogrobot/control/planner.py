"""Planners: current frame + instruction -> a predicted clip whose frames serve as policy goals.

- :class:`VideoPlanner` is the paper's loop: text-to-flow predicts a flow video, flow-to-video
  predicts the RGB clip from it (or, for the SFT baseline, one generator predicts the clip from
  frame + text directly).
- :class:`OraclePlanner` takes the "prediction" from the scripted expert's real future frames
  from the same initial state, to tell planner errors from policy errors.

A plan's frames are (F, H, W, 3) uint8 at the generator's size; frame 0 is the observation, and
frame j lies j * ``frame_interval`` control steps in the future (the clip's down-sample interval).

A text-to-flow model trained with ``data.history_frames`` k > 0 also sees the k frames observed
before the current one, ``interval`` control steps apart (its training data's ``data.interval``): the
planner is shown every observation (:meth:`Planner.observe`) and keeps the few a history needs in a
:class:`FrameHistory`, which gives the frames prepare stored for a clip starting at that step
(:func:`~cogrobot.data.clips.history_indices`; at an episode's start, its first frame repeated).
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
from cogrobot.data.clips import history_indices, resize_frames
from cogrobot.data.dataset import to_uint8, to_unit
from cogrobot.data.flowviz import keep_static, static_to_white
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

    def observe(self, frame: np.ndarray, step: int) -> None:  # noqa: B027 (a hook: most planners keep nothing)
        """The (H, W, 3) uint8 observation of control step ``step``: called for every step of an episode from
        step 0, before that step's plan; a planner whose model sees past frames keeps them (default: nothing)."""

    def history_steps(self, step: int) -> np.ndarray:
        """The earlier control steps whose observations a plan at ``step`` reads (default: none)."""
        return np.zeros(0, np.int64)


class FrameHistory:
    """The observations of the current episode that a plan's frame history needs, and that history.

    A plan at control step t reads the ``frames`` observations at ``history_indices(t, frames, interval)``
    (oldest first; steps before 0 are step 0), as prepare stored the history of a clip starting at t.
    Frames are kept resized to ``size`` (h, w) as the model sees them, and only the last
    ``frames * interval + 1`` steps' (frame 0 is among them while it can still be needed).
    """

    def __init__(self, frames: int, interval: int, size: tuple[int, int]):
        if frames < 0 or interval < 1:
            raise ValueError(f"a frame history needs frames >= 0 and interval >= 1, got {frames} and {interval}")
        self.frames, self.interval, self.size = int(frames), int(interval), tuple(size)
        self._seen: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        """Forget the episode's frames (a new episode starts)."""
        self._seen.clear()

    def steps(self, step: int) -> np.ndarray:
        """(frames,) control steps of the history of a plan at ``step``."""
        return history_indices(int(step), self.frames, self.interval)

    def observe(self, frame: np.ndarray, step: int) -> None:
        """Keep ``frame``, observed at control step ``step`` (a copy: a simulator may reuse its image buffer)."""
        if not self.frames:
            return
        self._seen[int(step)] = np.array(_resized(frame, self.size))
        oldest = int(step) - self.frames * self.interval  # no later plan reads a step before this
        for s in [s for s in self._seen if s < oldest]:
            del self._seen[s]

    def before(self, step: int) -> np.ndarray:
        """(frames, h, w, 3) uint8: the observations at :meth:`steps` ``(step)``."""
        steps = [int(s) for s in self.steps(step)]
        missing = sorted({s for s in steps if s not in self._seen})
        if missing:
            raise ValueError(
                f"the frame history of step {step} needs the observations of steps {missing}, which the planner "
                "was not shown: call observe() with every step of the episode from step 0"
            )
        return np.stack([self._seen[s] for s in steps])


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
    ``history_interval``: for a text-to-flow model with ``history_frames`` k > 0, the control steps between
    its history frames (its training data's ``data.interval``); the frames come from :meth:`observe`.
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
        history_interval: int | None = None,
    ):
        if video_generator.uses_flow and flow_generator is None:
            raise ValueError("the video generator is conditioned on flow: give the text-to-flow generator too")
        if video_generator.history_frames and flow_generator is not None:
            raise ValueError("only text-to-flow takes a frame history; the video generator was built with one")
        k = (flow_generator if flow_generator is not None else video_generator).history_frames
        if k and history_interval is None:
            raise ValueError(
                f"text-to-flow sees {k} earlier frames: give history_interval (its training data's data.interval)"
            )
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
        seeing = self.flow if self.flow is not None else self.video  # the model a history conditions
        self.history = FrameHistory(k, history_interval or 1, seeing.video_shape[1:])

    def reset(self, seed: int, sim: Simulator) -> None:
        self.generator.manual_seed(int(seed))
        self.history.reset()

    def observe(self, frame: np.ndarray, step: int) -> None:
        self.history.observe(frame, step)

    def history_steps(self, step: int) -> np.ndarray:
        return self.history.steps(step) if self.history.frames else super().history_steps(step)

    def _history(self, step: int) -> dict:
        """``sample``'s ``history`` argument for a plan at ``step`` ({} without a history)."""
        if not self.history.frames:
            return {}
        return {"history": to_unit(self.history.before(step))[None].to(self.device)}  # (1, k, 3, h, w)

    @torch.no_grad()
    def plan(self, frame: np.ndarray, instruction: str, step: int) -> Plan:
        self.observe(frame, step)
        _, h, w = self.video.video_shape
        x = _to_model(frame, (h, w), self.device)
        text, mask = self.text_encoder.encode([instruction])
        text, mask = text.to(self.device), mask.to(self.device)
        seconds, flow_video = {}, None
        cond = None
        if self.flow is not None:
            t0 = time.perf_counter()
            fx = x if self.flow.video_shape[1:] == (h, w) else _to_model(frame, self.flow.video_shape[1:], self.device)
            flow_video = self.flow.sample(
                fx, text, mask, None, steps=self.flow_steps, generator=self.generator, **self._history(step)
            )
            seconds["flow"] = time.perf_counter() - t0
            cond = flow_video if self.video.uses_flow else None
        t0 = time.perf_counter()
        history = self._history(step) if self.flow is None else {}  # an SFT-style planner's one generator
        video = self.video.sample(x, text, mask, cond, steps=self.steps, generator=self.generator, **history)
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
        return static_to_white(flow_video, self.static_px, n.max_mag, n.gamma, wheel=n.wheel)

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
    spec: str | None,
    registry,
    *,
    steps: int = 10,
    frame_interval: int = 2,
    device: str = "cpu",
    static_px: float | None = None,
) -> Planner | None:
    """``None``/``"none"``: no planner; ``"oracle"``: expert goals; else a video run directory's models
    (``static_px``: see :func:`video_planner`)."""
    if spec in (None, "", "none"):
        return None
    if spec == "oracle":
        return OraclePlanner(frames=17, frame_interval=frame_interval)
    return video_planner(spec, registry, steps=steps, device=device, static_px=static_px)[0]


def video_planner(
    run, registry, *, steps: int = 10, device: str = "cpu", static_px: float | None = None
) -> tuple[VideoPlanner, VideoModels]:
    """The :class:`VideoPlanner` of video run directory ``run`` and the models it was made of.

    ``steps`` DDIM steps for the video generator; text-to-flow's steps and flow-guided compositing
    come from the run's ``sampling`` section (see :func:`planner_of`, :meth:`RunDir.sampling`), the compositing
    threshold from ``static_px`` instead when given (an SFT run still plans without compositing).
    """
    models = RunDir(run).load_video_models(registry, device=device)
    if models.video is None:
        raise ConfigError(f"{run}: no trained video model (flow-to-video or sft) to plan with")
    sampling = None if static_px is None else models.sampling.model_copy(update={"static_px": float(static_px)})
    return planner_of(models, steps=steps, device=device, sampling=sampling), models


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
        history_interval=models.config.data.interval,
    )


def plans_video(spec: str | None) -> bool:
    """Whether :func:`load_planner` ``(spec)`` samples video models (a video run), not the oracle or no planner."""
    return spec not in (None, "", "none", "oracle")


def predicts_flow(spec: str | None) -> bool:
    """Whether :func:`load_planner` ``(spec)`` makes plans with a flow video, known without loading a model.

    A video run's planner does when the run has a trained text-to-flow model (the SFT baseline has none);
    the oracle and no planner never do.
    """
    if not plans_video(spec):
        return False
    return RunDir(spec).training("text-to-flow").has_model()
