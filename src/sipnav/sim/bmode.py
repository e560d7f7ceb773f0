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


def relabel_left_to_right(labels: np.ndarray) -> np.ndarray:
    """Map arbitrary positive labels to 1..n ordered by mean column (0 stays 0)."""
    lab = np.asarray(labels)
    if lab.size and int(lab.min()) >= 0 and int(lab.max()) < 4096:  # small labels: counting, no sort
        flat = lab.ravel().astype(np.intp)
        cols = np.broadcast_to(np.arange(lab.shape[1]), lab.shape).ravel()
        count = np.bincount(flat)
        mean_col = np.bincount(flat, weights=cols) / np.maximum(count, 1)
        fg = np.nonzero(count[1:])[0] + 1
        lut = np.zeros(len(count), dtype=np.uint8)
        lut[fg[np.argsort(mean_col[fg], kind="stable")]] = np.arange(1, len(fg) + 1)
        return lut[flat].reshape(lab.shape)
    values, inverse = np.unique(lab, return_inverse=True)
    inverse = inverse.reshape(lab.shape)
    cols = np.broadcast_to(np.arange(lab.shape[1]), lab.shape)
    mean_col = np.bincount(inverse.ravel(), weights=cols.ravel(), minlength=len(values))
    mean_col /= np.maximum(np.bincount(inverse.ravel(), minlength=len(values)), 1)
    fg = np.nonzero(values > 0)[0]
    lut = np.zeros(len(values), dtype=np.uint8)
    lut[fg[np.argsort(mean_col[fg], kind="stable")]] = np.arange(1, len(fg) + 1)
    return lut[inverse]


def _mix(h: np.ndarray) -> np.ndarray:
    """Integer hash finaliser (xor-shift-multiply) of int64 cell keys, in place (``h`` is a fresh array)."""
    h ^= h >> 15
    h *= 0x2C1B3C6D
    h ^= h >> 12
    return h


