"""How far a scanner's burnt-in marks move the fan that :func:`~sipnav.perception.fan.detect_fan` finds.

A screen capture of a convex probe carries marks beside its fan: depth ticks along an edge, digits, a focus
arrow. Where they lie within a few pixels of the fan, the closing and the convex hull of the fan's region
take them in, and the fitted edges, the apex and the radii move: the scale in mm per pixel moves with them.
This measures it on synthetic frames of known geometry (speckle inside the fan, a rib's dark shadow, black
margins), over several fan geometries and seeds, for each kind of mark (:data:`MARKS`), and reports the
errors that matter downstream:

- ``apex_px``: the apex's distance from the true one;
- ``edge_deg``: the larger of the two edge-angle errors;
- ``scale_face_pct``: the error of the mm per pixel from a known face radius (the default when the depth is
  not given: ``50 mm / r_inner``);
- ``scale_depth_pct``: the error of the mm per pixel from a known imaging depth (``--depth-mm``:
  ``depth / (r_outer - r_inner)``): a shift of the apex moves both radii, not their difference.

A frame whose fan is not found counts as a failure (``failed``), apart from the errors.

:func:`clip_fans` checks the same on real recordings, where no geometry is known but one is shared: the clips
of one scanner and preset have one fan, so the spread of each clip's face radius and depth (in px) over such
clips is the detection's own scatter.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..perception.fan import Fan, FanError, detect_fan

__all__ = ["GEOMETRIES", "MARKS", "clip_fans", "draw_marks", "fan_errors", "fan_mark_study", "synthetic_scan", "true_fan",
           "write_fan_marks"]

#: Fans of known geometry: (name, image (H, W), half sector [deg], face radius [px], depth [px]). The whole
#: face lies in the image (its corners on row 5) and so does the bottom; the zoomed one's edges leave the
#: image's sides, as in an export zoomed onto the pleura; the others lie whole inside it.
GEOMETRIES: tuple[tuple[str, tuple[int, int], float, float, float], ...] = (
    ("380 x 380, 60 deg, zoomed", (380, 380), 30.0, 155.0, 350.0),
    ("600 x 800, 70 deg", (600, 800), 35.0, 120.0, 560.0),
    ("480 x 700, 80 deg", (480, 700), 40.0, 70.0, 450.0),
    ("720 x 960, 90 deg", (720, 960), 45.0, 160.0, 500.0),
)

#: Kinds of mark drawn beside the fan -> (gap outside the edge [px], edges: +1 right, -1 left), None for no
#: ticks; see :func:`draw_marks`.
_TICKS: dict[str, tuple[float, tuple[int, ...]] | None] = {
    "none": None,
    "ticks on the edge": (0.0, (1,)),
    "ticks 2 px outside": (2.0, (1,)),
    "ticks 5 px outside": (5.0, (1,)),
    "ticks 10 px outside": (10.0, (1,)),
    "ticks on both edges": (3.0, (1, -1)),
    "digit and focus arrow": None,
}
MARKS = tuple(_TICKS)


def true_fan(shape: tuple[int, int], half_deg: float, r_inner: float, depth: float) -> Fan:
    """The fan of a :data:`GEOMETRIES` entry: apex over the image's centre column, the face's corners on row 5."""
    half = math.radians(half_deg)
    return Fan(apex_x=shape[1] / 2.0, apex_y=5.0 - r_inner * math.cos(half), theta_left=-half, theta_right=half,
               r_inner=r_inner, r_outer=r_inner + depth, shape=shape)


def synthetic_scan(fan: Fan, seed: int = 0, ui: bool = True) -> np.ndarray:
    """Grey uint8 frame: Rayleigh speckle inside ``fan``, a dark rib shadow in it, black margins, and (``ui``)
    a line of text and a grey box in the margins."""
    rng = np.random.default_rng(seed)
    h, w = fan.shape
    img = np.clip(rng.rayleigh(40.0, (h, w)), 0, 255).astype(np.uint8)
    r, a = fan.polar(*np.meshgrid(np.arange(w), np.arange(h)))
    img[(a > -0.25) & (a < -0.12) & (r > fan.r_inner + 40)] //= 8  # a rib shadow: dark, inside the fan
    img[~fan.mask()] = 0
    if ui:
        cv2.putText(img, "C5-2  12cm  FR 25", (5, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 255, 1)
        cv2.rectangle(img, (w - 30, 5), (w - 10, 40), 200, -1)
    return img


def _edge_point(fan: Fan, r: float, side: int, out_px: float) -> tuple[int, int]:
    """The pixel ``out_px`` outside one edge (``side`` -1 left, +1 right) of ``fan``, at radius ``r`` along it."""
    th = fan.theta_right if side > 0 else fan.theta_left
    nx, ny = math.cos(th) * side, -math.sin(th) * side  # that edge's outward normal
    x, y = fan.apex_x + r * math.sin(th), fan.apex_y + r * math.cos(th)
    return int(round(x + nx * out_px)), int(round(y + ny * out_px))


def _ticks(img: np.ndarray, fan: Fan, gap_px: float, side: int, every_px: float, length_px: int = 8) -> None:
    """Ticks ``length_px`` long every ``every_px`` along one edge (``side`` -1 left, +1 right), starting
    ``gap_px`` outside it, drawn 1 px wide in a bright grey."""
    for r in np.arange(fan.r_inner + every_px / 2, fan.r_outer, every_px):
        cv2.line(img, _edge_point(fan, r, side, gap_px), _edge_point(fan, r, side, gap_px + length_px), 220, 1)


def draw_marks(img: np.ndarray, fan: Fan, kind: str) -> np.ndarray:
    """A copy of ``img`` with the marks of ``kind`` (one of :data:`MARKS`) drawn beside ``fan``: depth ticks
    every tenth of the fan's depth (a 1 cm scale on a 10 cm scan) on its right edge at a gap, or on both
    edges 3 px out; or a digit and a focus arrow just outside the right edge, halfway down."""
    if kind not in MARKS:
        raise ValueError(f"kind={kind!r}: expected one of {MARKS}")
    out = img.copy()
    spec = _TICKS[kind]
    if spec is not None:
        gap, sides = spec
        for side in sides:
            _ticks(out, fan, gap, side, fan.depth_px / 10.0)
    elif kind == "digit and focus arrow":
        r = fan.r_inner + 0.5 * fan.depth_px
        x, y = _edge_point(fan, r, +1, 4.0)
        cv2.putText(out, "5", (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 230, 1)  # text's origin: bottom left
        cv2.drawMarker(out, _edge_point(fan, r + 25.0, +1, 9.0), 230, cv2.MARKER_TRIANGLE_UP, 8, 1)
    return out


def fan_errors(found: Fan, true: Fan) -> dict[str, float]:
    """The errors of :mod:`this module <sipnav.eval.fan_marks>` of one detected fan against the true one."""
    return {
        "apex_px": float(math.hypot(found.apex_x - true.apex_x, found.apex_y - true.apex_y)),
        "edge_deg": float(math.degrees(max(abs(found.theta_left - true.theta_left),
                                           abs(found.theta_right - true.theta_right)))),
        # mm per px from a face radius R: R / r_inner, so the relative error is r_true / r_found - 1
        "scale_face_pct": float(100.0 * (true.r_inner / found.r_inner - 1.0)) if found.r_inner > 0 else float("inf"),
        "scale_depth_pct": float(100.0 * (true.depth_px / found.depth_px - 1.0)),
    }


def fan_mark_study(seeds: int = 3, kinds: tuple[str, ...] = MARKS,
                   detector: Callable[[np.ndarray], Fan] = detect_fan) -> dict:
    """Detect the fan of every :data:`GEOMETRIES` x ``kinds`` x ``seeds`` frame with ``detector``; per kind,
    the median and the largest absolute error of :func:`fan_errors` over the frames whose fan was found, and
    how many were not. The frames of one seed and geometry differ only by their marks."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds={seeds!r}: expected an integer >= 1")
    bad = [k for k in kinds if k not in MARKS]
    if bad or not kinds or len(set(kinds)) != len(kinds):
        raise ValueError(f"kinds={list(kinds)!r}: expected a non-empty list of distinct kinds of {MARKS}")
    rows = []
    for name, shape, half, r_in, depth in GEOMETRIES:
        true = true_fan(shape, half, r_in, depth)
        for seed in range(seeds):
            base = synthetic_scan(true, seed=seed, ui=False)
            for kind in kinds:
                row = {"geometry": name, "kind": kind, "seed": seed}
                try:
                    row |= fan_errors(detector(draw_marks(base, true, kind)), true)
                except FanError as exc:
                    row["failed"] = str(exc)
                rows.append(row)
    keys = ("apex_px", "edge_deg", "scale_face_pct", "scale_depth_pct")
    summary = {}
    for kind in kinds:
        mine = [r for r in rows if r["kind"] == kind]
        ok = [r for r in mine if "failed" not in r]
        summary[kind] = {"frames": len(mine), "failed": len(mine) - len(ok)}
        for k in keys:
            v = np.abs([r[k] for r in ok])
            summary[kind][k] = ({"median": float(np.median(v)), "max": float(np.max(v))} if ok
                                else {"median": None, "max": None})  # no fan found in any frame of this kind
    return {"geometries": [g[0] for g in GEOMETRIES], "seeds": seeds, "summary": summary, "rows": rows}


