"""The built-in goal policies: ``goal-diffusion`` (the paper's controller), ``diffusion-policy`` and ``dp3``
(its image and point-cloud baselines), ``rdt-small`` (the multi-view RDT-style baseline, :mod:`cogrobot.policy.rdt`)
``act`` (ALOHA's baseline, Action Chunking with Transformers) and ``goal-act`` (ACT with a goal image).

They live in :mod:`cogrobot.policy.model`, :mod:`cogrobot.policy.dp3`, :mod:`cogrobot.policy.rdt` and
:mod:`cogrobot.policy.act`; those modules import only torch at the top (torchvision and diffusers load when a
policy is built), so registering them keeps every CLI call fast.
"""

from __future__ import annotations

from cogrobot.hookspecs import hookimpl
from cogrobot.policy.act import ACTPolicy, GoalACTPolicy
from cogrobot.policy.dp3 import DP3Policy
from cogrobot.policy.model import DiffusionPolicy, GoalDiffusionPolicy
from cogrobot.policy.rdt import RDTPolicy


@hookimpl
def register_goal_policies(register):
    register(GoalDiffusionPolicy)
    register(DiffusionPolicy)
    register(DP3Policy)
    register(RDTPolicy)
    register(ACTPolicy)
    register(GoalACTPolicy)
