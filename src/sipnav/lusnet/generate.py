"""Generate a LUS-Net training set from the simulator (poses as in the paper's data)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..sim import UltrasoundWorld
from ..sim.subject import Subject

__all__ = ["PoseSampling", "generate_dataset"]


@dataclass(frozen=True)
class PoseSampling:
    """Views at and near the SIP.

    Attributes
    ----------
    offset_mm: uniform range of the cranio-caudal offset from an intercostal space's centre.
    lateral_mm: uniform range of the lateral offset.
    tilt_deg: uniform range of tilt about the probe's x and y axes.
    force_n: uniform range of the contact force.
    spaces: intercostal spaces drawn from (0 = the SIP's).
    """

    offset_mm: float = 20.0
    lateral_mm: float = 8.0
    tilt_deg: float = 10.0
    force_n: tuple[float, float] = (2.0, 5.0)
    spaces: tuple[int, ...] = (-1, 0, 1)


def generate_dataset(
    subjects: list[Subject],
    out: Path,
    per_subject: int,
    seed: int = 0,
    sampling: PoseSampling | None = None,
    progress: bool = True,
) -> Path:
    """Write ``per_subject`` frames per subject to ``out`` in the :mod:`~sipnav.lusnet.data` format."""
    from tqdm import tqdm

    if per_subject < 1:
        raise ValueError(f"per_subject={per_subject!r} must be >= 1")
    sampling = sampling or PoseSampling()
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rows = []
    bar = tqdm(total=per_subject * len(subjects), desc="generate", unit="img", disable=not progress)
    for si, subject in enumerate(subjects):
        rng = np.random.default_rng([seed, si])
        world = UltrasoundWorld(subject, seed=seed * 1000 + si, breathing_phase=float(rng.uniform(0, 2 * math.pi)))
        for i in range(per_subject):
            space = int(rng.choice(sampling.spaces))
            u = space * subject.rib_spacing_mm + rng.uniform(-sampling.offset_mm, sampling.offset_mm)
            v = rng.uniform(-sampling.lateral_mm, sampling.lateral_mm)
            tx, ty = np.radians(rng.uniform(-sampling.tilt_deg, sampling.tilt_deg, 2))
            force = rng.uniform(*sampling.force_n)
            t = rng.uniform(0, 1.0 / subject.breathing_rate_hz)
            delta = world.indentation_for_force(force, u, v, t)
            frame = world.render(world.surface_pose(u, v, delta, t, tilt_x_rad=tx, tilt_y_rad=ty), t)
            sid = f"{subject.name}_{i:05d}"
            cv2.imwrite(str(out / "images" / f"{sid}.png"), frame.image)
            cv2.imwrite(str(out / "masks" / f"{sid}_pl.png"), frame.pl_mask.astype(np.uint8) * 255)
            cv2.imwrite(str(out / "masks" / f"{sid}_rs.png"), frame.rs_mask.astype(np.uint8) * 255)
            rows.append(
                {
                    "id": sid,
                    "subject": subject.name,
                    "image": f"images/{sid}.png",
                    "pl": f"masks/{sid}_pl.png",
                    "rs": f"masks/{sid}_rs.png",
                    "u_mm": round(u, 3),
                    "v_mm": round(v, 3),
                    "tilt_x_deg": round(math.degrees(tx), 3),
                    "tilt_y_deg": round(math.degrees(ty), 3),
                    "force_n": round(force, 3),
                    "t_s": round(t, 4),
                    "seed": world.seed,
                }
            )
            bar.update()
    bar.close()
    manifest = out / "manifest.csv"
    with manifest.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return manifest
