"""LUS-Net on labelled real frames: Dice at the frames' own resolution, the PL as a line, and a prior.

The data set is the project's layout (what ``sipnav label build`` or ``sipnav dataset import`` writes).
A ``split`` column chooses the frames (``split=None``: all of them, e.g. an imported set); an
``mm_per_px`` column gives each frame's scale, else it comes from the frame's fan (``depth_mm``, else
``face_radius_mm``, as the network's resampling takes it). Each frame is segmented at the network's physical scale
(:meth:`~sipnav.lusnet.infer.Segmenter.predict_physical`) or, for comparison, with its
fan's bounding box squashed to the input size (``geometry="bbox"``, the old way).

Beside the network, a **location prior** that never looks at the image: the places most
often labelled in the ``prior_split`` frames on the network's grid, as many pixels as their
mean labelled area, mapped into each frame's fan. A network below it has learnt nothing about
real images. Frames whose manifest names their clip use the clip's fan (as their labels did).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..perception.fan import Fan, FanError, detect_fan, mm_per_px, resample_to_grid
from .data import DatasetError, _read_grey, load_sample, read_manifest
from .metrics import dice, line_distance_mm
from .servo_error import frame_servo, summarise_servo

__all__ = ["evaluate_real", "location_prior"]


def _split(samples, split: str | None, root) -> list:
    if split is None:
        return samples
    if any("split" not in s.meta for s in samples):
        raise DatasetError(f"data set {str(root)!r}: no 'split' column to choose split {split!r} from (write one, "
                           "or score all frames: split=None, --split all; no prior: --prior-split '')")
    out = [s for s in samples if s.meta["split"] == split]
    if not out:
        raise DatasetError(f"data set {str(root)!r}: no samples in split {split!r} "
                           f"(splits: {sorted({s.meta['split'] for s in samples})})")
    return out


def _fan_of(sample, img, clips_dir):
    """The fan a labelled frame's masks were drawn in: the manifest's, else its clip's (``clip_fan``) when
    known, else its own."""
    try:
        fan = Fan.from_row(sample.meta, img.shape)
    except FanError as exc:
        raise DatasetError(f"{sample.id}: {exc}") from exc
    if fan is not None:
        return fan
    clip = sample.meta.get("clip")
    if clip and clips_dir is not None and (Path(clips_dir) / clip).is_file():
        from .labels import clip_fan

        return clip_fan(Path(clips_dir) / clip)
    try:
        return detect_fan(img)
    except FanError as exc:
        raise DatasetError(f"{sample.id}: {exc}") from exc


def location_prior(samples, geometry, clips_dir=None, depth_mm: float | None = None,
                   face_radius_mm: float | None = None) -> np.ndarray:
    """``(2, h, w)`` bool: the most frequent places of PL and RS on the network's grid in these frames,
    as large as their mean labelled area (a thin PL is rarely at one place in half the frames); each frame
    laid on the grid at the scale of ``depth_mm`` / ``face_radius_mm`` (as the frames it is mapped into)."""
    acc = np.zeros((2, geometry.height, geometry.width))
    for s in samples:
        img, masks = load_sample(s)
        fan = _fan_of(s, img, clips_dir)
        for c in range(2):
            grid, _ = resample_to_grid(masks[c] * 255, fan, geometry, depth_mm, face_radius_mm)
            acc[c] += grid > 127
    freq = acc / len(samples)
    out = np.zeros(freq.shape, bool)
    for c in range(2):
        area = int(round(acc[c].sum() / len(samples)))
        if area > 0:
            order = np.argsort(freq[c], axis=None)[::-1][:area]
            out[c].flat[order] = freq[c].flat[order] > 0
    return out


def _scores(pred_pl, pred_rs, masks, s_mm) -> dict:
    d = dice(np.stack([pred_pl, pred_rs]), masks.astype(bool))
    return {"dice_pl": float(d[0]), "dice_rs": float(d[1]), "pl_line_mm": line_distance_mm(pred_pl, masks[0], s_mm),
            "rs_share": float(np.count_nonzero(pred_rs)) / pred_rs.size}  # of the frame painted as shadow


def _summary(rows: list[dict], key: str) -> dict:
    pl = [r[key]["dice_pl"] for r in rows]
    rs = [r[key]["dice_rs"] for r in rows]
    line = [r[key]["pl_line_mm"] for r in rows if math.isfinite(r[key]["pl_line_mm"])]
    missed = sum(1 for r in rows if r["label_pl"] and not math.isfinite(r[key]["pl_line_mm"]))
    return {"dice_pl": float(np.mean(pl)), "dice_rs": float(np.mean(rs)),
            "pl_line_mm": float(np.mean(line)) if line else float("nan"), "pl_missed": missed}


def _scale_of(sample, fan: Fan | None, depth_mm, face_radius_mm) -> tuple[float, str]:
    """A frame's mm per pixel and where it came from: its manifest's ``mm_per_px``, else its ``fan`` (the
    frame's own, detected by the caller)."""
    raw = sample.meta.get("mm_per_px", "")
    if raw not in ("", None):
        try:
            s_mm = float(raw)
        except ValueError as exc:
            raise DatasetError(f"{sample.id}: mm_per_px={raw!r} is not a number") from exc
        if not (math.isfinite(s_mm) and s_mm > 0):
            raise DatasetError(f"{sample.id}: mm_per_px={raw!r}, expected a positive number")
        return s_mm, "manifest"
    try:
        return mm_per_px(fan, depth_mm, face_radius_mm), "fan"
    except FanError as exc:
        raise DatasetError(f"{sample.id}: no mm_per_px column and {exc}") from exc


def _frame_fans(samples, need: set[str]) -> dict[str, tuple[Fan, str]]:
    """The fan of each frame in ``need`` (ids of ``samples``) and where it came from: found in the frame
    (``"frame"``); where none is found (a dark or cut frame), its manifest row's (``"manifest"``: the clip's,
    which its labels were drawn in), else the median of the fans found in the other frames of the same clip
    (``"clip"``, a ``clip`` column) or, without one, of the same person (``"subject"``) at the same image size:
    one scanner setting. A frame with none of these is a :class:`DatasetError` that names it. (Each frame is
    read here and again to be scored: the fans first, so that a frame can borrow a later frame's.)"""

    def detect(s):  # the image alone (load_sample checks it, and the masks, when the frame is scored)
        img = _read_grey(s.image)
        try:
            return detect_fan(img), img.shape, None
        except FanError as exc:
            return None, img.shape, exc

    def group(s):
        return s.subject, s.meta.get("clip") or ""

    found, failed = {}, {}
    for s in samples:
        if s.id in need:
            fan, shape, exc = detect(s)
            if fan is not None:
                found[s.id] = (fan, "frame")
            else:
                failed[s.id] = (s, tuple(shape), exc)
    if not failed:
        return found
    want = {group(s) for s, _, _ in failed.values()}
    peers: dict[tuple, list[Fan]] = {}
    for s in samples:  # the fans found in the failing frames' clips or people (frames that need none as well)
        if group(s) not in want or s.id in failed:
            continue
        fan = found[s.id][0] if s.id in found else detect(s)[0]
        if fan is not None:
            peers.setdefault((group(s), tuple(fan.shape)), []).append(fan)
    for sid, (s, shape, exc) in failed.items():
        try:
            fan = Fan.from_row(s.meta, shape)
        except FanError as bad:
            raise DatasetError(f"{sid}: {exc}; and its manifest row's fan: {bad}") from bad
        if fan is not None:
            found[sid] = (fan, "manifest")
            continue
        kind = "clip" if s.meta.get("clip") else "subject"
        same = peers.get((group(s), shape), [])
        if same:
            vals = np.median([[f.apex_x, f.apex_y, f.theta_left, f.theta_right, f.r_inner, f.r_outer] for f in same],
                             axis=0)
            try:
                found[sid] = (Fan(*map(float, vals), shape=shape), kind)
                continue
            except FanError:
                pass
        raise DatasetError(f"{sid}: {exc}, its manifest row has no fan columns ({', '.join(Fan.COLUMNS)}) and no "
                           f"other frame of its {'clip' if kind == 'clip' else 'person'} at {shape[1]} x {shape[0]} px "
                           "shows one to fall back on") from exc
    return found


def evaluate_real(segmenter, data: str | Path, split: str | None = "test", prior_split: str | None = "validation",
                  geometry: str = "physical", clips_dir: str | Path | None = "../shared/data/lus-real-cc-by/clips",
                  subjects: list[str] | None = None, depth_mm: float | None = None,
                  face_radius_mm: float | None = None, servo_template=None) -> dict:
    """Scores of ``segmenter`` (a :class:`~sipnav.lusnet.infer.Segmenter`) and of the location prior on
    the ``split`` frames (None: all; ``subjects``: only these people's) of a labelled real data set: per
    frame and mean (Dice per class at the frames' resolution; the PL line distance in mm over frames where
    both lines exist, and how many frames with a labelled PL got none). ``depth_mm`` / ``face_radius_mm``:
    the frames' imaging depth or probe radius where known (the network's resampling and, without an
    ``mm_per_px`` column, the scale of the line distance).

    Each frame is resampled through the fan found in it; where none is found (a dark or cut frame), through
    its manifest row's fan or its clip's or person's (:func:`_frame_fans`), and the row says which
    (``fan_from``).

    ``servo_template``: an :class:`~sipnav.perception.afm.AnatomicalFeatureMap`; each row then also holds the
    servo features of its labels and of the network's masks (:func:`~sipnav.lusnet.servo_error.frame_servo`, the
    same network pass), and the result their summary (``"servo"``, :func:`~sipnav.lusnet.servo_error.summarise_servo`)."""
    if geometry not in ("physical", "bbox"):
        raise ValueError(f"geometry={geometry!r}: expected 'physical' or 'bbox'")
    if servo_template is not None and geometry != "physical":
        raise ValueError("servo_template: the servo features need the frames' millimetres, geometry='physical'")
    root = Path(data)
    samples = read_manifest(root)
    test = _split(samples, split, root)
    if subjects is not None:
        test = [s for s in test if s.subject in subjects]
        if not test:
            raise DatasetError(f"data set {str(root)!r}: no frames of {subjects} in split {split!r}")
    grid = segmenter.network_geometry()
    prior = (location_prior(_split(samples, prior_split, root), grid, clips_dir, depth_mm, face_radius_mm)
             if prior_split else None)
    need = {s.id for s in test if geometry == "physical" or s.meta.get("mm_per_px", "") in ("", None)}
    fans = _frame_fans(test, need) if need else {}
    rows = []
    for s in test:
        img, masks = load_sample(s)
        own_fan, fan_from = fans.get(s.id, (None, None))  # found once for the resampling and the scale
        s_mm, scale_from = _scale_of(s, own_fan, depth_mm, face_radius_mm)
        if geometry == "physical":
            seg = segmenter.predict_physical(img, fan=own_fan, depth_mm=depth_mm, face_radius_mm=face_radius_mm)
        else:
            seg = segmenter.predict(img, crop_fan=True)
        row = {"id": s.id, "subject": s.subject, "label_pl": bool(masks[0].any()), "label_rs": bool(masks[1].any()),
               "mm_per_px": s_mm, "mm_per_px_from": scale_from, "net": _scores(seg.pl, seg.rs, masks, s_mm)}
        if fan_from is not None:
            row["fan_from"] = fan_from
        if servo_template is not None:
            row["servo"] = frame_servo(masks, seg.pl, seg.rs, own_fan, grid, servo_template, depth_mm, face_radius_mm)
        if prior is not None:
            fan = _fan_of(s, img, clips_dir)
            _, mapping = resample_to_grid(img, fan, grid, depth_mm, face_radius_mm)
            row["prior"] = _scores(mapping.to_source(prior[0]), mapping.to_source(prior[1]), masks, s_mm)
        rows.append(row)
    out = {"split": split, "frames": len(rows), "clips": len({r["id"].rsplit("_f", 1)[0] for r in rows}),
           "subjects": sorted({r["subject"] for r in rows}), "geometry": geometry,
           "net": _summary(rows, "net"), "rows": rows}
    by_view = {name: [r for r in rows if r["label_rs"] == has] for name, has in (("with_ribs", True), ("without_ribs", False))}
    if all(by_view.values()):  # frames with a labelled rib shadow apart from those without (transverse views)
        out["net_by_view"] = {name: _summary(part, "net") | {"frames": len(part)} for name, part in by_view.items()}
    if servo_template is not None:
        out["servo"] = summarise_servo([r["servo"] for r in rows])
    if prior is not None:
        out["prior"] = _summary(rows, "prior")
        out["prior_from"] = prior_split
    return out
