"""The one Dice of sipnav: hard Dice of binary masks, computed by MONAI.

Used by training, evaluation, replay and the reports; :mod:`sipnav.eval.metrics`
re-exports it beside the paper's navigation metrics.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dice"]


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
