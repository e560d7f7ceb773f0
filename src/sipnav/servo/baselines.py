"""Image laws that replace the anatomical-feature IBVS in the in-plane slot: the baselines of the comparison.

Both laws read the live B-mode frame itself (it travels to them inside the frame's features,
:class:`ImageFeatures`, so the supervisor's frame gate, confirmation and freshness rules apply to it
exactly as to IBVS's features) and return a probe-frame twist, like :class:`~sipnav.servo.IBVS`:
``update(features, now) -> LawOutput``, ``reset()``, ``gains.settle_tilt_deg``. A missing, stale,
future-stamped, blank (uncoupled) or malformed image gives an invalid output: never a motion.

:class:`PhotometricVS`
    Photometric (luminance) visual servoing: the feature is the image itself, compared with a
    reference image at the SIP (Collewet & Marchand, IEEE T-RO 2011; for the in-plane motion of an
    ultrasound probe, Nadeau & Krupa, IEEE T-RO 2013). Controls ``(vx, vz, wy)``.
:class:`ConfidenceServo`
    Confidence-map servoing (Chatelain, Krupa & Navab, ICRA 2015 / IEEE T-RO 2017): the
    confidence-weighted barycentre angle of the frame (MONAI's ``UltrasoundConfidenceMap``, the
    random walk of Karamalis et al. 2012) is turned to the central beam by an in-plane rotation
    ``wy``. It keeps the acoustic coupling and knows nothing about the target space.

Frames (:mod:`sipnav.frames`): probe x along the array (image columns), z along the beam into the
body (image rows), y = z x x; twists ``[vx, vy, vz, wx, wy, wz]`` in the probe frame about its origin.

Interaction matrix of the luminance (derivation, signs). A point fixed in the tissue at probe-frame
``p = (x, 0, z)`` moves, under the probe twist ``(v, w)``, as ``dp/dt = -v - w x p`` (the textbook
point, :func:`~sipnav.servo.interaction_matrix_point`); in the imaging plane with ``w = (0, wy, 0)``::

    dx/dt = -vx - z wy,        dz/dt = -vz + x wy

(a probe moving +x sees the anatomy move -x). The tissue carries its brightness (speckle fixed in
the tissue), ``I(p + dp, t + dt) = I(p, t)``, so at a fixed pixel ``dI/dt = -dI/dx dx/dt - dI/dz dz/dt``::

    dI/dt = Ix vx + Iz vz + (z Ix - x Iz) wy = L_I [vx, vz, wy],   L_I = [Ix, Iz, z Ix - x Iz]

with ``Ix, Iz`` the image gradient per metre. For the error ``e = s(I) - s(I*)`` over the fan the law is
Levenberg-Marquardt on ``de/dt = L v``: ``v = -lam (H + mu diag(H))^-1 L^T e``, ``H = L^T L``, which gives
``de/dt = -lam e`` near the reference for ``mu -> 0``. ``L`` is evaluated at the current image, the
reference or (default) their mean (the "efficient second-order" choice: it gave the widest basin here).

Barycentre and the sign of the rotation. The confidence map ``C`` is computed on the scan-line grid
(rows: range, columns: scan-line angle ``theta``, +x positive); ``theta_c = sum C theta / sum C``. A
probe rotation ``wy > 0`` turns the central beam toward +x (``R_y(a) e_z = (sin a, 0, cos a)``), so a
tissue point's angle falls (``dtheta/dt = -wy (x^2 + z(z + R)) / rho^2``), and it presses the face's -x
side into the body (a face point ``(x, 0, 0)`` moves by ``dz/dt = -x wy``). Confidence lost on the -x
side (``theta_c > 0``: poor coupling there) is therefore restored by ``wy = +lam theta_c``: the law
turns the beam toward the confidence barycentre. Rib shadows, which the barycentre also sees, move
the other way under the same rotation, so in a chest the law need not converge to the SIP at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping, Protocol

import cv2
import numpy as np

from ..perception.quality import COUPLING_THRESHOLD, near_field_level
from .types import LawOutput, Stamped, check_fresh

if TYPE_CHECKING:
    from ..sim.probe import ConvexProbe, ImageGeometry

__all__ = [
    "IMAGE_LAWS",
    "ConfidenceGains",
    "ConfidenceServo",
    "ImageFeatures",
    "InPlaneLaw",
    "PhotometricGains",
    "PhotometricVS",
    "luminance_interaction",
]

#: The in-plane laws a navigation can run: the anatomical-feature IBVS (the method) and the image baselines.
IMAGE_LAWS = ("ibvs", "photometric", "confidence")


class InPlaneLaw(Protocol):
    """What the controller's in-plane slot needs: IBVS (Eq. 6-8) and the image laws of this module."""

    def update(self, features: Stamped | None, now: float) -> LawOutput: ...

    def reset(self) -> None: ...


