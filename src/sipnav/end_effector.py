"""The A-SEE end-effector: probe mount and the four laser distance sensors.

Sensor layout (probe frame, see :mod:`sipnav.frames`), matching Eq. (1) of the
paper, where ``e13 = d3 - d1`` drives the rotation about the probe's x axis
(out-of-plane) and ``e24 = d4 - d2`` the rotation about its y axis (in-plane):

* pair 1-3 lies along **y**: S1 at ``-y``, S3 at ``+y``. A positive rotation about
  x moves the ``+y`` sensor towards the body, so ``e13 > 0`` (skin further away
  on the ``+y`` side) needs ``w_x > 0``;
* pair 2-4 lies along **x**: S2 at ``+x``, S4 at ``-x``. A positive rotation about
  y moves the ``-x`` sensor towards the body, so ``e24 > 0`` (skin further away
  on the ``-x`` side) needs ``w_y > 0``.

With this layout both PD gains of Eq. (1) are positive. All four sensors point
along the probe's +z axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .frames import make_T, rot_x

__all__ = ["ASeeLayout", "EndEffector"]


@dataclass(frozen=True)
class ASeeLayout:
    """Geometry of the four-laser ring around the probe.

    Attributes
    ----------
    ring_radius_m: distance of each sensor from the probe axis.
    mount_height_m: height of the sensor ring above the probe tip (along -z).
    """

    ring_radius_m: float = 0.040
    mount_height_m: float = 0.030

    #: azimuth of sensors 1..4 in the probe x-y plane [rad]: S1 -y, S2 +x, S3 +y, S4 -x.
    azimuths: tuple[float, float, float, float] = (-math.pi / 2, 0.0, math.pi / 2, math.pi)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ring_radius_m) and self.ring_radius_m > 0):
            raise ValueError(f"ASeeLayout: ring_radius_m={self.ring_radius_m!r} must be > 0")
        if not (math.isfinite(self.mount_height_m) and self.mount_height_m >= 0):
            raise ValueError(f"ASeeLayout: mount_height_m={self.mount_height_m!r} must be >= 0")

    def positions_probe(self) -> np.ndarray:
        """Sensor origins ``(4, 3)`` in the probe frame [m]."""
        a = np.asarray(self.azimuths)
        r = self.ring_radius_m
        return np.stack([r * np.cos(a), r * np.sin(a), np.full(4, -self.mount_height_m)], axis=1)

    def directions_probe(self) -> np.ndarray:
        """Unit beam directions ``(4, 3)`` in the probe frame (all +z)."""
        return np.tile(np.array([0.0, 0.0, 1.0]), (4, 1))


@dataclass(frozen=True)
class EndEffector:
    """Probe mount on the Panda flange.

    ``T_flange_probe`` is built from the probe's offset along the flange z axis
    (``probe_offset_m``: flange face to probe tip) and a rotation of the probe
    about the flange z axis (``probe_yaw_rad``), which sets where the array
    (probe x) points. The Panda flange z axis points out of the flange, so the
    probe's z (beam) coincides with the flange's z.
    """

    probe_offset_m: float = 0.160
    probe_yaw_rad: float = -math.pi / 4
    lateral_offset_m: tuple[float, float] = (0.0, 0.0)
    layout: ASeeLayout = field(default_factory=ASeeLayout)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.probe_offset_m) and self.probe_offset_m > 0):
            raise ValueError(f"EndEffector: probe_offset_m={self.probe_offset_m!r} must be > 0")
        if not math.isfinite(self.probe_yaw_rad):
            raise ValueError(f"EndEffector: probe_yaw_rad={self.probe_yaw_rad!r} must be finite")

    @property
    def T_flange_probe(self) -> np.ndarray:
        """Pose of the probe tip frame in the flange frame ``(4, 4)``."""
        c, s = math.cos(self.probe_yaw_rad), math.sin(self.probe_yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = np.array([self.lateral_offset_m[0], self.lateral_offset_m[1], self.probe_offset_m])
        return make_T(R, p)


# Probe frame pointing down in a z-up world: used to build default poses.
R_PROBE_DOWN = rot_x(math.pi)
