"""The LUS-Net loss (paper Eq. 2-4): weighted BCE plus per-class Dice with +1 smoothing (MONAI ``DiceLoss``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from monai.losses import DiceLoss

__all__ = ["lusnet_loss"]

#: Eq. (4): ``1 - (2 sum(y y_hat) + 1) / (sum(y^2) + sum(y_hat^2) + 1)`` per sample and class, averaged.
_DICE_LOSS = DiceLoss(include_background=True, sigmoid=True, squared_pred=True, smooth_nr=1.0, smooth_dr=1.0,
                      reduction="mean")


def lusnet_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.5) -> torch.Tensor:
    """Eq. (2): ``alpha * L_bce + (1 - alpha) * L_dice``.

    ``L_bce`` (Eq. 3) is the ordinary binary cross-entropy averaged over all
    pixels and classes (the paper's prose swaps "predicted" and "ground truth";
    the formula is standard BCE). ``L_dice`` (Eq. 4) is ``1 - Dice index``,
    averaged over samples and the foreground classes (PL, RS).
    ``logits, target: (B, C, H, W)``.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha={alpha!r} must lie in [0, 1]")
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} must have the same shape")
    bce = F.binary_cross_entropy_with_logits(logits, target)
    dice = _DICE_LOSS(logits, target)
    return alpha * bce + (1 - alpha) * dice
