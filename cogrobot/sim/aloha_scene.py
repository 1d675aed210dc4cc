"""The ALOHA bimanual ViperX scene that gym-aloha ships: its task files and the arms' grip point.

Shared by the ``aloha`` simulator and the ``aloha`` embodiment (whose kinematic chains are read from
the same MJCF), so neither plugin imports the other.
"""

from __future__ import annotations

from pathlib import Path

from cogrobot.core.errors import require

#: task -> (gym-aloha scene file, instruction)
TASKS = {
    "transfer-cube": (
        "bimanual_viperx_transfer_cube.xml",
        "pick up the red cube with the right arm and hand it over to the left arm",
    ),
    "insertion": ("bimanual_viperx_insertion.xml", "pick up the peg and the socket and insert the peg into the socket"),
}
EE_OFFSET = 0.13  # grip point on the gripper link's x axis, between the finger pads (m)


def model_path(task: str) -> Path:
    """The scene file of ``task`` in the installed gym-aloha assets."""
    gym_aloha = require("gym_aloha", "simulator 'aloha'", "sim")
    return Path(gym_aloha.__file__).parent / "assets" / TASKS[task][0]
