"""Generate a LUS-Net training set from the simulator (poses as in the paper's data)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..frames import make_T, rot_z
from ..sim import UltrasoundWorld
from ..sim.bmode import BModeSettings
from ..sim.probe import ConvexProbe
from ..sim.subject import Subject
from ..sim.world import WorldConfig
from .data import network_grid

__all__ = ["PoseSampling", "ScannerSampling", "generate_dataset"]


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
    yaw_deg: uniform range of the probe's turn about its beam axis (0: the paper's longitudinal views).
    p_transverse: share of transverse intercostal views: the probe turned 90 deg (+- ``yaw_deg``) to lie
        along an intercostal space, within ``transverse_offset`` rib spacings of its centre, so the pleural
        line crosses the whole sector and no rib shadows it (the other standard LUS view; without such
        frames a network learns that every frame has shadows).
    """

    offset_mm: float = 20.0
    lateral_mm: float = 8.0
    tilt_deg: float = 10.0
    force_n: tuple[float, float] = (2.0, 5.0)
    spaces: tuple[int, ...] = (-1, 0, 1)
    yaw_deg: float = 0.0
    p_transverse: float = 0.0
    transverse_offset: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_transverse <= 1.0:
            raise ValueError(f"PoseSampling: p_transverse={self.p_transverse!r} must be in [0, 1]")
        if not 0.0 <= self.yaw_deg <= 45.0:
            raise ValueError(f"PoseSampling: yaw_deg={self.yaw_deg!r} must be in [0, 45] deg")

    @classmethod
    def randomised(cls) -> "PoseSampling":
        """The views of ``sipnav dataset generate --randomise``: the paper's, turned by up to 10 deg about
        the beam, and 15 % transverse intercostal views."""
        return cls(yaw_deg=10.0, p_transverse=0.15)

    def draw(self, subject: Subject, rng: np.random.Generator) -> tuple[float, float, float]:
        """``(u_mm, v_mm, yaw_rad)`` of one view."""
        space = int(rng.choice(self.spaces))
        yaw = rng.uniform(-self.yaw_deg, self.yaw_deg) if self.yaw_deg > 0 else 0.0
        if self.p_transverse > 0 and rng.uniform() < self.p_transverse:
            du = rng.uniform(-self.transverse_offset, self.transverse_offset) * subject.rib_spacing_mm
            u, yaw = space * subject.rib_spacing_mm + du, yaw + 90.0 * float(rng.choice((-1, 1)))
        else:
            u = space * subject.rib_spacing_mm + rng.uniform(-self.offset_mm, self.offset_mm)
        v = rng.uniform(-self.lateral_mm, self.lateral_mm)
        return float(u), float(v), math.radians(yaw)


