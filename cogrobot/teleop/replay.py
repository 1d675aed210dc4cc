"""Replay a hand-tracking recording through the retargeter into an :class:`~cogrobot.core.Episode`.

Without a simulator the arms follow the commands exactly (qpos[t+1] = action[t]) and the episode's
only camera is the drawn :data:`~cogrobot.teleop.sketch.SKETCH_CAMERA` (there is no video in a
recording). With a simulator, the simulator is reset, the arms are moved over ``engage_steps``
commands to the first sample's IK solution, then every further sample is retargeted from the
simulator's measured joints and stepped; the episode holds the simulator's rendered frames.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cogrobot.core import Embodiment, Episode, Simulator
from cogrobot.core.errors import ConfigError
from cogrobot.teleop.config import TeleopConfig
from cogrobot.teleop.recording import Recording
from cogrobot.teleop.retarget import Retargeter, RetargetStats
from cogrobot.teleop.sketch import SKETCH_CAMERA, render_sketch


def default_qpos(emb: Embodiment) -> np.ndarray:
    """(D,) middle of every joint range, grippers open: where arms start without a simulator."""
    lo, hi = emb.limits()
    lo, hi = np.where(np.isfinite(lo), lo, 0.0), np.where(np.isfinite(hi), hi, 0.0)
    q = ((lo + hi) / 2).astype(np.float32)
    for part in ("left_gripper", "right_gripper"):
        q[emb.layout.slices()[part]] = 1.0
    return q


def select_samples(recording: Recording, config: TeleopConfig, sim: Simulator | None = None):
    """The samples to replay and the episode's fps.

    ``config.stride`` set: every stride-th sample, at recording rate / stride. Otherwise, with a simulator:
    for each of its control ticks (``control_freq``, or 50 Hz as ALOHA) the sample nearest in time, at the
    simulator's rate, so the motion keeps its real speed. Otherwise every sample, at the recording rate.
    """
    samples = recording.samples
    if config.stride is not None:
        return samples[:: config.stride], recording.rate_hz / config.stride
    if sim is None:
        return list(samples), recording.rate_hz

    hz = sim.control_hz
    t = np.array([s.t for s in samples])
    ticks = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * hz + 1e-9)) + 1) / hz
    idx = np.clip(np.searchsorted(t, ticks), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(ticks), int)
    if len(t) > 1:
        idx = np.where(np.abs(t[idx - 1] - ticks) <= np.abs(t[idx] - ticks), idx - 1, idx)
    return [samples[i] for i in idx], hz


def replay(
    recording: Recording,
    emb: Embodiment,
    config: TeleopConfig | None = None,
    *,
    instruction: str = "",
    sim: Simulator | None = None,
    sim_seed: int = 0,
    initial_qpos: np.ndarray | None = None,
    image_size: int = 128,
    progress: Callable[[int], None] | None = None,
) -> tuple[Episode, RetargetStats]:
    """Retarget ``recording`` for ``emb`` (and drive ``sim``); returns the episode and the counts."""
    config = config or TeleopConfig()
    samples, fps = select_samples(recording, config, sim)
    instruction = instruction or recording.instruction or (sim.instruction if sim is not None else "")
    if not instruction:
        raise ConfigError(
            "teleop replay: no instruction; give --instruction or put 'instruction' in the recording header"
        )
    rt = Retargeter(emb, config)
    d = emb.layout.dim
    attrs: dict = {"source": "teleop", "recording_rate_hz": recording.rate_hz, "samples_used": len(samples)}
    tick = progress or (lambda n: None)
    if sim is None:
        q = default_qpos(emb) if initial_qpos is None else np.asarray(initial_qpos, np.float32)
        if q.shape != (d,):
            raise ConfigError(f"teleop replay: initial joints need {d} values for '{emb.name}', got {q.shape[0]}")
        q = rt.engage(samples[0], emb.clamp(q))
        qpos, actions = [q], [q]
        tick(1)
        for s in samples[1:]:
            current = actions[-1]  # without a simulator the arms reach every command exactly
            qpos.append(current)
            actions.append(rt.step(s, current))
            tick(1)
        qpos_arr, act_arr = np.stack(qpos), np.stack(actions)
        images = {SKETCH_CAMERA: render_sketch(emb, qpos_arr, image_size)}
        attrs.update(sim=False, images_source=f"'{SKETCH_CAMERA}' is drawn from the joints; the recording has no video")
    else:
        images_list, qpos, actions = [], [], []
        obs = sim.reset(sim_seed)
        if obs.qpos.shape != (d,):
            raise ConfigError(
                f"teleop replay: simulator '{sim.name}' has {obs.qpos.shape[0]} joints but '{emb.name}' has {d}"
            )
        start = obs.qpos.astype(np.float32)
        goal = rt.engage(samples[0], start)
        plan = [start + (goal - start) * (k / config.engage_steps) for k in range(1, config.engage_steps + 1)]
        failure = None

        def record_and_step(a):
            nonlocal obs, failure
            images_list.append(obs.image)
            qpos.append(obs.qpos.astype(np.float32))
            actions.append(a)
            obs = sim.step(a)
            failure = getattr(sim, "failure", None)

        for a in plan:
            record_and_step(emb.clamp(a))
            if failure:
                break
        tick(1)
        for s in samples[1:]:
            if failure:
                break
            record_and_step(rt.step(s, measured=obs.qpos.astype(np.float32)))
            tick(1)
        camera = str(getattr(sim.config, "camera", "") or "camera")
        images = {camera: np.stack(images_list)}
        qpos_arr, act_arr = np.stack(qpos), np.stack(actions)
        attrs.update(sim=True, simulator=sim.name, sim_seed=sim_seed, engage_steps=config.engage_steps)
        attrs["success"] = bool(sim.success()) if not failure else False
        if failure:
            attrs["failure"] = str(failure)
    attrs["teleop_stats"] = rt.stats.as_dict()
    episode = Episode(images, qpos_arr, act_arr, instruction, emb.name, fps, attrs)
    episode.validate("teleop replay")
    return episode, rt.stats