class ImageFeatures(dict):
    """A frame's anatomical features ``{class: (p (3,), p* (3,))}`` [m] (what IBVS and the supervisor read),
    with the frame's ``image: (H, W) uint8`` for the image laws and the perception's ``note`` (e.g. a blank frame).
    """

    def __init__(self, features: Mapping | None = None, image: np.ndarray | None = None, note: str = "") -> None:
        super().__init__(features or {})
        self.image = image
        self.note = note


def _image_of(value, shape: tuple[int, int], coupling_threshold: float) -> tuple[np.ndarray | None, LawOutput | None]:
    """The features' image if it may drive a motion, else ``(None, invalid output)``: no image, malformed, or
    blank (no coupling)."""
    image = getattr(value, "image", None)
    if image is None:
        return None, LawOutput.invalid("image: the features carry no image (the loop must deliver ImageFeatures)",
                                       fault=True)
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape != tuple(shape):
        got = f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}"
        return None, LawOutput.invalid(f"image: expected {tuple(shape)} uint8, got {got}", fault=True)
    level = near_field_level(image)
    if level < coupling_threshold:
        return None, LawOutput.invalid(f"image: blank (near field {level:.0f} < {coupling_threshold:.0f} grey levels)")
    return image, None


class _ImageLaw:
    """What both image laws share: the validity rules and one evaluation per frame.

    ``update`` is called at 1 kHz with the newest frame's features; freshness is judged at every call, the
    law itself runs once per frame (the features object and its stamp) and its output is reused until the
    next frame, as IBVS would recompute the same twist from the same features."""

    gains: PhotometricGains | ConfidenceGains
    shape: tuple[int, int]

    def _clear(self) -> None:
        self._cache: tuple[object, float, LawOutput] | None = None

    def _law(self, image: np.ndarray) -> LawOutput:
        raise NotImplementedError

    def update(self, features: Stamped | None, now: float) -> LawOutput:
        """Twist from the stamped frame features (:class:`ImageFeatures`, their ``image``); invalid (zero) when
        missing, stale or future-stamped (:func:`check_fresh`), without an image, malformed or blank."""
        if features is None:
            return LawOutput.invalid("image: missing")
        bad = check_fresh("image", Stamped(features.t, 0.0), now, self.gains.max_age_s)
        if bad is not None:
            return bad
        cache = self._cache
        if cache is not None and cache[0] is features.value and cache[1] == features.t:
            return cache[2]
        image, out = _image_of(features.value, self.shape, self.gains.coupling_threshold)
        if out is None:
            out = self._law(image)
        self._cache = (features.value, features.t, out)
        return out


