"""``sipnav segment``: LUS-Net over image files, folders of images and videos."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..perception.instances import instances_from_mask
from ..viz import overlay_masks
from .infer import Segmenter

__all__ = ["iter_frames", "segment_paths", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES"]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
VIDEO_SUFFIXES = {".mp4", ".mpeg", ".mpg", ".mov", ".avi", ".mkv"}


def _expand(paths: list[Path]) -> Iterator[Path]:
    """The files of ``paths``, a folder as its images and videos (sorted, and so on into folders among them)."""
    for path in paths:
        path = Path(path)
        if path.is_dir():
            yield from _expand(sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES | VIDEO_SUFFIXES))
        else:
            yield path


def iter_frames(paths: list[Path], every: int = 1) -> Iterator[tuple[str, np.ndarray]]:
    """Yield ``(stem, grey frame)`` for image files, images in folders and video frames.

    Video frames are named ``<stem>_f<index>``; every ``every``-th frame is used.
    """
    if every < 1:
        raise ValueError(f"every={every!r} must be >= 1")
    for path in _expand(paths):
        if not path.exists():
            raise FileNotFoundError(f"input {str(path)!r} does not exist")
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise ValueError(f"input {str(path)!r} is not a readable image")
            yield path.stem, img
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise ValueError(f"input {str(path)!r} is not a readable video")
            i = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                if i % every == 0:
                    yield f"{path.stem}_f{i:04d}", cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                i += 1
            cap.release()
        else:
            raise ValueError(
                f"input {str(path)!r}: unsupported type {path.suffix!r}; expected images {sorted(IMAGE_SUFFIXES)} "
                f"or videos {sorted(VIDEO_SUFFIXES)}"
            )


def segment_paths(paths: list[Path], out: Path, segmenter: Segmenter, every: int = 1, progress: bool = True,
                  geometry: str = "physical", depth_mm: float | None = None, radius_mm: float | None = None) -> int:
    """Segment every frame; writes ``<stem>_pl.png``, ``<stem>_rs.png`` (0/255, input size),
    ``<stem>_overlay.png`` and ``<stem>_centroids.json`` (pixel centroids per instance, and ``fan_from``).
    Returns the count.

    ``geometry="physical"`` (default): the fan is found and resampled to the network's grid in mm (scale from
    ``depth_mm``, else ``radius_mm``, else the default face radius), the masks mapped back. A video's frames
    share its recording's fan (found on the brightest value of each pixel over frames spread through it,
    :func:`~sipnav.lusnet.video.brightest_frame`, as :func:`~sipnav.lusnet.labels.clip_fan` finds a labelled
    clip's: a dark frame does not lose it; ``fan_from: "video"``); where that
    is not found, and for images, each frame's own (``"frame"``). A frame without either is a
    :class:`~sipnav.perception.fan.FanError` naming it (what was written before it stays).
    ``"bbox"``: the fan's bounding box squashed to the network's input (any image, no physical scale)."""
    from tqdm import tqdm

    from ..perception.fan import FanError, detect_fan
    from .video import brightest_frame

    if geometry not in ("physical", "bbox"):
        raise ValueError(f"geometry={geometry!r}: expected 'physical' or 'bbox'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    bar = tqdm(desc="segment", unit="frame", disable=not progress)
    try:
        for path in _expand(paths):
            video_fan = None
            if geometry == "physical" and path.suffix.lower() in VIDEO_SUFFIXES and path.is_file():
                try:
                    video_fan = detect_fan(brightest_frame(path))
                except (FanError, ValueError):
                    video_fan = None  # each frame's own, where it shows one (an unreadable video fails below)
            for stem, frame in iter_frames([path], every):
                fan_from = None
                if geometry == "physical":
                    fan_from = "video" if video_fan is not None else "frame"
                    try:
                        seg = segmenter.predict_physical(frame, fan=video_fan, depth_mm=depth_mm, face_radius_mm=radius_mm)
                    except FanError as exc:
                        raise FanError(f"{stem}: {exc} (or use --geometry bbox)") from exc
                else:
                    seg = segmenter.predict(frame)
                cv2.imwrite(str(out / f"{stem}_pl.png"), seg.pl.astype(np.uint8) * 255)
                cv2.imwrite(str(out / f"{stem}_rs.png"), seg.rs.astype(np.uint8) * 255)
                cv2.imwrite(str(out / f"{stem}_overlay.png"), overlay_masks(frame, seg.pl, seg.rs))
                min_area = max(int(frame.size * 30 / 65536), 1)  # 30 px at 256 x 256
                cents = {
                    name: [list(ins.centroid_px) for ins in instances_from_mask(mask, min_area)]
                    for name, mask in (("pl", seg.pl), ("rs", seg.rs))
                }
                info = {"size": list(frame.shape), **cents} | ({"fan_from": fan_from} if fan_from else {})
                (out / f"{stem}_centroids.json").write_text(json.dumps(info, indent=1))
                n += 1
                bar.update()
    finally:
        bar.close()  # an error is reported on a line of its own, below the bar
    if n == 0:
        raise ValueError(f"no frames found in {[str(p) for p in paths]}")
    return n
