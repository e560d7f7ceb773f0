"""Convex probe geometry, scan lines and the pixel <-> probe-frame mapping.

The probe frame is defined in :mod:`sipnav.frames`: origin at the apex of the
convex face, z along the central beam into the body, x along the array. A convex
array of radius ``R`` has its virtual apex (centre of curvature) at
``(0, 0, -R)``; scan line ``i`` leaves the face at angle ``theta_i`` and a sample
at range ``r`` (from the face) lies at::

    x = (R + r) * sin(theta),   z = (R + r) * cos(theta) - R.

The scan-converted image is a regular pixel grid over the fan's bounding box
(:class:`ImageGeometry`): pixel centre ``(col, row)`` sits at
``x = x_min + (col + 0.5) * dx``, ``z = z_min + (row + 0.5) * dz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ConvexProbe", "ImageGeometry", "ScanConverter"]


@dataclass(frozen=True)
class ConvexProbe:
    """Convex (curvilinear) probe, defaults like a Clarius C3 HD in lung mode.

    Attributes
    ----------
    radius_mm: face curvature radius.
    sector_deg: total field-of-view angle.
    depth_mm: imaging depth measured from the face.
    n_lines: number of scan lines across the sector.
    n_samples: samples per scan line.
    frequency_mhz: centre frequency (drives attenuation).
    elevation_mm: face width along y (contact and force).
    """

    radius_mm: float = 45.0
    sector_deg: float = 70.0
    depth_mm: float = 100.0
    n_lines: int = 128
    n_samples: int = 256
    frequency_mhz: float = 3.5
    elevation_mm: float = 12.0

    def __post_init__(self) -> None:
        for key in ("radius_mm", "depth_mm", "frequency_mhz", "elevation_mm"):
            value = getattr(self, key)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"ConvexProbe: {key}={value!r} must be a finite number > 0")
        if not 0 < self.sector_deg < 180:
            raise ValueError(f"ConvexProbe: sector_deg={self.sector_deg!r} must lie in (0, 180)")
        for key in ("n_lines", "n_samples"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 8:
                raise ValueError(f"ConvexProbe: {key}={value!r} must be an integer >= 8")

    @property
    def thetas(self) -> np.ndarray:
        """Scan-line angles ``(n_lines,)`` [rad], from -x to +x."""
        half = math.radians(self.sector_deg) / 2
        return np.linspace(-half, half, self.n_lines)

    @property
    def ranges_mm(self) -> np.ndarray:
        """Sample ranges from the face ``(n_samples,)`` [mm]."""
        dr = self.depth_mm / self.n_samples
        return (np.arange(self.n_samples) + 0.5) * dr

    def sample_points_mm(self) -> np.ndarray:
        """Probe-frame positions of every scan-line sample, ``(n_lines, n_samples, 3)`` [mm]."""
        th = self.thetas[:, None]
        rho = self.radius_mm + self.ranges_mm[None, :]
        x = rho * np.sin(th)
        z = rho * np.cos(th) - self.radius_mm
        return np.stack([x, np.zeros_like(x), z], axis=-1)

    def face_points_mm(self, n_elevation: int = 3) -> np.ndarray:
        """Probe-frame points on the convex face ``(n_lines, n_elevation, 3)`` [mm]."""
        th = self.thetas[:, None]
        ys = np.linspace(-self.elevation_mm / 2, self.elevation_mm / 2, n_elevation)[None, :]
        x = np.broadcast_to(self.radius_mm * np.sin(th), (self.n_lines, n_elevation))
        z = np.broadcast_to(self.radius_mm * np.cos(th) - self.radius_mm, (self.n_lines, n_elevation))
        y = np.broadcast_to(ys, (self.n_lines, n_elevation))
        return np.stack([x, y, z], axis=-1)

    def fan_bounds_mm(self) -> tuple[float, float, float, float]:
        """Bounding box ``(x_min, x_max, z_min, z_max)`` of the fan [mm]."""
        half = math.radians(self.sector_deg) / 2
        rho = self.radius_mm + self.depth_mm
        x_max = rho * math.sin(half)
        z_min = self.radius_mm * math.cos(half) - self.radius_mm
        return -x_max, x_max, z_min, self.depth_mm


@dataclass(frozen=True)
class ImageGeometry:
    """Pixel grid of a scan-converted image over a probe-frame rectangle.

    Pixel ``(col, row)`` has its centre at probe-frame
    ``x = x_min_mm + (col + 0.5) * dx_mm`` and ``z = z_min_mm + (row + 0.5) * dz_mm``
    (y = 0, the imaging plane). Images are ``(height, width)`` arrays.
    """

    width: int
    height: int
    x_min_mm: float
    x_max_mm: float
    z_min_mm: float
    z_max_mm: float

    def __post_init__(self) -> None:
        for key in ("width", "height"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 8:
                raise ValueError(f"ImageGeometry: {key}={value!r} must be an integer >= 8")
        if not self.x_max_mm > self.x_min_mm or not self.z_max_mm > self.z_min_mm:
            raise ValueError(
                f"ImageGeometry: empty extent x=[{self.x_min_mm}, {self.x_max_mm}], "
                f"z=[{self.z_min_mm}, {self.z_max_mm}] mm"
            )

    @classmethod
    def for_probe(cls, probe: ConvexProbe, width: int = 256, height: int = 256) -> "ImageGeometry":
        """The grid that exactly covers the probe's fan."""
        x0, x1, z0, z1 = probe.fan_bounds_mm()
        return cls(width=width, height=height, x_min_mm=x0, x_max_mm=x1, z_min_mm=z0, z_max_mm=z1)

    @property
    def dx_mm(self) -> float:
        """Pixel width [mm]."""
        return (self.x_max_mm - self.x_min_mm) / self.width

    @property
    def dz_mm(self) -> float:
        """Pixel height [mm]."""
        return (self.z_max_mm - self.z_min_mm) / self.height

    def pixel_to_mm(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Probe-frame ``(x, z)`` [mm] of (fractional) pixel coordinates."""
        col = np.asarray(col, dtype=float)
        row = np.asarray(row, dtype=float)
        return self.x_min_mm + (col + 0.5) * self.dx_mm, self.z_min_mm + (row + 0.5) * self.dz_mm

    def mm_to_pixel(self, x_mm: np.ndarray, z_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional pixel ``(col, row)`` of probe-frame ``(x, z)`` [mm]."""
        x_mm = np.asarray(x_mm, dtype=float)
        z_mm = np.asarray(z_mm, dtype=float)
        return (x_mm - self.x_min_mm) / self.dx_mm - 0.5, (z_mm - self.z_min_mm) / self.dz_mm - 0.5

    def resized(self, width: int, height: int) -> "ImageGeometry":
        """Same extent at another pixel count."""
        return ImageGeometry(width, height, self.x_min_mm, self.x_max_mm, self.z_min_mm, self.z_max_mm)


class ScanConverter:
    """Polar (scan line x sample) to Cartesian image conversion with OpenCV ``remap``.

    The maps are computed once; :meth:`image` interpolates linearly,
    :meth:`nearest_index` gives the nearest neighbours (for instance masks). Pixels outside
    the fan are 0.
    """

    def __init__(self, probe: ConvexProbe, geometry: ImageGeometry) -> None:
        self.probe = probe
        self.geometry = geometry
        cols, rows = np.meshgrid(np.arange(geometry.width), np.arange(geometry.height))
        x, z = geometry.pixel_to_mm(cols, rows)
        theta = np.arctan2(x, z + probe.radius_mm)
        rng = np.hypot(x, z + probe.radius_mm) - probe.radius_mm
        thetas = probe.thetas
        dtheta = thetas[1] - thetas[0]
        dr = probe.depth_mm / probe.n_samples
        line = (theta - thetas[0]) / dtheta
        sample = rng / dr - 0.5
        inside = (line >= -0.5) & (line <= probe.n_lines - 0.5) & (rng >= 0) & (rng <= probe.depth_mm)
        self.fan_mask = inside
        # Pixels outside the fan point outside the source, where remap writes the border value.
        line = np.where(inside, np.clip(line, 0, probe.n_lines - 1), -10)
        sample = np.where(inside, np.clip(sample, 0, probe.n_samples - 1), -10)
        self._map_x = sample.astype(np.float32)  # remap: x indexes columns (samples)
        self._map_y = line.astype(np.float32)  # y indexes rows (lines)

    def image(self, polar: np.ndarray) -> np.ndarray:
        """Scan-convert ``polar: (n_lines, n_samples)`` float32 -> ``(H, W)`` float32."""
        return cv2.remap(polar, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def nearest_index(self) -> np.ndarray:
        """``(H, W)`` int64 flat index ``line * n_samples + sample`` of each pixel's nearest polar sample (the one
        OpenCV's nearest-neighbour ``remap`` takes), -1 outside the fan: scan conversion of labels."""
        L, S = self.probe.n_lines, self.probe.n_samples
        if L * S >= 1 << 24:  # float32 holds the indices exactly below 2^24
            raise ValueError(f"ScanConverter: n_lines * n_samples = {L * S} must be < 2^24 for label scan conversion")
        flat = np.arange(L * S, dtype=np.float32).reshape(L, S)
        out = cv2.remap(flat, self._map_x, self._map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=-1)
        return np.where(self.fan_mask, out, -1).astype(np.int64)
