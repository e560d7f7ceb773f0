"""Anatomical plausibility of segmented rib shadows: a shadow begins at a rib, and a rib lies at the pleura.

A rib's acoustic shadow starts at the rib's superficial surface and runs down; the rib itself lies at the
pleural line's depth or above it (the pleura lines the inside of the chest wall, the ribs are in it). A dark
region that begins well below the pleural line is something else: the far field beneath A-lines, a dark
patch between B-lines, attenuation. So is a speck a few square millimetres large: a rib is 10-20 mm wide and
its shadow reaches the bottom of the scan, hundreds of square millimetres in any view.

:func:`filter_rib_shadows` removes the shadow components (8-connected) of a frame on a probe-frame grid in
millimetres that break these rules; a piece broken off the bottom of a rib's shadow (it begins near the bottom
of one that passes, on the beams that one fills there) stays. Measured on the real validation frames with the shipped network (``data/lus_real_labels``, 44 frames of
5 people, before the rule was chosen): the predicted shadows of 50 mm^2 or more that lie mostly inside a
labelled one began at most 3.2 mm below the pleural line beside them (but for one such broken-off piece); the
false ones of the views without ribs began 8-80 mm below it or were smaller than 45 mm^2. The defaults (5 mm,
50 mm^2) sit between. Where the frame has no pleural line at all, only the area rule applies (no depth to
compare with).

A third rule: a rib hides the pleura beneath it, so the pleural line is not seen right above a rib's
shadow; in a view where no shadow passes without it (no rib in view), a component with the line within
10 mm above its top on more than 80 % of its beam angles is the dark lung beneath the pleura (between
A-lines, beside B-lines), not a rib's shadow. Where a rib is in view the rule leaves such a component
alone: the line over a dark column may then be another rib's bright surface taken for the pleura (on an
unlabelled Neuruppin clip, 10 of 28 frames lost what looks like a rib's shadow so before this condition).
Measured on the 56 real validation frames of 8 people with the shipped network, before the test frames
were scored with it: the shadows that lie mostly inside a labelled one had the line over at most 62 % of
their beams; the five false ones of the views without ribs that passed the other rules, 100 % (the pieces
beneath them go with them): RS 0.803 -> 0.893, no frame with ribs changed. On the simulator's frames at
the network's grid (300 of the five humans, 100 of the phantom) it changes nothing. Where the network
paints the line on across every rib of a view, it drops their shadows: the rule trusts the line.
"""

from __future__ import annotations

