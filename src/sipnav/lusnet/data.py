"""LUS segmentation data set on disk: PNG images, one PNG mask per class, a manifest.

Layout (real labelled data can be put in the same form)::

    DIR/manifest.csv          id,subject,image,pl,rs[,u_mm,tilt_x_deg,tilt_y_deg,force_n,t_s,seed]
    DIR/images/<id>.png       8-bit grey B-mode image
    DIR/masks/<id>_pl.png     0/255 pleural-line mask, same size as the image
    DIR/masks/<id>_rs.png     0/255 rib-shadow mask

Paths in the manifest are relative to DIR. :func:`read_manifest` and
:class:`SegmentationDataset` check everything once and raise
:class:`DatasetError` (a ``ValueError``) naming the row, file and problem.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..sim.probe import ConvexProbe, ImageGeometry

__all__ = ["network_grid", "row_scale", "DatasetError", "Sample", "read_manifest", "load_sample", "SegmentationDataset", "REQUIRED_COLUMNS"]

REQUIRED_COLUMNS = ("id", "subject", "image", "pl", "rs")


class DatasetError(ValueError):
    """A data set on disk is malformed."""


@dataclass(frozen=True)
class Sample:
    """One manifest row with resolved paths."""

    id: str
    subject: str
    image: Path
    pl: Path
    rs: Path
    meta: dict


def read_manifest(root: str | Path, subjects: list[str] | None = None) -> list[Sample]:
    """Rows of ``root/manifest.csv`` (optionally only some subjects), files checked to exist."""
    root = Path(root)
    path = root / "manifest.csv"
    if not path.is_file():
        raise DatasetError(f"data set {str(root)!r}: missing manifest.csv")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise DatasetError(f"{path}: missing column(s) {missing}; expected at least {list(REQUIRED_COLUMNS)}")
        rows = list(reader)
    out = []
    for n, row in enumerate(rows, start=2):
        if subjects is not None and row["subject"] not in subjects:
            continue
        files = {k: root / row[k] for k in ("image", "pl", "rs")}
        for k, f in files.items():
            if not f.is_file():
                raise DatasetError(f"{path}: line {n} (id {row['id']!r}): {k} file {str(f)!r} does not exist")
        meta = {k: v for k, v in row.items() if k not in REQUIRED_COLUMNS}
        out.append(Sample(row["id"], row["subject"], files["image"], files["pl"], files["rs"], meta))
    if subjects is not None:
        found = {s.subject for s in out}
        absent = [s for s in subjects if s not in found]
        if absent:
            raise DatasetError(f"data set {str(root)!r}: no rows for subject(s) {absent}")
    if not out:
        raise DatasetError(f"data set {str(root)!r}: no samples")
    return out


def _read_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{str(path)!r} is not a readable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def load_sample(sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """``(image (H, W) uint8, masks (2, H, W) uint8 in {0, 1})`` of one sample, checked."""
    img = _read_grey(sample.image)
    if img.dtype != np.uint8:
        raise DatasetError(f"{str(sample.image)!r}: expected an 8-bit image, got {img.dtype}")
    masks = []
    for name, path in (("pl", sample.pl), ("rs", sample.rs)):
        m = _read_grey(path)
        if m.shape != img.shape:
            raise DatasetError(f"{str(path)!r}: {name} mask is {m.shape}, image is {img.shape}")
        values = np.unique(m)
        if not set(values.tolist()) <= {0, 255} and not set(values.tolist()) <= {0, 1}:
            raise DatasetError(f"{str(path)!r}: {name} mask is not binary (values {values[:8].tolist()}...)")
        masks.append((m > 0).astype(np.uint8))
    return img, np.stack(masks)


class SegmentationDataset:
    """PyTorch-style data set: ``(image (1, H, W) float32 [0, 1], masks (2, H, W) float32)``.

    Loads all samples once (and checks them) at construction, and resizes them once:
    ``size`` is the network's working resolution; with ``physical`` each frame's fan is found
    and resampled to the simulator probe's grid in mm (real frames of any scanner and size),
    otherwise the image is resized as it is (simulated sets are on that grid already).
    ``augment`` is a callable ``(image, masks, rng) -> (image, masks)`` on uint8 arrays.
    """

    def __init__(self, samples: list[Sample], size: tuple[int, int] = (256, 256), augment=None, seed: int = 0,
                 physical: bool = False) -> None:
        self.samples = samples
        self.size = size
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.physical = physical
        self._cache = []
        for s in samples:
            img, masks = load_sample(s)
            if physical:  # a scanner frame: its fan onto the network's probe-frame grid in mm, once
                img, masks = _to_network_grid(img, masks, size, s)
            elif img.shape != tuple(size):
                img = cv2.resize(img, size[::-1], interpolation=cv2.INTER_AREA)
                masks = np.stack([cv2.resize(m, size[::-1], interpolation=cv2.INTER_NEAREST) for m in masks])
            self._cache.append((img, masks))

    def __len__(self) -> int:
        return len(self._cache)

    def __getitem__(self, i: int):
        import torch

        img, masks = self._cache[i]
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            img, masks = self.augment(img, masks, rng)
        x = torch.from_numpy(img.astype(np.float32) / 255.0)[None]
        y = torch.from_numpy(masks.astype(np.float32))
        return x, y


def network_grid(size: tuple[int, int] = (256, 256)) -> ImageGeometry:
    """The probe-frame grid LUS-Net works on: the simulator's default probe's fan at ``size`` ``(h, w)``.
    Real frames are resampled onto it (:func:`sipnav.perception.fan.resample_to_grid`) and randomised
    simulated frames rendered onto it."""
    return ImageGeometry.for_probe(ConvexProbe(), size[1], size[0])


def _to_network_grid(img: np.ndarray, masks: np.ndarray, size: tuple[int, int], sample: Sample):
    from ..perception.fan import Fan, FanError, detect_fan, resample_to_grid

    geometry = network_grid(size)
    try:  # the fan the manifest names (the clip's, which labels were drawn in), else the frame's own
        fan = Fan.from_row(sample.meta, img.shape) or detect_fan(img)
    except FanError as exc:
        raise DatasetError(f"{str(sample.image)!r}: {exc}") from exc
    scale = row_scale(sample)
    grid, _ = resample_to_grid(img, fan, geometry, **scale)
    out = [resample_to_grid(m * 255, fan, geometry, **scale)[0] > 127 for m in masks]
    return grid, np.stack(out).astype(np.uint8)


def row_scale(sample: Sample) -> dict[str, float]:
    """The scale a manifest row gives its frame: ``{"depth_mm": ...}`` or ``{"face_radius_mm": ...}`` from its
    ``depth_mm`` / ``face_radius_mm`` columns (``sipnav dataset import --depth-mm``), else ``{}`` (the fan's
    default scale)."""
    out = {}
    for key in ("depth_mm", "face_radius_mm"):
        raw = sample.meta.get(key, "")
        if raw in ("", None):
            continue
        try:
            value = float(raw)
        except ValueError:
            raise DatasetError(f"{sample.id}: {key}={raw!r} is not a number") from None
        if not (np.isfinite(value) and value > 0):
            raise DatasetError(f"{sample.id}: {key}={raw!r}, expected a positive number of mm")
        out[key] = value
    if len(out) == 2:
        raise DatasetError(f"{sample.id}: both depth_mm and face_radius_mm are given; the scale comes from one")
    return out
