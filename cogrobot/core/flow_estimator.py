"""FlowEstimator: dense optical flow between frame pairs, used for the ground-truth flow f_{0->i}."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator

import numpy as np

from cogrobot.core.component import Component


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
