"""Perception in the loop: frame -> semantic masks -> instances -> centroids [mm, probe frame].

:class:`LUSNetPerception` is the default (the trained network).
:class:`OraclePerception` reads the simulator's ground-truth masks: an ORACLE
ablation for evaluation only; reports name it so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..perception.instances import centroids_mm, instances_from_labels, instances_from_mask
from ..sim.world import Frame

__all__ = ["PerceptionResult", "LUSNetPerception", "OraclePerception"]


@dataclass(frozen=True)
class PerceptionResult:
    """Per class centroids ``{class: (n, 2)}`` [mm, probe x and z] and the masks they came from."""

    centroids: dict[str, np.ndarray]
    pl_mask: np.ndarray
    rs_mask: np.ndarray


class LUSNetPerception:
    """LUS-Net segmentation + connected-component instances.

    Parameters
    ----------
    segmenter: a :class:`sipnav.lusnet.Segmenter` (default: the shipped model, ONNX Runtime).
    min_area_px: smallest instance kept [px at the frame's size].
    """

    name = "lusnet"
    oracle = False

    def __init__(self, segmenter=None, min_area_px: int = 30) -> None:
        if segmenter is None:
            from ..lusnet.infer import Segmenter

            segmenter = Segmenter()
        self.segmenter = segmenter
        self.min_area_px = min_area_px

    def __call__(self, frame: Frame) -> PerceptionResult:
        seg = self.segmenter.predict(frame.image, crop_fan=False)
        cents = {
            "pl": centroids_mm(instances_from_mask(seg.pl, self.min_area_px), frame.geometry),
            "rs": centroids_mm(instances_from_mask(seg.rs, self.min_area_px), frame.geometry),
        }
        return PerceptionResult(cents, seg.pl, seg.rs)


class OraclePerception:
    """Ground-truth instances from the simulator (ORACLE ablation, never the default)."""

    name = "oracle"
    oracle = True

    def __init__(self, min_area_px: int = 30) -> None:
        self.min_area_px = min_area_px

    def __call__(self, frame: Frame) -> PerceptionResult:
        cents = {
            "pl": centroids_mm(instances_from_labels(frame.pl_instances, self.min_area_px), frame.geometry),
            "rs": centroids_mm(instances_from_labels(frame.rs_instances, self.min_area_px), frame.geometry),
        }
        return PerceptionResult(cents, frame.pl_mask, frame.rs_mask)
