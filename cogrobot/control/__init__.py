"""Deployment: planners that predict the future from the current frame (:mod:`.planner`), one prediction
from an image (:mod:`.predict`, ``cogrobot predict``) and closed-loop evaluation of a trained policy in
a simulator (:mod:`.closed_loop`, ``cogrobot eval``)."""
