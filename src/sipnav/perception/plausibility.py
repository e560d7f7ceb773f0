"""Anatomical plausibility of segmented rib shadows: a shadow begins at a rib, and a rib lies at the pleura.

A rib's acoustic shadow starts at the rib's superficial surface and runs down; the rib itself lies at the
pleural line's depth or above it (the pleura lines the inside of the chest wall, the ribs are in it). A dark
region that begins well below the pleural line is something else: the far field beneath A-lines, a dark
patch between B-lines, attenuation. So is a speck a few square millimetres large: a rib is 10-20 mm wide and
its shadow reaches the bottom of the scan, hundreds of square millimetres in any view.

:func:`filter_rib_shadows` removes the shadow components (8-connected) of a frame on a probe-frame grid in
millimetres that break either rule; a piece broken off the bottom of a rib's shadow (it begins near the bottom
of one that passes, under the columns that one fills there) stays. Measured on the real validation frames with the shipped network (``data/lus_real_labels``, 44 frames of
5 people, before the rule was chosen): the predicted shadows of 50 mm^2 or more that lie mostly inside a
labelled one began at most 3.2 mm below the pleural line beside them (but for one such broken-off piece); the
false ones of the views without ribs began 8-80 mm below it or were smaller than 45 mm^2. The defaults (5 mm,
50 mm^2) sit between. Where the frame has no pleural line at all, only the area rule applies (no depth to
compare with).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..sim.probe import ImageGeometry

__all__ = ["ShadowRule", "filter_rib_shadows"]


@dataclass(frozen=True)
class ShadowRule:
    """When a segmented rib-shadow component counts as a rib's shadow.

    Attributes
    ----------
    max_start_below_pl_mm: its top may lie at most this far below the pleural line's depth: the median depth of
        the PL pixels within ``window_mm`` to either side of the component or of all PL pixels, whichever is
        deeper (a shallow false piece of line beside a true shadow cannot condemn it).
    min_area_mm2: its area must be at least this.
    window_mm: how far to either side of the component the pleural line's depth is read.
    beneath_mm: a component that fails the depth test still counts as part of a passing shadow (broken off its
        bottom) when it begins at most this far above that shadow's bottom and shares half the columns that the
        shadow fills in its lowest ``beneath_mm`` (half of the narrower of the two).
    """

    max_start_below_pl_mm: float = 5.0
    min_area_mm2: float = 50.0
    window_mm: float = 15.0
    beneath_mm: float = 10.0

    def __post_init__(self) -> None:
        for name in ("max_start_below_pl_mm", "min_area_mm2", "window_mm", "beneath_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"ShadowRule: {name}={v!r}, expected a finite number >= 0")


def _beneath(i: int, j: int, lab: np.ndarray, stats: np.ndarray, band: int, bottoms: dict) -> bool:
    """Component ``i`` continues component ``j`` downwards: it begins no higher than ``band`` rows above ``j``'s
    bottom, and half the narrower of ``i``'s columns and the columns ``j`` fills in its lowest ``band`` rows are
    shared (a slanted shadow's wide box does not claim a patch beside its lower part)."""
    top_i = stats[i, cv2.CC_STAT_TOP]
    bottom_j = stats[j, cv2.CC_STAT_TOP] + stats[j, cv2.CC_STAT_HEIGHT]  # one past its last row
    if top_i < bottom_j - band:
        return False
    if j not in bottoms:
        c0 = stats[j, cv2.CC_STAT_LEFT]
        rows = slice(max(bottom_j - band, stats[j, cv2.CC_STAT_TOP]), bottom_j)
        bottoms[j] = c0 + np.flatnonzero((lab[rows, c0:c0 + stats[j, cv2.CC_STAT_WIDTH]] == j).any(axis=0))
    cols_j = bottoms[j]
    left_i, width_i = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_WIDTH]
    shared = np.count_nonzero((cols_j >= left_i) & (cols_j < left_i + width_i))
    return shared >= 0.5 * min(width_i, cols_j.size)


def filter_rib_shadows(pl: np.ndarray, rs: np.ndarray, geometry: ImageGeometry,
                       rule: ShadowRule = ShadowRule()) -> np.ndarray:
    """``rs`` (``(H, W)`` bool, on ``geometry``'s grid) without the components that cannot be a rib's shadow
    under ``rule``: those smaller than ``rule.min_area_mm2`` and, where ``pl`` (the pleural line's mask on the
    same grid) is not empty, those whose top lies more than ``rule.max_start_below_pl_mm`` below the pleural
    line's depth beside them, unless they continue a shadow that passes downwards (a piece broken off its bottom:
    ``rule.beneath_mm``). Returns a new bool mask; ``rs`` is not changed."""
    pl, rs = np.asarray(pl), np.asarray(rs)
    shape = (geometry.height, geometry.width)
    if pl.shape != shape or rs.shape != shape:
        raise ValueError(f"filter_rib_shadows: pl {pl.shape} and rs {rs.shape} must both be the grid's {shape}")
    rs8 = np.ascontiguousarray(rs, dtype=bool).view(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(rs8, connectivity=8)
    px_mm2 = geometry.dx_mm * geometry.dz_mm
    keep = stats[:, cv2.CC_STAT_AREA] * px_mm2 >= rule.min_area_mm2
    keep[0] = False
    pl_at = np.flatnonzero(np.ascontiguousarray(pl, dtype=bool))  # (np.nonzero of a 2-D mask is 20x slower)
    if pl_at.size and keep.any():
        pl_rows, pl_cols = np.divmod(pl_at, shape[1])
        left = stats[:, cv2.CC_STAT_LEFT]
        right = left + stats[:, cv2.CC_STAT_WIDTH] - 1
        win = rule.window_mm / geometry.dx_mm
        overall = np.median(pl_rows)
        deep = np.zeros_like(keep)
        for i in np.flatnonzero(keep):
            near = (pl_cols >= left[i] - win) & (pl_cols <= right[i] + win)
            pl_row = max(np.median(pl_rows[near]), overall) if near.any() else overall
            deep[i] = (stats[i, cv2.CC_STAT_TOP] - pl_row) * geometry.dz_mm > rule.max_start_below_pl_mm
        ribs = np.flatnonzero(keep & ~deep)
        band = max(int(round(rule.beneath_mm / geometry.dz_mm)), 1)
        bottoms: dict[int, np.ndarray] = {}
        for i in np.flatnonzero(deep):  # a piece broken off the bottom of a rib's shadow still belongs to it
            keep[i] = any(_beneath(i, j, lab, stats, band, bottoms) for j in ribs)
    if keep[1:].all():
        return rs.astype(bool, copy=True)
    if n <= 256:  # a table lookup on 8-bit labels (4x faster than indexing with the int32 ones)
        return cv2.LUT(lab.astype(np.uint8), np.resize(keep.astype(np.uint8), 256)).view(bool)
    return keep[lab]
