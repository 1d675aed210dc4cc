"""The run config, owned in one place: its schema (:mod:`.run` and one module per group of sections),
the embedded YAML configs (``default.yaml``, the demo; ``bare.yaml``, nothing set), and how files
and ``--set`` flags become a config (:mod:`.files`).

Pydantic and YAML only: every layer above imports its section from here, nothing here imports them.
"""

from cogrobot.config.data import DataConfig, EpisodesConfig
from cogrobot.config.evaluation import ClosedLoopConfig, EvalConfig, SamplingConfig
from cogrobot.config.files import apply_sets, parse_set, read_yaml
from cogrobot.config.run import (
    BARE_CONFIG,
    DEFAULT_CONFIG,
    SLOTS,
    ComponentSpec,
    RunConfig,
    apply_overrides,
    load_config,
    resolve,
    with_sets,
)
from cogrobot.config.train import TASKS, TrainConfig

__all__ = [
    "BARE_CONFIG",
    "DEFAULT_CONFIG",
    "SLOTS",
    "TASKS",
    "ClosedLoopConfig",
    "ComponentSpec",
    "DataConfig",
    "EpisodesConfig",
    "EvalConfig",
    "RunConfig",
    "SamplingConfig",
    "TrainConfig",
    "apply_overrides",
    "apply_sets",
    "load_config",
    "parse_set",
    "read_yaml",
    "resolve",
    "with_sets",
]
