"""Recorded clips read whole: their frame count and each pixel's brightest value over frames spread through them
(where a clip's fan is found: its geometry does not change, and over many frames no dark shadow or near field
happens to hide its border)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = ["brightest_frame", "frame_count", "spread_frames"]


def frame_count(clip: str | Path) -> int:
    """How many frames OpenCV decodes from ``clip`` (0: none, or not a video)."""
    cap = cv2.VideoCapture(str(clip))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def spread_frames(clip: str | Path, samples: int = 24) -> Iterator[np.ndarray]:
    """Grey ``(H, W)`` uint8 frames: ``samples`` of them spread evenly through ``clip`` (all, if it has fewer),
    in order; the frames between are only demuxed, not decoded. Raises ``ValueError`` naming the clip when it
    decodes no frame."""
    n = frame_count(clip)
    if n == 0:
        raise ValueError(f"clip {str(clip)!r}: no decodable frames")
    want = set(np.linspace(0, n - 1, min(samples, n)).astype(int).tolist())
    cap = cv2.VideoCapture(str(clip))
    try:
        for k in range(n):
            if k not in want:  # skipped frames are only demuxed, not decoded
                if not cap.grab():
                    break
                continue
            ok, f = cap.read()
            if not ok:
                break
            yield cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
    finally:
        cap.release()


def brightest_frame(clip: str | Path, samples: int = 24) -> np.ndarray:
    """Grey ``(H, W)`` uint8: the brightest value of each pixel over ``samples`` frames spread evenly through
    ``clip`` (:func:`spread_frames`). Raises ``ValueError`` naming the clip when it decodes no frame."""
    acc = None
    for g in spread_frames(clip, samples):
        acc = g if acc is None else np.maximum(acc, g)
    if acc is None:
        raise ValueError(f"clip {str(clip)!r}: no decodable frames")
    return acc
