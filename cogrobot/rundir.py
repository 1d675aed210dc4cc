"""The run directory: one type that owns every path of a run, and loads what a run trained.

Layout (nothing else in cogrobot spells these names)::

    <run>/config.yaml            the resolved run config
    <run>/run.json               cogrobot version and config digest (a directory holds one config)
    <run>/environment.json       what produced it: versions, machine, git commit
    <run>/log.jsonl              stage events
    <run>/run.lock               held by the process running the run (another one waits for it)
    <run>/stages/<stage>/        a stage's output, and its done.json (key, result, seconds, outputs)
    <run>/train/<task>/          one training (autoencoder, text-to-flow, flow-to-video, sft, policy),
                                 a :class:`TrainDir`:
        model/                   config.json + model.safetensors, the exported (EMA) weights
        checkpoints/             resumable training states
        log.jsonl, tb/           the loss curve (JSON lines, TensorBoard), summary.json
        val.jsonl                held-out scores every train.eval_every steps (when the task has them)
        run.yaml                 the resolved run config it trained with
        data.json                the data it trained on (prepared dataset or episodes, normaliser)
        open_loop.json           (policy) open-loop action error of the final weights
    <run>/metrics.json, metrics.md, report.html    the video evaluation and its report
    <run>/eval/<label>/          closed-loop evaluations of a trained policy

Shared stages (the same for every variant of an ablation) live in ``<output_dir>/cache/<stage>-<key>/``
(:func:`stage_cache`); a run's ``train/<task>`` may be a link into it.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cogrobot import __version__, runtime
from cogrobot.config import TASKS, RunConfig, load_config
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.io import append_jsonl, read_json, write_json, write_text

#: Training tasks whose model is a video model, in the order ``auto`` prefers them.
VIDEO_TASKS = ("flow-to-video", "sft")


def stage_cache(output_dir: str | Path, stage: str, key: str) -> Path:
    """Where a shared stage with input key ``key`` keeps its output, for every run of ``output_dir``."""
    return Path(output_dir) / "cache" / f"{stage}-{key}"


class TrainDir:
    """One training's folder (``<run>/train/<task>``): what the Trainer writes and loading reads."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"TrainDir({str(self.root)!r})"

    model = property(lambda self: self.root / "model", doc="The exported model: config.json + model.safetensors.")
    checkpoints = property(lambda self: self.root / "checkpoints", doc="Resumable training states.")
    latents = property(lambda self: self.root / "latents", doc="(autoencoder) Latents it encoded: a cache.")
    log_file = property(lambda self: self.root / "log.jsonl", doc="One JSON record per logged step.")
    val_file = property(lambda self: self.root / "val.jsonl", doc="Held-out scores, one record per evaluation.")
    summary_file = property(lambda self: self.root / "summary.json", doc="The final training summary.")
    tensorboard = property(lambda self: self.root / "tb", doc="TensorBoard event files.")
    config_file = property(lambda self: self.root / "run.yaml", doc="The resolved run config it trained with.")
    data_file = property(lambda self: self.root / "data.json", doc="The data it trained on, and its normaliser.")
    open_loop_file = property(lambda self: self.root / "open_loop.json", doc="(policy) Open-loop action error.")

    def has_model(self) -> bool:
        return (self.model / "config.json").is_file()

    def record(self, config: RunConfig, data: dict) -> None:
        """Write what this training trains with beside it: the resolved config and its data."""
        self.root.mkdir(parents=True, exist_ok=True)
        write_text(self.config_file, config.to_yaml())
        write_json(self.data_file, data)

    def trained_config(self) -> RunConfig:
        """The run config this was trained with; a missing, unreadable or invalid run.yaml is a one-line
        ConfigError naming it (and the field)."""
        if not self.config_file.is_file():
            raise ConfigError(f"training run config '{self.config_file}' not found")
        return load_config(self.config_file)

    def trained_data(self) -> dict:
        """data.json: the dataset it trained on and its flow normaliser."""
        return read_json(self.data_file, missing=f"{self.data_file}: no record of the data {self.root.name} trained on")


def find_model(path: str | Path, task: str) -> Path:
    """The saved model (config.json + model.safetensors) at ``path``: a model folder, a training folder
    (``<path>/model``) or a run directory (``<path>/train/<task>/model``)."""
    path = Path(path)
    candidates = (path, TrainDir(path).model, RunDir(path).training(task).model)
    for candidate in candidates:
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    raise ConfigError(
        f"{path}: no trained {task} model (looked for config.json + model.safetensors in "
        f"{', '.join(str(c) for c in candidates)}); train it first ('cogrobot train {task}')"
    )


