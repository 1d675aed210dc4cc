"""Goal-image augmentation for policy training: make real future frames look more like predicted ones.

A predicted goal is blurred, a little off in colour and place, and noisy; :func:`augment_goal` applies
each of these at random to a training goal, scaled by one ``strength`` in [0, 1] (the policy field
``goal_augment``). At strength 1, for a frame of side S:

=========  ==========================================================================
shift      an integer translation of up to round(0.08 * S) px in x and y (edges repeated)
blur       Gaussian, sigma ~ U(0, 1.5) px
colour     brightness, contrast and saturation factors each ~ U(0.8, 1.2)
noise      Gaussian pixel noise, std ~ U(0, 0.05) (in [0, 1] units)
=========  ==========================================================================

Every amount scales linearly with ``strength`` and every draw comes from the given numpy
``Generator``, so a sample's augmentation is a function of the dataset's (seed, epoch, index) alone.
Strength 0 returns the frame unchanged.
"""

from __future__ import annotations

import numpy as np

MAX_SHIFT = 0.08  # of the frame's side
MAX_BLUR_SIGMA = 1.5  # px
MAX_COLOUR = 0.2  # factor range 1 +- this
MAX_NOISE = 0.05  # std in [0, 1] units
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def augment_goal(frame: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) uint8 -> (S, S, 3) float32 in [0, 1], shifted, blurred, recoloured and noised at ``strength``."""
    img = frame.astype(np.float32) / 255.0
    if strength <= 0:
        return img
    import cv2

    h, w, _ = img.shape
    shift = int(round(MAX_SHIFT * strength * min(h, w)))
    dy, dx = (int(v) for v in rng.integers(-shift, shift + 1, 2)) if shift else (0, 0)
    sigma = float(rng.uniform(0, MAX_BLUR_SIGMA * strength))
    bright, contrast, sat = (1 + rng.uniform(-MAX_COLOUR, MAX_COLOUR, 3) * strength).tolist()
    noise_std = float(rng.uniform(0, MAX_NOISE * strength))
    noise = rng.standard_normal(img.shape, dtype=np.float32) * noise_std  # drawn always: a fixed number of draws
    if dy or dx:
        pad = np.pad(img, ((abs(dy), abs(dy)), (abs(dx), abs(dx)), (0, 0)), mode="edge")
        img = pad[abs(dy) - dy : abs(dy) - dy + h, abs(dx) - dx : abs(dx) - dx + w]
    if sigma > 0.05:
        img = cv2.GaussianBlur(np.ascontiguousarray(img), (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REPLICATE)
    img = img * bright
    img = (img - img.mean()) * contrast + img.mean()
    grey = (img @ _LUMA)[..., None]
    img = (img - grey) * sat + grey
    return np.clip(img + noise, 0.0, 1.0).astype(np.float32)
