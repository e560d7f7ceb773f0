"""Bring your own labels: import a folder of images and one mask folder per class into sipnav's layout.

Common layout of labelled ultrasound sets::

    images/<stem>.png|jpg|bmp|tif
    pl_masks/<stem><pl_suffix>.png       e.g. suffix "-pleural_line", or none
    rs_masks/<stem><rs_suffix>.png

Masks are matched to images by file stem (plus the class's optional suffix); a missing
mask is an empty class (nothing of it in that image). Subject ids come from a regular
expression on the image stem (its first group, or the whole match), so leave-one-subject-out
and splits by person work on the result. Images keep their size; the training set resizes
them once when it loads them (:class:`~sipnav.lusnet.data.SegmentationDataset`).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import cv2
import numpy as np

from .data import DatasetError

__all__ = ["IMAGE_SUFFIXES", "import_dataset"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _read(path: Path, what: str) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{what} {str(path)!r} is not a readable image (corrupt or not an image)")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _files(folder: Path, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise DatasetError(f"{what}: {str(folder)!r} is not a folder")
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in IMAGE_SUFFIXES:
            if p.stem in out:
                raise DatasetError(f"{what}: {out[p.stem].name!r} and {p.name!r} have one stem: which is meant?")
            out[p.stem] = p
    return out


def import_dataset(
    images: str | Path,
    out: str | Path,
    pl_masks: str | Path | None = None,
    rs_masks: str | Path | None = None,
    pl_suffix: str = "",
    rs_suffix: str = "",
    subject_pattern: str | None = None,
    default_subject: str = "imported",
    mask_threshold: int | None = None,
    scale: dict[str, float] | None = None,
) -> list[dict]:
    """Write ``out/images``, ``out/masks`` and ``out/manifest.csv`` from a labelled folder; returns the rows.

    ``mask_threshold``: masks with more than two grey levels (JPEG, anti-aliased drawings) are binarised at
    ``value > mask_threshold``; each row's ``mask_grey_px`` counts the pixels that were neither black nor the
    mask's brightest level (the ones the threshold decided). Without it such a mask is an error.
    ``scale``: ``{"depth_mm": ...}`` or ``{"face_radius_mm": ...}`` written to every row, so that training and
    evaluation read the frames at that scale.

    Raises :class:`DatasetError` naming the file and the problem: an empty image folder, a
    corrupt file, a mask of another size or not binary (without a threshold), a mask folder of which no file
    matches any image (the layout or suffix does not match), a subject pattern that does not match."""
    images, out = Path(images), Path(out)
    imgs = _files(images, "images")
    if not imgs:
        raise DatasetError(f"images: {str(images)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    if pl_masks is None and rs_masks is None:
        raise DatasetError("import: give at least one mask folder (pl_masks or rs_masks)")
    if mask_threshold is not None and (isinstance(mask_threshold, bool) or not isinstance(mask_threshold, int)
                                       or not 0 <= mask_threshold < 255):
        raise DatasetError(f"mask_threshold={mask_threshold!r}: expected an integer grey level in [0, 254]")
    pattern = None
    if subject_pattern:
        try:
            pattern = re.compile(subject_pattern)
        except re.error as exc:
            raise DatasetError(f"subject_pattern={subject_pattern!r} is not a regular expression: {exc}") from exc
    masks: dict[str, dict[str, Path]] = {}
    for name, folder, suffix in (("pl", pl_masks, pl_suffix), ("rs", rs_masks, rs_suffix)):
        if folder is None:
            masks[name] = {}
            continue
        files = _files(Path(folder), f"{name} masks")
        matched = {}
        for stem, p in files.items():
            if suffix and not stem.endswith(suffix):
                continue
            key = stem[: len(stem) - len(suffix)] if suffix else stem
            if key in imgs:
                matched[key] = p
        if files and not matched:
            example = next(iter(files))
            raise DatasetError(
                f"{name} masks in {str(folder)!r}: none of {len(files)} files matches an image stem with suffix "
                f"{suffix!r} (e.g. {example!r} vs image {next(iter(imgs))!r}): the layout does not match")
        masks[name] = matched
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rows, ids = [], {}
    for stem, path in imgs.items():
        img = _read(path, "image")
        subject = default_subject
        if pattern is not None:
            m = pattern.search(stem)
            if m is None:
                raise DatasetError(f"image {path.name!r}: subject_pattern {subject_pattern!r} does not match its stem")
            subject = m.group(1) if m.groups() else m.group(0)
        sid = re.sub(r"[^A-Za-z0-9_.-]", "_", stem)
        if sid in ids:
            raise DatasetError(f"images {ids[sid]!r} and {path.name!r} map to one id {sid!r}: rename one")
        ids[sid] = path.name
        row = {"id": sid, "subject": subject, "image": f"images/{sid}.png"}
        cv2.imwrite(str(out / row["image"]), img)
        grey = 0
        for name in ("pl", "rs"):
            mask = np.zeros_like(img)
            if stem in masks[name]:
                m = _read(masks[name][stem], f"{name} mask")
                if m.shape != img.shape:
                    raise DatasetError(f"{name} mask {str(masks[name][stem])!r} is {m.shape[1]} x {m.shape[0]}, "
                                       f"its image {path.name!r} is {img.shape[1]} x {img.shape[0]}")
                values = np.unique(m)
                if len(values) > 2 or (mask_threshold is not None and len(values) == 2 and values[0] != 0):
                    if mask_threshold is None:
                        raise DatasetError(f"{name} mask {str(masks[name][stem])!r} is not binary "
                                           f"({len(values)} grey levels, e.g. a JPEG): give a threshold "
                                           "(--mask-threshold, e.g. 127)")
                    grey += int(np.count_nonzero((m > 0) & (m < m.max())))
                    mask = (m > mask_threshold).astype(np.uint8) * 255
                else:
                    mask = (m > 0).astype(np.uint8) * 255
            row[name] = f"masks/{row['id']}_{name}.png"
            cv2.imwrite(str(out / row[name]), mask)
        row["source_file"] = str(path)
        row["mask_grey_px"] = grey
        row |= dict(scale or {})
        rows.append(row)
    with (out / "manifest.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return rows