def _positive(owner: str, key: str, value, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and \
        (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{owner}: {key}={value!r} must be a finite number {'>=' if allow_zero else '>'} 0")


# --- photometric visual servoing ----------------------------------------------------------
def luminance_interaction(grad_x: np.ndarray, grad_z: np.ndarray, x_m: np.ndarray, z_m: np.ndarray) -> np.ndarray:
    """Interaction matrix ``(N, 3)`` of ``N`` pixel intensities for the twist ``(vx, vz, wy)`` (module docstring).

    ``grad_x, grad_z: (N,)`` image gradient [intensity per m] along probe x and z at the pixels'
    probe-frame positions ``x_m, z_m: (N,)`` [m]. Row ``i``: ``[Ix, Iz, z Ix - x Iz]``.
    """
    return np.stack([grad_x, grad_z, z_m * grad_x - x_m * grad_z], axis=1)


@dataclass(frozen=True)
class PhotometricGains:
    """Parameters of :class:`PhotometricVS`.

    Attributes
    ----------
    lam: control gain lambda [1/s] (IBVS's, so the loops compare at the same rate).
    mu: Levenberg-Marquardt damping, relative to ``diag(H)``.
    sigma_mm: Gaussian smoothing of both images before the comparison [mm] (wider basin, no speckle).
    step_px: the comparison grid takes every ``step_px``-th pixel of the smoothed image in rows and columns.
    margin_sigmas: the fan is eroded by this many ``sigma_mm`` (the smoothed fan edge is fixed to the probe).
    interaction: where ``L`` is evaluated: ``"current"`` image, ``"desired"`` (the reference) or ``"mean"``.
    max_age_s: images older than this are stale (as IBVS's features).
    settle_tilt_deg: waits for A-SEE while the probe is this far off the normal, as IBVS (None: never).
    coupling_threshold: a frame whose near field is darker is blank (no coupling): no command.
    """

    lam: float = 1.6
    mu: float = 0.01
    sigma_mm: float = 3.0
    step_px: int = 4
    margin_sigmas: float = 3.0
    interaction: str = "mean"
    max_age_s: float = 0.1
    settle_tilt_deg: float | None = 4.0
    coupling_threshold: float = COUPLING_THRESHOLD

    def __post_init__(self) -> None:
        for key in ("lam", "sigma_mm", "max_age_s"):
            _positive("PhotometricGains", key, getattr(self, key))
        for key in ("mu", "margin_sigmas", "coupling_threshold"):
            _positive("PhotometricGains", key, getattr(self, key), allow_zero=True)
        if isinstance(self.step_px, bool) or not isinstance(self.step_px, int) or self.step_px < 1:
            raise ValueError(f"PhotometricGains: step_px={self.step_px!r} must be an integer >= 1")
        if self.interaction not in ("current", "desired", "mean"):
            raise ValueError(f"PhotometricGains: interaction={self.interaction!r}, expected 'current', 'desired' or 'mean'")
        if self.settle_tilt_deg is not None:
            _positive("PhotometricGains", "settle_tilt_deg", self.settle_tilt_deg)


class PhotometricVS(_ImageLaw):
    """Photometric visual servoing of the in-plane motion ``(vx, vz, wy)`` to a reference image.

    ``e = s(I) - s(I*)``, ``s`` the smoothed intensities [0, 1] on a coarse grid inside the eroded
    fan; ``v = -lam (H + mu diag(H))^-1 L^T e`` with ``L`` from :func:`luminance_interaction`
    (module docstring). Returns a probe-frame twist with only ``vx``, ``vz``, ``wy`` set.

    Parameters
    ----------
    reference: ``(H, W)`` uint8, the image at the SIP (the reference of the paper's metrics).
    geometry: the frames' pixel grid (:class:`sipnav.sim.ImageGeometry`: ``width``, ``height``, ``dx_mm``,
        ``dz_mm``, ``pixel_to_mm``).
    fan_mask: ``(H, W)`` bool, the pixels inside the sector.
    gains: :class:`PhotometricGains`.
    """

    DOFS = (0, 2, 4)  # vx, vz, wy

    def __init__(self, reference: np.ndarray, geometry: "ImageGeometry", fan_mask: np.ndarray,
                 gains: PhotometricGains | None = None) -> None:
        self.gains = g = gains or PhotometricGains()
        self.shape = (int(geometry.height), int(geometry.width))
        reference, fan_mask = np.asarray(reference), np.asarray(fan_mask, dtype=bool)
        if reference.dtype != np.uint8 or reference.shape != self.shape:
            raise ValueError(f"PhotometricVS: reference must be a {self.shape} uint8 image, got {reference.dtype} "
                             f"{reference.shape}")
        if fan_mask.shape != self.shape:
            raise ValueError(f"PhotometricVS: fan_mask shape {fan_mask.shape} must be {self.shape}")
        self._dx_m, self._dz_m = geometry.dx_mm / 1000.0, geometry.dz_mm / 1000.0
        self._sigma_px = (g.sigma_mm / geometry.dx_mm, g.sigma_mm / geometry.dz_mm)  # (x: columns, z: rows)
        kx, kz = (2 * int(math.ceil(g.margin_sigmas * s)) + 1 for s in self._sigma_px)
        inner = cv2.erode(fan_mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kx, kz))) > 0
        rows = np.arange(g.step_px // 2, self.shape[0], g.step_px)
        cols = np.arange(g.step_px // 2, self.shape[1], g.step_px)
        R, C = np.meshgrid(rows, cols, indexing="ij")
        keep = inner[R, C]
        if keep.sum() < 3:
            raise ValueError("PhotometricVS: fewer than 3 comparison pixels inside the eroded fan (sigma_mm or "
                             "margin_sigmas too large)")
        self._rows, self._cols = R[keep], C[keep]
        x_mm, z_mm = geometry.pixel_to_mm(self._cols, self._rows)
        self.x_m, self.z_m = np.asarray(x_mm) / 1000.0, np.asarray(z_mm) / 1000.0
        self.s_star, self.L_star = self.features(reference)
        self.last_cost = math.nan
        self._clear()

    @property
    def n_pixels(self) -> int:
        """Number of compared pixels."""
        return int(self._rows.size)

    def reset(self) -> None:
        self.last_cost = math.nan
        self._clear()

    def features(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(s (N,), L (N, 3))``: smoothed intensities [0, 1] on the grid and their interaction matrix."""
        smooth = cv2.GaussianBlur(np.asarray(image, dtype=np.float32) * (1.0 / 255.0), (0, 0),
                                  sigmaX=self._sigma_px[0], sigmaY=self._sigma_px[1])
        gz, gx = np.gradient(smooth)  # per pixel, along rows (z) and columns (x)
        r, c = self._rows, self._cols
        L = luminance_interaction(gx[r, c] / self._dx_m, gz[r, c] / self._dz_m, self.x_m, self.z_m)
        return smooth[r, c].astype(float), L.astype(float)

    def error(self, image: np.ndarray) -> np.ndarray:
        """``e = s(I) - s(I*)`` ``(N,)``."""
        return self.features(image)[0] - self.s_star

    def twist(self, image: np.ndarray) -> np.ndarray:
        """The law's ``(6,)`` probe-frame twist for a ``(H, W)`` uint8 image (no validity checks)."""
        g = self.gains
        s, L = self.features(image)
        e = s - self.s_star
        if g.interaction == "desired":
            L = self.L_star
        elif g.interaction == "mean":
            L = 0.5 * (L + self.L_star)
        H = L.T @ L
        v = -g.lam * np.linalg.solve(H + g.mu * np.diag(np.diag(H)), L.T @ e)
        self.last_cost = float(e @ e) / e.size
        out = np.zeros(6)
        out[list(self.DOFS)] = v
        return out

    def _law(self, image: np.ndarray) -> LawOutput:
        try:
            twist = self.twist(image)
        except np.linalg.LinAlgError:
            return LawOutput.invalid("image: no texture to servo on (singular photometric Hessian)")
        if not np.all(np.isfinite(twist)):
            return LawOutput.invalid("image: non-finite photometric twist", fault=True)
        return LawOutput(twist, True, f"photometric error {self.last_cost:.2e}")


# --- confidence-map servoing ----------------------------------------------------------------
@dataclass(frozen=True)
class ConfidenceGains:
    """Parameters of :class:`ConfidenceServo`.

    Attributes
    ----------
    lam: gain [1/s] of ``wy = lam * theta_c``.
    n_lines, n_samples: the scan-line grid the confidence map is solved on (scan lines x range samples).
    smooth_mm: Gaussian smoothing inside the fan before resampling to that grid [mm].
    alpha, beta, gamma: the random walk's attenuation, edge sensitivity and horizontal penalty
        (``monai.data.ultrasound_confidence_map.UltrasoundConfidenceMap``; its defaults).
    uncoupled_line_level: a scan line whose first ``near_field_mm`` average below this grey level is not
        coupled and carries no confidence (None: MONAI's map as it is). The B-mode random walk rates a line
        that is dark from the face (no echo at all: the simulator's uncoupled lines, which have no air-gap
        reverberation) as *confident*, since it has no edges to cross: the raw barycentre then points at
        the uncoupled side, and the law would turn the probe off the skin.
    near_field_mm: the depth over which a line's coupling is judged [mm].
    max_age_s, settle_tilt_deg, coupling_threshold: as :class:`PhotometricGains`.
    """

    lam: float = 1.0
    n_lines: int = 32
    n_samples: int = 48
    smooth_mm: float = 1.5
    alpha: float = 2.0
    beta: float = 90.0
    gamma: float = 0.05
    uncoupled_line_level: float | None = COUPLING_THRESHOLD
    near_field_mm: float = 10.0
    max_age_s: float = 0.1
    settle_tilt_deg: float | None = 4.0
    coupling_threshold: float = COUPLING_THRESHOLD

    def __post_init__(self) -> None:
        for key in ("lam", "max_age_s", "beta", "near_field_mm"):
            _positive("ConfidenceGains", key, getattr(self, key))
        if self.uncoupled_line_level is not None:
            _positive("ConfidenceGains", "uncoupled_line_level", self.uncoupled_line_level, allow_zero=True)
        for key in ("smooth_mm", "alpha", "gamma", "coupling_threshold"):
            _positive("ConfidenceGains", key, getattr(self, key), allow_zero=True)
        for key in ("n_lines", "n_samples"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 4:
                raise ValueError(f"ConfidenceGains: {key}={v!r} must be an integer >= 4")
        if self.settle_tilt_deg is not None:
            _positive("ConfidenceGains", "settle_tilt_deg", self.settle_tilt_deg)


class ConfidenceServo(_ImageLaw):
    """Turns the central beam to the confidence barycentre: ``wy = lam * theta_c`` (module docstring).

    The frame is resampled (smoothed inside the fan, so the black outside does not bleed in) onto a
    coarse scan-line grid, ``C = UltrasoundConfidenceMap(alpha, beta, gamma, mode="B", sink_mode="all")``
    is solved there (rows: range from the face, columns: scan lines), lines without echo in their near
    field get no confidence (``gains.uncoupled_line_level``), and ``theta_c = sum C theta / sum C`` [rad].
    Returns a probe-frame twist with only ``wy`` set: no translation, nothing about the target space.

    Parameters
    ----------
    geometry: the frames' pixel grid (:class:`sipnav.sim.ImageGeometry`: ``width``, ``height``, ``dx_mm``,
        ``dz_mm``, ``mm_to_pixel``).
    probe: the convex probe (:class:`sipnav.sim.ConvexProbe`: ``radius_mm``, ``sector_deg``, ``depth_mm``).
    fan_mask: ``(H, W)`` bool, the pixels inside the sector (None: every pixel).
    gains: :class:`ConfidenceGains`.
    """

    def __init__(self, geometry: "ImageGeometry", probe: "ConvexProbe", fan_mask: np.ndarray | None = None,
                 gains: ConfidenceGains | None = None) -> None:
        from monai.data.ultrasound_confidence_map import UltrasoundConfidenceMap

        self.gains = g = gains or ConfidenceGains()
        self.shape = (int(geometry.height), int(geometry.width))
        half = math.radians(probe.sector_deg) / 2.0
        #: scan-line angles of the grid's columns [rad], -x to +x (line centres: none on the fan's edge)
        self.thetas = -half + (np.arange(g.n_lines) + 0.5) * (2.0 * half / g.n_lines)
        ranges = (np.arange(g.n_samples) + 0.5) * probe.depth_mm / g.n_samples
        self._near = max(1, int(np.sum(ranges <= g.near_field_mm)))  # samples of a line's near field
        TH, RR = np.meshgrid(self.thetas, ranges)  # (n_samples, n_lines)
        rho = probe.radius_mm + RR
        col, row = geometry.mm_to_pixel(rho * np.sin(TH), rho * np.cos(TH) - probe.radius_mm)
        self._map_x, self._map_y = np.asarray(col, np.float32), np.asarray(row, np.float32)
        fan = np.ones(self.shape, bool) if fan_mask is None else np.asarray(fan_mask, dtype=bool)
        if fan.shape != self.shape:
            raise ValueError(f"ConfidenceServo: fan_mask shape {fan.shape} must be {self.shape}")
        self._fan = fan.astype(np.float32)
        self._sigma_px = (g.smooth_mm / geometry.dx_mm, g.smooth_mm / geometry.dz_mm)
        self._fan_smooth = self._blur(self._fan)
        self._cmap = UltrasoundConfidenceMap(alpha=g.alpha, beta=g.beta, gamma=g.gamma, mode="B", sink_mode="all")
        self.last_theta_c = math.nan
        self._clear()

    def reset(self) -> None:
        self.last_theta_c = math.nan
        self._clear()

    def _blur(self, a: np.ndarray) -> np.ndarray:
        if self.gains.smooth_mm == 0:
            return a
        return cv2.GaussianBlur(a, (0, 0), sigmaX=self._sigma_px[0], sigmaY=self._sigma_px[1])

    def scan_lines(self, image: np.ndarray) -> np.ndarray:
        """The image on the scan-line grid, ``(n_samples, n_lines)`` float32 (rows: range, columns: lines)."""
        im = np.asarray(image, dtype=np.float32) * self._fan
        smooth = self._blur(im) / np.maximum(self._fan_smooth, 1e-6)  # the mean of the fan's own pixels
        return cv2.remap(smooth, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def confidence(self, image: np.ndarray) -> np.ndarray:
        """Confidence map ``(n_samples, n_lines)`` in [0, 1] of a ``(H, W)`` image (uncoupled lines 0, see
        ``gains.uncoupled_line_level``)."""
        lines = self.scan_lines(image)
        C = np.asarray(self._cmap(lines), dtype=float)
        level = self.gains.uncoupled_line_level
        if level is not None:
            C = C * (lines[: self._near].mean(axis=0) >= level)[None, :]
        return C

    def barycentre(self, image: np.ndarray) -> float:
        """Confidence-weighted barycentre angle ``theta_c`` [rad] (+: toward +x)."""
        C = self.confidence(image)
        total = float(C.sum())
        return float((C.sum(axis=0) @ self.thetas) / total) if total > 0 else math.nan

    def twist(self, image: np.ndarray) -> np.ndarray:
        """The law's ``(6,)`` probe-frame twist: only ``wy = lam * theta_c``."""
        self.last_theta_c = theta = self.barycentre(image)
        out = np.zeros(6)
        out[4] = self.gains.lam * theta
        return out

    def _law(self, image: np.ndarray) -> LawOutput:
        twist = self.twist(image)
        if not np.all(np.isfinite(twist)):
            return LawOutput.invalid("image: no confidence (the map is empty or non-finite)")
        return LawOutput(twist, True, f"confidence barycentre {math.degrees(self.last_theta_c):+.1f} deg")