@dataclass
class VideoModels:
    """The trained parts of a run that plan videos (see :meth:`RunDir.load_video_models`)."""

    text_encoder: Any
    flow: Any  # the text-to-flow generator, or None
    video: Any  # the flow-to-video or sft generator, or None
    video_task: str | None
    normalizer: dict  # how the training data's flow videos were scaled: {mode, max_mag, gamma, wheel}
    config: RunConfig  # the run config the models trained with
    sampling: Any = None  # how planners sample them: the run's config.yaml section, else the trained one


class RunDir:
    """The paths of one run directory (see the module docstring) and loading its trained models."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    # ------------------------------------------------------------------ paths
    @property
    def config_file(self) -> Path:
        return self.root / "config.yaml"

    @property
    def meta_file(self) -> Path:
        return self.root / "run.json"

    @property
    def environment_file(self) -> Path:
        return self.root / "environment.json"

    @property
    def log_file(self) -> Path:
        return self.root / "log.jsonl"

    @property
    def lock_file(self) -> Path:
        return self.root / "run.lock"

    @property
    def metrics_file(self) -> Path:
        return self.root / "metrics.json"

    @property
    def metrics_table(self) -> Path:
        return self.root / "metrics.md"

    @property
    def report_file(self) -> Path:
        return self.root / "report.html"

    def stage_dir(self, stage: str) -> Path:
        return self.root / "stages" / stage

    def done_file(self, stage: str) -> Path:
        return self.stage_dir(stage) / "done.json"

    def training(self, task: str) -> TrainDir:
        return TrainDir(self.root / "train" / task)

    def training_logs(self) -> dict[str, Path]:
        """The loss log of every training in ``train/`` (through the links into a shared cache), by task:
        the generator tasks in pipeline order, then any other (the policy)."""
        folder = self.root / "train"
        found = sorted(p.name for p in folder.iterdir() if TrainDir(p).log_file.is_file()) if folder.is_dir() else []
        order = [t for t in TASKS if t in found] + [t for t in found if t not in TASKS]
        return {task: self.training(task).log_file for task in order}

    @property
    def autoencoder_weights(self) -> Path:
        """Where ``cogrobot train autoencoder`` leaves the trained autoencoder (read by ``load_autoencoder``)."""
        return self.training("autoencoder").model / "model.safetensors"

    @property
    def latent_cache(self) -> Path:
        """A run's latent caches: beside its autoencoder (shared with it when that is linked), else train/latents."""
        ae = self.training("autoencoder")
        return TrainDir(ae.root.resolve()).latents if ae.root.is_dir() else self.root / "train" / "latents"

    def eval_dir(self, label: str) -> Path:
        return self.root / "eval" / label

    # ------------------------------------------------------------------ a run being made
    def open(self, config: RunConfig, force: bool = False) -> None:
        """Create the directory or check that it holds this config; record config, version and environment."""
        self.check(config, force)
        self.root.mkdir(parents=True, exist_ok=True)
        write_text(self.config_file, config.to_yaml())
        write_json(self.meta_file, {"cogrobot": __version__, "config_digest": config.digest()})
        write_json(self.environment_file, environment())

    def check(self, config: RunConfig, force: bool = False) -> None:
        """Raise a one-line ConfigError when this directory holds a run of another config or version (unless
        ``force``); write nothing."""
        if self.meta_file.is_file() and not force:
            meta = json.loads(self.meta_file.read_text())
            if meta.get("cogrobot") != __version__:
                raise ConfigError(
                    f"{self.root}: made by cogrobot {meta.get('cogrobot')}, this is {__version__}; "
                    "use another --run-dir or --force to start it over"
                )
            if meta.get("config_digest") not in config.digests():
                raise ConfigError(
                    f"{self.root}: holds a run of a different config ({meta.get('config_digest')} vs "
                    f"{config.digest()}); use another --run-dir or --force to start it over"
                )

    def event(self, **record: Any) -> None:
        """Append one JSON line to the run's log.jsonl."""
        append_jsonl(self.log_file, {"time": round(time.time(), 3), **record})

    # ------------------------------------------------------------------ what a run trained
    def trained_data_dir(self, task: str) -> str:
        """The prepared dataset ``task`` trained on, which must still exist."""
        data_dir = self.training(task).trained_data()["data_dir"]
        if not Path(data_dir).is_dir():
            raise ConfigError(f"{self.root}: its training data {data_dir} is gone; give --data")
        return data_dir

    def load_model(self, task: str, registry, device: str = "cpu"):
        """``task``'s exported model in eval mode, or None when it is not trained."""
        from cogrobot import checkpoint

        if not self.training(task).has_model():
            return None
        return checkpoint.load(self.training(task).model, registry, map_location=device).to(device).eval()

    def load_video_models(
        self, registry, video_model: str = "auto", device: str = "cpu", assembler=None
    ) -> VideoModels:
        """The text encoder, text-to-flow and video generators of this run, and its flow normaliser.

        ``video_model``: ``flow-to-video``, ``sft`` or ``auto`` (flow-to-video when trained, else sft).
        ``assembler``: the running run's, whose text encoder is used when the models trained with the same
        one (so a run builds it once); otherwise it is built from the config the models trained with.
        """
        from cogrobot.assembler import Assembler

        if not (self.root / "train").is_dir():
            raise ConfigError(f"{self.root}: no trained models (no train/ folder); run 'cogrobot train ...' first")
        choices = {"auto": VIDEO_TASKS, **{t: (t,) for t in VIDEO_TASKS}}
        if video_model not in choices:
            raise ConfigError(f"unknown video model '{video_model}'; valid: {', '.join(choices)}")
        flow = self.load_model("text-to-flow", registry, device)
        video_task = next((t for t in choices[video_model] if self.training(t).has_model()), None)
        video = self.load_model(video_task, registry, device) if video_task else None
        if flow is None and video is None:
            raise ConfigError(f"{self.root}: neither a text-to-flow nor a video model is trained there")
        if video is not None and video.uses_flow and flow is None:
            raise ConfigError(
                f"{self.root}: the flow-to-video model needs the text-to-flow model, which is not trained"
            )
        source = "text-to-flow" if flow is not None else video_task
        config = self.training(source).trained_config()
        if flow is not None and video is not None:
            other = self.training(video_task).trained_config()
            if other.text_encoder != config.text_encoder:
                raise ConfigError(
                    f"{self.root}: text-to-flow and {video_task} were trained with different text encoders "
                    f"({config.text_encoder.type} vs {other.text_encoder.type}); retrain one of them"
                )
        same = assembler is not None and assembler.config.text_encoder == config.text_encoder
        encoder = (assembler if same else Assembler(config, registry)).text_encoder()
        normalizer = self.training(source).trained_data()["normalizer"]
        return VideoModels(encoder, flow, video, video_task, normalizer, config, self.sampling(config))

    def sampling(self, trained: RunConfig):
        """The ``sampling`` section its planners use: the run's own config.yaml (what ``cogrobot run`` was
        given last), else ``trained``'s (a run trained stage by stage)."""
        if self.config_file.is_file():
            return load_config(self.config_file).sampling
        return trained.sampling

    def load_policy(self, registry, device: str = "cpu"):
        """The trained policy of this run (or of the model folder this points at), in eval mode."""
        return load_policy(self.root, registry, device)


