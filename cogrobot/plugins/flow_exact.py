"""Flow source ``exact``: f_{0->i} computed from the scene geometry a simulated episode records.

Episodes written by ``cogrobot sim demos --geometry`` hold per step the camera's depth, the body each
pixel shows, every body's pose and the camera (see :mod:`cogrobot.data.geometry`). From them
:mod:`cogrobot.data.exact_flow` moves every pixel of frame 0 with its body and projects it into frame
i: the true motion, not an estimate. Occluded and out-of-view pixels keep the motion of their surface
point (where it went, seen or not); the flow is resized to the prepared size like the frames.

    cogrobot data prepare data/demos/two-arm-lift --out data/prepared-exact --flow exact
"""

from __future__ import annotations

from pydantic import Field

from cogrobot.core import ComponentConfig, DataError, FlowEstimator
from cogrobot.hookspecs import hookimpl


class ExactFlow(FlowEstimator):
    """True optical flow from recorded depth, per-pixel body ids, body poses and cameras (simulators only)."""

    name = "exact"
    from_geometry = True
    gil_free = True  # numpy and h5py reads: the heavy work runs without the GIL

    class Config(ComponentConfig):
        tol_abs: float = Field(0.003, ge=0, description="Occlusion test: absolute depth tolerance, metres.")
        tol_rel: float = Field(0.005, ge=0, description="Occlusion test: depth tolerance as a fraction of depth.")

    def estimate(self, src, dst):
        raise DataError(
            "flow 'exact' computes flow from an episode's recorded geometry (cogrobot sim demos --geometry); "
            "it does not estimate it from two images"
        )

    def clips_from_episode(self, frames, clips, episode):
        from cogrobot.data.exact_flow import clips_exact_flow

        steps = [episode.steps[idx] for idx in clips]
        tol = {"tol_abs": self.config.tol_abs, "tol_rel": self.config.tol_rel}
        for flow, _valid in clips_exact_flow(episode.path, episode.camera, steps, episode.size, **tol):
            yield flow


@hookimpl
def register_flow_estimators(register):
    register(ExactFlow)
