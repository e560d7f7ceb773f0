"""Pseudo-labels on unlabelled scanner frames: what a teacher network is sure of becomes training data.

Self-training (Xie et al., *Noisy Student*, CVPR 2020; for segmentation across domains Zou et al.,
ECCV 2018): a teacher segments every ``every``-th frame of unlabelled clips at the network's physical
scale (the whole fan, mirrored and unmirrored averaged), the ``keep`` share of frames the teacher is
surest of is kept, and their thresholded masks are written in the project's data-set layout beside the frame, ready for
``sipnav train --pseudo``. The student then learns them under the full augmentation (the noise of
*Noisy Student*) together with the simulated and any labelled real frames.

How sure: per class, the pixels the teacher leaves undecided (0.2 < p < 0.8) per pixel it calls the
class (at least one), averaged over the two classes, lower is surer. On the validation frames this
ratio follows the teacher's Dice (correlation -0.53 for RS, -0.27 for PL, with the simulator-trained
model) where the plain mean certainty ``|2p - 1|`` inside the fan does not (the fan is mostly sure
background whatever the anatomy).

The clips of ``exclude_people`` (e.g. the held-out test people, and the validation people when the
validation frames are to judge the result) are never read.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

from .labels import LabelError, clip_fan, people_clips, subject_of_clip

__all__ = ["pseudo_label"]


def pseudo_label(segmenter, clips_dir: str | Path, out: str | Path, every: int = 10,
                 exclude_people: tuple[str, ...] = (), keep: float = 0.5, progress: bool = True,
                 replace: bool = False) -> dict:
    """Write the teacher's (``segmenter``'s) surest masks of unlabelled clips to ``out``; returns counts.

    The manifest has the real sets' columns (``clip``, ``frame``, ``mm_per_px``, ``split`` = ``pseudo``,
    the clip's fan), and each frame's ``undecided`` ratio (see the module)."""
    from tqdm import tqdm

    from ..perception.fan import mm_per_px
    from .segment_files import iter_frames

    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every={every!r}: expected an integer >= 1")
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep={keep!r}: expected the share of frames to keep, in (0, 1]")
    clips_dir = Path(clips_dir)
    if not clips_dir.is_dir():
        raise FileNotFoundError(f"clips_dir={str(clips_dir)!r} is not a folder")
    clips = people_clips(clips_dir, exclude_people)
    if not clips:
        raise FileNotFoundError(f"clips_dir={str(clips_dir)!r}: no video clips left after excluding {list(exclude_people)}")
    out = Path(out)
    if (out / "manifest.csv").exists():
        if not replace:
            raise FileExistsError(f"out={str(out)!r} already holds a data set (manifest.csv); give another folder")
        import shutil

        (out / "manifest.csv").unlink()
        for sub in ("images", "masks"):
            shutil.rmtree(out / sub, ignore_errors=True)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rows, no_fan = [], []
    for clip in tqdm(clips, desc="pseudo-label", unit="clip", disable=not progress):
        try:
            fan = clip_fan(clip)
        except LabelError:
            no_fan.append(clip.name)  # cropped through the fan's edges: its geometry is unknown
            continue
        scale = mm_per_px(fan)
        inside = fan.mask()
        for stem, grey in iter_frames([clip], every):
            seg = segmenter.predict_physical(grey, fan=fan, flip=True)
            undecided = float(np.mean([((p > 0.2) & (p < 0.8))[inside].sum() / max(int((p > 0.5)[inside].sum()), 1)
                                       for p in seg.prob]))
            cv2.imwrite(str(out / "images" / f"{stem}.png"), grey)
            cv2.imwrite(str(out / "masks" / f"{stem}_pl.png"), seg.pl.astype(np.uint8) * 255)
            cv2.imwrite(str(out / "masks" / f"{stem}_rs.png"), seg.rs.astype(np.uint8) * 255)
            rows.append({"id": stem, "subject": subject_of_clip(clip.name), "image": f"images/{stem}.png",
                         "pl": f"masks/{stem}_pl.png", "rs": f"masks/{stem}_rs.png", "clip": clip.name,
                         "frame": int(stem.rsplit("_f", 1)[1]), "mm_per_px": round(scale, 4), "split": "pseudo",
                         "undecided": round(undecided, 4)} | fan.to_row())
    if not rows:
        raise ValueError(f"pseudo_label: no frame of {len(clips)} clips had a detectable fan ({no_fan})")
    seen = len(rows)
    rows.sort(key=lambda r: r["undecided"])
    n = max(1, int(round(keep * seen)))
    for r in rows[n:]:  # written as they came (a long run keeps little in memory); the unsure go again
        for k in ("image", "pl", "rs"):
            (out / r[k]).unlink()
    rows = sorted(rows[:n], key=lambda r: (r["clip"], r["frame"]))
    with (out / "manifest.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return {"frames_seen": seen, "frames_kept": len(rows), "clips": len({r["clip"] for r in rows}),
            "people": sorted({r["subject"] for r in rows}), "clips_without_fan": no_fan}
