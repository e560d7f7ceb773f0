"""Image quality gate: is the probe acoustically coupled at all?

Without gel or contact a B-mode frame is dark noise, and a segmenter trained on
rib shadows (dark regions) sees one giant "shadow" in it. The gate looks at the
near field, where a coupled probe always shows bright chest-wall tissue: the
95th percentile grey level of the top third of the image. Measured on this
project's data: coupled simulated frames 113-176 (all subjects, 1-6 N, +-17 mm,
3 mm lift-off with partial coupling included), the 36 real clips 69-255
(3 frames each), blank frames 10-12; the default threshold 40 sits between.
"""

from __future__ import annotations

import numpy as np

__all__ = ["COUPLING_THRESHOLD", "GARBAGE_FRACTION", "is_coupled", "lit_outside_fan", "near_field_level"]

#: A frame with more than this fraction of lit pixels (> 16 grey levels) outside its fan is garbage.
GARBAGE_FRACTION = 0.05

#: Near-field grey level below which a frame counts as uncoupled (blank).
COUPLING_THRESHOLD = 40.0


def near_field_level(image: np.ndarray) -> float:
    """95th percentile grey level of the top third of an ``(H, W)`` uint8 image."""
    image = np.asarray(image)
    if image.ndim != 2 or image.shape[0] < 3 or image.shape[1] < 1:
        raise ValueError(f"image must be (H, W) with H >= 3 and W >= 1, got shape {image.shape}")
    top = image[: image.shape[0] // 3]
    if top.dtype != np.uint8:
        return float(np.percentile(top, 95))
    # uint8: the two order statistics around the 95 % point from a histogram, interpolated as np.percentile's
    # default ("linear") does, to the bit (4x faster than its partition on a 256 x 256 frame)
    n = top.size
    below = np.cumsum(np.bincount(top.ravel(), minlength=256))  # below[g]: pixels <= g
    virtual = (n - 1) * 0.95
    k = int(virtual)
    gamma = virtual - k
    a = int(np.searchsorted(below, k, side="right"))  # the k-th smallest (from 0)
    b = int(np.searchsorted(below, min(k + 1, n - 1), side="right"))
    return float(a + (b - a) * gamma) if gamma < 0.5 else float(b - (b - a) * (1 - gamma))


def lit_outside_fan(image: np.ndarray, fan_mask: np.ndarray) -> float:
    """Fraction of the pixels outside the fan (``fan_mask: (H, W) bool``) brighter than 16 grey levels.

    A scan-converted frame is black outside its sector; a corrupted transfer (noise, a
    shifted or mixed-up buffer) is not. Simulated frames: 0; frames of uniform noise: 0.94.
    """
    image, fan_mask = np.asarray(image), np.asarray(fan_mask, dtype=bool)
    if image.shape != fan_mask.shape:
        raise ValueError(f"image {image.shape} and fan_mask {fan_mask.shape} must have the same shape")
    outside = image[~fan_mask]
    return float(np.mean(outside > 16)) if outside.size else 0.0


def is_coupled(image: np.ndarray, threshold: float = COUPLING_THRESHOLD) -> bool:
    """True if the near field is bright enough for the probe to be coupled to the skin."""
    return near_field_level(image) >= threshold
