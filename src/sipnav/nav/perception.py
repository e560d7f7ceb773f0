"""Perception in the loop: frame -> semantic masks -> instances -> centroids [mm, probe frame].

:class:`LUSNetPerception` is the default (the trained network).
:class:`OraclePerception` reads the simulator's ground-truth masks: an ORACLE
ablation for evaluation only; reports name it so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..perception.instances import centroids_mm, instances_from_labels, instances_from_mask
from ..perception.quality import COUPLING_THRESHOLD, near_field_level
from ..sim.world import Frame

__all__ = ["PerceptionResult", "LUSNetPerception", "OraclePerception"]


@dataclass(frozen=True)
class PerceptionResult:
    """Per class centroids ``{class: (n, 2)}`` [mm, probe x and z] and the masks they came from."""

    centroids: dict[str, np.ndarray]
    pl_mask: np.ndarray
    rs_mask: np.ndarray
    note: str = ""  # e.g. why the frame gave nothing (a blank, uncoupled image)


class LUSNetPerception:
    """LUS-Net segmentation + connected-component instances.

    Parameters
    ----------
    segmenter: a :class:`sipnav.lusnet.Segmenter` (default: the shipped model, ONNX Runtime).
    min_area_px: smallest instance kept [px at the frame's size].
    coupling_threshold: frames whose near field is darker than this are blank
        (no gel / no contact, :mod:`sipnav.perception.quality`): no anatomy, the
        network is not asked (it would call the dark image one big rib shadow).
    """

    name = "lusnet"
    oracle = False

    def __init__(self, segmenter=None, min_area_px: int = 30, coupling_threshold: float = COUPLING_THRESHOLD) -> None:
        if segmenter is None:
            from ..lusnet.infer import Segmenter

            segmenter = Segmenter()
        self.segmenter = segmenter
        self.min_area_px = min_area_px
        self.coupling_threshold = coupling_threshold

    def __call__(self, frame: Frame) -> PerceptionResult:
        level = near_field_level(frame.image)
        if level < self.coupling_threshold:
            empty = np.zeros(frame.image.shape, dtype=bool)
            none = np.zeros((0, 2))
            note = f"blank image: near field {level:.0f} < {self.coupling_threshold:.0f} grey levels (no acoustic coupling)"
            return PerceptionResult({"pl": none, "rs": none}, empty, empty, note)
        seg = self._segment(frame)
        cents = {
            "pl": centroids_mm(instances_from_mask(seg.pl, self.min_area_px), frame.geometry),
            "rs": centroids_mm(instances_from_mask(seg.rs, self.min_area_px), frame.geometry),
        }
        return PerceptionResult(cents, seg.pl, seg.rs)

    def _segment(self, frame: Frame):
        """Frames on the network's own grid (the simulator's) go straight in; a scanner's frame with another
        geometry is resampled onto it in mm first (:meth:`~sipnav.lusnet.Segmenter.predict_on_geometry`)."""
        net = getattr(self.segmenter, "network_geometry", None)
        if net is None or frame.geometry == net():
            return self.segmenter.predict(frame.image, crop_fan=False)
        return self.segmenter.predict_on_geometry(frame.image, frame.geometry)


class OraclePerception:
    """Ground-truth instances from the simulator (ORACLE ablation, never the default)."""

    name = "oracle"
    oracle = True

    def __init__(self, min_area_px: int = 30) -> None:
        self.min_area_px = min_area_px

    def __call__(self, frame: Frame) -> PerceptionResult:
        if not np.all(np.isfinite(frame.T_base_probe)):
            raise ValueError("oracle perception: this frame carries no ground truth (a scanner's frame); "
                             "the oracle works on simulated frames only")
        cents = {
            "pl": centroids_mm(instances_from_labels(frame.pl_instances, self.min_area_px), frame.geometry),
            "rs": centroids_mm(instances_from_labels(frame.rs_instances, self.min_area_px), frame.geometry),
        }
        return PerceptionResult(cents, frame.pl_mask, frame.rs_mask)
