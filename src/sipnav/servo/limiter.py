"""Jerk- and acceleration-limited joint velocity commands that keep their direction.

A Panda refuses a joint-velocity command stream whose acceleration or jerk
exceeds its limits (a *reflex*: the arm stops). Control laws jump, at every new
image for instance, so the last stage of the command path turns each target
velocity into the next 1 kHz sample of a smooth profile towards it.

Why not a per-joint time-optimal generator (Ruckig, libfranka's own)? Run per
joint, its profiles end together but differ in shape whenever they cannot be
phase-synchronised (from any state with non-proportional accelerations), so
during every transient the joints move in a mix the laws never asked for: the
probe drifts sideways (measured on a navigation: up to 0.7 mm/s along probe y
and 1.7 mrad/s about z, axes no law drives). Here every change is a uniform
scaling of one vector, so the command stays a linear combination of what the
laws asked for: a motion none of them requested cannot appear (the auditor of
the fault campaign checks exactly this).

The profile is a first-order approach to the target (time constant ``tau_s``):
the acceleration that would close the gap in ``tau_s`` is scaled, as one vector,
into the acceleration limits, and the current acceleration moves towards it as
fast as the jerk limits allow, again by one scale for the whole vector.

The arithmetic of a step runs in one numba kernel (:func:`sipnav.servo._kernels.limiter_kernel`, the same
operations in the same order); :meth:`JointMotionLimiter._step_np` is the NumPy form, used where the state
was set from outside with other shapes.
"""

from __future__ import annotations

import math

import numpy as np

from . import _kernels

__all__ = ["JointMotionLimiter"]


class JointMotionLimiter:
    """Next joint-velocity sample towards a target, within velocity, acceleration and jerk limits.

    Parameters
    ----------
    dq_max, ddq_max, dddq_max: ``(n,)`` limits [rad/s, rad/s^2, rad/s^3].
    dt: control period [s].
    fraction: the limits used are this fraction of the given ones (margin for the arm's own checks).
    tau_s: time constant of the approach to the target [s].
    """

    #: Closer than this to the target [rad/s], with almost no acceleration left, the profile has arrived.
    SNAP_RAD_S = 1e-6

    def __init__(self, dq_max: np.ndarray, ddq_max: np.ndarray, dddq_max: np.ndarray, dt: float = 1e-3,
                 fraction: float = 0.9, tau_s: float = 0.004) -> None:
        lims = [np.asarray(v, dtype=float) for v in (dq_max, ddq_max, dddq_max)]
        n = lims[0].size
        if any(v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v <= 0) for v in lims):
            raise ValueError(f"JointMotionLimiter: limits must be positive finite ({n},) vectors, got {lims!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"JointMotionLimiter: dt={dt!r} must be > 0 s")
        if not 0 < fraction <= 1:
            raise ValueError(f"JointMotionLimiter: fraction={fraction!r} must lie in (0, 1]")
        if not (math.isfinite(tau_s) and tau_s >= dt):
            raise ValueError(f"JointMotionLimiter: tau_s={tau_s!r} must be at least dt={dt!r}")
        self.n, self.dt, self.fraction, self.tau_s = n, float(dt), float(fraction), float(tau_s)
        self.dq_max, self.ddq_max, self.dddq_max = (fraction * v for v in lims)
        self.reset()

    def reset(self, dq: np.ndarray | None = None) -> None:
        """Start the next profile from velocity ``dq`` (zero if None) at zero acceleration."""
        self.dq = np.zeros(self.n) if dq is None else np.array(dq, dtype=float)  # own copies: step updates them
        self.ddq = np.zeros(self.n)

    def step(self, target_dq: np.ndarray) -> np.ndarray:
        """The next command ``(n,)`` [rad/s] on the way to ``target_dq``."""
        target = np.asarray(target_dq, dtype=float)
        if target.shape == (self.n,):
            out = np.empty(self.n)
            code = _kernels.limiter_kernel(np.ascontiguousarray(target), self.dq, self.ddq, self.dq_max, self.ddq_max,
                                           self.dddq_max, self.dt, self.tau_s, self.SNAP_RAD_S, out)
            if code == _kernels.LIM_OK:
                return out
            if code == _kernels.LIM_SHAPES:  # a state set from outside: NumPy's rules
                return self._step_np(target, target_dq)
        raise ValueError(f"JointMotionLimiter.step: target_dq must be a finite ({self.n},) vector, got {target_dq!r}")

    def _step_np(self, target: np.ndarray, target_dq: np.ndarray) -> np.ndarray:
        """:meth:`step` in NumPy."""
        if target.shape != (self.n,) or not np.isfinite(target).all():
            raise ValueError(f"JointMotionLimiter.step: target_dq must be a finite ({self.n},) vector, got {target_dq!r}")
        over = float((np.abs(target) / self.dq_max).max())
        if over > 1.0:
            target = target / over  # same direction, within the velocity limits
        dt = self.dt
        # the acceleration that would close the gap in tau_s, scaled as one vector into the acceleration limits
        a_des = (target - self.dq) / self.tau_s
        a_des = a_des / max(1.0, float((np.abs(a_des) / self.ddq_max).max()))
        # reached from the current acceleration within the jerk limits, again by one scale for the whole vector
        # (both ends lie within the acceleration box, so every point between them does)
        step = a_des - self.ddq
        self.ddq = self.ddq + step / max(1.0, float((np.abs(step) / (self.dddq_max * dt)).max()))
        self.dq = self.dq + self.ddq * dt
        if float(np.abs(self.dq - target).max()) < self.SNAP_RAD_S and float((np.abs(self.ddq) / self.ddq_max).max()) < 1e-3:
            self.dq, self.ddq = target.copy(), np.zeros(self.n)  # arrived (exactly at rest, for a zero target)
        return self.dq.copy()
