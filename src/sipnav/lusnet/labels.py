"""Labels drawn on real frames: the annotation format, its rasterisation and the data set built from it.

An annotation is one JSON file per frame (pixel coordinates of the frame as decoded)::

    {"clip": "Reg_pat1Image_132943.mpeg", "frame": 42,
     "pl": [[[x, y], [x, y], ...], ...],    # the pleural line: one centre polyline per visible piece
     "rs": [[[x, y], [x, y], ...], ...],    # one polygon per rib shadow (top = the rib's surface)
     "annotator": "...", "notes": "...",
     "fan": {"apex_x": ..., "apex_y": ..., "theta_left": ..., "theta_right": ..., "r_inner": ..., "r_outer": ...}}

``fan`` (optional): the fan's geometry fitted by hand (pixels, radians), for a clip whose fan cannot be found
(its edges cut by the crop); without it the clip's fan is found (:func:`clip_fan`).

The protocol (``data/lus_real_labels/README.md``): PL is the bright pleural line between
the shadows, drawn as its centre line and rasterised as a band :data:`PL_BAND_MM` thick
along its visible length; RS is the whole shadow region of each rib, from the rib's
superficial surface to the bottom of the fan (polygons are clipped to the fan). The
millimetres per pixel come from the frame's fan (:mod:`sipnav.perception.fan`).
"""

from __future__ import annotations

import csv
import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..perception.fan import Fan, FanError, detect_fan, fan_region, mm_per_px
from ..viz import overlay_masks
from .video import brightest_frame, frame_count

__all__ = ["FAN_KEYS", "PL_BAND_MM", "Annotation", "LabelError", "annotation_fan", "build_real_set", "clip_fan", "label_agreement", "decode_frame", "frame_count",
           "grid_image", "load_annotation", "people_clips", "rasterise", "subject_of_clip"]

#: The keys of a hand-fitted fan in an annotation file (:class:`~sipnav.perception.fan.Fan`'s geometry).
FAN_KEYS = ("apex_x", "apex_y", "theta_left", "theta_right", "r_inner", "r_outer")

#: Thickness of the pleural-line band [mm] (the protocol: about 2-3 mm).
PL_BAND_MM = 2.5


class LabelError(ValueError):
    """An annotation file or the frames it refers to are malformed."""


@dataclass
class Annotation:
    clip: str
    frame: int
    pl: list[np.ndarray] = field(default_factory=list)  # polylines (N, 2) in pixels
    rs: list[np.ndarray] = field(default_factory=list)  # polygons (N, 2) in pixels
    annotator: str = ""
    notes: str = ""
    fan: dict | None = None  # a fan geometry fitted by hand (FAN_KEYS, frame pixels) where none can be found

    @property
    def id(self) -> str:
        return f"{Path(self.clip).stem}_f{self.frame:04d}"


