"""Contact-force regulation along the probe axis (paper Eq. 9)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..defaults import DESIRED_FORCE_N
from .types import LawOutput, Stamped, check_fresh

__all__ = ["ForceRegulation", "ForceGains"]


@dataclass(frozen=True)
class ForceGains:
    """Parameters of Eq. (9).

    Attributes
    ----------
    target_n: desired contact force (the paper's 3.5 N, :data:`sipnav.defaults.DESIRED_FORCE_N`).
    kp: proportional gain [m/s per N].
    w: smoothing weight in [0, 1] (1 = no smoothing), per 1 kHz step.
    max_age_s: force readings older than this are stale.
    """

    target_n: float = DESIRED_FORCE_N
    kp: float = 0.02
    w: float = 0.1
    max_age_s: float = 0.005

    def __post_init__(self) -> None:
        if not (math.isfinite(self.target_n) and self.target_n > 0):
            raise ValueError(f"ForceGains: target_n={self.target_n!r} must be a force > 0 N")
        if not (math.isfinite(self.kp) and self.kp >= 0):
            raise ValueError(f"ForceGains: kp={self.kp!r} must be >= 0")
        if not 0.0 <= self.w <= 1.0:
            raise ValueError(f"ForceGains: w={self.w!r} must lie in [0, 1]")
        if not self.max_age_s > 0:
            raise ValueError(f"ForceGains: max_age_s={self.max_age_s!r} must be > 0")


class ForceRegulation:
    """Velocity-based force control with smoothing (Eq. 9)::

        v_fz[t] = w * Kpf * (F_des - F_z) + (1 - w) * v_fz[t - 1]

    ``F_z`` is the compressive force along the probe's +z (into the body), so
    too little force drives the probe in (+z). Returns a probe-frame twist with
    only ``vz`` set; invalid force readings return an invalid output and reset
    the smoothing state to zero.
    """

    def __init__(self, gains: ForceGains | None = None) -> None:
        self.gains = gains or ForceGains()
        self.v = 0.0

    def reset(self) -> None:
        self.v = 0.0

    def update(self, force: Stamped | None, now: float) -> LawOutput:
        bad = check_fresh("force", force, now, self.gains.max_age_s)
        if bad is not None:
            self.reset()
            return bad
        g = self.gains
        v = force.value
        if isinstance(v, float):
            f = v
        else:
            a = np.asarray(v, dtype=float)
            if a.size != 1:  # e.g. a wrench passed for the axial force
                self.reset()
                return LawOutput.invalid(f"force: expected one axial force [N], got shape {a.shape}", fault=True)
            f = float(a.reshape(()))
        self.v = g.w * g.kp * (g.target_n - f) + (1 - g.w) * self.v
        return LawOutput._of(np.array([0.0, 0.0, self.v, 0.0, 0.0, 0.0]))
