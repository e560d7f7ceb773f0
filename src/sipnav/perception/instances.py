"""Semantic masks -> instances -> centroids in pixels and probe-frame millimetres (Sec. II-D/E)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..sim.probe import ImageGeometry

__all__ = ["Instance", "instances_from_mask", "instances_from_labels", "centroids_mm"]


@dataclass(frozen=True)
class Instance:
    """One connected anatomy instance.

    Attributes
    ----------
    area_px: pixel count.
    centroid_px: ``(col, row)`` first-order image moment.
    """

    area_px: int
    centroid_px: tuple[float, float]


def _check_mask(mask: np.ndarray, name: str) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.size == 0:
        raise ValueError(f"{name} must be a non-empty (H, W) array, got shape {mask.shape}")
    return mask


def instances_from_mask(mask: np.ndarray, min_area_px: int = 30) -> list[Instance]:
    """Connected components (8-connectivity) of a binary ``mask (H, W)`` with at
    least ``min_area_px`` pixels, sorted left to right."""
    mask = _check_mask(mask, "mask")
    if min_area_px < 1:
        raise ValueError(f"min_area_px={min_area_px!r} must be >= 1")
    n, _, stats, cents = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
    out = [
        Instance(int(stats[i, cv2.CC_STAT_AREA]), (float(cents[i, 0]), float(cents[i, 1])))
        for i in range(1, n)
        if stats[i, cv2.CC_STAT_AREA] >= min_area_px
    ]
    return sorted(out, key=lambda ins: ins.centroid_px[0])


def instances_from_labels(labels: np.ndarray, min_area_px: int = 30) -> list[Instance]:
    """Instances of an instance-label image (0 = background), sorted left to right."""
    labels = _check_mask(labels, "labels")
    out = []
    for v in np.unique(labels):
        if v == 0:
            continue
        rows, cols = np.nonzero(labels == v)
        if rows.size >= min_area_px:
            out.append(Instance(int(rows.size), (float(cols.mean()), float(rows.mean()))))
    return sorted(out, key=lambda ins: ins.centroid_px[0])


def centroids_mm(instances: list[Instance], geometry: ImageGeometry) -> np.ndarray:
    """Probe-frame ``(x, z)`` centroids ``(n, 2)`` [mm] of instances."""
    if not instances:
        return np.zeros((0, 2))
    px = np.array([ins.centroid_px for ins in instances])
    x, z = geometry.pixel_to_mm(px[:, 0], px[:, 1])
    return np.stack([x, z], axis=1)