def _points(value, where: str, min_points: int) -> np.ndarray:
    try:
        pts = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise LabelError(f"{where}: expected a list of [x, y] points, got {value!r:.80}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < min_points or not np.isfinite(pts).all():
        raise LabelError(f"{where}: expected at least {min_points} finite [x, y] points, got shape {pts.shape}")
    return pts


def load_annotation(path: str | Path) -> Annotation:
    """Read and check one annotation file (errors name the file, the key and what was expected)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LabelError(f"annotation {str(path)!r}: not readable JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise LabelError(f"annotation {str(path)!r}: expected a JSON object")
    for key, kind in (("clip", str), ("frame", int)):
        if not isinstance(raw.get(key), kind) or isinstance(raw.get(key), bool):
            raise LabelError(f"annotation {str(path)!r}: {key}={raw.get(key)!r}, expected a {kind.__name__}")
    if raw["frame"] < 0:
        raise LabelError(f"annotation {str(path)!r}: frame={raw['frame']} must be >= 0")
    out = Annotation(raw["clip"], raw["frame"], annotator=str(raw.get("annotator", "")), notes=str(raw.get("notes", "")))
    fan = raw.get("fan")
    if fan is not None:
        if not isinstance(fan, dict) or set(fan) != set(FAN_KEYS) or not all(
                isinstance(fan[k], (int, float)) and not isinstance(fan[k], bool) and np.isfinite(fan[k]) for k in FAN_KEYS):
            raise LabelError(f"annotation {str(path)!r}: fan={fan!r:.120}, expected an object of numbers {list(FAN_KEYS)}")
        out.fan = {k: float(fan[k]) for k in FAN_KEYS}
    for key, min_points in (("pl", 2), ("rs", 3)):
        items = raw.get(key, [])
        if not isinstance(items, list):
            raise LabelError(f"annotation {str(path)!r}: {key} must be a list of point lists")
        setattr(out, key, [_points(p, f"annotation {str(path)!r}: {key}[{i}]", min_points) for i, p in enumerate(items)])
    return out


def decode_frame(clip: str | Path, index: int) -> np.ndarray:
    """Grey frame ``index`` of a clip, decoded in order from the start (seeking in MPEG-2 can be off by one)."""
    clip = Path(clip)
    if not clip.is_file():
        raise LabelError(f"clip {str(clip)!r} does not exist")
    cap = cv2.VideoCapture(str(clip))
    try:
        frame = None
        for _ in range(index + 1):
            ok, frame = cap.read()
            if not ok:
                raise LabelError(f"clip {str(clip)!r}: has no frame {index}")
    finally:
        cap.release()
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def grid_image(frame: np.ndarray, step: int = 25, scale: int = 2) -> np.ndarray:
    """The frame enlarged ``scale`` times with a labelled pixel grid every ``step`` pixels (for drawing labels)."""
    h, w = frame.shape
    big = cv2.cvtColor(cv2.resize(frame, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)
    for v in range(0, max(h, w), step):
        strong = v % (4 * step) == 0
        colour = (0, 200, 255) if strong else (0, 110, 160)
        if v < w:
            cv2.line(big, (v * scale, 0), (v * scale, h * scale - 1), colour, 1)
            cv2.putText(big, str(v), (v * scale + 2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 255, 255), 1)
        if v < h:
            cv2.line(big, (0, v * scale), (w * scale - 1, v * scale), colour, 1)
            cv2.putText(big, str(v), (2, v * scale - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 255, 255), 1)
    return big


def annotation_fan(ann: Annotation, clips: str | Path, shape: tuple[int, int]):
    """The fan an annotation's masks are drawn in: the one fitted by hand in the file (``"fan"``), else its
    clip's (:func:`clip_fan`). ``shape``: the frame's ``(H, W)``."""
    if ann.fan is not None:
        try:
            return Fan(**ann.fan, shape=tuple(shape))
        except FanError as exc:
            raise LabelError(f"annotation {ann.id}: its fan: {exc}") from exc
    return clip_fan(Path(clips) / ann.clip)


@functools.lru_cache(maxsize=64)
def clip_fan(clip: str | Path, samples: int = 24):
    """The fan of a clip, found on the brightest value of each pixel over ``samples`` frames spread through it
    (:func:`~sipnav.lusnet.video.brightest_frame`).

    A clip's geometry does not change; over many frames the fan is filled (no dark shadow or near field
    happens to hide its border), so every frame of the clip gets the same, steadier scale."""
    clip = Path(clip)
    if not clip.is_file():
        raise LabelError(f"clip {str(clip)!r} does not exist")
    try:
        frame = brightest_frame(clip, samples)
    except ValueError as exc:  # no decodable frame (the message names the clip)
        raise LabelError(str(exc)) from exc
    try:
        return detect_fan(frame)
    except FanError as exc:
        raise LabelError(f"clip {str(clip)!r}: {exc}") from exc


def frame_scale(frame: np.ndarray, fan=None) -> tuple[float, np.ndarray]:
    """``(mm per pixel, fan mask)`` of a real frame (``fan``, e.g. its clip's, or the one detected in it)."""
    try:
        fan = fan if fan is not None else detect_fan(frame)
        return mm_per_px(fan), fan.mask() & fan_region(frame)
    except FanError as exc:
        raise LabelError(f"frame: {exc}") from exc


def rasterise(ann: Annotation, frame: np.ndarray, fan=None) -> tuple[np.ndarray, np.ndarray, float]:
    """``(pl mask, rs mask, mm per pixel)`` (uint8 0/1, the frame's size) of an annotation; ``fan``: the
    geometry to use (default: detected in the frame)."""
    h, w = frame.shape
    s, fan = frame_scale(frame, fan)
    band = max(1, int(round(PL_BAND_MM / s)))
    pl = np.zeros((h, w), np.uint8)
    rs = np.zeros((h, w), np.uint8)
    for name, items in (("pl", ann.pl), ("rs", ann.rs)):
        for i, p in enumerate(items):
            if (p[:, 0] < -2 * w).any() or (p[:, 0] > 3 * w).any() or (p[:, 1] < -2 * h).any() or (p[:, 1] > 3 * h).any():
                raise LabelError(f"annotation {ann.id}: {name}[{i}] has points far outside the {w} x {h} frame")
    for line in ann.pl:
        cv2.polylines(pl, [np.round(line).astype(np.int32)], False, 1, thickness=band, lineType=cv2.LINE_8)
    for poly in ann.rs:
        cv2.fillPoly(rs, [np.round(poly).astype(np.int32)], 1)
    pl &= fan.astype(np.uint8)
    rs &= fan.astype(np.uint8)
    return pl, rs, s


def subject_of_clip(clip: str) -> str:
    """The person a CC BY clip shows (clips of one person share a subject, so splits are by person)."""
    stem = Path(clip).stem
    for k in range(1, 5):
        if stem.startswith(f"Reg_pat{k}Image"):
            return f"neuruppin_pat{k}"
    if stem.startswith("Reg_Image_18"):
        return "neuruppin_a"
    if "volpecelli" in stem:
        return "volpicelli_" + stem.rsplit("_", 1)[-1]
    return stem


def overlay(frame: np.ndarray, pl: np.ndarray, rs: np.ndarray) -> np.ndarray:
    return overlay_masks(frame, pl, rs)


def build_real_set(annotations: str | Path | Sequence[str | Path], clips: str | Path, out: str | Path,
                   splits: dict[str, str]) -> list[dict]:
    """Write the project's data-set layout (``images/``, ``masks/``, ``manifest.csv``) from annotation files.

    ``annotations``: a folder of annotation files, or several (a sequence): their frames together, each frame
    (clip and frame index) drawn once. ``splits``: subject -> split name (e.g. ``"val"``, ``"test"``); a subject
    not in it raises. Every annotation is read and checked before anything is written."""
    dirs = [Path(annotations)] if isinstance(annotations, (str, Path)) else [Path(a) for a in annotations]
    if not dirs:
        raise LabelError("annotations: no folder given")
    if len(set(dirs)) < len(dirs):
        raise LabelError(f"annotations: a folder is given twice ({[str(d) for d in dirs]})")
    clips, out = Path(clips), Path(out)
    anns, seen = [], {}
    for ann_dir in dirs:
        found = sorted(ann_dir.glob("*.json"))
        if not found:
            raise LabelError(f"annotations {str(ann_dir)!r}: no *.json files")
        for f in found:
            ann = load_annotation(f)
            if ann.id in seen:
                raise LabelError(f"annotations: frame {ann.id!r} is drawn in both {str(seen[ann.id])!r} and {str(f)!r}")
            seen[ann.id] = f
            subject = subject_of_clip(ann.clip)
            if subject not in splits:
                raise LabelError(f"annotation {str(f)!r}: subject {subject!r} has no split (known: {sorted(splits)})")
            anns.append((ann, subject))
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rows = []
    for ann, subject in anns:
        frame = decode_frame(clips / ann.clip, ann.frame)
        fan = annotation_fan(ann, clips, frame.shape)
        pl, rs, s = rasterise(ann, frame, fan)
        cv2.imwrite(str(out / "images" / f"{ann.id}.png"), frame)
        cv2.imwrite(str(out / "masks" / f"{ann.id}_pl.png"), pl * 255)
        cv2.imwrite(str(out / "masks" / f"{ann.id}_rs.png"), rs * 255)
        rows.append({"id": ann.id, "subject": subject, "image": f"images/{ann.id}.png", "pl": f"masks/{ann.id}_pl.png",
                     "rs": f"masks/{ann.id}_rs.png", "clip": ann.clip, "frame": ann.frame,
                     "mm_per_px": round(s, 4), "split": splits[subject]} | fan.to_row())
    with (out / "manifest.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return rows


def people_clips(clips_dir: str | Path, exclude_people: tuple[str, ...] = ()) -> list[Path]:
    """The video clips of a folder, sorted, without those of ``exclude_people`` (:func:`subject_of_clip`);
    a folder that holds no clips at all is an error."""
    from .segment_files import VIDEO_SUFFIXES

    clips = sorted(p for p in Path(clips_dir).iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if not clips:
        raise FileNotFoundError(f"clips folder {str(clips_dir)!r} holds no video clips")
    return [c for c in clips if subject_of_clip(c.name) not in exclude_people]


def real_grid_frames(clips_dir: str | Path, geometry, every: int = 10, exclude_people: tuple[str, ...] = (),
                     progress: bool = True) -> list[tuple[str, np.ndarray]]:
    """``(clip name, frame on ``geometry``)`` for every ``every``-th frame of each clip whose fan is found
    (through the clip's fan, :func:`clip_fan`), leaving out the clips of ``exclude_people``
    (:func:`subject_of_clip`), e.g. the people of a held-out test set."""
    from tqdm import tqdm

    from ..perception.fan import resample_to_grid
    from .segment_files import iter_frames

    out = []
    for clip in tqdm(people_clips(clips_dir, exclude_people), desc="real clips", unit="clip", disable=not progress):
        try:
            fan = clip_fan(clip)
        except LabelError:
            continue  # cropped through the fan's edges: its geometry is unknown
        for _, grey in iter_frames([clip], every):
            out.append((clip.name, resample_to_grid(grey, fan, geometry)[0]))
    return out


def label_agreement(first: str | Path, second: str | Path, clips: str | Path) -> dict:
    """Dice between two annotators' labels of the same frames: every annotation of ``second`` against the one of
    ``first`` with its clip and frame (rasterised in the first's fan, so both are read at one scale). Returns
    per-frame rows and the means per class, over all frames and over frames where either drew a rib shadow.
    A frame of ``second`` that ``first`` lacks is an error."""
    from .metrics import dice

    for where in (first, second):
        if not Path(where).is_dir():
            raise LabelError(f"annotations {str(where)!r}: not a folder")
    first_by_id = {}
    for f in sorted(Path(first).glob("*.json")):
        ann = load_annotation(f)
        first_by_id[ann.id] = ann
    if not first_by_id:
        raise LabelError(f"annotations {str(first)!r}: no *.json files")
    found = sorted(Path(second).glob("*.json"))
    if not found:
        raise LabelError(f"annotations {str(second)!r}: no *.json files")
    rows = []
    for f in found:
        b = load_annotation(f)
        if b.id not in first_by_id:
            raise LabelError(f"annotation {str(f)!r}: frame {b.id!r} has no annotation in {str(first)!r}")
        a = first_by_id[b.id]
        frame = decode_frame(Path(clips) / a.clip, a.frame)
        fan = annotation_fan(a, clips, frame.shape)
        pa, ra, _ = rasterise(a, frame, fan)
        pb, rb, _ = rasterise(b, frame, fan)
        d = dice(np.stack([pb, rb]).astype(bool), np.stack([pa, ra]).astype(bool))
        rows.append({"id": b.id, "annotators": [a.annotator, b.annotator], "dice_pl": float(d[0]),
                     "dice_rs": float(d[1]), "ribs": bool(ra.any() or rb.any())})
    ribs = [r for r in rows if r["ribs"]]
    return {"frames": len(rows), "rows": rows,
            "dice_pl": float(np.mean([r["dice_pl"] for r in rows])),
            "dice_rs": float(np.mean([r["dice_rs"] for r in rows])),
            "dice_pl_ribs": float(np.mean([r["dice_pl"] for r in ribs])) if ribs else float("nan"),
            "dice_rs_ribs": float(np.mean([r["dice_rs"] for r in ribs])) if ribs else float("nan"),
            "frames_with_ribs": len(ribs)}
