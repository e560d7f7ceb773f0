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

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ._kernels import Anatomy, face_force, face_indentation, lateral_blur, scan_labels, tissue_echo
from .chest import Chest, SpeckleField
from .probe import ConvexProbe, ImageGeometry, ScanConverter

__all__ = ["BModeSettings", "BModeSimulator", "PolarScan"]

#: Labels of the polar ground truth lie in [0, _MAX_LABEL) (rib / space index + BModeSimulator._LABEL_OFFSET).
_MAX_LABEL = 1 << 12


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
    bandwidth: fractional -6 dB bandwidth of the pulse (its length sets the axial resolution).
    focus_mm, aperture_mm: transmit focus depth and active aperture (the lateral beam width:
        narrowest at the focus, wider off it).
    display_gamma: the scanner's display map (grey = compressed level ** gamma).
    gain_db: receive gain added to the subject's.
    near_field_reverb: strength of the reverberation bands just below the face.
    speckle_reduction: width [samples] of the scanner's smoothing of the compressed image (0 = none).
    clutter: level of the side-lobe and multipath haze (re. soft tissue) that fills the shadows.
    """

    tgc_compensation: float = 0.55
    display_top_db: float = 25.0
    noise_db: float = -29.0
    gel_gap_mm: float = 4.0
    pl_mask_half_mm: float = 1.4
    bandwidth: float = 0.5
    focus_mm: float = 60.0
    aperture_mm: float = 20.0
    display_gamma: float = 1.0
    gain_db: float = 0.0
    near_field_reverb: float = 0.25
    speckle_reduction: float = 0.8
    clutter: float = 0.18

    def __post_init__(self) -> None:
        for key in ("bandwidth", "focus_mm", "aperture_mm", "display_gamma"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"BModeSettings: {key}={value!r} must be a finite number > 0")
        for key in ("near_field_reverb", "speckle_reduction", "clutter"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"BModeSettings: {key}={value!r} must be a finite number >= 0")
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


@functools.lru_cache(maxsize=4)
def _scatter_table(seed: int) -> np.ndarray:
    """2^20 complex Gaussian scatterers (8 MiB) for a seed, indexed by a hash of the tissue cell.

    A 2^16 table (512 KiB, in a core's L2 cache) made a frame 0.5 ms faster in a navigation, but the hash's low
    16 bits repeat scatterers often enough to move the photometric baseline's end point (0.25-0.5 deg from a
    3 mm offset on three seeds, against 0.01-0.15 deg with this table): measured and not taken."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CA77]))
    table = (rng.standard_normal(1 << 20) + 1j * rng.standard_normal(1 << 20)) / np.sqrt(2)
    table = table.astype(np.complex64)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=1)
