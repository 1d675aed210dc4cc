"""The interfaces every plugin implements, and the value types they exchange: the bottom layer.

One abstract base per file with shapes in its docstrings; nothing here imports the rest of cogrobot.
"""

from cogrobot.core.component import Component, ComponentConfig
from cogrobot.core.embodiment import Embodiment
from cogrobot.core.errors import CogrobotError, ConfigError, DataError, PluginError
from cogrobot.core.flow_conditioner import FlowConditioner
from cogrobot.core.flow_estimator import EpisodeFrames, FlowEstimator
from cogrobot.core.goal_policy import GoalPolicy, PolicyBatch
from cogrobot.core.simulator import Expert, Observation, Simulator
from cogrobot.core.text_encoder import TextEncoder
from cogrobot.core.types import ActionLayout, Clip, Episode
from cogrobot.core.video_generator import LatentVideoGenerator, VideoBatch, VideoGenerator

#: kind name -> interface, in pipeline order.
INTERFACES = {
    cls.kind: cls
    for cls in (FlowEstimator, TextEncoder, FlowConditioner, VideoGenerator, GoalPolicy, Embodiment, Simulator)
}

__all__ = [
    "INTERFACES",
    "ActionLayout",
    "Clip",
    "CogrobotError",
    "Component",
    "ComponentConfig",
    "ConfigError",
    "DataError",
    "Embodiment",
    "Episode",
    "EpisodeFrames",
    "Expert",
    "FlowConditioner",
    "FlowEstimator",
    "GoalPolicy",
    "LatentVideoGenerator",
    "Observation",
    "PluginError",
    "PolicyBatch",
    "Simulator",
    "TextEncoder",
    "VideoBatch",
    "VideoGenerator",
]
