"""The 1 kHz servo step: laws -> fusion -> base frame -> joint velocities, or a stop."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..robot.interface import RobotState
from ..robot.panda import PandaKinematics
from .force import ForceRegulation
from .fusion import FusionLimits, fuse_twists, joint_velocity, limit_twist, probe_twist_to_base
from .ibvs import IBVS
from .limiter import JointMotionLimiter
from .normal import NormalPositioning
from .types import LawOutput, Stamped

__all__ = ["ServoController", "JointVelocityCommand", "StopCommand"]


@dataclass(frozen=True)
class JointVelocityCommand:
    """A motion command, produced only from fresh, finite inputs.

    Attributes
    ----------
    dq: ``(7,)`` joint velocities [rad/s].
    twist_probe: ``(6,)`` probe-frame twist ``dq`` realises (after the step's envelope
        and smoothing: the motion executed, not the one asked for).
    laws: the individual law outputs that went into it (for logging and audits).
    twist_target: ``(6,)`` the fused, speed-limited twist the step asked for (None: as ``twist_probe``).
    """

    dq: np.ndarray
    twist_probe: np.ndarray
    laws: dict[str, LawOutput] = field(default_factory=dict)
    twist_target: np.ndarray | None = None


@dataclass(frozen=True)
class StopCommand:
    """No motion: some input was missing, stale or bad.

    Attributes
    ----------
    reason: which input and why.
    latched: True for faults (non-finite or malformed data): the arm must be
        stopped and stay stopped. False for data that is merely missing or
        stale (e.g. before the first image): the arm holds still with zero
        velocity and servoing resumes when fresh data arrive.
    """

    reason: str
    latched: bool = False


class ServoController:
    """Combines A-SEE normal positioning, force regulation and IBVS.

    Any enabled law whose input is invalid makes the step return a
    :class:`StopCommand`, never a motion. A law set to ``None`` is disabled and
    contributes nothing.

    Parameters
    ----------
    kinematics: robot model (probe pose and Jacobian).
    normal, force, ibvs: the laws (``None`` disables one). ``ibvs`` is the in-plane law: IBVS (Eq. 6-8) or an
        image baseline of :mod:`sipnav.servo.baselines` with the same ``update`` / ``reset`` / ``gains`` face.
    limits: speed limits, damping and the owner of the axial velocity.
    max_state_age_s: joint states older than this are stale.
    """

    def __init__(
        self,
        kinematics: PandaKinematics,
        normal: NormalPositioning | None = None,
        force: ForceRegulation | None = None,
        ibvs: IBVS | None = None,
        limits: FusionLimits | None = None,
        max_state_age_s: float = 0.002,
    ) -> None:
        self.kin = kinematics
        self.normal = normal
        self.force = force
        self.ibvs = ibvs
        self.limits = limits or FusionLimits()
        self.max_state_age_s = max_state_age_s
        self.limiter = JointMotionLimiter(kinematics.dq_max, kinematics.ddq_max, kinematics.dddq_max)
        self._waiting, self._tilt_deg = False, 0.0

    def reset(self) -> None:
        self._waiting, self._tilt_deg = False, 0.0
        for law in (self.normal, self.force, self.ibvs):
            if law is not None:
                law.reset()
        self.limiter.reset()

    def executed(self, state: RobotState, dq: np.ndarray, laws: dict[str, LawOutput],
                 twist_target: np.ndarray | None = None) -> JointVelocityCommand:
        """The command ``dq`` with the probe-frame twist it realises at ``state``."""
        T, J = self.kin.pose_and_jacobian_unchecked(state.q)
        v, R = J @ dq, T[:3, :3]  # probe-origin velocity in base axes (LOCAL_WORLD_ALIGNED)
        return JointVelocityCommand(dq=dq, twist_probe=np.concatenate([R.T @ v[:3], R.T @ v[3:]]), laws=laws,
                                    twist_target=twist_target)

    def step(
        self,
        now: float,
        state: RobotState | None,
        lasers: Stamped | None = None,
        force: Stamped | None = None,
        features: Stamped | None = None,
    ) -> JointVelocityCommand | StopCommand:
        """One control step at time ``now`` [s]: the command, jerk-limited (:class:`JointMotionLimiter`), or a stop."""
        cmd = self._step(now, state, lasers, force, features)
        if isinstance(cmd, StopCommand):
            self.limiter.reset()  # the arm comes to rest; the next motion starts from rest
            return cmd
        return self.executed(state, self.limiter.step(cmd.dq), cmd.laws, cmd.twist_probe)

    def _step(self, now, state, lasers, force, features) -> JointVelocityCommand | StopCommand:
        if state is None:
            return StopCommand("robot state: missing")
        if not math.isfinite(float(state.q.sum() + state.dq.sum()) + state.t):
            return StopCommand("robot state: non-finite joints", latched=True)
        if now - state.t > self.max_state_age_s:
            return StopCommand(f"robot state: stale ({(now - state.t) * 1e3:.1f} ms old)")
        laws = self.laws(now, lasers, force, features)
        for name, out in laws.items():
            if not out.valid:
                return StopCommand(f"{name}: {out.reason}", latched=out.fault)
        twist_p = limit_twist(fuse_twists(laws["normal"], laws["ibvs"], laws["force"], self.limits.axial_owner), self.limits)
        return self.command(state, twist_p, laws)

    def laws(
        self, now: float, lasers: Stamped | None, force: Stamped | None, features: Stamped | None
    ) -> dict[str, LawOutput]:
        """Each law's output at ``now`` (a disabled law gives a valid zero twist)."""
        zero = LawOutput()
        out = {
            "normal": self.normal.update(lasers, now) if self.normal else zero,
            "force": self.force.update(force, now) if self.force else zero,
            "ibvs": self.ibvs.update(features, now) if self.ibvs else zero,
        }
        if out["ibvs"].valid and self._settling(out["normal"], lasers):
            out["ibvs"] = LawOutput(np.zeros(6), True, f"waiting for A-SEE: {self._tilt_deg:.1f} deg off the normal",
                                    waiting=True)
        return out

    def _settling(self, normal: LawOutput, lasers: Stamped | None) -> bool:
        """Whether IBVS waits for A-SEE (``IBVSGains.settle_tilt_deg``, with hysteresis); without valid
        lasers the last decision stands."""
        gate = self.ibvs.gains.settle_tilt_deg if self.ibvs is not None else None
        if gate is None or self.normal is None:
            return False
        if normal.valid and lasers is not None:
            tilt = math.degrees(float(np.abs(NormalPositioning.tilt_rad(np.asarray(lasers.value, float))).max()))
            if math.isfinite(tilt):
                self._tilt_deg = tilt
                if tilt > gate:
                    self._waiting = True
                elif tilt < 0.6 * gate:
                    self._waiting = False
        return self._waiting

    def command(
        self, state: RobotState, twist_probe: np.ndarray, laws: dict[str, LawOutput] | None = None
    ) -> JointVelocityCommand | StopCommand:
        """Joint velocities realising a probe-frame twist (already fused and limited) at ``state``."""
        if state.q.shape != (self.kin.nq,):
            return StopCommand(f"robot state: expected {self.kin.nq} joints, got shape {state.q.shape}", latched=True)
        if not math.isfinite(float(np.sum(twist_probe))):
            return StopCommand("twist: non-finite", latched=True)
        T, J = self.kin.pose_and_jacobian_unchecked(state.q)
        dq = joint_velocity(J, probe_twist_to_base(T, twist_probe), self.kin.dq_max, self.limits)
        if not math.isfinite(float(dq.sum())):
            return StopCommand("joint velocity: non-finite (singular Jacobian)", latched=True)
        return JointVelocityCommand(dq=dq, twist_probe=np.asarray(twist_probe, float), laws=laws or {})