@dataclass(frozen=True)
class ScannerSampling:
    """Domain randomisation: every ``chunk`` frames a new probe, scanner setting and tissue look is drawn
    (uniform in each range), the frames are rendered at their physical scale onto the network's grid
    (the default probe's fan, where :meth:`~sipnav.lusnet.infer.Segmenter.predict_physical` puts real
    frames), then passed through what exports do to images (crops of the fan, text and markers, JPEG).

    Attributes
    ----------
    radius_mm, sector_deg, depth_mm, frequency_mhz: the probe.
    gain_db, tgc, dynamic_range_db, focus_mm, bandwidth, speckle_reduction, clutter, near_field_reverb,
        display_gamma: the scanner.
    fat_fraction, pleura_irregularity_mm, comet_tails_per_cm, b_lines: the tissue (b_lines: how many).
    rib_shadow, chest_wall_extra_mm, soft_tissue_echo: the shadows' strength (1 blocks all sound below a rib;
        lower values let part through, so the shadow holds dim speckle), mm added to the subject's chest wall,
        and the chest wall's echogenicity; ``None`` keeps the subject's own (the defaults). :meth:`varied`
        draws faint shadows under thick, bright chest walls at high gain, as some scanners show them.
    p_rib_free: share of extra views placed so that no rib lies in the sector: a narrow, shallow-angled
        sector centred in an intercostal space (``None``: none beyond the transverse views of
        :class:`PoseSampling`), so the network meets frames without any shadow.
    p_default: probability that a chunk keeps the simulator's own probe, scanner and tissue look
        (what the navigation sees), so randomisation widens the training domain without leaving it.
    p_crop, p_text, p_jpeg: probability of each export effect per frame.
    """

    radius_mm: tuple[float, float] = (20.0, 60.0)
    sector_deg: tuple[float, float] = (55.0, 100.0)
    depth_mm: tuple[float, float] = (60.0, 180.0)
    frequency_mhz: tuple[float, float] = (2.0, 6.0)
    gain_db: tuple[float, float] = (-8.0, 8.0)
    tgc: tuple[float, float] = (0.3, 0.9)
    dynamic_range_db: tuple[float, float] = (45.0, 75.0)
    focus_mm: tuple[float, float] = (30.0, 110.0)
    bandwidth: tuple[float, float] = (0.35, 0.8)
    speckle_reduction: tuple[float, float] = (0.0, 1.6)
    clutter: tuple[float, float] = (0.08, 0.4)
    near_field_reverb: tuple[float, float] = (0.0, 0.8)
    display_gamma: tuple[float, float] = (0.7, 1.5)
    fat_fraction: tuple[float, float] = (0.1, 0.6)
    pleura_irregularity_mm: tuple[float, float] = (0.1, 1.0)
    comet_tails_per_cm: tuple[float, float] = (0.0, 1.5)
    b_lines: tuple[int, int] = (0, 3)
    rib_shadow: tuple[float, float] | None = None
    chest_wall_extra_mm: tuple[float, float] | None = None
    soft_tissue_echo: tuple[float, float] | None = None
    p_rib_free: float = 0.0
    chunk: int = 10
    p_default: float = 0.25
    p_crop: float = 0.4
    p_text: float = 0.3
    p_jpeg: float = 0.4

    def __post_init__(self) -> None:
        for key in ("rib_shadow", "chest_wall_extra_mm", "soft_tissue_echo"):
            r = getattr(self, key)
            if r is not None and not (len(r) == 2 and all(math.isfinite(v) for v in r) and 0 <= r[0] <= r[1]):
                raise ValueError(f"ScannerSampling: {key}={r!r} must be None or (low, high) with 0 <= low <= high")
        if self.rib_shadow is not None and self.rib_shadow[1] > 1:
            raise ValueError(f"ScannerSampling: rib_shadow={self.rib_shadow!r} must lie in [0, 1]")
        if not 0.0 <= self.p_rib_free <= 1.0:
            raise ValueError(f"ScannerSampling: p_rib_free={self.p_rib_free!r} must be in [0, 1]")

    @classmethod
    def varied(cls) -> "ScannerSampling":
        """The randomisation with faint shadows (partial transmission), thick echogenic chest walls, high gain
        and more clutter, and 10 % views without a rib in the sector (``dataset generate --shadows varied``)."""
        return cls(gain_db=(-8.0, 12.0), clutter=(0.08, 0.6), rib_shadow=(0.5, 0.97),
                   chest_wall_extra_mm=(0.0, 18.0), soft_tissue_echo=(0.8, 2.2), p_rib_free=0.1)

    def rib_free(self, rng: np.random.Generator) -> bool:
        """Whether this chunk's views are placed with no rib in the sector (drawn per chunk)."""
        return self.p_rib_free > 0 and rng.uniform() < self.p_rib_free

    def draw(self, subject: Subject, rng: np.random.Generator) -> tuple[Subject, WorldConfig]:
        """A subject with another tissue look and a world config with another probe and scanner."""
        def u(r):
            return float(rng.uniform(*r))

        if rng.uniform() < self.p_default:
            return subject, WorldConfig()

        sector = u(self.sector_deg)
        probe = ConvexProbe(radius_mm=u(self.radius_mm), sector_deg=sector, depth_mm=u(self.depth_mm),
                            n_lines=int(round(128 * sector / 70.0)), frequency_mhz=u(self.frequency_mhz))
        bmode = BModeSettings(tgc_compensation=u(self.tgc), focus_mm=u(self.focus_mm), bandwidth=u(self.bandwidth),
                              speckle_reduction=u(self.speckle_reduction), clutter=u(self.clutter),
                              near_field_reverb=u(self.near_field_reverb), display_gamma=u(self.display_gamma),
                              gain_db=u(self.gain_db))
        n_b = int(rng.integers(self.b_lines[0], self.b_lines[1] + 1))
        b_lines = tuple(float(x) for x in rng.uniform(-2.5, 2.5, n_b) * subject.rib_spacing_mm)
        sub = replace(subject, fat_fraction=u(self.fat_fraction), pleura_irregularity_mm=u(self.pleura_irregularity_mm),
                      comet_tails_per_cm=u(self.comet_tails_per_cm), dynamic_range_db=u(self.dynamic_range_db),
                      b_lines_mm=b_lines)
        extra = {}
        if self.rib_shadow is not None:
            extra["rib_shadow"] = u(self.rib_shadow)
        if self.chest_wall_extra_mm is not None:
            extra["chest_wall_thickness_mm"] = subject.chest_wall_thickness_mm + u(self.chest_wall_extra_mm)
        if self.soft_tissue_echo is not None:
            extra["soft_tissue_echo"] = u(self.soft_tissue_echo)
        if extra:
            sub = replace(sub, **extra)
        return sub, WorldConfig(probe=probe, bmode=bmode, geometry=network_grid())

    def export(self, image: np.ndarray, masks: tuple[np.ndarray, np.ndarray], rng: np.random.Generator):
        """What scanners and exports do to a frame: a crop through the fan (the cut part is black and has
        no labels), burnt-in text and markers (labels unchanged: the anatomy is still there), JPEG."""
        img, pl, rs = image.copy(), masks[0].copy(), masks[1].copy()
        h, w = img.shape
        if rng.uniform() < self.p_crop:
            keep = np.ones((h, w), bool)
            side = rng.integers(4)
            cut = int(rng.uniform(0.04, 0.2) * (h if side < 2 else w))
            if side == 0:
                keep[:cut] = False  # through the near field (many exports start below the face)
            elif side == 1:
                keep[h - cut:] = False
            elif side == 2:
                keep[:, :cut] = False
            else:
                keep[:, w - cut:] = False
            img[~keep], pl[~keep], rs[~keep] = 0, False, False
        if rng.uniform() < self.p_text:
            for _ in range(int(rng.integers(1, 4))):
                x, y = int(rng.integers(0, w - 40)), int(rng.integers(8, h))
                text = "".join(rng.choice(list("0123456789 cmHzdBGAIN"), int(rng.integers(3, 9))))
                cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.25, 0.45)),
                            int(rng.integers(150, 256)), 1)
            if rng.uniform() < 0.5:  # a focus or depth marker
                x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
                cv2.drawMarker(img, (x, y), int(rng.integers(150, 256)), cv2.MARKER_TRIANGLE_DOWN, 6, 1)
        if rng.uniform() < self.p_jpeg:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 90))])
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return img, pl, rs


