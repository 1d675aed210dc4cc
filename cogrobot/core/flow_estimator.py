"""FlowEstimator: dense optical flow between frame pairs, used for the ground-truth flow f_{0->i}.

A flow source may instead read what an episode file records about its scene (``from_geometry``: the
``exact`` plugin computes f_{0->i} from recorded depth, body poses and cameras); prepare asks every
source the same question, :meth:`FlowEstimator.clips_from_episode`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cogrobot.core.component import Component


@dataclass(frozen=True)
class EpisodeFrames:
    """Where a prepare worker's frames come from: the episode file, its camera, the episode step of each
    loaded frame (T,), and the square size the frames were resized to (flow must come at that size)."""

    path: str
    camera: str | None
    steps: np.ndarray
    size: int


class FlowEstimator(Component, ABC):
    """Estimate the flow that carries each pixel of ``src`` to ``dst``.

    Flow is in pixels, (u, v) = (x, y) displacement, so ``dst[y + v, x + u] ~ src[y, x]``.
    An estimator takes no deps: ``type(est)(est.config)`` builds an equal copy, which is how each
    prepare worker thread gets its own (an instance may hold state that is not thread-safe).
    """

    kind = "flow"
    _interface = True
    #: True when estimating runs almost entirely without the GIL (OpenCV's estimators): prepare then
    #: runs its workers as threads of one process; otherwise (many small torch ops) as processes.
    gil_free: bool = False
    #: True for a source that reads the scene geometry an episode file records instead of the pixels.
    from_geometry: ClassVar[bool] = False

    def __init__(self, config=None):
        self.config = self.parse_config(config)

    @abstractmethod
    def estimate(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 and (B, H, W, 3) uint8 -> (B, H, W, 2) float32 flow in pixels."""

    def from_first(self, frames: np.ndarray) -> np.ndarray:
        """(F, H, W, 3) uint8 clip -> (F-1, H, W, 2): flow from frame 0 to each frame 1..F-1."""
        src = np.broadcast_to(frames[:1], frames[1:].shape)
        return self.estimate(np.ascontiguousarray(src), frames[1:])

    def clips_from_first(self, frames: np.ndarray, clips: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """``from_first(frames[idx])`` for each (F,) index array ``idx`` in ``clips``, in order, one at a time.

        ``frames`` (T, H, W, 3) are an episode's frames and the clips share many of them: an estimator
        may do its per-frame work once per frame instead of once per clip (DIS converts each frame to
        grey once). The flows must be exactly those of :meth:`from_first`.
        """
        for idx in clips:
            yield self.from_first(frames[idx])

    def clips_from_episode(
        self, frames: np.ndarray, clips: Iterable[np.ndarray], episode: EpisodeFrames
    ) -> Iterator[np.ndarray]:
        """What prepare calls per episode: for each (F,) index array into ``frames`` (T, S, S, 3), the clip's
        (F-1, S, S, 2) flow f_{0->i}. An estimator works on the frames (:meth:`clips_from_first`); a
        ``from_geometry`` source reads ``episode``'s file at ``episode.steps[idx]`` instead."""
        return self.clips_from_first(frames, clips)