@functools.lru_cache(maxsize=4)
def _scatter_table(seed: int) -> np.ndarray:
    """2^20 complex Gaussian scatterers (8 MiB) for a seed, indexed by a hash of the tissue cell."""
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
            self._lat_w = [np.ones(len(r), np.float32)]
        else:
            t = np.clip((sigma_lines - levels[k]) / (levels[k + 1] - levels[k]), 0, 1)
            self._lat_w = [np.where(k == j, 1 - t, 0) + np.where(k + 1 == j, t, 0) for j in range(len(levels))]
            self._lat_w = [w.astype(np.float32) for w in self._lat_w]
        self._lat_levels = [float(v) for v in levels]
        # Diffuse scatterers are white: a Gaussian of width sigma (unit sum) keeps 1 / sqrt(2 sqrt(pi) sigma) of
        # their amplitude. Undo that per depth, so speckle brightness does not depend on the beam (a specular,
        # coherent reflector keeps its amplitude under a unit-sum kernel).
        ax = self._axial_sigma if self._axial_sigma >= 0.3 else None
        g = np.sqrt(2 * np.sqrt(np.pi) * sigma_lines) * (np.sqrt(2 * np.sqrt(np.pi) * ax) if ax else 1.0)
        self._diffuse_gain = g.astype(np.float32)[None, :]
        self._lat_used = [j for j, w in enumerate(self._lat_w) if w.any()]
        self._table = _scatter_table(int(seed))

    # --- beam formation helpers -----------------------------------------------------------
    @staticmethod
    def _cell_hash(u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Hash of the tissue cell (0.3 x 0.5 x 0.2 mm) of each point: scatterers are fixed in the tissue."""
        iu = np.floor(u * (1 / 0.3)).astype(np.int64)
        iv = np.floor(v * (1 / 0.5)).astype(np.int64)
        idd = np.floor(d * (1 / 0.2)).astype(np.int64)
        return _mix((iu * 0x9E3779B1) ^ (iv * 0x85EBCA77) ^ (idd * 0xC2B2AE3D))

    def _scatterers(self, h: np.ndarray, offset: int = 0) -> np.ndarray:
        """Complex Gaussian scatterers, white: the table at the cells' hashes (``offset``: another set, same cells)."""
        return self._table[(h + offset) & ((1 << 20) - 1)]

    def _comet_tails(self, u_pl: np.ndarray, per_cm: float) -> np.ndarray:
        """Profile across the lines of comet tails fixed on the lung surface (``per_cm`` of them)."""
        if per_cm <= 0:
            return np.zeros(len(u_pl), np.float32)
        cell = np.floor(u_pl / 2.0).astype(np.int64)
        h = _mix((cell * 0x9E3779B1) ^ 0x7F4A7C15)
        chosen = ((h & 0xFFFF) / 65536.0) < per_cm * 0.2
        return np.where(chosen, np.exp(-0.5 * ((u_pl - (cell + 0.5) * 2.0) / 0.45) ** 2), 0.0).astype(np.float32)

    def _axial(self, field: np.ndarray) -> np.ndarray:
        """The pulse: Gaussian along each line (complex, as two channels)."""
        sig = self._axial_sigma
        if sig < 0.3:
            return field
        two = np.stack([field.real, field.imag], axis=-1).astype(np.float32)
        k = 2 * int(np.ceil(3 * sig)) + 1
        two = cv2.GaussianBlur(two, (k, 1), sigmaX=sig, sigmaY=1e-6)
        return two[..., 0] + 1j * two[..., 1]

    def _lateral(self, field: np.ndarray) -> np.ndarray:
        """The beam: Gaussian across the lines, as wide as the beam at each depth (blend of a few widths)."""
        cplx = np.iscomplexobj(field)
        src = np.stack([field.real, field.imag], axis=-1).astype(np.float32) if cplx else field.astype(np.float32)
        out = None
        for j in self._lat_used:
            sig = self._lat_levels[j]
            k = 2 * int(np.ceil(3 * sig)) + 1
            b = cv2.GaussianBlur(src, (1, k), sigmaX=1e-6, sigmaY=sig, borderType=cv2.BORDER_REFLECT)
            w = self._lat_w[j][None, :, None] if cplx else self._lat_w[j][None, :]
            out = b * w if out is None else out + b * w
        return out[..., 0] + 1j * out[..., 1] if cplx else out

    def _noise(self, rng: np.random.Generator, L: int, S: int) -> np.ndarray:
        """Electronic noise: complex Gaussian, a random stretch of a long table (fresh per frame)."""
        table = _noise_table()
        start = int(rng.integers(len(table) - L * S))
        return table[start:start + L * S].reshape(L, S)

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

        # --- echogenicity: the mean echo of each tissue, and its specular (coherent) part ---
        d_pl = sub.pleura_depth_mm
        T = sub.chest_wall_thickness_mm
        streak = self.speckle.sample(u * 0.12, v + 9.0, d * 0.9)  # smooth texture, elongated along the skin
        # slow textures along the skin, one value per line (taken where the line crosses the chest wall)
        k_wall = np.clip(np.argmax(d >= 0.5 * sub.pleura_depth_mm, axis=1), 0, S - 1)
        u_w, v_w = u[rows, k_wall][:, None], v[rows, k_wall][:, None]
        wobble = self.speckle.sample(u_w * 0.05, v_w + 3.0, np.full_like(u_w, 7.0)) - 1.0  # slow undulation, ~0
        skin = 1.5 + 0.0 * d
        fat_end = 1.5 + sub.fat_fraction * (T - 1.5)
        fat = 0.35 * (0.6 + 0.8 * streak)
        muscle = 0.85 * (0.45 + 0.55 * streak * streak)
        diffuse = np.where(d < 1.5, skin, np.where(d < fat_end, fat, muscle)) * sub.soft_tissue_echo
        specular = np.zeros_like(d)
        # fasciae: thin bright lines at the layer boundaries, slightly irregular
        patchy = np.clip(self.speckle.sample(u_w * 0.25, v_w + 5.0, np.full_like(u_w, 11.0)), 0.0, 2.5)  # bright/faint stretches
        for n, (depth, gain) in enumerate(((fat_end, 1.6), (fat_end + 0.45 * (T - fat_end), 0.9), (T - 1.2, 1.3))):
            bend = (1.2 + 0.4 * n) * wobble
            specular = specular + gain * patchy * np.exp(-(((d - depth - bend) / 0.45) ** 2))
        in_wall = (d >= 0) & (d < d_pl)
        diffuse = np.where(in_wall, diffuse, 0.0)
        specular = np.where(in_wall, specular, 0.0)

        # Rib: only its superficial surface echoes (a bright curve); bone absorbs the rest.
        rib_surface = 2.5 * sub.rib_echo * np.exp(-np.clip(s_in, 0, None) / 0.5) * (s_in > -0.4)
        specular = np.where(in_rib, rib_surface, specular)
        diffuse = np.where(in_rib, (1.0 - sub.rib_shadow) * 0.3 * sub.soft_tissue_echo, diffuse)

        # Pleural line: thin, bright, slightly irregular (its depth wanders along the lung).
        spk_lung = self.speckle.sample(u - slide, v + 16.0, d)
        k_pl = np.clip(np.argmax(d >= d_pl, axis=1), 0, S - 1)
        u_p, v_p = u[rows, k_pl][:, None] - slide, v[rows, k_pl][:, None]
        irregular = sub.pleura_irregularity_mm * (self.speckle.sample(u_p * 0.6, v_p + 21.0, np.full_like(u_p, 3.0)) - 1.0)
        d_line = d_pl + irregular
        pleura = sub.pleura_echo * np.exp(-(((d - d_line) / 0.55) ** 2))
        below = d > d_line + 0.6
        first_pl = np.argmax(d >= d_pl, axis=1)
        reaches = (d >= d_pl).any(axis=1)
        r_pl = np.where(reaches, self._ranges[first_pl], np.inf)[:, None]
        u_pl = u[rows, first_pl] - slide
        b = np.zeros(L, dtype=np.float32)
        for b_u in sub.b_lines_mm:
            b = np.maximum(b, np.exp(-0.5 * ((u_pl - b_u) / 1.6) ** 2))
        comet = self._comet_tails(u_pl, sub.comet_tails_per_cm)
        b = np.where(reaches, b, 0.0)[:, None]
        comet = np.where(reaches, comet, 0.0)[:, None]
        r = self._ranges[None, :]
        alines = np.zeros((L, S), dtype=np.float32)
        for m in (2, 3, 4, 5):  # reverberations between the face and the pleura
            alines += (0.6 ** (m - 2)) * np.exp(-(((r - m * r_pl) / (0.8 + 0.5 * m)) ** 2))
        depth_below = d - d_pl
        lung = sub.lung_echo * np.exp(-depth_below / 45.0) * (1 - 0.7 * b) * (0.6 + 0.4 * spk_lung)
        lung_spec = sub.a_line_strength * sub.pleura_echo * alines * (1 - b)
        lung_spec = lung_spec + 0.7 * sub.pleura_echo * b * np.exp(-depth_below / 160.0)  # B-lines: to the bottom
        lung_spec = lung_spec + 0.8 * sub.pleura_echo * comet * np.exp(-depth_below / 6.0)  # comet tails: short
        not_rib = ~in_rib
        diffuse = np.where(below & not_rib, lung, diffuse)
        specular = np.where(below & not_rib, lung_spec, specular) + np.where(not_rib, pleura, 0.0)
        # near-field reverberation between the face and the skin's first layers
        near = st.near_field_reverb * np.exp(-r / 6.0) * (0.6 + 0.4 * np.cos(2 * np.pi * r / 2.6))
        specular = specular + np.where(d >= 0, near, 0.0)

        # --- propagation: two-way transmission past the ribs, blurred by the beam's width ---
        transmission = (1.0 - sub.rib_shadow) ** 2
        after_rib = hit & ~(in_rib & (s_in < 0.8))
        # the path through the bone is shorter near a rib's rounded edges: partial shadow there
        chord = np.sqrt(np.clip(1.0 - du_rib[rows, first] ** 2, 0.0, 1.0))[:, None]
        trans = np.where(after_rib, transmission ** chord, 1.0).astype(np.float32)
        trans = self._lateral(trans)  # the beam's width softens the shadow's edges

        # --- beam formation: complex scatterers fixed in the tissue, convolved with the PSF ---
        cells = self._cell_hash(u, v, d)
        z = self._scatterers(cells)
        field = z * (diffuse.astype(np.float32) * self._diffuse_gain) + specular.astype(np.float32)  # specular: coherent
        field = field * trans
        clutter = self._scatterers(cells, 524287)  # other scatterers, same tissue
        field = field + np.where(d > 0, st.clutter * sub.soft_tissue_echo, 0.0).astype(np.float32) * clutter * \
            self._diffuse_gain
        # (side-lobe / multipath clutter: fills the shadows with a dim haze)
        rf = self._axial(field)
        rf = self._lateral(rf)
        env = np.abs(rf) * self._depth_gain * coupling[:, None].astype(np.float32)
        noise_amp = 10 ** (st.noise_db / 20)
        env = np.abs(env + noise_amp * self._noise(noise_rng, L, S))
        db = 20 * np.log10(env + 1e-6) + sub.gain_db + st.gain_db
        lo = st.display_top_db - sub.dynamic_range_db
        x = np.clip((db - lo) / sub.dynamic_range_db, 0.0, 1.0).astype(np.float32)
        if st.speckle_reduction > 0:  # the scanner's smoothing of the compressed image
            sr = st.speckle_reduction
            x = cv2.GaussianBlur(x, (2 * int(np.ceil(2 * sr)) + 1, 3), sigmaX=sr, sigmaY=0.6)
        intensity = (x ** st.display_gamma) * 255.0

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

