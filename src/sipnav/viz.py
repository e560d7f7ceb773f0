"""Drawing primitives (OpenCV): masks outlined on B-mode images. The figures themselves are in :mod:`sipnav.eval.figures`."""

from __future__ import annotations

import numpy as np

__all__ = ["overlay_masks"]


def overlay_masks(image: np.ndarray, pl: np.ndarray, rs: np.ndarray, alpha: float = 0.25) -> np.ndarray:
    """BGR overlay ``(H, W, 3)`` uint8 of a grey image with PL (yellow) and RS (blue) masks."""
    import cv2

    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    colour = bgr.copy()
    colour[rs.astype(bool)] = (255, 80, 0)
    colour[pl.astype(bool)] = (0, 230, 255)
    out = cv2.addWeighted(bgr, 1 - alpha, colour, alpha, 0)
    for mask, c in ((pl, (0, 230, 255)), (rs, (255, 80, 0))):
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, c, 1)
    return out