def generate_dataset(
    subjects: list[Subject],
    out: Path,
    per_subject: int,
    seed: int = 0,
    sampling: PoseSampling | None = None,
    progress: bool = True,
    scanner: ScannerSampling | None = None,
) -> Path:
    """Write ``per_subject`` frames per subject to ``out`` in the :mod:`~sipnav.lusnet.data` format.

    ``scanner``: domain randomisation (:class:`ScannerSampling`); default: the simulator's own probe
    and scanner (the paper's data)."""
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
        phase = float(rng.uniform(0, 2 * math.pi))
        world = UltrasoundWorld(subject, seed=seed * 1000 + si, breathing_phase=phase)
        look = subject
        poses = sampling
        for i in range(per_subject):
            if scanner is not None and i % scanner.chunk == 0:
                look, cfg = scanner.draw(subject, rng)
                world = UltrasoundWorld(look, config=cfg, seed=seed * 1000 + si, breathing_phase=phase)
                # a chunk without ribs in the sector: the beam plane along the middle of an intercostal space
                poses = replace(sampling, p_transverse=1.0, transverse_offset=0.1) if scanner.rib_free(rng) else sampling
            u, v, yaw = poses.draw(subject, rng)
            tx, ty = np.radians(rng.uniform(-sampling.tilt_deg, sampling.tilt_deg, 2))
            force = rng.uniform(*sampling.force_n)
            t = rng.uniform(0, 1.0 / subject.breathing_rate_hz)
            delta = world.indentation_for_force(force, u, v, t)
            pose = world.surface_pose(u, v, delta, t, tilt_x_rad=tx, tilt_y_rad=ty)
            if yaw:
                pose = pose @ make_T(rot_z(yaw))
            frame = world.render(pose, t)
            image, pl, rs = frame.image, frame.pl_mask, frame.rs_mask
            if scanner is not None:
                image, pl, rs = scanner.export(image, (pl, rs), rng)
            sid = f"{subject.name}_{i:05d}"
            cv2.imwrite(str(out / "images" / f"{sid}.png"), image)
            cv2.imwrite(str(out / "masks" / f"{sid}_pl.png"), pl.astype(np.uint8) * 255)
            cv2.imwrite(str(out / "masks" / f"{sid}_rs.png"), rs.astype(np.uint8) * 255)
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
                    "yaw_deg": round(math.degrees(yaw), 3),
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