def _noise_table() -> np.ndarray:
    """4 M complex Gaussian values (32 MiB); a frame's electronic noise is a random stretch of it."""
    rng = np.random.default_rng(np.random.SeedSequence([0x401CE]))
    table = ((rng.standard_normal(1 << 22) + 1j * rng.standard_normal(1 << 22)) / np.sqrt(2)).astype(np.complex64)
    table.setflags(write=False)
    return table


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
        seed: int = 0,
    ) -> None:
        self.chest = chest
        self.speckle = speckle
        self.probe = probe
        self.geometry = geometry
        self.settings = settings or BModeSettings()
        self.converter = ScanConverter(probe, geometry)
        self._face = np.ascontiguousarray(probe.face_points_mm().reshape(-1, 3), dtype=float)
        self._n_elev = 3
        r = probe.ranges_mm.astype(np.float32)
        self._ranges = r
        s = chest.subject
        # Round-trip attenuation, the part TGC does not undo, plus beam spread (amplitude).
        att_db = 2 * s.attenuation_db_cm_mhz * probe.frequency_mhz * (r / 10.0)
        residual_db = (1 - self.settings.tgc_compensation) * att_db
        self._depth_gain = (10 ** (-residual_db / 20) / np.sqrt(1 + r / 60.0)).astype(np.float32)[None, :]
        # Point-spread function on the scan-line grid (c = 1.54 mm/us).
        st = self.settings
        lam = 1.54 / probe.frequency_mhz
        dr = probe.depth_mm / probe.n_samples
        pulse_fwhm_mm = 1.54 / (2.0 * st.bandwidth * probe.frequency_mhz)
        self._axial_sigma = pulse_fwhm_mm / 2.355 / dr  # [samples]
        f_number = st.focus_mm / st.aperture_mm
        w_focus = 1.02 * lam * f_number  # lateral FWHM at the focus [mm]
        dof = 7.0 * lam * f_number**2  # depth of field [mm]
        width = w_focus * np.sqrt(1.0 + ((r - st.focus_mm) / dof) ** 2)
        spacing = np.radians(probe.sector_deg) / max(probe.n_lines - 1, 1) * (probe.radius_mm + r)
        sigma_lines = np.clip(width / 2.355 / spacing, 0.3, 12.0)
        self.lateral_fwhm_mm = width.astype(np.float32)
        levels = np.geomspace(sigma_lines.min(), sigma_lines.max() * 1.0001, 4) if np.ptp(sigma_lines) > 1e-3 else \
            np.array([sigma_lines.min()])
        k = np.clip(np.searchsorted(levels, sigma_lines) - 1, 0, max(len(levels) - 2, 0))
        if len(levels) == 1:
            weights = np.ones((1, len(r)))
        else:  # each depth blends the two levels around its width
            t = np.clip((sigma_lines - levels[k]) / (levels[k + 1] - levels[k]), 0, 1)
            weights = np.stack([np.where(k == j, 1 - t, 0) + np.where(k + 1 == j, t, 0) for j in range(len(levels))])
        self._lat_w1 = weights.astype(np.float32)  # (levels, S); interleaved twice for complex fields
        self._lat_w2 = np.repeat(self._lat_w1, 2, axis=1)
        self._lat_half = np.array([int(np.ceil(3 * sig)) for sig in levels], np.int64)
        self._lat_taps = np.zeros((len(levels), 2 * int(self._lat_half.max()) + 1))
        for j, sig in enumerate(levels):
            self._lat_taps[j, :2 * self._lat_half[j] + 1] = cv2.getGaussianKernel(2 * int(self._lat_half[j]) + 1,
                                                                                  float(sig))[:, 0]
        # Diffuse scatterers are white: a Gaussian of width sigma (unit sum) keeps 1 / sqrt(2 sqrt(pi) sigma) of
        # their amplitude. Undo that per depth, so speckle brightness does not depend on the beam (a specular,
        # coherent reflector keeps its amplitude under a unit-sum kernel).
        ax = self._axial_sigma if self._axial_sigma >= 0.3 else None
        g = np.sqrt(2 * np.sqrt(np.pi) * sigma_lines) * (np.sqrt(2 * np.sqrt(np.pi) * ax) if ax else 1.0)
        self._diffuse_gain = g.astype(np.float32)[None, :]
        self._table = _scatter_table(int(seed))
        # what the tissue kernel reads (sipnav.sim._kernels.tissue_echo)
        self._pts = np.ascontiguousarray(probe.sample_points_mm(), dtype=float)
        self._ranges64 = r.astype(float)
        self._near = (st.near_field_reverb * np.exp(-self._ranges64 / 6.0)
                      * (0.6 + 0.4 * np.cos(2 * np.pi * self._ranges64 / 2.6)))
        self._anatomy = Anatomy(**{key: float(value) for key, value in dict(
            a_u=chest._a_u, a_v=chest._a_v, k_uv=chest._k_uv, wall_mm=s.chest_wall_thickness_mm,
            rib_compliance=chest.rib_compliance, rib_spacing=s.rib_spacing_mm, rib_half_w=0.5 * s.rib_width_mm,
            rib_half_t=0.5 * s.rib_thickness_mm, rib_depth=s.rib_centre_depth_mm, rib_shadow=s.rib_shadow,
            rib_echo=s.rib_echo, pleura_depth=s.pleura_depth_mm, pleura_echo=s.pleura_echo,
            pleura_irregularity=s.pleura_irregularity_mm, soft_echo=s.soft_tissue_echo, lung_echo=s.lung_echo,
            a_line=s.a_line_strength, fat_fraction=s.fat_fraction, comets_per_cm=s.comet_tails_per_cm,
            clutter=st.clutter * s.soft_tissue_echo, pl_mask_half=st.pl_mask_half_mm,
            label_offset=self._LABEL_OFFSET).items()})
        self._b_lines = np.asarray(s.b_lines_mm, dtype=float).reshape(-1)
        self._spk_inv_spacing = np.array([1.0 / h for h in speckle.spacing_mm])
        self._spk_log2 = np.array(speckle.shape_log2, dtype=np.int64)
        self._label_index = self.converter.nearest_index()

    # --- beam formation helpers -----------------------------------------------------------
    def _axial(self, field: np.ndarray) -> np.ndarray:
        """The pulse: Gaussian along each line (complex, as two channels)."""
        sig = self._axial_sigma
        if sig < 0.3:
            return field
        L, S = field.shape
        two = np.ascontiguousarray(field, np.complex64).view(np.float32).reshape(L, S, 2)
        k = 2 * int(np.ceil(3 * sig)) + 1
        return cv2.GaussianBlur(two, (k, 1), sigmaX=sig, sigmaY=1e-6).reshape(L, 2 * S).view(np.complex64)

    def _lateral(self, field: np.ndarray) -> np.ndarray:
        """The beam: Gaussian across the lines, as wide as the beam at each depth (blend of a few widths)."""
        if np.iscomplexobj(field):  # real and imaginary parts interleaved along the samples
            two = np.ascontiguousarray(field, np.complex64).view(np.float32)
            return lateral_blur(two, self._lat_w2, self._lat_taps, self._lat_half).view(np.complex64)
        return lateral_blur(np.ascontiguousarray(field, np.float32), self._lat_w1, self._lat_taps, self._lat_half)

    def _noise(self, rng: np.random.Generator, L: int, S: int) -> np.ndarray:
        """Electronic noise: complex Gaussian, a random stretch of a long table (fresh per frame)."""
        table = _noise_table()
        start = int(rng.integers(len(table) - L * S))
        return table[start:start + L * S].reshape(L, S)

    # ------------------------------------------------------------------------------------
    @staticmethod
    def _pose(R: np.ndarray, p_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``R (3, 3)``, ``p_mm (3,)`` as contiguous float64 for the kernels (which do not check shapes)."""
        R, p_mm = np.ascontiguousarray(R, float), np.ascontiguousarray(p_mm, float)
        if R.shape != (3, 3) or p_mm.shape != (3,):
            raise ValueError(f"R must be (3, 3) and p_mm (3,), got shapes {R.shape} and {p_mm.shape}")
        return R, p_mm

    def face_indentation_mm(self, R: np.ndarray, p_mm: np.ndarray, rise_mm: float) -> np.ndarray:
        """Indentation of the face points below the skin ``(n_lines, n_elev)`` [mm] (< 0: gap)."""
        an = self._anatomy
        R, p_mm = self._pose(R, p_mm)
        return face_indentation(self._face, R, p_mm, float(rise_mm), an.a_u, an.a_v,
                                an.k_uv).reshape(self.probe.n_lines, self._n_elev)

    def face_force_n(self, R: np.ndarray, p_mm: np.ndarray, rise_mm: float, stiffness: float) -> float:
        """Hertz-like axial force [N] of the face's indentation (:meth:`face_indentation_mm` into
        :meth:`~sipnav.sim.sensors.ForceModel.contact_force_n`, in one kernel)."""
        an = self._anatomy
        R, p_mm = self._pose(R, p_mm)
        return float(face_force(self._face, R, p_mm, float(rise_mm), an.a_u, an.a_v, an.k_uv, float(stiffness)))

    def polar(self, R: np.ndarray, p_mm: np.ndarray, t: float, noise_rng: np.random.Generator) -> PolarScan:
        """Render one frame on the scan-line grid.

        ``R: (3, 3)``, ``p_mm: (3,)`` is the probe pose in the chest frame
        (translation in mm); ``t`` [s] sets breathing and lung sliding.
        """
        sub, st = self.chest.subject, self.settings
        L, S = self.probe.n_lines, self.probe.n_samples
        rise, slide = self.chest.breathing(t)

        indent = self.face_indentation_mm(R, p_mm, rise)
        coupling = np.clip((indent + st.gel_gap_mm) / 0.5, 0.0, 1.0).mean(axis=1)
        delta = np.maximum(indent[:, self._n_elev // 2], 0.0)

        # Tissue, ribs, pleura, lung artefacts and ground truth per sample (sipnav.sim._kernels.tissue_echo).
        echo = np.empty((L, S), np.complex64)
        haze = np.empty((L, S), np.complex64)
        trans = np.empty((L, S), np.float32)
        pl_label = np.empty((L, S), np.int32)
        rs_label = np.empty((L, S), np.int32)
        spk = self.speckle
        tissue_echo(self._pts, np.ascontiguousarray(R, float), np.ascontiguousarray(p_mm, float), float(rise),
                    float(slide), delta, coupling > 0.5, self._ranges64, self._near, self._diffuse_gain[0],
                    self._anatomy, self._b_lines, spk.values, self._spk_inv_spacing, self._spk_log2, self._table,
                    echo, haze, trans, pl_label, rs_label)

        # --- propagation and beam formation: the PSF's blur on the scan-line grid ----------
        trans = self._lateral(trans)  # the beam's width softens the shadow's edges
        field = np.multiply(echo, trans, out=echo)
        field += haze  # haze: side-lobe / multipath clutter, fills the shadows with a dim haze
        rf = self._axial(field)
        rf = self._lateral(rf)
        env = np.abs(rf)
        env *= self._depth_gain
        env *= coupling[:, None].astype(np.float32)
        env = np.abs(env + np.float32(10 ** (st.noise_db / 20)) * self._noise(noise_rng, L, S))
        env += np.float32(1e-6)
        db = np.log10(env, out=env)
        db *= np.float32(20.0)
        # level re. the bottom of the displayed range, in units of the range: [0, 1]
        lo = st.display_top_db - sub.dynamic_range_db
        db += np.float32(sub.gain_db + st.gain_db - lo)
        db *= np.float32(1.0 / sub.dynamic_range_db)
        x = np.clip(db, 0.0, 1.0, out=db)
        if st.speckle_reduction > 0:  # the scanner's smoothing of the compressed image
            sr = st.speckle_reduction
            x = cv2.GaussianBlur(x, (2 * int(np.ceil(2 * sr)) + 1, 3), sigmaX=sr, sigmaY=0.6)
        intensity = (x * 255.0 if st.display_gamma == 1.0 else (x ** st.display_gamma) * 255.0).astype(np.float32)
        return PolarScan(intensity, pl_label, rs_label, coupling, delta)

    def render(
        self, R: np.ndarray, p_mm: np.ndarray, t: float, noise_rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, PolarScan]:
        """Scan-converted ``(image uint8, pl_instances uint8, rs_instances uint8, polar)``."""
        scan = self.polar(R, p_mm, t, noise_rng)
        image = self.converter.image(scan.intensity)
        image += 0.5
        image = np.clip(image, 0, 255, out=image).astype(np.uint8)
        pl = scan_labels(scan.pl_label, self._label_index, _MAX_LABEL)
        rs = scan_labels(scan.rs_label, self._label_index, _MAX_LABEL)
        return image, pl, rs, scan