def load_policy(path: str | Path, registry, device: str = "cpu"):
    """The policy saved at ``path`` (a run directory, training folder or model folder), in eval mode."""
    from cogrobot import checkpoint
    from cogrobot.core import GoalPolicy

    folder = find_model(path, "policy")
    policy = checkpoint.load(folder, registry, map_location=device)
    if not isinstance(policy, GoalPolicy):
        raise DataError(f"{folder}: holds a {policy.kind} '{policy.name}', not a policy")
    return policy.to(device).eval()


def environment() -> dict[str, Any]:
    """What produced a run: versions, machine, git commit."""
    import importlib.metadata as md

    def version(dist: str) -> str | None:
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    env = {
        "cogrobot": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.machine(),
        "cpus": os.cpu_count(),
        "git_commit": commit,
        "argv": sys.argv,
        "packages": {
            d: version(d)
            for d in (
                "torch",
                "torchvision",
                "diffusers",
                "numpy",
                "opencv-python-headless",
                "robosuite",
                "mujoco",
                "pytorch-kinematics",
                "pydantic",
                "pluggy",
            )
        },
    }
    try:
        import torch

        env["torch_threads"] = torch.get_num_threads()
        env["runtime"] = runtime.describe()  # CPU model and flags (AVX-512, bf16, AMX), thread policy
        env["cuda"] = torch.cuda.is_available()
        if env["cuda"]:
            env["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    except ImportError:
        pass
    return env
