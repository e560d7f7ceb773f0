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

The frame's probe-frame millimetres come from its fan (:func:`~sipnav.perception.fan.resample_to_grid`, the
frame laid onto the network's grid at its physical scale, the whole fan covered). The template is the generic
one of the loop (the phantom's SIP, :func:`~sipnav.nav.build.make_template`) from the simulator's ground truth,
so that the metric measures the real frame's masks alone.
"""

from __future__ import annotations

from pathlib import Path

from ..lusnet.servo_error import MIN_AREA_MM2, servo_features, summarise_servo
from ..perception.afm import AnatomicalFeatureMap

__all__ = ["MIN_AREA_MM2", "oracle_template", "servo_features", "servo_metric", "summarise_servo"]


def oracle_template(tie_mm: float | None = None) -> AnatomicalFeatureMap:
    """The loop's generic template (the phantom's SIP at the template space) from the simulator's ground truth."""
    from ..defaults import TIE_MM
    from ..nav.build import make_template
    from ..nav.perception import OraclePerception

    afm, _ = make_template(OraclePerception(), tie_mm=TIE_MM if tie_mm is None else tie_mm)
    return afm


def servo_metric(segmenter, data: str | Path, split: str | None = None, subjects: list[str] | None = None,
                 template: AnatomicalFeatureMap | None = None, depth_mm: float | None = None,
                 face_radius_mm: float | None = None) -> dict:
    """Per frame the servo features of the network's masks and of the labels, and :func:`summarise_servo` of
    them, on a labelled real set (``split`` / ``subjects`` choose frames as in
    :func:`~sipnav.lusnet.evaluate_real.evaluate_real`, which computes them; ``template``: default the loop's,
    :func:`oracle_template`)."""
    from ..lusnet.evaluate_real import evaluate_real

    r = evaluate_real(segmenter, data, split, prior_split=None, subjects=subjects, depth_mm=depth_mm,
                      face_radius_mm=face_radius_mm, servo_template=template or oracle_template())
    rows = [{"id": row["id"], "subject": row["subject"]} | row["servo"] for row in r["rows"]]
    return {"frames": len(rows), "rows": rows, "summary": r["servo"]}
