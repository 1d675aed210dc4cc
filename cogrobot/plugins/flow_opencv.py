"""OpenCV flow estimators: ``dis`` (Dense Inverse Search, the default) and ``farneback``.

Both take (B, H, W, 3) uint8 RGB pairs, work on grayscale and return (B, H, W, 2) float32 flow in
pixels. OpenCV runs one pair at a time; ``threads`` caps OpenCV's own threads (1 when prepare
already runs one worker per core).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from cogrobot.core import ComponentConfig, FlowEstimator
from cogrobot.hookspecs import hookimpl


def _gray(frames: np.ndarray):
    import cv2

    return [cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in frames]


def _check(src: np.ndarray, dst: np.ndarray) -> None:
    if src.shape != dst.shape or src.ndim != 4 or src.shape[-1] != 3 or src.dtype != np.uint8:
        raise ValueError(
            f"flow needs two (B, H, W, 3) uint8 arrays of one shape, got {src.shape} {src.dtype} "
            f"and {dst.shape} {dst.dtype}"
        )


class DISFlow(FlowEstimator):
    """OpenCV DIS optical flow (Kroeger et al. 2016): fast, no weights, the default ground truth."""

    name = "dis"
    gil_free = True

    class Config(ComponentConfig):
        preset: Literal["ultrafast", "fast", "medium"] = Field("medium", description="DIS speed/quality preset.")
        threads: int = Field(1, ge=0, description="OpenCV threads (0 = OpenCV's default).")

    def __init__(self, config=None):
        super().__init__(config)
        import cv2

        cv2.setNumThreads(self.config.threads)
        self._preset = {
            "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
            "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
        }[self.config.preset]
        self._by_size: dict = {}

    def _dis(self, shape: tuple[int, int]):
        """One OpenCV DIS object per image size: an object first used at one size keeps state from it and
        gives other (and up to 10x slower) flow at another size."""
        if shape not in self._by_size:
            import cv2

            self._by_size[shape] = cv2.DISOpticalFlow_create(self._preset)
        return self._by_size[shape]

    def estimate(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        _check(src, dst)
        out = np.empty((*src.shape[:3], 2), dtype=np.float32)
        dis = self._dis(src.shape[1:3])
        for i, (a, b) in enumerate(zip(_gray(src), _gray(dst))):
            out[i] = dis.calc(a, b, None)
        return out

    def clips_from_first(self, frames: np.ndarray, clips):
        """The flows of :meth:`from_first` for clips of one episode, each frame converted to grey once."""
        _check(frames, frames)
        gray, dis = _gray(frames), self._dis(frames.shape[1:3])
        for idx in clips:
            idx = [int(i) for i in idx]
            out = np.empty((len(idx) - 1, *frames.shape[1:3], 2), dtype=np.float32)
            src = gray[idx[0]]
            for k, j in enumerate(idx[1:]):
                out[k] = dis.calc(src, gray[j], None)
            yield out


class FarnebackFlow(FlowEstimator):
    """OpenCV Farneback polynomial-expansion flow: slower than DIS, smooth."""

    name = "farneback"
    gil_free = True

    class Config(ComponentConfig):
        pyr_scale: float = Field(0.5, gt=0, lt=1, description="Image scale between pyramid levels.")
        levels: int = Field(3, ge=1, description="Pyramid levels.")
        winsize: int = Field(15, ge=3, description="Averaging window size in pixels.")
        iterations: int = Field(3, ge=1, description="Iterations per pyramid level.")
        poly_n: int = Field(5, ge=3, description="Pixel neighbourhood of the polynomial expansion (5 or 7).")
        poly_sigma: float = Field(1.2, gt=0, description="Gaussian sigma of the polynomial expansion.")
        threads: int = Field(1, ge=0, description="OpenCV threads (0 = OpenCV's default).")

    def __init__(self, config=None):
        super().__init__(config)
        import cv2

        cv2.setNumThreads(self.config.threads)

    def estimate(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        import cv2

        _check(src, dst)
        c = self.config
        out = np.empty((*src.shape[:3], 2), dtype=np.float32)
        for i, (a, b) in enumerate(zip(_gray(src), _gray(dst))):
            out[i] = cv2.calcOpticalFlowFarneback(
                a, b, None, c.pyr_scale, c.levels, c.winsize, c.iterations, c.poly_n, c.poly_sigma, 0
            )
        return out


@hookimpl
def register_flow_estimators(register):
    register(DISFlow)
    register(FarnebackFlow)