import functools
import math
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
        bottom) when it begins at most this far above that shadow's bottom (along the beam) and shares half the
        beam angles that the shadow fills in its lowest ``beneath_mm`` (half of the narrower of the two ranges;
        columns on a linear grid).
    max_under_pl: a rib hides the pleura beneath it, so the pleural line is not seen just above its shadow; a
        component with the pleural line within ``under_pl_mm`` above its top (along the beam) on more than this
        fraction of its beam angles is a dark region beneath the pleura, not a rib's shadow, in a view where no
        other shadow passes every test (with a rib in view, the line over it may be a rib's surface). The angles
        are 16 equal bins across the component; a bin counts as covered when any line pixel lies in it within
        the band above the component's top there (a bin the line crosses only in part counts whole). 1: off.
    under_pl_mm: how far above a component's top (along the beam) the pleural line counts as lying over it.
    """

    max_start_below_pl_mm: float = 5.0
    min_area_mm2: float = 50.0
    window_mm: float = 15.0
    beneath_mm: float = 10.0
    max_under_pl: float = 0.8
    under_pl_mm: float = 10.0

    def __post_init__(self) -> None:
        for name in ("max_start_below_pl_mm", "min_area_mm2", "window_mm", "beneath_mm", "max_under_pl",
                     "under_pl_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"ShadowRule: {name}={v!r}, expected a finite number >= 0")
        if self.max_under_pl > 1:
            raise ValueError(f"ShadowRule: max_under_pl={self.max_under_pl!r}, expected a fraction in [0, 1]")
        if self.max_under_pl < 1 and self.under_pl_mm == 0:
            raise ValueError("ShadowRule: under_pl_mm=0 would never find the line above a shadow; expected a length > 0 "
                             "(or max_under_pl=1 to turn the line-over-it test off)")


@functools.lru_cache(maxsize=16)
def _beam_coordinates(geometry: ImageGeometry, apex_mm: float | None) -> tuple[np.ndarray, np.ndarray]:
    """``(u, v)`` of every grid pixel, flattened: across and along the beam. A convex fan (``apex_mm``: the z of
    its apex, the face's centre of curvature): ``u`` the beam's angle [rad], ``v`` the distance from the apex
    [mm]. A linear grid (None): ``u = x``, ``v = z`` [mm]."""
    x, z = geometry.pixel_to_mm(*np.meshgrid(np.arange(geometry.width), np.arange(geometry.height)))
    if apex_mm is None:
        u, v = x, z
    else:
        u, v = np.arctan2(x, z - apex_mm), np.hypot(x, z - apex_mm)
    u, v = u.ravel(), v.ravel()
    u.flags.writeable = v.flags.writeable = False
    return u, v


def filter_rib_shadows(pl: np.ndarray, rs: np.ndarray, geometry: ImageGeometry,
                       rule: ShadowRule = ShadowRule(), apex_mm: float | None = None) -> np.ndarray:
    """``rs`` (``(H, W)`` bool, on ``geometry``'s grid) without the components that cannot be a rib's shadow
    under ``rule``: those smaller than ``rule.min_area_mm2`` and, where ``pl`` (the pleural line's mask on the
    same grid) is not empty, those whose top lies more than ``rule.max_start_below_pl_mm`` below the pleural
    line's depth beside them, unless they continue a shadow that passes downwards (a piece broken off its bottom:
    ``rule.beneath_mm``), and, where no shadow passes all of these, those with the line right above them on
    most of their beams (``rule.max_under_pl``, ``rule.under_pl_mm``; a piece beneath one of them is not claimed
    by it). Returns a new bool mask; ``rs`` is not changed.

    Depths are the grid's z (the pleural line of a convex scan lies across the image, not along the face's
    arc: measured on the real validation frames, depth along the beam made a lateral rib's shadow begin 6 mm
    below a flat line), "beside" is within ``rule.window_mm`` in x. "Beneath" follows the beam: ``apex_mm`` is
    the z [mm] of a convex fan's apex in the grid's probe frame (minus the face's radius of curvature);
    shadows run along rays from it, slanting outwards near the sector's edges, so a broken-off piece is
    compared by beam angle and distance from the apex. None: a linear grid (columns and rows)."""
    pl, rs = np.asarray(pl), np.asarray(rs)
    shape = (geometry.height, geometry.width)
    if pl.shape != shape or rs.shape != shape:
        raise ValueError(f"filter_rib_shadows: pl {pl.shape} and rs {rs.shape} must both be the grid's {shape}")
    if apex_mm is not None and not (math.isfinite(apex_mm) and apex_mm < geometry.z_min_mm):
        raise ValueError(f"filter_rib_shadows: apex_mm={apex_mm!r}, expected a finite z above the grid "
                         f"(< z_min_mm = {geometry.z_min_mm:.1f})")
    rs8 = np.ascontiguousarray(rs, dtype=bool).view(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(rs8, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] * (geometry.dx_mm * geometry.dz_mm) >= rule.min_area_mm2
    keep[0] = False
    pl_at = np.flatnonzero(np.ascontiguousarray(pl, dtype=bool))  # (np.nonzero of a 2-D mask is 20x slower)
    if pl_at.size and keep.any():
        x, z = _beam_coordinates(geometry, None)
        pl_x, pl_z = x[pl_at], z[pl_at]
        overall = np.median(pl_z)
        deep = []
        for i in np.flatnonzero(keep):
            x0, y0, w = stats[i, :3]
            (xl, xr), (top, _) = geometry.pixel_to_mm(np.array([x0, x0 + w - 1]), np.array([y0, y0]))
            near = (pl_x >= xl - rule.window_mm) & (pl_x <= xr + rule.window_mm)
            pl_depth = max(np.median(pl_z[near]), overall) if near.any() else overall
            if top - pl_depth > rule.max_start_below_pl_mm:
                deep.append(i)
        u, v = _beam_coordinates(geometry, None if apex_mm is None else float(apex_mm))
        u2, v2 = u.reshape(shape), v.reshape(shape)

        def beam(i):  # (u, v) of component i's pixels
            x0, y0, w, h = stats[i, :4]
            box = np.s_[y0:y0 + h, x0:x0 + w]
            sel = lab[box] == i
            return u2[box][sel], v2[box][sel]

        ribs, under = [], []
        line_test = rule.max_under_pl < 1
        if line_test or deep:
            pl_u, pl_v = u[pl_at], v[pl_at]
            for j in np.flatnonzero(keep):
                if j in deep:
                    continue
                rib = beam(j)
                if line_test and _under_pl(rib, pl_u, pl_v, rule.under_pl_mm) > rule.max_under_pl:
                    under.append((j, rib))  # the pleura seen right above it: no rib there, in a view without ribs
                else:
                    ribs.append(rib)
        if under and not ribs:
            keep[[j for j, _ in under]] = False
        else:  # a rib in view: the line over a dark column may be another rib's bright surface taken for the pleura
            ribs += [rib for _, rib in under]
        for i in deep:  # a piece broken off the bottom of a rib's shadow still belongs to it
            piece = beam(i)
            keep[i] = any(_beneath(piece, rib, rule.beneath_mm) for rib in ribs)
    if keep[1:].all():
        return rs.astype(bool, copy=True)
    if n <= 256:  # a table lookup on 8-bit labels (4x faster than indexing with the int32 ones)
        return cv2.LUT(lab.astype(np.uint8), np.resize(keep.astype(np.uint8), 256)).view(bool)
    return keep[lab]


def _beneath(piece: tuple[np.ndarray, np.ndarray], rib: tuple[np.ndarray, np.ndarray], band_mm: float) -> bool:
    """``piece`` continues ``rib`` down the beam (each ``(u, v)`` of its pixels): it begins no less deep than
    ``band_mm`` above the rib's bottom, and half the narrower of its beam range and the range the rib fills in
    its lowest ``band_mm`` is shared (a patch beside a shadow's lower part, or inside a U, is not claimed)."""
    (pu, pv), (ru, rv) = piece, rib
    bottom = rv.max()
    if pv.min() < bottom - band_mm:
        return False
    low = ru[rv >= bottom - band_mm]
    shared = min(pu.max(), low.max()) - max(pu.min(), low.min())
    return bool(shared >= 0.5 * min(pu.max() - pu.min(), low.max() - low.min()))


_UNDER_PL_BINS = 16


def _under_pl(piece: tuple[np.ndarray, np.ndarray], pl_u: np.ndarray, pl_v: np.ndarray, band_mm: float) -> float:
    """The fraction of ``piece``'s beam range (``(u, v)`` of its pixels; 16 equal bins of ``u``) where a pleural-line
    pixel (``pl_u``, ``pl_v``) lies at most ``band_mm`` above the piece's top along the beam."""
    pu, pv = piece
    lo, hi = float(pu.min()), float(pu.max())
    if not hi > lo:
        return 0.0
    scale = _UNDER_PL_BINS / (hi - lo)
    b = np.minimum(((pu - lo) * scale).astype(np.intp), _UNDER_PL_BINS - 1)
    top = np.full(_UNDER_PL_BINS, np.inf)
    np.minimum.at(top, b, pv)
    inside = (pl_u >= lo) & (pl_u <= hi)
    lb = np.minimum(((pl_u[inside] - lo) * scale).astype(np.intp), _UNDER_PL_BINS - 1)
    lv = pl_v[inside]
    over = (lv < top[lb]) & (lv >= top[lb] - band_mm)
    covered = np.zeros(_UNDER_PL_BINS, bool)
    covered[lb[over]] = True
    filled = np.isfinite(top)
    return float(covered[filled].mean())
