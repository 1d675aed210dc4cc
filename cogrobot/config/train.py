"""The ``train:`` section of a run config: optimiser, schedule, logging and checkpoint settings.

Import-light (pydantic only): :mod:`cogrobot.config` imports it for ``RunConfig.train``.

One set of fields applies to every training task; ``per_task`` overrides any of them for one task
(``autoencoder``, ``text-to-flow``, ``flow-to-video``, ``sft``, later ``policy``), e.g.
``--set train.per_task.autoencoder.steps=500``. :meth:`TrainConfig.for_task` merges them.

Defaults are for the small models that train on a CPU from scratch (see docs/training.md): the
paper fine-tunes CogVideoX-2B with lr 2e-5 and 100 warm-up steps; a small DiT trained from random
weights wants a larger rate (1e-4) and keeps the paper's 100 warm-up steps.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

#: Names of the training tasks the CLI knows; ``per_task`` may also name tasks added later (policy).
TASKS = ("autoencoder", "text-to-flow", "flow-to-video", "sft")


def _default_per_task() -> dict[str, dict[str, Any]]:
    # The autoencoder is a small conv net with a reconstruction loss: it takes a larger rate and no EMA.
    return {"autoencoder": {"lr": 5e-4, "ema_decay": 0.0}}


class TrainConfig(BaseModel):
    """Trainer settings shared by every task (the generators now, the goal-conditioned policy later)."""

    model_config = ConfigDict(extra="forbid")
    steps: int = Field(2000, ge=0, description="Optimiser steps to train for (in total, counting resumed ones).")
    batch_size: int = Field(8, ge=1, description="Global batch size, split evenly across torchrun ranks.")
    lr: float = Field(1e-4, gt=0, description="Peak AdamW learning rate (the paper fine-tunes CogVideoX with 2e-5).")
    warmup_steps: int = Field(100, ge=0, description="Linear learning-rate warm-up from 0 to lr (the paper: 100).")
    weight_decay: float = Field(0.01, ge=0, description="AdamW decoupled weight decay.")
    betas: tuple[float, float] = Field((0.9, 0.999), description="AdamW (beta1, beta2).")
    grad_clip: float = Field(1.0, ge=0, description="Clip the global gradient norm to this; 0 turns clipping off.")
    ema_decay: float = Field(
        0.999,
        ge=0,
        lt=1,
        description=(
            "Decay of an exponential moving average of the weights, warmed up as min(decay, (1+s)/(10+s)); "
            "0 turns EMA off. Saved models and predictions use the EMA weights when it is on."
        ),
    )
    precision: Literal["auto", "bf16", "fp32"] = Field(
        "auto",
        description=(
            "auto: bf16 autocast on GPU; on a CPU the DiT's core runs under bf16 autocast only where the CPU has "
            "native bf16 (AVX512-BF16, AMX; COGROBOT_PRECISION), the rest fp32; bf16 forces autocast (CUDA only); "
            "fp32 turns both off."
        ),
    )
    log_every: int = Field(10, ge=1, description="Write a JSONL/TensorBoard record every N steps.")
    checkpoint_every: int = Field(500, ge=1, description="Write a resumable checkpoint every N steps (and at the end).")
    keep_last: int = Field(3, ge=1, description="Keep only the newest K checkpoints.")
    num_workers: int = Field(0, ge=0, description="DataLoader worker processes per rank.")
    cache_latents: bool = Field(
        True,
        description=(
            "Generators with a frozen autoencoder: encode the training split once (cached next to the "
            "autoencoder, shared by text-to-flow, flow-to-video and sft) instead of every batch."
        ),
    )
    init_from: str | None = Field(
        None,
        description=(
            "Checkpoint or model directory whose weights start this training (the paper's two-stage fine-tuning): "
            "tensors of the same name and shape load; a convolution that gained input channels keeps its old "
            "kernel on the leading ones, the new ones start at zero."
        ),
    )
    eval_every: int = Field(
        0,
        ge=0,
        description=(
            "Score the model (its EMA weights when EMA is on) on held-out data every N steps and at the end "
            "(0: never). The scores go to val.jsonl; the best-scoring weights become the model."
        ),
    )
    export: Literal["best", "last"] = Field(
        "best",
        description=(
            "With eval_every: which weights become the model, 'best' (the best held-out score) or 'last' (the "
            "final step's; the scores are still logged and patience still stops). A held-out open-loop action "
            "error need not track closed-loop success: ACT on transfer-cube succeeded 2/20 with its best-scoring "
            "weights (step 1500) and 15/20 with its last (step 4500), docs/results.md session 10."
        ),
    )
    eval_clips: int = Field(16, ge=1, description="Validation clips (evenly spaced) scored at each evaluation.")
    patience: int = Field(
        0,
        ge=0,
        description=(
            "With eval_every: stop once the held-out metric has not improved for this many evaluations in a row "
            "(0: train all steps). Training to convergence: set steps high and let this stop it."
        ),
    )
    find_unused_parameters: bool = Field(False, description="Pass to DDP when some parameters get no gradient.")
    progress: bool = Field(True, description="Show a tqdm progress bar on rank 0.")
    per_task: dict[str, dict[str, Any]] = Field(
        default_factory=_default_per_task,
        description=(
            "Task name -> fields above that differ for that task, e.g. {autoencoder: {steps: 500}}; "
            "merged over the built-in autoencoder defaults (lr 5e-4, no EMA)."
        ),
    )

    @field_validator("per_task")
    @classmethod
    def _check_overrides(cls, value: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for task, fields in value.items():
            if not isinstance(fields, dict):
                raise ValueError(f"per_task.{task} must be a mapping of train fields")
            bad = sorted(set(fields) - set(cls.model_fields) | ({"per_task"} & set(fields)))
            if bad:
                valid = ", ".join(sorted(f for f in cls.model_fields if f != "per_task"))
                raise ValueError(f"per_task.{task} has no field '{bad[0]}'; valid fields: {valid}")
        # Overriding one task must not drop the built-in defaults of another (or of the same task's other fields).
        merged = {task: dict(fields) for task, fields in _default_per_task().items()}
        for task, fields in value.items():
            merged[task] = {**merged.get(task, {}), **fields}
        return merged

    def for_task(self, task: str) -> TrainConfig:
        """These settings with ``per_task[task]`` applied (and ``per_task`` emptied)."""
        data = self.model_dump()
        data.update(self.per_task.get(task, {}))
        data["per_task"] = {}
        try:
            return TrainConfig.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            from cogrobot.core.errors import ConfigError

            raise ConfigError(f"train.per_task.{task}.{loc}: {err['msg']}") from None
