"""The fast 1 kHz control step (numba kernels, plain-float laws) computes what the NumPy formulas compute.

The reference functions below are the NumPy code of the servo step as it was before the kernels
(fusion, damped pseudo-inverse, jerk limiter, the supervisor's envelope and laser checks, the three
laws, the executed twist). They are run side by side with the shipped code on a few hundred steps of
varied inputs, good and bad (NaN and infinite lasers, stale and future stamps, missing force, a
near-singular Jacobian, joint and workspace limits), unsupervised and under the supervisor, and every
command, stop reason and supervisor state must agree (joint velocities to round-off).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import numpy as np
import pinocchio as pin
import pytest

from sipnav.robot import PandaKinematics
from sipnav.robot.interface import RobotState
from sipnav.robot.panda import PANDA_READY_Q
from sipnav.servo import (IBVS, ForceRegulation, FusionLimits, IBVSGains, LawOutput, NormalPositioning,
                          ServoController, Stamped, Supervisor, SupervisorLimits, check_fresh, fuse_twists,
                          joint_velocity, limit_twist, probe_twist_to_base)
from sipnav.servo import _kernels
from sipnav.servo.controller import JointVelocityCommand, StopCommand
from sipnav.servo.fusion import _fuse, _limit
from sipnav.servo.limiter import JointMotionLimiter
from sipnav.servo.supervisor import _offset

RTOL = 1e-9  # on dq and the twists, relative to the vector's largest entry


# --- the NumPy reference ---------------------------------------------------------------------------------------
def ref_check_fresh(name, m, now, max_age):
    if m is None:
        return LawOutput.invalid(f"{name}: missing")
    if not math.isfinite(m.t):
        return LawOutput.invalid(f"{name}: time stamp {m.t!r} is not finite", fault=True)
    age = now - m.t
    if age > max_age:
        return LawOutput.invalid(f"{name}: stale ({age * 1e3:.1f} ms old, limit {max_age * 1e3:.1f} ms)")
    if age < -1e-9:
        return LawOutput.invalid(f"{name}: time stamp {m.t:.4f} s is in the future (now {now:.4f} s)", fault=True)
    try:
        v = np.asarray(m.value, dtype=float)
    except (TypeError, ValueError):
        return LawOutput.invalid(f"{name}: value {m.value!r} is not a number", fault=True)
    if not math.isfinite(float(v.sum())):
        return LawOutput.invalid(f"{name}: non-finite value {v!r}", fault=True)
    return None


def ref_joint_velocity(J, twist_b, dq_max, limits):
    JJt = J @ J.T
    s_min2 = max(float(np.linalg.eigvalsh(JJt)[0]), 0.0)
    eps, lam = limits.dls_epsilon, limits.dls_lambda_max
    lam2 = lam**2 * (1.0 - s_min2 / eps**2) if s_min2 < eps**2 else 0.0
    if lam2 > 0:
        JJt = JJt + lam2 * np.eye(6)
    dq = J.T @ np.linalg.solve(JJt, twist_b)
    ratio = float((np.abs(dq) / dq_max).max())
    return dq / ratio if ratio > 1.0 else dq


class RefLimiter(JointMotionLimiter):
    def step(self, target_dq):
        target = np.asarray(target_dq, dtype=float)
        if target.shape != (self.n,) or not np.isfinite(target).all():
            raise ValueError(f"JointMotionLimiter.step: target_dq must be a finite ({self.n},) vector, got {target_dq!r}")
        over = float((np.abs(target) / self.dq_max).max())
        if over > 1.0:
            target = target / over
        a_des = (target - self.dq) / self.tau_s
        a_des = a_des / max(1.0, float((np.abs(a_des) / self.ddq_max).max()))
        step = a_des - self.ddq
        self.ddq = self.ddq + step / max(1.0, float((np.abs(step) / (self.dddq_max * self.dt)).max()))
        self.dq = self.dq + self.ddq * self.dt
        if float(np.abs(self.dq - target).max()) < self.SNAP_RAD_S and float((np.abs(self.ddq) / self.ddq_max).max()) < 1e-3:
            self.dq, self.ddq = target.copy(), np.zeros(self.n)
        return self.dq.copy()


class RefNormal(NormalPositioning):
    def reset(self):
        self._p, self._d = None, np.zeros(2)

    def update(self, lasers, now):
        bad = ref_check_fresh("lasers", lasers, now, self.gains.max_age_s)
        if bad is not None:
            self.reset()
            return bad
        d = np.asarray(lasers.value, dtype=float)
        if d.shape != (4,):
            self.reset()
            return LawOutput.invalid(f"lasers: expected 4 readings, got shape {d.shape}", fault=True)
        g = self.gains
        if self._p is None:
            self._p = (lasers.t, self.errors(d))
        elif lasers.t > self._p[0]:
            t_prev, e_prev = self._p
            dt = lasers.t - t_prev
            e_new = e_prev + dt / (g.error_tau_s + dt) * (self.errors(d) - e_prev)
            self._d = self._d + dt / (g.derivative_tau_s + dt) * ((e_new - e_prev) / dt - self._d)
            self._p = (lasers.t, e_new)
        w = g.kp * self._p[1] + g.kd * self._d
        twist = np.zeros(6)
        twist[3], twist[4] = w[0], w[1]
        return LawOutput(twist)


class RefForce(ForceRegulation):
    def update(self, force, now):
        bad = ref_check_fresh("force", force, now, self.gains.max_age_s)
        if bad is not None:
            self.reset()
            return bad
        g = self.gains
        f = float(np.asarray(force.value, dtype=float))
        self.v = g.w * g.kp * (g.target_n - f) + (1 - g.w) * self.v
        twist = np.zeros(6)
        twist[2] = self.v
        return LawOutput(twist)


class RefIBVS(IBVS):
    def update(self, features, now):
        g = self.gains
        if features is None:
            return LawOutput.invalid("features: missing")
        if not isinstance(features.value, Mapping):
            return LawOutput.invalid("features: expected a mapping {class: (p, p_star)}", fault=True)
        bad = ref_check_fresh("features", Stamped(features.t, 0.0), now, g.max_age_s)
        if bad is not None:
            return bad
        if self._memo is not None and self._memo[0] is features:
            return self._memo[1]
        feats = {}
        out = None
        for name, pair in features.value.items():
            p, p_star = (np.asarray(x, dtype=float) for x in pair)
            if p.shape != (3,) or p_star.shape != (3,) or not math.isfinite(float(p.sum() + p_star.sum())):
                out = LawOutput.invalid(f"features: class {name!r} has a non-finite or malformed point", fault=True)
                break
            if g.weights.get(name, 0.0) > 0:
                feats[name] = (p, p_star)
        if out is None and not feats:
            out = LawOutput.invalid("features: no anatomy detected")
        if out is None:
            err = float(np.linalg.norm(self.weighted_error(feats)[self._rows]))
            if self.terminated:
                if g.rearm_factor is not None and err > g.rearm_factor * g.stop_threshold_m:
                    self.terminated = False
                else:
                    out = LawOutput(np.zeros(6), True, "converged")
            elif err < g.stop_threshold_m:
                self.terminated = True
                out = LawOutput(np.zeros(6), True, "converged")
        if out is None:
            twist = np.zeros(6)
            for name, (p, p_star) in feats.items():
                twist += g.weights[name] * self.class_twist(p, p_star)  # class_twist: the NumPy form
            out = LawOutput(twist)
        out.twist.setflags(write=False)
        self._memo = (features, out)
        return out


def ref_executed(kin, state, dq, laws, twist_target=None):
    T, J = kin.pose_and_jacobian_unchecked(state.q)
    v, R = J @ dq, T[:3, :3]
    return JointVelocityCommand(dq=dq, twist_probe=np.concatenate([R.T @ v[:3], R.T @ v[3:]]), laws=laws,
                                twist_target=twist_target)


class RefController(ServoController):
    """:class:`ServoController` with every numeric step in NumPy (the laws are the Ref* ones)."""

    def __init__(self, kin, normal=True, fusion=None, gains=None):
        super().__init__(kin, RefNormal() if normal else None, RefForce(), RefIBVS(gains), fusion)
        self.limiter = RefLimiter(kin.dq_max, kin.ddq_max, kin.dddq_max)

    def executed(self, state, dq, laws, twist_target=None):
        return ref_executed(self.kin, state, dq, laws, twist_target)

    def _step(self, now, state, lasers, force, features):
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
        tw = limit_twist(fuse_twists(laws["normal"], laws["ibvs"], laws["force"], self.limits.axial_owner), self.limits)
        return self.command(state, tw, laws)

    def laws(self, now, lasers, force, features):
        zero = LawOutput()
        out = {"normal": self.normal.update(lasers, now) if self.normal else zero,
               "force": self.force.update(force, now) if self.force else zero,
               "ibvs": self.ibvs.update(features, now) if self.ibvs else zero}
        if out["ibvs"].valid and self._settling(out["normal"], lasers):
            out["ibvs"] = LawOutput(np.zeros(6), True, f"waiting for A-SEE: {self._tilt_deg:.1f} deg off the normal",
                                    waiting=True)
        return out

    def _settling(self, normal, lasers):
        gate = self.ibvs.gains.settle_tilt_deg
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

    def command(self, state, twist_probe, laws=None):
        if state.q.shape != (self.kin.nq,):
            return StopCommand(f"robot state: expected {self.kin.nq} joints, got shape {state.q.shape}", latched=True)
        if not math.isfinite(float(np.sum(twist_probe))):
            return StopCommand("twist: non-finite", latched=True)
        T, J = self.kin.pose_and_jacobian_unchecked(state.q)
        dq = ref_joint_velocity(J, probe_twist_to_base(T, twist_probe), self.kin.dq_max, self.limits)
        if not math.isfinite(float(dq.sum())):
            return StopCommand("joint velocity: non-finite (singular Jacobian)", latched=True)
        return JointVelocityCommand(dq=dq, twist_probe=np.asarray(twist_probe, float), laws=laws or {})


def ref_envelope(sup, state, cmd, workspace=True, away=False):
    lim, kin = sup.limits, sup.kin
    dq = np.asarray(cmd.dq, dtype=float)
    ratio = float((np.abs(dq) / (lim.joint_velocity_fraction * kin.dq_max)).max())
    if ratio > 1.0:
        dq = dq / ratio
    T, J = kin.pose_and_jacobian_unchecked(state.q)
    v = J @ dq
    max_linear = lim.max_retreat_m_s if away else lim.max_linear_m_s
    dq = dq / max(math.sqrt(float(v[:3] @ v[:3])) / max_linear, math.sqrt(float(v[3:] @ v[3:])) / lim.max_angular_rad_s, 1.0)
    q_next = state.q + dq * lim.horizon_s
    near = ((q_next < kin.q_min + lim.joint_margin_rad) & (dq < 0)) | ((q_next > kin.q_max - lim.joint_margin_rad) & (dq > 0))
    if near.any():
        return np.zeros_like(dq), f"joint {int(np.nonzero(near)[0][0]) + 1} at its position limit"
    if workspace and sup._T_start is not None:
        v = J @ dq
        now_t, now_r, axis = _offset(sup._T_start, T)  # pinocchio's log3
        d = T[:3, 3] - sup._T_start[:3, 3] + v[:3] * lim.horizon_s
        next_t = math.sqrt(float(d @ d))
        rate = float(axis @ v[3:]) if now_r > 1e-9 else math.sqrt(float(v[3:] @ v[3:]))
        next_r = now_r + rate * lim.horizon_s
        if next_t > lim.workspace_m and next_t > now_t or next_r > lim.workspace_rad and next_r > now_r:
            return np.zeros_like(dq), (f"workspace bound ({lim.workspace_m * 1e3:.0f} mm, "
                                       f"{math.degrees(lim.workspace_rad):.0f} deg from the start pose) reached")
    return dq, ""


class RefSupervisor(Supervisor):
    """:class:`Supervisor` on a :class:`RefController`, with the envelope, laser checks, force checks and rate in
    NumPy (the state machine is the shipped one)."""

    def __init__(self, ctl, limits=None):
        super().__init__(ctl, limits)
        self.limiter = RefLimiter(self.kin.dq_max, self.kin.ddq_max, self.kin.dddq_max, fraction=self.limits.joint_accel_fraction)
        self._rep = [None, np.zeros(4, dtype=int)]

    def _envelope(self, state, cmd, workspace=True, away=False):
        return ref_envelope(self, state, cmd, workspace, away)

    def _check_lasers(self, lasers, now):
        if lasers is None:
            return False, "lasers: missing"
        age = now - lasers.t
        if not math.isfinite(age) or age > self.limits.laser_timeout_s or age < -1e-9:
            return False, f"lasers: stale or badly stamped (age {age * 1e3:.1f} ms)"
        d = np.asarray(lasers.value, dtype=float)
        if d.shape != (4,):
            return False, f"lasers: expected 4 readings, got shape {d.shape}"
        if np.isnan(d).any():
            return False, "lasers: NaN reading"
        if not np.isfinite(d).all():
            return False, "lasers: out of range"
        if lasers.t != self._laser_seen_t:
            self._laser_seen_t = lasers.t
            last, runs = self._rep
            runs = np.where(d == last, runs + 1, 0) if last is not None else runs
            self._rep = [d.copy(), runs]
            last = self._laser_last
            jump = last is not None and float(np.abs(d - last[1]).max()) > self.limits.laser_jump_m
            if jump and lasers.t - last[0] <= self.limits.laser_jump_s:
                self._laser_jump = True
            else:
                self._laser_last, self._laser_jump = (lasers.t, d.copy()), False
        if self._laser_jump:
            return False, f"lasers: implausible jump (> {self.limits.laser_jump_m * 1e3:.0f} mm in one reading)"
        stuck = np.nonzero(self._rep[1] + 1 >= self.limits.laser_stuck_readings)[0]
        if stuck.size:
            return False, f"lasers: sensor {int(stuck[0]) + 1} stuck (the same reading {self.limits.laser_stuck_readings} times)"
        return True, ""

    def _check_force(self, force, now):
        bad = ref_check_fresh("force", force, now, self.limits.force_timeout_s)
        if bad is not None:
            return bad.reason
        if np.ndim(force.value) != 0:
            return f"force: value {force.value!r} is not a number"
        f = float(force.value)
        self._force_repeat = [f, self._force_repeat[1] + 1 if f == self._force_repeat[0] else 1]
        if self._force_repeat[1] >= self.limits.force_stuck_readings:
            return f"force: sensor stuck ({f:.3f} N {self._force_repeat[1]} times in a row)"
        return ""

    def force_rate(self):
        rec, span = self._force_recent, self.limits.force_rate_s
        if len(rec) < 3:
            return 0.0
        ends = [len(rec) - 1]
        k = ends[0] - 1
        for back in (span, 2.0 * span):
            while k >= 2 and rec[-1][0] - rec[k][0] < back - 1e-9:
                k -= 1
            if k < 2 or rec[-1][0] - rec[k][0] < back - 1e-9:
                return 0.0
            ends.append(k)
        m = [max(min(rec[e - 2][1], rec[e - 1][1]), min(max(rec[e - 2][1], rec[e - 1][1]), rec[e][1])) for e in ends]
        if m[1] - m[2] <= self.limits.force_rise_n:
            return 0.0
        return (m[0] - m[1]) / (rec[ends[0] - 1][0] - rec[ends[1] - 1][0])


# --- comparison ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def _close(a, b, what):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), (what, a, b)
    ok = ~np.isnan(a)
    scale = max(float(np.abs(a[ok]).max(initial=0.0)), 1e-300)
    diff = float(np.abs(a[ok] - b[ok]).max(initial=0.0)) / scale
    assert diff <= RTOL, (what, diff, a, b)
    return diff


def _same_command(ref, new, where):
    """Asserts the two step outputs agree; returns the largest relative difference of their vectors."""
    assert type(ref) is type(new), (where, ref, new)
    if isinstance(ref, StopCommand):
        assert (ref.reason, ref.latched) == (new.reason, new.latched), where
        return 0.0
    worst = max(_close(ref.dq, new.dq, (where, "dq")), _close(ref.twist_probe, new.twist_probe, (where, "twist")))
    assert (ref.twist_target is None) == (new.twist_target is None), where
    if ref.twist_target is not None:
        worst = max(worst, _close(ref.twist_target, new.twist_target, (where, "twist_target")))
    assert list(ref.laws) == list(new.laws), where
    for name in ref.laws:
        a, b = ref.laws[name], new.laws[name]
        assert (a.valid, a.reason, a.fault, a.waiting) == (b.valid, b.reason, b.fault, b.waiting), (where, name)
        worst = max(worst, _close(a.twist, b.twist, (where, name)))
    return worst


def _inputs(seed, n, kind, singular=False):
    """Step inputs ``(t, state, lasers, force, features)`` at 1 kHz: a slow joint walk with noisy sensors, and
    during a window the fault ``kind`` (and, for "mixed", a bit of every fault at random)."""
    rng = np.random.default_rng(seed)
    q = np.array([0.0, 0.3, 0.0, -0.08, 0.0, 0.4, 0.7]) if singular else np.array([0.1, 0.2, -0.1, -2.0, 0.05, 2.2, 0.8])
    t0, t1 = 0.08, 0.08 + 0.04 + 0.1 * rng.random()
    base = np.array([0.03, 0.031, 0.0305, 0.0298])
    feats, level = None, 3.5
    p_star = np.array([0.0, 0.0, 0.03])
    for k in range(n):
        t = k * 1e-3
        on = t0 <= t < t1 if kind != "mixed" else rng.random() < 0.04
        pick = kind if kind != "mixed" else ("las_nan", "las_inf", "las_jump", "feat_nan", "feat_stale", "state_stale",
                                             "tilt", "tilt_in", "force_soft", "feat_future")[rng.integers(10)]
        q = q + 1e-4 * rng.standard_normal(7) + (3e-4 if kind == "ws" and k > 100 else 0.0)
        if singular and k % 40 == 0:
            q[3] = -0.07 - 0.03 * rng.random()  # the elbow nearly stretched: s_min of J below dls_epsilon
        state = RobotState(t, q.copy(), 0.01 * rng.standard_normal(7))
        v = base + 0.0008 * rng.standard_normal(4)
        if on and pick in ("tilt", "tilt_in"):  # out of plane (e13) or in plane (e24) the larger: IBVS waits
            v = v + (np.array([0.006, 0, -0.006, 0.003]) if pick == "tilt" else np.array([0.0, 0.006, 0.003, -0.006]))
        lasers = Stamped(t, v)
        if on and pick == "las_nan":
            lasers = Stamped(t, np.where(np.arange(4) == 1, np.nan, v))
        elif on and pick == "las_inf":
            lasers = Stamped(t, np.where(np.arange(4) == 2, np.inf, v))
        elif on and pick == "las_jump":
            lasers = Stamped(t, v + [0.02, 0, 0, 0])
        elif on and pick == "las_missing":
            lasers = None
        level = 9.0 if on and pick == "force_soft" else 0.2 if on and pick == "force_low" else 3.5
        if kind == "force_rise":  # a body pushing into the probe: the predicted force reaches the soft limit first
            level = 3.5 + 0.05 * min(max(k - 80, 0), 100)
        force = Stamped(t, float(level + 0.05 * rng.standard_normal()))
        if on and pick == "force_missing":
            force = None
        elif on and pick == "force_nan":
            force = Stamped(t, math.nan)
        if k % 33 == 0:
            ex = 0.008 + 0.002 * rng.standard_normal()
            d = {"pl": (p_star + [ex, 0, 0.0005 * rng.standard_normal()], p_star),
                 "rs": (p_star + [ex + 0.015, 0, 0.02], p_star + [0.015, 0, 0.02])}
            if on and pick == "feat_nan":
                d["pl"] = (np.array([np.nan, 0, 0.03]), p_star)
            stamp = t - 0.15 if on and pick == "feat_stale" else t + 0.02 if on and pick == "feat_future" else t
            feats = Stamped(stamp, d)
        if on and pick == "state_stale":
            state = RobotState(t - 0.01, state.q, state.dq)
        elif on and pick == "state_nan":
            state = RobotState(t, state.q * np.nan, state.dq)
        yield t, state, lasers, force, feats


CASES = ["mixed", "las_nan", "las_missing", "tilt", "tilt_in", "force_soft", "force_rise", "force_low", "force_missing",
         "force_nan", "state_nan", "ws"]


@pytest.mark.parametrize("kind", CASES + ["singular"])
def test_supervised_step_matches_the_numpy_reference(kin, kind):
    limits = SupervisorLimits(workspace_m=0.01) if kind == "ws" else SupervisorLimits()
    new = Supervisor(ServoController(kin, NormalPositioning(), ForceRegulation(), IBVS()), limits)
    ref = RefSupervisor(RefController(kin), limits)
    worst = 0.0
    for k, (t, state, lasers, force, feats) in enumerate(_inputs(3 + len(kind), 300, kind, singular=kind == "singular")):
        a, b = ref.step(t, state, lasers, force, feats), new.step(t, state, lasers, force, feats)
        worst = max(worst, _same_command(a, b, (kind, k)))
        assert (ref.state, ref.reason, ref.normal_paused, ref._hold_kind) == (new.state, new.reason, new.normal_paused,
                                                                               new._hold_kind), (kind, k)
    assert [(x.t, x.source, x.target, x.reason) for x in ref.transitions] == \
           [(x.t, x.source, x.target, x.reason) for x in new.transitions]
    assert worst <= RTOL


@pytest.mark.parametrize("kind", ["mixed", "singular", "las_missing", "tilt", "tilt_in", "feat_stale", "state_nan"])
@pytest.mark.parametrize("variant", ["default", "paper", "sum", "no_asee"])
def test_unsupervised_step_matches_the_numpy_reference(kin, kind, variant):
    gains = IBVSGains(interaction="paper", dofs=("vx", "vz", "wy", "wx"), settle_tilt_deg=None) if variant == "paper" else None
    fusion = FusionLimits(axial_owner="sum", max_linear_m_s=0.005, max_angular_rad_s=0.02) if variant == "sum" else None
    asee = variant != "no_asee"
    new = ServoController(kin, NormalPositioning() if asee else None, ForceRegulation(), IBVS(gains), fusion)
    ref = RefController(kin, normal=asee, fusion=fusion, gains=gains)
    n_moves = 0
    for k, (t, state, lasers, force, feats) in enumerate(_inputs(11, 250, kind, singular=kind == "singular")):
        a, b = ref.step(t, state, lasers, force, feats), new.step(t, state, lasers, force, feats)
        _same_command(a, b, (kind, variant, k))
        n_moves += isinstance(b, JointVelocityCommand)
    assert n_moves > 50  # the comparison covered motion, not only stops


def test_damped_pseudo_inverse_matches_eigvalsh_and_solve(kin):
    rng = np.random.default_rng(0)
    limits, damped = FusionLimits(), 0
    for k in range(400):
        J = 0.3 * rng.standard_normal((6, 7))
        if k % 2:  # near-singular: one singular value shrunk, across the damping threshold dls_epsilon
            U, S, Vt = np.linalg.svd(J)
            S[-1] = rng.choice([0.2, 0.06, 0.049, 0.03, 1e-3, 1e-6, 0.0])
            J = (U[:, :6] * S) @ Vt[:6]
        damped += np.linalg.svd(J, compute_uv=False)[-1] < limits.dls_epsilon
        tw = 0.05 * rng.standard_normal(6) * (100.0 if k % 7 == 0 else 1.0)  # some beyond the joint limits
        _close(ref_joint_velocity(J, tw, kin.dq_max, limits), joint_velocity(J, tw, kin.dq_max, limits), k)
    assert damped > 100
    with pytest.raises(np.linalg.LinAlgError):  # as NumPy's eigvalsh did
        joint_velocity(np.full((6, 7), np.nan), np.zeros(6), kin.dq_max, limits)
    assert joint_velocity(np.eye(3), np.ones(3), np.ones(3), limits).shape == (3,)  # other shapes: the NumPy form


def test_limiter_matches_the_numpy_profile(kin):
    rng = np.random.default_rng(1)
    new, ref = (cls(kin.dq_max, kin.ddq_max, kin.dddq_max, fraction=0.9) for cls in (JointMotionLimiter, RefLimiter))
    target = np.zeros(7)
    for k in range(1500):
        if k % 100 == 0:
            target = rng.uniform(-1, 1, 7) * kin.dq_max * rng.choice([0.01, 0.5, 2.0])
        if k % 400 == 399:
            target = np.zeros(7)
        _close(ref.step(target), new.step(target), k)
        _close(ref.ddq, new.ddq, k)
    assert np.array_equal(ref.step(np.zeros(7)) == 0, new.step(np.zeros(7)) == 0)
    for bad in (np.full(7, np.nan), np.ones(6), [1.0, np.inf, 0, 0, 0, 0, 0]):
        with pytest.raises(ValueError, match="must be a finite"):
            new.step(bad)


def test_envelope_and_log3_match_numpy_and_pinocchio(kin):
    rng = np.random.default_rng(2)
    sup = Supervisor(ServoController(kin), SupervisorLimits(workspace_m=0.01, workspace_rad=0.05))
    reasons = set()
    for k in range(400):
        q = PANDA_READY_Q + 0.3 * rng.standard_normal(7)
        if k % 5 == 0:
            j = rng.integers(7)
            q[j] = (kin.q_min if k % 2 else kin.q_max)[j] + rng.uniform(-0.05, 0.05)
        q = np.clip(q, kin.q_min, kin.q_max)
        sup._T_start = None if k % 9 == 0 else kin.probe_pose(q + 0.05 * rng.standard_normal(7))
        state = RobotState(0.0, q, np.zeros(7))
        cmd = JointVelocityCommand(dq=rng.standard_normal(7) * rng.choice([0.01, 0.3, 5.0]), twist_probe=np.zeros(6))
        for workspace, away in ((True, False), (False, True), (True, True)):
            dq_r, why_r = ref_envelope(sup, state, cmd, workspace, away)
            dq_n, why_n = sup._envelope(state, cmd, workspace, away)
            assert why_r == why_n, k
            _close(dq_r, dq_n, k)
            reasons.add(why_r.split(" ")[0])
    assert reasons == {"", "joint", "workspace"}
    w = np.empty(3)
    for k in range(300):  # rotations near 0, generic, and near pi
        angle = [1e-12, 1e-7, 1e-3, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7, math.pi][k % 8]
        axis = rng.standard_normal(3)
        R = pin.exp3(angle * axis / np.linalg.norm(axis))
        _kernels.log3(R, w)
        expect = pin.log3(R)
        if angle >= math.pi - 1e-3:  # the axis' sign is ambiguous at pi
            assert min(np.abs(w - expect).max(), np.abs(w + expect).max()) < 1e-6, (angle, w, expect)
        else:
            np.testing.assert_allclose(w, expect, rtol=1e-9, atol=1e-15)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # NumPy's own: a singular L L^T, sums that overflow
def test_laws_and_checks_match_their_numpy_forms(kin):
    rng = np.random.default_rng(3)
    for gains in (IBVSGains(), IBVSGains(interaction="paper"), IBVSGains(dofs=("vx", "wy"), weights={"pl": 0.5, "rs": 1.0}),
                  IBVSGains(dofs=("vy",))):  # the last: L L^T singular, NumPy's NaN twist
        new, ref = IBVS(gains), RefIBVS(gains)
        for k in range(100):
            feats = {"pl": (rng.normal(0, 0.02, 3) + [0, 0, 0.03], rng.normal(0, 0.02, 3)),
                     "rs": (rng.normal(0, 0.02, 3), rng.normal(0, 0.02, 3)), "other": (np.zeros(3), np.ones(3))}
            a, b = ref.update(Stamped(k * 1e-3, feats), k * 1e-3), new.update(Stamped(k * 1e-3, feats), k * 1e-3)
            assert (a.valid, a.reason) == (b.valid, b.reason)
            _close(a.twist, b.twist, (gains, k))
    n_new, n_ref = NormalPositioning(), RefNormal()
    f_new, f_ref = ForceRegulation(), RefForce()
    for k in range(300):
        las = Stamped(k * 2e-3, 0.03 + 0.002 * rng.standard_normal(4))
        a, b = n_ref.update(las, las.t + 1e-3), n_new.update(las, las.t + 1e-3)
        _close(a.twist, b.twist, k)
        assert np.array_equal(n_ref._d, n_new._de)
        frc = Stamped(k * 1e-3, 3.5 + rng.standard_normal())
        _close(f_ref.update(frc, frc.t).twist, f_new.update(frc, frc.t).twist, k)
        tw = [LawOutput(rng.standard_normal(6) * rng.choice([0.01, 1.0])) for _ in range(3)]
        for owner in ("force", "sum"):
            fused = fuse_twists(*tw, owner)
            _close(fused, _fuse(*tw, owner), k)
            _close(limit_twist(fused, FusionLimits()), _limit(list(fused), FusionLimits()), k)
    values = [3.5, np.float64(2.0), 1e305, math.inf, math.nan, "x", None, [1.0, 2.0], [1e308, 1e308],
              np.array([0.03, 0.03, 0.03, 0.03]), np.array([0.03, np.nan, 0.03, 0.03]), np.array([1e308, 1e308]),
              np.array([np.inf, -np.inf]), np.arange(4), np.zeros((2, 2))]
    for v in values:
        for t in (0.0, -0.01, 0.01, math.nan):
            a, b = ref_check_fresh("x", Stamped(t, v), 0.0, 0.005), check_fresh("x", Stamped(t, v), 0.0, 0.005)
            assert (a is None) == (b is None) and (a is None or (a.reason, a.fault) == (b.reason, b.fault)), (v, t)
    q, dq = np.zeros(7), np.zeros(7)
    assert _kernels.bounded2(q, dq) and not _kernels.bounded2(q + np.nan, dq) and not _kernels.bounded2(q, dq + 2e300)


def test_kinematics_cache_returns_fk_and_jacobian(kin):
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = PANDA_READY_Q + 0.2 * rng.standard_normal(7)
        T, J = kin.pose_and_jacobian_unchecked(q)
        np.testing.assert_array_equal(T, kin.probe_pose(q))
        np.testing.assert_array_equal(J, kin.jacobian(q))
        assert not T.flags.writeable and not J.flags.writeable


def test_kernels_are_compiled_and_fast(kin):
    """Warm: a supervised step with every input new takes well under a millisecond (a loose bound for a shared
    CI machine; ``sipnav bench control`` gives the real figure)."""
    sup = Supervisor(ServoController(kin, NormalPositioning(), ForceRegulation(), IBVS()))
    times = []
    for k, (t, state, lasers, force, feats) in enumerate(_inputs(5, 400, "none")):
        t0 = time.perf_counter()
        cmd = sup.step(t, state, lasers, force, Stamped(t, feats.value))
        times.append(time.perf_counter() - t0)
        assert isinstance(cmd, JointVelocityCommand)
    assert np.median(times[100:]) < 1e-3