def clip_fans(clips_dir: str | Path, pattern: str = "*", frames: int = 12) -> dict:
    """The fan of ``frames`` frames spread through each video in ``clips_dir`` (:func:`~sipnav.lusnet.video.spread_frames`) whose name matches ``pattern``
    (a glob): per clip the median face radius ``r_inner`` and depth ``r_outer - r_inner`` in px and how many
    frames showed a fan, and over the clips the range of those medians. Raises ``ValueError`` when no clip
    matches or none shows a fan."""
    from ..lusnet.segment_files import VIDEO_SUFFIXES
    from ..lusnet.video import spread_frames

    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames={frames!r}: expected an integer >= 1")
    paths = sorted(p for p in Path(clips_dir).glob(pattern) if p.suffix.lower() in VIDEO_SUFFIXES)
    if not paths:
        raise ValueError(f"clips_dir={str(clips_dir)!r}: no video matches {pattern!r}")
    clips = {}
    for path in paths:
        found = []
        try:
            for img in spread_frames(path, frames):
                try:
                    found.append(detect_fan(img))
                except FanError:
                    continue
        except ValueError:  # no decodable frame: a clip without a fan, as one whose frames show none
            pass
        if found:
            clips[path.name] = {"frames": len(found), "r_inner_px": float(np.median([f.r_inner for f in found])),
                                "depth_px": float(np.median([f.depth_px for f in found]))}
    if not clips:
        raise ValueError(f"clips_dir={str(clips_dir)!r}: no fan found in any clip matching {pattern!r}")
    span = {k: (min(c[k] for c in clips.values()), max(c[k] for c in clips.values())) for k in ("r_inner_px", "depth_px")}
    return {"dir": str(clips_dir), "pattern": pattern, "clips": clips, "without_fan": len(paths) - len(clips),
            "range": {k: {"min": lo, "max": hi, "spread_pct": 100.0 * (hi / lo - 1.0)} for k, (lo, hi) in span.items()}}


