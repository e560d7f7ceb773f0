"""What the robot would do on a labelled real frame: the servo-level metric of a segmentation.

Dice counts pixels; the controller reads centroids. A missed rib shadow moves the rib-shadow feature by half a
rib space, a pixel-perfect mask of the wrong number of shadows pairs differently with the template. So for each
labelled frame the network's masks and the labels each go the way the loop takes them (masks -> instances ->
centroids in probe-frame millimetres -> the Eq. 5 pairing with the template -> the IBVS point features, Sec.
II-D/E), and the two in-plane feature errors are compared:

- ``x_error_mm``: the mean over the classes found on both sides of ``p_x - p*_x`` (query minus template along
  the probe's x axis); its sign is the sign of the commanded in-plane x velocity (Eq. 6-8: the law drives the
  error to zero, so one sign of error is one direction of motion);
- ``direction agrees``: the network's and the labels' errors have the same sign (a frame where the labels give
  a feature and the network none counts as a disagreement: the loop would hold);
- ``|dx|``: the difference of the two x errors [mm], median and 90th percentile over frames where both exist;
- ``rib shadows right``: the network finds as many rib-shadow instances as the labels hold.

This module holds the per-frame features and their summary; :func:`~sipnav.lusnet.evaluate_real.evaluate_real`
computes them on the same network pass as the Dice (``servo_template``). The frame's probe-frame millimetres come from its fan (:func:`~sipnav.perception.fan.resample_to_grid`, the
frame laid onto the network's grid at its physical scale, the whole fan covered). The template is the generic
one of the loop (the phantom's SIP, :func:`~sipnav.nav.build.make_template`) from the simulator's ground truth,
so that the metric measures the real frame's masks alone.
"""

from __future__ import annotations

import math

import numpy as np

from ..perception.afm import AnatomicalFeatureMap
from ..perception.fan import covering_grid, resample_to_grid
from ..perception.instances import centroids_mm, instances_from_mask

__all__ = ["MIN_AREA_MM2", "frame_servo", "servo_features", "summarise_servo"]

#: Smallest instance the metric keeps [mm^2] (the loop's 30 px at the simulator's grid, about 7 mm^2).
MIN_AREA_MM2 = 7.0


def servo_features(pl: np.ndarray, rs: np.ndarray, geometry, template: AnatomicalFeatureMap) -> dict:
    """``{"x_error_mm", "n_rs", "n_pl"}`` of grid masks ``pl, rs (H, W)`` on ``geometry`` (probe-frame mm):
    the mean x error of the matched class features (NaN where no class pairs with the template)."""
    min_px = max(1, int(round(MIN_AREA_MM2 / (geometry.dx_mm * geometry.dz_mm))))
    ins = {"pl": instances_from_mask(pl, min_px), "rs": instances_from_mask(rs, min_px)}
    query = {k: centroids_mm(v, geometry) for k, v in ins.items()}
    feats = template.features(query)
    errors = [1000.0 * (p[0] - p_star[0]) for p, p_star in feats.values()]
    return {"x_error_mm": float(np.mean(errors)) if errors else math.nan, "n_rs": len(ins["rs"]), "n_pl": len(ins["pl"])}


def frame_servo(labels: np.ndarray, pred_pl: np.ndarray, pred_rs: np.ndarray, fan, base, template: AnatomicalFeatureMap,
                depth_mm: float | None = None, face_radius_mm: float | None = None) -> dict:
    """``{"label": ..., "net": ...}``: :func:`servo_features` of a frame's labels ``(2, H, W)`` and of the network's
    masks ``(H, W)``, each laid onto a grid at ``base``'s pixel size that covers the frame's ``fan``."""
    grid = covering_grid(fan, base, depth_mm, face_radius_mm, multiple=16)

    def on_grid(mask):
        return resample_to_grid(mask.astype(np.uint8) * 255, fan, grid, depth_mm, face_radius_mm)[0] > 127

    return {"label": servo_features(on_grid(labels[0]), on_grid(labels[1]), grid, template),
            "net": servo_features(on_grid(pred_pl), on_grid(pred_rs), grid, template)}


def summarise_servo(rows: list[dict], key: str = "net") -> dict:
    """The shares and distances of the module docstring over ``rows`` (``key``: whose features are judged
    against the labels')."""
    judged = [r for r in rows if math.isfinite(r["label"]["x_error_mm"])]
    agree = [math.isfinite(r[key]["x_error_mm"]) and np.sign(r[key]["x_error_mm"]) == np.sign(r["label"]["x_error_mm"])
             for r in judged]
    both = [abs(r[key]["x_error_mm"] - r["label"]["x_error_mm"]) for r in judged if math.isfinite(r[key]["x_error_mm"])]
    return {
        "frames": len(rows),
        "frames_with_label_feature": len(judged),
        "direction_agrees": float(np.mean(agree)) if agree else math.nan,
        "holds": sum(1 for r in judged if not math.isfinite(r[key]["x_error_mm"])),
        "dx_median_mm": float(np.median(both)) if both else math.nan,
        "dx_p90_mm": float(np.percentile(both, 90)) if both else math.nan,
        "rs_count_right": float(np.mean([r[key]["n_rs"] == r["label"]["n_rs"] for r in rows])) if rows else math.nan,
        "label_x_error_median_mm": float(np.median([abs(r["label"]["x_error_mm"]) for r in judged])) if judged else math.nan,
    }
