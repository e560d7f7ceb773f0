"""B-mode image formation for a convex probe on the virtual chest.

Every scan line samples the anatomy (ray-based, in the chest frame, mm):

1. sample points of the probe are placed in the chest with the probe pose;
   depth below the skin is corrected for the probe's indentation
   (:meth:`Chest.undeform_depth`) so the anatomy moves with compression;
2. tissue reflectivity: chest-wall speckle with fascia layers, the ribs'
   hyperechoic superficial surface, the pleural line, the lung's reverberation
   haze, A-lines at multiples of the face-to-pleura range along the line and
   B-lines (ray artefacts that start at the pleura and slide with the lung);
3. propagation: shadows below ribs (cumulative along the line), attenuation
   with partial TGC compensation, beam spread, loss of echo where the face is
   not coupled to the skin;
4. log compression to 8 bit and scan conversion to the fan image.

Ground-truth instance masks for the pleural line (PL) and rib shadows (RS)
come from the same geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .chest import Chest, SpeckleField
from .probe import ConvexProbe, ImageGeometry, ScanConverter

__all__ = ["BModeSettings", "BModeSimulator", "PolarScan", "relabel_left_to_right"]


@dataclass(frozen=True)
class BModeSettings:
    """Scanner settings (lung preset).

    Attributes
    ----------
    tgc_compensation: fraction of the tissue attenuation undone by TGC, in [0, 1].
    display_top_db: echo level (dB re. mean soft tissue) shown as white.
    noise_db: electronic noise level (dB re. mean soft tissue).
    gel_gap_mm: largest face-to-skin gap that gel still couples.
    pl_mask_half_mm: half thickness of the pleural-line ground-truth band.
    """

    tgc_compensation: float = 0.55
    display_top_db: float = 25.0
    noise_db: float = -29.0
    gel_gap_mm: float = 4.0
    pl_mask_half_mm: float = 1.4

    def __post_init__(self) -> None:
        if not 0.0 <= self.tgc_compensation <= 1.0:
            raise ValueError(f"BModeSettings: tgc_compensation={self.tgc_compensation!r} must lie in [0, 1]")
        if not self.gel_gap_mm >= 0:
            raise ValueError(f"BModeSettings: gel_gap_mm={self.gel_gap_mm!r} must be >= 0")
        if not self.pl_mask_half_mm > 0:
            raise ValueError(f"BModeSettings: pl_mask_half_mm={self.pl_mask_half_mm!r} must be > 0")


@dataclass
class PolarScan:
    """One frame before scan conversion, ``(n_lines, n_samples)`` arrays."""

    intensity: np.ndarray  # float32 display intensity in [0, 255]
    pl_label: np.ndarray  # int32 intercostal-space index + offset, 0 = none
    rs_label: np.ndarray  # int32 rib index + offset, 0 = none
    coupling: np.ndarray  # (n_lines,) fraction of the face coupled to the skin
    indentation_mm: np.ndarray  # (n_lines,) face indentation per line


def relabel_left_to_right(labels: np.ndarray) -> np.ndarray:
    """Map arbitrary positive labels to 1..n ordered by mean column (0 stays 0)."""
    values, inverse = np.unique(labels, return_inverse=True)
    inverse = inverse.reshape(labels.shape)
    cols = np.broadcast_to(np.arange(labels.shape[1]), labels.shape)
    mean_col = np.bincount(inverse.ravel(), weights=cols.ravel(), minlength=len(values))
    mean_col /= np.maximum(np.bincount(inverse.ravel(), minlength=len(values)), 1)
    fg = np.nonzero(values > 0)[0]
    lut = np.zeros(len(values), dtype=np.uint8)
    lut[fg[np.argsort(mean_col[fg], kind="stable")]] = np.arange(1, len(fg) + 1)
    return lut[inverse]


class BModeSimulator:
    """Renders B-mode frames and ground-truth masks for one chest and probe."""

    _LABEL_OFFSET = 128  # rib / space indices are shifted to positive labels

    def __init__(
        self,
        chest: Chest,
        speckle: SpeckleField,
        probe: ConvexProbe,
        geometry: ImageGeometry,
        settings: BModeSettings | None = None,
    ) -> None:
        self.chest = chest
        self.speckle = speckle
        self.probe = probe
        self.geometry = geometry
        self.settings = settings or BModeSettings()
        self.converter = ScanConverter(probe, geometry)
        pts = probe.sample_points_mm().astype(np.float32)
        self._pts = pts.reshape(-1, 3)
        self._face = probe.face_points_mm().reshape(-1, 3)
        self._n_elev = 3
        r = probe.ranges_mm.astype(np.float32)
        self._ranges = r
        s = chest.subject
        # Round-trip attenuation, the part TGC does not undo, plus beam spread (amplitude).
        att_db = 2 * s.attenuation_db_cm_mhz * probe.frequency_mhz * (r / 10.0)
        residual_db = (1 - self.settings.tgc_compensation) * att_db
        self._depth_gain = (10 ** (-residual_db / 20) / np.sqrt(1 + r / 60.0)).astype(np.float32)[None, :]

    # ------------------------------------------------------------------------------------
    def face_indentation_mm(self, R: np.ndarray, p_mm: np.ndarray, rise_mm: float) -> np.ndarray:
        """Indentation of the face points below the skin ``(n_lines, n_elev)`` [mm] (< 0: gap)."""
        f = self._face @ R.T + p_mm
        h = self.chest.skin_height_mm(f[:, 0], f[:, 1]) + rise_mm
        return (h - f[:, 2]).reshape(self.probe.n_lines, self._n_elev)

    def polar(self, R: np.ndarray, p_mm: np.ndarray, t: float, noise_rng: np.random.Generator) -> PolarScan:
        """Render one frame on the scan-line grid.

        ``R: (3, 3)``, ``p_mm: (3,)`` is the probe pose in the chest frame
        (translation in mm); ``t`` [s] sets breathing and lung sliding.
        """
        chest, sub, st = self.chest, self.chest.subject, self.settings
        L, S = self.probe.n_lines, self.probe.n_samples
        rise, slide = chest.breathing(t)

        indent = self.face_indentation_mm(R, p_mm, rise)
        coupling = np.clip((indent + st.gel_gap_mm) / 0.5, 0.0, 1.0).mean(axis=1)
        delta = np.maximum(indent[:, self._n_elev // 2], 0.0)

        P = self._pts @ R.T.astype(np.float32) + p_mm.astype(np.float32)
        # Tissue coordinates: foot point on the skin and depth along the skin normal.
        u, v, d_obs = chest.normal_coordinates(P[:, 0].reshape(L, S), P[:, 1].reshape(L, S), P[:, 2].reshape(L, S), rise)
        d = chest.undeform_depth(d_obs, delta[:, None]).astype(np.float32)

        # --- ribs and their shadows -------------------------------------------------------
        half_w = 0.5 * sub.rib_width_mm
        half_t = 0.5 * sub.rib_thickness_mm
        k = chest.nearest_rib(u)
        du_rib = (u - chest.rib_centre_u_mm(k)) / half_w
        q = du_rib * du_rib + ((d - sub.rib_centre_depth_mm) / half_t) ** 2
        in_rib = q < 1.0
        hit = np.logical_or.accumulate(in_rib, axis=1)
        any_hit = hit[:, -1]
        first = np.argmax(in_rib, axis=1)
        rows = np.arange(L)
        rib_of_line = np.where(any_hit, k[rows, first], np.nan)
        top = sub.rib_centre_depth_mm - half_t * np.sqrt(np.clip(1 - du_rib * du_rib, 0, 1))
        s_in = d - top  # depth below the rib's superficial surface

        # --- reflectivity -----------------------------------------------------------------
        d_pl = sub.pleura_depth_mm
        spk = self.speckle.sample(u, v, d)
        # Chest wall: speckle modulated by horizontal muscle/fascia striation.
        streak = self.speckle.sample(u * 0.12, v + 9.0, d * 0.9)
        wall = sub.soft_tissue_echo * spk * (0.35 + 0.45 * streak * streak)
        T = sub.chest_wall_thickness_mm
        for depth, gain, width in ((0.6, 2.0, 0.5), (0.33 * T, 1.0, 0.5), (0.68 * T, 1.4, 0.6)):
            wall = wall * (1.0 + gain * np.exp(-(((d - depth) / width) ** 2)))
        refl = np.where((d >= 0) & (d < d_pl), wall, 0.0)

        # Rib: bright superficial surface, dim interior.
        rib_surface = sub.rib_echo * (0.5 + 0.5 * spk) * np.exp(-np.clip(s_in, 0, None) / 1.2)
        rib_inside = (1.0 - sub.rib_shadow) * sub.soft_tissue_echo * spk
        refl = np.where(in_rib, rib_surface + rib_inside, refl)

        # Pleural line and lung (texture slides with the lung).
        spk_lung = self.speckle.sample(u - slide, v + 16.0, d)
        pleura = sub.pleura_echo * (0.4 + 0.6 * spk_lung) * np.exp(-(((d - d_pl) / 1.1) ** 2))
        below = d > d_pl
        # Face-to-pleura range per line, for the reverberations (A-lines).
        first_pl = np.argmax(d >= d_pl, axis=1)
        reaches = (d >= d_pl).any(axis=1)
        r_pl = np.where(reaches, self._ranges[first_pl], np.inf)[:, None]
        u_pl = u[rows, first_pl] - slide
        b = np.zeros(L, dtype=np.float32)
        for b_u in sub.b_lines_mm:
            b = np.maximum(b, np.exp(-0.5 * ((u_pl - b_u) / 1.6) ** 2))
        b = np.where(reaches, b, 0.0)[:, None]
        r = self._ranges[None, :]
        alines = np.zeros((L, S), dtype=np.float32)
        for m in (2, 3, 4, 5):
            alines += (0.6 ** (m - 2)) * np.exp(-(((r - m * r_pl) / (1.2 + 0.4 * m)) ** 2))
        haze = np.exp(-(d - d_pl) / 45.0)
        lung = sub.lung_echo * spk_lung * haze * (1 - 0.7 * b)
        lung = lung + sub.a_line_strength * sub.pleura_echo * spk_lung * alines * (1 - b) * (0.5 + 0.5 * streak)
        lung = lung + 0.7 * sub.pleura_echo * b * spk_lung * np.exp(-(d - d_pl) / 160.0)
        refl = np.where(below & ~in_rib, lung, refl) + np.where(in_rib, 0.0, pleura)

        # --- propagation ------------------------------------------------------------------
        # rib_shadow is the fraction of the wave the rib stops each way: round trip squares it.
        transmission = (1.0 - sub.rib_shadow) ** 2
        after_rib = hit & ~in_rib
        amp = refl * np.where(after_rib, transmission, 1.0)
        # Side-lobe / multipath clutter that fills shadows with a dim haze.
        amp = amp + np.where(d > 0, 0.1 * sub.soft_tissue_echo * spk_lung, 0.0)
        amp = amp * self._depth_gain * coupling[:, None].astype(np.float32)
        noise_amp = 10 ** (st.noise_db / 20)
        noise = noise_rng.rayleigh(noise_amp, size=(L, S)).astype(np.float32)
        env = amp + noise
        db = 20 * np.log10(env + 1e-6) + sub.gain_db
        lo = st.display_top_db - sub.dynamic_range_db
        intensity = np.clip((db - lo) / sub.dynamic_range_db, 0.0, 1.0) * 255.0
        # The scanner's speckle-reduction filter: a light smoothing on the line grid.
        intensity = cv2.GaussianBlur(intensity.astype(np.float32), (3, 3), 0.7)

        # --- ground truth -----------------------------------------------------------------
        seen = (coupling > 0.5)[:, None]
        space = chest.intercostal_space(u)
        pl_band = (np.abs(d - d_pl) < st.pl_mask_half_mm) & ~hit & seen
        pl_label = np.where(pl_band, space + self._LABEL_OFFSET, 0).astype(np.int32)
        rs_region = hit & (s_in > -0.5) & seen
        rs_label = np.where(rs_region, rib_of_line[:, None] + self._LABEL_OFFSET, 0)
        rs_label = np.nan_to_num(rs_label).astype(np.int32)
        return PolarScan(intensity.astype(np.float32), pl_label, rs_label, coupling, delta)

    def render(
        self, R: np.ndarray, p_mm: np.ndarray, t: float, noise_rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, PolarScan]:
        """Scan-converted ``(image uint8, pl_instances uint8, rs_instances uint8, polar)``."""
        scan = self.polar(R, p_mm, t, noise_rng)
        image = np.clip(self.converter.image(scan.intensity) + 0.5, 0, 255).astype(np.uint8)
        pl = relabel_left_to_right(self.converter.labels(scan.pl_label))
        rs = relabel_left_to_right(self.converter.labels(scan.rs_label))
        return image, pl, rs, scan