def write_fan_marks(result: dict, out: str | Path) -> tuple[Path, Path]:
    """``fan_marks.md`` (the table: median / largest absolute error per kind of mark) and ``fan_marks.json``
    (every frame) in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| marks beside the fan | apex [px] | edge angle [deg] | scale from the face radius [%] | "
             "scale from the depth [%] | not found |", "|---|---|---|---|---|---|"]
    for kind, s in result["summary"].items():
        cells = [f"{s[k]['median']:.1f} / {s[k]['max']:.1f}" if s[k]["max"] is not None else "-"
                 for k in ("apex_px", "edge_deg", "scale_face_pct", "scale_depth_pct")]
        lines.append(f"| {kind} | " + " | ".join(cells) + f" | {s['failed']} of {s['frames']} |")
    n = len(result["geometries"])
    lines += ["", f"median / largest absolute error over {n} fan geometries x {result['seeds']} speckle seeds "
              f"({'; '.join(result['geometries'])})"]
    real = result.get("real")
    if real:  # clip_fans: one scanner's clips share one fan, so this is the detection's scatter
        rg = real["range"]
        lines += ["", f"Real clips `{real['pattern']}` of `{real['dir']}` ({len(real['clips'])} with a fan, "
                  f"{real['without_fan']} without): each clip's median over its frames; across clips the face radius "
                  f"spans {rg['r_inner_px']['min']:.0f}-{rg['r_inner_px']['max']:.0f} px "
                  f"({rg['r_inner_px']['spread_pct']:.1f} %), the depth {rg['depth_px']['min']:.0f}-"
                  f"{rg['depth_px']['max']:.0f} px ({rg['depth_px']['spread_pct']:.1f} %).", "",
                  "| clip | frames with a fan | face radius [px] | depth [px] |", "|---|---|---|---|"]
        lines += [f"| {name} | {c['frames']} | {c['r_inner_px']:.1f} | {c['depth_px']:.1f} |"
                  for name, c in real["clips"].items()]
    md, js = out / "fan_marks.md", out / "fan_marks.json"
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps(result, indent=1))
    return md, js
