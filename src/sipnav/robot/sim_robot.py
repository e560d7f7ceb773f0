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
        if dq.shape != (self.kin.nq,) or not np.all(np.isfinite(dq)):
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
        kin, tol = self.kin, 1.0 + self.REFLEX_TOLERANCE
        acc = (dq - self._cmd) / self.dt
        for name, value, limit in (("velocity", dq, kin.dq_max), ("acceleration", acc, kin.ddq_max),
                                   ("jerk", (acc - self._cmd_acc) / self.dt, kin.dddq_max)):
            over = np.abs(value) > limit * tol
            if over.any():
                j = int(np.argmax(np.abs(value) / limit))
                return f"joint {j + 1} commanded {name} {abs(value[j]):.3g} above its limit {limit[j]:.3g}"
        q_next = self._q + dq * self.dt
        past = ((q_next > kin.q_max) & (dq > 0)) | ((q_next < kin.q_min) & (dq < 0))
        if past.any():
            return f"joint {int(np.argmax(past)) + 1} commanded past its position limit"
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
        cmd = np.clip(self._cmd, -kin.dq_max, kin.dq_max)
        if self.lag_s > 0:
            want = self._dq + (cmd - self._dq) * (1.0 - math.exp(-dt / self.lag_s))
        else:
            want = cmd
        # Brake ahead of the position limits: never faster than what can still stop in time.
        room_up = np.maximum(kin.q_max - self._q, 0.0)
        room_down = np.maximum(self._q - kin.q_min, 0.0)
        a = kin.ddq_max
        v_up = a * (np.sqrt(dt * dt / 4 + 2 * room_up / a) - dt / 2)  # discrete-time stopping speed
        v_down = a * (np.sqrt(dt * dt / 4 + 2 * room_down / a) - dt / 2)
        want = np.clip(want, -v_down, v_up)
        ddq = np.clip((want - self._dq) / dt, -kin.ddq_max, kin.ddq_max)
        dq = np.clip(self._dq + ddq * dt, -kin.dq_max, kin.dq_max)
        q = self._q + dq * dt
        at_limit = (q < kin.q_min) | (q > kin.q_max)
        q = np.clip(q, kin.q_min, kin.q_max)
        dq[at_limit] = 0.0
        self._q, self._dq = q, dq
        self._t += dt

    def run(self, duration: float) -> None:
        """Advance ``duration`` [s] with the current command."""
        for _ in range(int(round(duration / self.dt))):
            self.step()
