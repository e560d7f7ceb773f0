"""A simulated Panda: integrates joint-velocity commands at 1 kHz.

The joints follow the command through a first-order lag (time constant
``lag_s``), saturated by the Panda's acceleration and velocity limits, and brake
ahead of the joint position limits so that they stop on them. ``read_state`` reports the integrated state.

Like a Panda, the arm checks the command stream (``reflexes``): a commanded joint
velocity above its limit, a commanded acceleration or jerk (differences of
consecutive commands) above the Panda's limits, or a command that would carry a
joint past its position limit within one step stops the arm (latched, with the
reason in :attr:`SimulatedRobot.stop_reason`) instead of being clipped.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .interface import Robot, RobotState
from .panda import PandaKinematics

__all__ = ["SimulatedRobot"]


class SimulatedRobot(Robot):
    """Simulated Panda arm.

    Parameters
    ----------
    kinematics: the arm model (limits come from it).
    q0: ``(7,)`` initial joints [rad].
    dt: integration step [s] (1 ms: the Panda's control rate).
    lag_s: first-order velocity response time constant [s]; 0 = ideal tracking.
    reflexes: stop on a command that breaks the velocity, acceleration, jerk or position limits.
    """

    #: Relative tolerance of the reflex checks (floating-point slack, not a margin).
    REFLEX_TOLERANCE = 1e-6

    def __init__(self, kinematics: PandaKinematics, q0: np.ndarray, dt: float = 1e-3, lag_s: float = 0.005,
                 reflexes: bool = True) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"SimulatedRobot: dt={dt!r} must be > 0 s")
        if not (math.isfinite(lag_s) and lag_s >= 0):
            raise ValueError(f"SimulatedRobot: lag_s={lag_s!r} must be >= 0 s")
        self.kin = kinematics
        q0 = kinematics.check_q(q0)
        if np.any(q0 < kinematics.q_min) or np.any(q0 > kinematics.q_max):
            raise ValueError(f"SimulatedRobot: q0={q0!r} is outside the joint limits")
        self.dt = float(dt)
        self.lag_s = float(lag_s)
        self._q = q0.copy()
        self._dq = np.zeros(kinematics.nq)
        self._cmd = np.zeros(kinematics.nq)
        self._cmd_acc = np.zeros(kinematics.nq)
        self.reflexes = bool(reflexes)
        self._t = 0.0
        self._stopped = False
        self.stop_reason = ""

    # --- Robot interface -----------------------------------------------------------------
    def read_state(self) -> RobotState:
        return RobotState(t=self._t, q=self._q.copy(), dq=self._dq.copy())

    def command_joint_velocity(self, dq: np.ndarray) -> None:
        dq = np.asarray(dq, dtype=float)
        if dq.shape != (self.kin.nq,) or not np.isfinite(dq).all():
            raise ValueError(f"command_joint_velocity: dq must be a finite ({self.kin.nq},) vector [rad/s], got {dq!r}")
        if self._stopped:
            return
        if self.reflexes:
            reflex = self._reflex(dq)
            if reflex:
                self.stop(f"reflex: {reflex}")
                return
        self._cmd_acc = (dq - self._cmd) / self.dt
        self._cmd = dq.copy()

    def _reflex(self, dq: np.ndarray) -> str:
        """Why the command ``dq`` breaks a limit ("" if it does not), as a Panda's reflex would."""
        kin = self.kin
        kind, j, value, limit = _reflex_check(dq, self._cmd, self._cmd_acc, self._q, kin.dq_max, kin.ddq_max,
                                              kin.dddq_max, kin.q_min, kin.q_max, self.dt, 1.0 + self.REFLEX_TOLERANCE)
        if kind == _REFLEX_POSITION:
            return f"joint {j + 1} commanded past its position limit"
        if kind != _REFLEX_NONE:
            return f"joint {j + 1} commanded {_REFLEX_NAMES[kind]} {value:.3g} above its limit {limit:.3g}"
        return ""

    def hold(self) -> None:
        """Zero command, reached within the arm's own limits (no reflex check: the arm brakes itself)."""
        self._cmd = np.zeros(self.kin.nq)
        self._cmd_acc = np.zeros(self.kin.nq)

    def stop(self, reason: str = "") -> None:
        self._stopped = True
        self.stop_reason = reason
        self._cmd = np.zeros(self.kin.nq)
        self._cmd_acc = np.zeros(self.kin.nq)

    def resume(self) -> None:
        self._stopped = False
        self.stop_reason = ""

    @property
    def stopped(self) -> bool:
        return self._stopped

    # --- physics ---------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    def step(self) -> None:
        """Advance one step ``dt``."""
        kin, dt = self.kin, self.dt
        follow = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0 else -1.0
        q, dq = np.empty_like(self._q), np.empty_like(self._dq)
        _integrate(self._q, self._dq, self._cmd, kin.dq_max, kin.ddq_max, kin.q_min, kin.q_max, dt, follow, q, dq)
        self._q, self._dq = q, dq
        self._t += dt

    def run(self, duration: float) -> None:
        """Advance ``duration`` [s] with the current command."""
        for _ in range(int(round(duration / self.dt))):
            self.step()


@numba.njit(cache=True, nogil=True)
def _integrate(q, dq, cmd, dq_max, ddq_max, q_min, q_max, dt, follow, q_out, dq_out):
    """One step of the joints (into ``q_out``, ``dq_out``): the command clipped to the velocity limits, followed
    through the lag (``follow = 1 - exp(-dt / lag)``, < 0 without lag), never faster than what can still stop before
    a position limit (discrete-time stopping speed), acceleration- and velocity-saturated; a joint that reaches a
    position limit stops on it."""
    half_dt2 = dt * dt / 4
    half_dt = dt / 2
    for k in range(q.shape[0]):
        c = min(max(cmd[k], -dq_max[k]), dq_max[k])
        want = dq[k] + (c - dq[k]) * follow if follow >= 0 else c
        a = ddq_max[k]
        v_up = a * (math.sqrt(half_dt2 + 2 * max(q_max[k] - q[k], 0.0) / a) - half_dt)
        v_down = a * (math.sqrt(half_dt2 + 2 * max(q[k] - q_min[k], 0.0) / a) - half_dt)
        want = min(max(want, -v_down), v_up)
        ddq = min(max((want - dq[k]) / dt, -a), a)
        v = min(max(dq[k] + ddq * dt, -dq_max[k]), dq_max[k])
        p = q[k] + v * dt
        if p < q_min[k] or p > q_max[k]:
            v = 0.0
        q_out[k] = min(max(p, q_min[k]), q_max[k])
        dq_out[k] = v


_REFLEX_NONE, _REFLEX_POSITION = 0, 4
_REFLEX_NAMES = {1: "velocity", 2: "acceleration", 3: "jerk"}


@numba.njit(cache=True, nogil=True)
def _reflex_check(dq, cmd, cmd_acc, q, dq_max, ddq_max, dddq_max, q_min, q_max, dt, tol):
    """``(kind, joint, |value|, limit)`` of the first limit the command ``dq`` breaks: velocity (1), commanded
    acceleration (2), jerk (3), each naming the joint furthest over it, or a joint carried past its position limit
    within one step (4); ``(0, -1, 0, 0)`` when none."""
    n = dq.shape[0]
    acc = (dq - cmd) / dt
    jerk = (acc - cmd_acc) / dt
    for kind in range(1, 4):
        value = dq if kind == 1 else (acc if kind == 2 else jerk)
        limit = dq_max if kind == 1 else (ddq_max if kind == 2 else dddq_max)
        over = False
        for k in range(n):
            if abs(value[k]) > limit[k] * tol:
                over = True
        if over:
            j, worst = 0, -1.0
            for k in range(n):
                r = abs(value[k]) / limit[k]
                if r > worst:
                    j, worst = k, r
            return kind, j, abs(value[j]), limit[j]
    for k in range(n):
        p = q[k] + dq[k] * dt
        if (p > q_max[k] and dq[k] > 0) or (p < q_min[k] and dq[k] < 0):
            return _REFLEX_POSITION, k, 0.0, 0.0
    return _REFLEX_NONE, -1, 0.0, 0.0
