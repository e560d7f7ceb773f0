"""Chest geometry, breathing, tissue deformation and fixed-in-tissue speckle.

All quantities here are in the chest frame (see :mod:`sipnav.frames`) and in
millimetres: ``u`` cranio-caudal, ``v`` lateral, ``z`` outward. The skin is the
height field

    h(u, v) = -u^2 / (2 R_cc) - v^2 / (2 R_lat) + k_twist * u * v

(convex in both directions, with a twist so that moving along ``u`` also
changes the lateral slope). Depth ``d`` is measured downwards from the
undeformed skin: ``d = h(u, v) + rise(t) - z``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ._kernels import ray_skin_distance
from .subject import Subject

__all__ = ["Chest", "SpeckleField", "speckle_field"]


class Chest:
    """Analytic chest anatomy of one :class:`~sipnav.sim.subject.Subject`.

    Parameters
    ----------
    subject: the anatomy.
    breathing_phase: phase offset of the breathing cycle [rad].
    rib_compliance: fraction of the probe indentation that reaches the ribs
        and pleura (the chest wall above the ribs takes the rest).
    """

    def __init__(self, subject: Subject, breathing_phase: float = 0.0, rib_compliance: float = 0.25) -> None:
        if not math.isfinite(breathing_phase):
            raise ValueError(f"Chest: breathing_phase={breathing_phase!r} must be finite")
        if not 0.0 <= rib_compliance <= 1.0:
            raise ValueError(f"Chest: rib_compliance={rib_compliance!r} must lie in [0, 1]")
        self.subject = subject
        self.breathing_phase = float(breathing_phase)
        #: Optional body motion (``breathing_time(t)``, ``breathing_scale(t)``); see :mod:`sipnav.sim.faults`.
        self.motion = None
        self.rib_compliance = float(rib_compliance)
        s = subject
        self._a_u = 0.5 / s.skin_radius_cc_mm
        self._a_v = 0.5 / s.skin_radius_lat_mm
        self._k_uv = math.radians(s.skin_twist_deg_per_cm) / 10.0

    # --- skin -----------------------------------------------------------------------------
    def skin_height_mm(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Undeformed skin height ``h(u, v)`` [mm] at rest (no breathing)."""
        return -self._a_u * u * u - self._a_v * v * v + self._k_uv * u * v

    def skin_normal(self, u: float, v: float) -> np.ndarray:
        """Outward unit skin normal ``(3,)`` at ``(u, v)`` [mm]."""
        dh_du = -2 * self._a_u * u + self._k_uv * v
        dh_dv = -2 * self._a_v * v + self._k_uv * u
        n = np.array([-dh_du, -dh_dv, 1.0])
        return n / np.linalg.norm(n)

    def normal_coordinates(
        self, u: np.ndarray, v: np.ndarray, z: np.ndarray, rise_mm: float, iterations: int = 2
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tissue coordinates ``(u0, v0, d)`` of chest-frame points ``(u, v, z)`` [mm].

        ``(u0, v0)`` is the foot of the point on the (risen) skin along the
        skin normal and ``d`` the depth along that normal, so that ribs and
        pleura follow the curved chest wall at constant depth (as anatomy does)
        rather than at constant vertical depth. Fixed-point iterations from the
        vertical projection; two are exact to ~0.01 mm for the radii here.
        """
        u0, v0 = u, v
        for _ in range(iterations):
            hu = -2 * self._a_u * u0 + self._k_uv * v0
            hv = -2 * self._a_v * v0 + self._k_uv * u0
            inv_n = 1.0 / np.sqrt(1.0 + hu * hu + hv * hv)
            d = (self.skin_height_mm(u0, v0) + rise_mm - z) * inv_n
            u0 = u - d * hu * inv_n
            v0 = v - d * hv * inv_n
        return u0, v0, d

    def ray_skin_distance_mm(self, origins: np.ndarray, directions: np.ndarray, rise_mm: float) -> np.ndarray:
        """Distance along rays to the (risen) skin, ``inf`` where a ray misses.

        ``origins, directions: (N, 3)`` [mm] in the chest frame, directions unit.
        The skin is quadratic, so the hit is the smallest positive root of a
        quadratic in the ray parameter.
        """
        origins = np.ascontiguousarray(origins, dtype=float)
        directions = np.ascontiguousarray(directions, dtype=float)
        if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
            raise ValueError(f"origins and directions must both be (N, 3), got shapes {origins.shape} and "
                             f"{directions.shape}")
        return ray_skin_distance(origins, directions, float(rise_mm), self._a_u, self._a_v, self._k_uv)

    # --- breathing ------------------------------------------------------------------------
    def breathing(self, t: float) -> tuple[float, float]:
        """``(rise_mm, slide_mm)`` at time ``t`` [s]: skin/rib rise and pleural slide."""
        s = self.subject
        amplitude = s.breathing_amplitude_mm
        if self.motion is not None:  # breath hold / deep breath (fault injection)
            t, scale = self.motion.breathing_time(t), self.motion.breathing_scale(t)
            amplitude = amplitude * scale
        ph = 2 * math.pi * s.breathing_rate_hz * t + self.breathing_phase
        rise = 0.5 * amplitude * (1 - math.cos(ph))
        slide = s.pleura_slide_mm * math.sin(ph)
        return rise, slide

    # --- deformation ----------------------------------------------------------------------
    def undeform_depth(self, d_obs: np.ndarray, indentation_mm: np.ndarray) -> np.ndarray:
        """Undeformed depth of tissue seen at depth ``d_obs`` under an indentation.

        The skin moves with the probe (indentation ``delta``); the soft tissue
        above the ribs compresses linearly; ribs and everything deeper move by
        ``rib_compliance * delta``. Forward map for ``d >= 0``::

            d_obs = d + delta * (1 - (1 - c) * min(d / T, 1))

        This is its exact inverse (``T`` = chest-wall thickness). Depths above
        the deformed skin (``d_obs < delta``) map to negative depth (gel / air).
        """
        T = self.subject.chest_wall_thickness_mm
        c = self.rib_compliance
        delta = indentation_mm
        scale = 1.0 - delta * (1.0 - c) / T
        shallow = (d_obs - delta) / scale
        deep = d_obs - c * delta
        return np.where(d_obs < delta, d_obs - delta, np.where(shallow <= T, shallow, deep))

    # --- anatomy --------------------------------------------------------------------------
    def nearest_rib(self, u: np.ndarray) -> np.ndarray:
        """Index ``k`` of the nearest rib, whose centre is at ``(k + 1/2) * d_rib``."""
        return np.rint(u / self.subject.rib_spacing_mm - 0.5)

    def rib_centre_u_mm(self, k: np.ndarray) -> np.ndarray:
        """``u`` of rib ``k``'s centre [mm]."""
        return (np.asarray(k) + 0.5) * self.subject.rib_spacing_mm

    def intercostal_space(self, u: np.ndarray) -> np.ndarray:
        """Index ``m`` of the intercostal space (centred at ``m * d_rib``) containing ``u``."""
        return np.rint(u / self.subject.rib_spacing_mm)


@dataclass(frozen=True)
class SpeckleField:
    """Rayleigh-distributed scatterer amplitude on a periodic 3-D grid in the chest.

    The field is the magnitude of smoothed complex white noise, so it has the
    statistics of fully developed speckle, with correlation lengths of the
    smoothing kernel (the system's point-spread function). It is fixed in the
    tissue: sampling it at tissue coordinates makes the same pose give the same
    speckle, and a move decorrelate it. Lookups are nearest-neighbour on a grid
    finer than the correlation length; the grid wraps around.
    """

    values: np.ndarray  # flat float32, shape n_u * n_v * n_d, mean 1
    spacing_mm: tuple[float, float, float]
    shape_log2: tuple[int, int, int]

    def sample(self, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Speckle amplitude at tissue coordinates (any broadcastable shape)."""
        su, sv, sd = self.spacing_mm
        lu, lv, ld = self.shape_log2
        iu = np.rint(u * (1.0 / su)).astype(np.int64) & ((1 << lu) - 1)
        iv = np.rint(v * (1.0 / sv)).astype(np.int64) & ((1 << lv) - 1)
        idd = np.rint(d * (1.0 / sd)).astype(np.int64) & ((1 << ld) - 1)
        return self.values[(iu << (lv + ld)) | (iv << ld) | idd]

    @property
    def nbytes(self) -> int:
        return int(self.values.nbytes)


@functools.lru_cache(maxsize=4)
def speckle_field(
    seed: int,
    spacing_mm: tuple[float, float, float] = (0.5, 0.5, 0.25),
    shape_log2: tuple[int, int, int] = (9, 6, 9),
    psf_sigma_mm: tuple[float, float, float] = (1.5, 1.0, 0.45),
) -> SpeckleField:
    """Generate (and cache) the speckle field for a seed.

    Defaults: 256 x 32 x 128 mm (u, v, depth) at 0.5 / 0.5 / 0.25 mm, 64 MiB.
    ``psf_sigma_mm`` is the Gaussian point-spread function (lateral, elevation,
    axial) of a ~3.5 MHz convex probe.
    """
    shape = tuple(1 << n for n in shape_log2)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EC1E]))
    sigma = [s / h for s, h in zip(psf_sigma_mm, spacing_mm)]
    # In-place filtering keeps the peak at two fields (ndimage filters work on line buffers).
    re = rng.standard_normal(shape, dtype=np.float32)
    ndimage.gaussian_filter(re, sigma, mode="wrap", output=re)
    im = rng.standard_normal(shape, dtype=np.float32)
    ndimage.gaussian_filter(im, sigma, mode="wrap", output=im)
    np.hypot(re, im, out=re)
    del im
    re /= re.mean()
    return SpeckleField(values=re.reshape(-1), spacing_mm=spacing_mm, shape_log2=shape_log2)
