"""The one Dice of sipnav: hard Dice of binary masks, computed by MONAI.

Used by training, evaluation, replay and the reports; :mod:`sipnav.eval.metrics`
re-exports it beside the paper's navigation metrics.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dice", "line_distance_mm"]


def dice(pred: np.ndarray, target: np.ndarray) -> np.ndarray | float:
    """Dice ``2 |P & T| / (|P| + |T|)`` of binary masks, over the last two axes.

    ``pred, target``: ``(H, W)`` (returns a float) or ``(..., H, W)`` (returns an
    array of the leading shape, e.g. ``(B, C)`` per sample and class). Both masks
    empty gives 1 (nothing to find, nothing found); an empty target with a
    non-empty prediction gives 0. MONAI's ``compute_dice`` with ``ignore_empty=False``.
    """
    import torch
    from monai.metrics import compute_dice

    p, t = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    if p.shape != t.shape or p.ndim < 2:
        raise ValueError(f"dice: pred {p.shape} and target {t.shape} must be masks of one shape (..., H, W)")
    lead = p.shape[:-2]
    flat = (1, int(np.prod(lead, dtype=int))) + p.shape[-2:]  # MONAI's (B, C, H, W)
    d = compute_dice(torch.from_numpy(p.reshape(flat)), torch.from_numpy(t.reshape(flat)), include_background=True,
                     ignore_empty=False)
    out = d.numpy().astype(float).reshape(lead)
    return float(out) if not lead else out


def line_distance_mm(pred: np.ndarray, target: np.ndarray, mm_per_px: float | tuple[float, float] = 1.0) -> float:
    """Mean symmetric distance [mm] between two pleural lines given as masks (the PL reported as a line).

    Both masks are thinned to their centre lines (scikit-image's ``skeletonize``) and MONAI's
    symmetric average surface distance is taken between them, with the pixel spacing
    ``mm_per_px`` (one number, or ``(row, column)`` mm). ``nan`` where either mask is empty
    (the line was missed or is absent: count those apart)."""
    import torch
    from monai.metrics import compute_average_surface_distance
    from skimage.morphology import skeletonize

    p, t = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    if p.shape != t.shape or p.ndim != 2:
        raise ValueError(f"line_distance_mm: pred {p.shape} and target {t.shape} must be (H, W) masks of one shape")
    spacing = (float(mm_per_px),) * 2 if np.ndim(mm_per_px) == 0 else tuple(float(v) for v in mm_per_px)
    if len(spacing) != 2 or not all(np.isfinite(spacing)) or min(spacing) <= 0:
        raise ValueError(f"line_distance_mm: mm_per_px={mm_per_px!r} must be > 0 (one number or (row, column))")
    if not p.any() or not t.any():
        return float("nan")
    import warnings

    sp, st = skeletonize(p), skeletonize(t)
    with warnings.catch_warnings():  # MONAI 1.5+ warns about its own internal argument
        warnings.simplefilter("ignore", FutureWarning)
        d = compute_average_surface_distance(torch.from_numpy(sp[None, None]), torch.from_numpy(st[None, None]),
                                             include_background=True, symmetric=True, spacing=spacing)
    return float(d.reshape(-1)[0])
