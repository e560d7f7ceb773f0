"""Evaluation metrics of the paper (Sec. III-C), each a pure function.

Image similarity between a query image and the reference (ground-truth SIP)
image, over the pixels of both fans (``mask``):

* NCC: zero-mean normalised cross-correlation in [-1, 1].
* NSSD (Eq. 13): ``1 - SSD / max SSD``. The paper leaves "max SSD" open; here it
  is the largest SSD of the sequence being evaluated (a navigation trial), so
  NSSD is 0 at the least similar frame and 1 for an identical image.
  :func:`nssd` takes it as an argument; :func:`nssd_series` applies the rule.
* MI: mutual information [nats] of the joint grey-level histogram with
  ``bins`` bins per axis.

Pose error, pixel distance of paired anatomies and RMS force error complete the set;
the segmentation Dice is :func:`sipnav.lusnet.metrics.dice`, re-exported here.
"""

from __future__ import annotations

import numpy as np

from ..frames import pose_error
from ..lusnet.metrics import dice

__all__ = ["dice", "ncc", "ssd", "nssd", "nssd_series", "mutual_information", "pose_error_mm_deg", "pixel_distance", "rms_force_error"]


def _pair(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images must have the same shape, got {a.shape} and {b.shape}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != a.shape:
            raise ValueError(f"mask shape {mask.shape} does not match the images {a.shape}")
        return a[mask], b[mask]
    return a.ravel(), b.ravel()


def ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Zero-mean normalised cross-correlation of two images (0 if either is constant)."""
    x, y = _pair(a, b, mask)
    x = x - x.mean()
    y = y - y.mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / den) if den > 0 else 0.0


def ssd(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Sum of squared grey-level differences."""
    x, y = _pair(a, b, mask)
    return float(((x - y) ** 2).sum())


def nssd(a: np.ndarray, b: np.ndarray, max_ssd: float, mask: np.ndarray | None = None) -> float:
    """Eq. (13): ``1 - SSD(a, b) / max_ssd``."""
    if not max_ssd > 0:
        raise ValueError(f"max_ssd={max_ssd!r} must be > 0")
    return 1.0 - ssd(a, b, mask) / max_ssd


def nssd_series(images: list[np.ndarray], reference: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """NSSD of each image of a sequence to the reference, max SSD = the sequence's largest SSD."""
    values = np.array([ssd(im, reference, mask) for im in images])
    top = values.max() if values.size and values.max() > 0 else 1.0
    return 1.0 - values / top


def mutual_information(a: np.ndarray, b: np.ndarray, bins: int = 32, mask: np.ndarray | None = None) -> float:
    """Mutual information [nats] from the joint histogram (``bins`` per axis over 0..255)."""
    if not isinstance(bins, (int, np.integer)) or bins < 2:
        raise ValueError(f"bins={bins!r} must be an integer >= 2")
    x, y = _pair(a, b, mask)
    # Joint histogram over [0, 256) per axis (same bins as histogram2d), via one bincount.
    ix = np.clip((x * (bins / 256.0)).astype(np.int64), 0, bins - 1)
    iy = np.clip((y * (bins / 256.0)).astype(np.int64), 0, bins - 1)
    joint = np.bincount(ix * bins + iy, minlength=bins * bins).reshape(bins, bins).astype(np.float64)
    p = joint / joint.sum()
    px = p.sum(axis=1, keepdims=True)
    py = p.sum(axis=0, keepdims=True)
    nz = p > 0
    return float((p[nz] * np.log(p[nz] / (px @ py)[nz])).sum())


def pose_error_mm_deg(T_ref: np.ndarray, T: np.ndarray) -> dict[str, float]:
    """Translation [mm] and rotation [deg] error of ``T`` from ``T_ref`` in the base frame, per axis and norm."""
    dp, dr = pose_error(T_ref, T)
    dp_mm, dr_deg = dp * 1000.0, np.degrees(dr)
    out = {f"t{a}_mm": float(v) for a, v in zip("xyz", dp_mm)}
    out |= {f"r{a}_deg": float(v) for a, v in zip("xyz", dr_deg)}
    out["trans_mm"] = float(np.linalg.norm(dp_mm))
    out["rot_deg"] = float(np.linalg.norm(dr_deg))
    return out


def pixel_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Euclidean distance [px] between two ``(col, row)`` image points."""
    return float(np.hypot(*(np.asarray(p, float) - np.asarray(q, float))))


def rms_force_error(force_n: np.ndarray, target_n: float) -> float:
    """Root-mean-square of ``target - measured`` [N] over the samples ``force_n: (N,)``."""
    f = np.asarray(force_n, dtype=float)
    if f.size == 0:
        raise ValueError("rms_force_error: force_n is empty, expected at least one force sample")
    return float(np.sqrt(np.mean((target_n - f) ** 2)))
