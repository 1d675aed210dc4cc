"""Simulation support shared by the simulator plugins: MuJoCo IK, waypoint experts, demo runs, scene facts.

The plugins themselves live in ``cogrobot/plugins/sim_robosuite.py``, ``sim_aloha.py`` and
``sim_realman.py``; this package holds what they share, and imports nothing heavy at import time.
"""
