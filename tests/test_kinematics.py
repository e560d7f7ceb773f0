"""Panda kinematics, the twist -> joint-velocity mapping and the simulated arm."""

import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from sipnav.robot import PANDA_READY_Q, PandaKinematics, SimulatedRobot
from sipnav.servo import FusionLimits, joint_velocity, paper_eq11, probe_twist_to_base


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


@pytest.fixture(scope="module")
def q_sip(kin, world):
    return kin.inverse_kinematics(world.sip_pose())


def test_jacobian_matches_finite_differences(kin):
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.clip(PANDA_READY_Q + rng.uniform(-0.4, 0.4, 7), kin.q_min + 0.1, kin.q_max - 0.1)
        J = kin.jacobian(q)
        h = 1e-6
        Jfd = np.zeros((6, 7))
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            Tp, Tm = kin.probe_pose(q + dq), kin.probe_pose(q - dq)
            Jfd[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            Jfd[3:, i] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * h)
        assert np.abs(J - Jfd).max() <= 1e-6


def test_probe_frame_is_the_mounted_tool(kin):
    T_flange, T_probe = kin.fk(PANDA_READY_Q)
    np.testing.assert_allclose(T_probe, T_flange @ kin.end_effector.T_flange_probe, atol=1e-12)
    # ready pose: probe beam points down, array along base x
    np.testing.assert_allclose(T_probe[:3, 2], [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(T_probe[:3, 0], [1, 0, 0], atol=1e-9)


def test_inverse_kinematics_reaches_the_sip(kin, world, q_sip):
    np.testing.assert_allclose(kin.probe_pose(q_sip), world.sip_pose(), atol=1e-6)
    with pytest.raises(ValueError, match="not reached"):
        far = world.sip_pose().copy()
        far[:3, 3] += [2.0, 0, 0]  # 2 m away: out of reach
        kin.inverse_kinematics(far, max_iter=50)


def _realised_body_twist(kin, robot, twist_p, limits, steps=300):
    """Drive the simulated arm with a constant probe-frame twist; return the twist it realises."""
    for _ in range(steps):
        q = robot.read_state().q
        T, J = kin.pose_and_jacobian(q)
        robot.command_joint_velocity(joint_velocity(J, probe_twist_to_base(T, twist_p), kin.dq_max, limits))
        robot.step()
    q0 = robot.read_state().q
    robot.step()
    q1 = robot.read_state().q
    T0, T1 = kin.probe_pose(q0), kin.probe_pose(q1)
    return pin.log6(pin.SE3(T0).actInv(pin.SE3(T1))).vector / robot.dt


def test_commanded_probe_twist_is_realised_by_the_simulated_robot(kin, q_sip):
    twist = np.array([0.01, -0.004, 0.006, 0.08, -0.05, 0.06])
    limits = FusionLimits()
    robot = SimulatedRobot(kin, q_sip, reflexes=False)  # a step command: the physics, not the command checks
    got = _realised_body_twist(kin, robot, twist, limits)
    assert np.linalg.norm(got - twist) <= 0.01 * np.linalg.norm(twist)


def test_paper_eq11_as_printed_does_not_realise_the_twist(kin, q_sip):
    """The [p]-block form of Eq. 11 belongs to another reference point: it fails the same check."""
    twist = np.array([0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    T, J = kin.pose_and_jacobian(q_sip)
    dq = np.linalg.pinv(J) @ paper_eq11(T, twist)
    body = pin.log6(pin.SE3(T).actInv(pin.SE3(kin.probe_pose(q_sip + dq * 1e-4)))).vector / 1e-4
    assert np.linalg.norm(body - twist) > 0.1 * np.linalg.norm(twist)


def test_simulated_robot_respects_limits(kin):
    robot = SimulatedRobot(kin, PANDA_READY_Q, reflexes=False)
    robot.command_joint_velocity(np.full(7, 10.0))
    prev = robot.read_state().dq
    for _ in range(3000):
        robot.step()
        s = robot.read_state()
        assert np.all(np.abs(s.dq) <= kin.dq_max + 1e-12)
        free = (s.q > kin.q_min + 1e-9) & (s.q < kin.q_max - 1e-9)  # a joint landing on its limit stops there
        assert np.all((np.abs(s.dq - prev) / robot.dt)[free] <= kin.ddq_max[free] + 1e-6)
        assert np.all(s.q >= kin.q_min - 1e-12) and np.all(s.q <= kin.q_max + 1e-12)
        prev = s.dq
    assert np.any(np.isclose(robot.read_state().q, kin.q_max))  # some joint ran into its limit and stayed


def test_reflexes_stop_a_command_stream_that_breaks_the_limits(kin):
    """Like a Panda: a jump in the commanded velocity (acceleration or jerk too high) stops the arm; no clipping."""
    dt = 1e-3
    for name, stream in (
        ("velocity", [np.r_[1.1 * kin.dq_max[0], np.zeros(6)]]),
        ("acceleration", [np.full(7, 0.05)]),  # 0 -> 0.05 rad/s in 1 ms: 50 rad/s^2
        ("jerk", [np.r_[0.0, 0.005, np.zeros(5)]]),  # joint 2: 5 rad/s^2 (< 7.5) from 0 in 1 ms: 5000 rad/s^3 (> 3750)
    ):
        robot = SimulatedRobot(kin, PANDA_READY_Q)
        for dq in stream:
            robot.command_joint_velocity(dq)
            robot.step()
        assert robot.stopped and name in robot.stop_reason, (name, robot.stop_reason)
    # a stream within the limits (the jerk limiter's) is accepted
    from sipnav.servo.limiter import JointMotionLimiter

    lim = JointMotionLimiter(kin.dq_max, kin.ddq_max, kin.dddq_max, dt)
    robot = SimulatedRobot(kin, PANDA_READY_Q)
    for _ in range(200):
        robot.command_joint_velocity(lim.step(np.full(7, 0.3)))
        robot.step()
    assert not robot.stopped and np.allclose(robot.read_state().dq, 0.3, atol=1e-3)
    robot.hold()  # the arm brakes itself: no reflex
    robot.run(0.1)
    assert not robot.stopped and np.allclose(robot.read_state().dq, 0.0, atol=1e-6)


def test_first_order_lag(kin):
    robot = SimulatedRobot(kin, PANDA_READY_Q, lag_s=0.01, reflexes=False)
    cmd = np.full(7, 0.05)
    robot.command_joint_velocity(cmd)
    robot.run(0.01)
    frac = robot.read_state().dq[0] / cmd[0]
    assert 0.55 < frac < 0.7  # 1 - e^-1 = 0.63 after one time constant


def test_robot_refuses_bad_commands_and_latches_stop(kin):
    robot = SimulatedRobot(kin, PANDA_READY_Q)
    with pytest.raises(ValueError, match="finite"):
        robot.command_joint_velocity(np.array([np.nan] * 7))
    with pytest.raises(ValueError, match="q0"):
        SimulatedRobot(kin, kin.q_max + 0.1)
    robot.stop("test")
    robot.command_joint_velocity(np.full(7, 0.1))
    robot.run(0.2)
    np.testing.assert_allclose(robot.read_state().q, PANDA_READY_Q)


class _NumPyArm:
    """The simulated arm's step and reflex check in NumPy, the formulas of sipnav.robot.sim_robot written out."""

    def __init__(self, kin, q0, lag_s):
        self.kin, self.lag_s, self.dt = kin, lag_s, 1e-3
        self.q, self.dq, self.cmd, self.cmd_acc = q0.copy(), np.zeros(7), np.zeros(7), np.zeros(7)
        self.stop_reason = ""

    def reflex(self, dq):
        kin, tol = self.kin, 1.0 + 1e-6
        acc = (dq - self.cmd) / self.dt
        for name, value, limit in (("velocity", dq, kin.dq_max), ("acceleration", acc, kin.ddq_max),
                                   ("jerk", (acc - self.cmd_acc) / self.dt, kin.dddq_max)):
            if (np.abs(value) > limit * tol).any():
                j = int(np.argmax(np.abs(value) / limit))
                return f"joint {j + 1} commanded {name} {abs(value[j]):.3g} above its limit {limit[j]:.3g}"
        q_next = self.q + dq * self.dt
        past = ((q_next > kin.q_max) & (dq > 0)) | ((q_next < kin.q_min) & (dq < 0))
        return f"joint {int(np.argmax(past)) + 1} commanded past its position limit" if past.any() else ""

    def command(self, dq):
        if self.stop_reason:
            return
        reflex = self.reflex(dq)
        if reflex:
            self.stop_reason, self.cmd, self.cmd_acc = "reflex: " + reflex, np.zeros(7), np.zeros(7)
        else:
            self.cmd_acc, self.cmd = (dq - self.cmd) / self.dt, dq.copy()

    def step(self):
        kin, dt = self.kin, self.dt
        cmd = np.clip(self.cmd, -kin.dq_max, kin.dq_max)
        want = self.dq + (cmd - self.dq) * (1.0 - math.exp(-dt / self.lag_s)) if self.lag_s > 0 else cmd
        a = kin.ddq_max
        v_up = a * (np.sqrt(dt * dt / 4 + 2 * np.maximum(kin.q_max - self.q, 0.0) / a) - dt / 2)
        v_down = a * (np.sqrt(dt * dt / 4 + 2 * np.maximum(self.q - kin.q_min, 0.0) / a) - dt / 2)
        want = np.clip(want, -v_down, v_up)
        ddq = np.clip((want - self.dq) / dt, -kin.ddq_max, kin.ddq_max)
        dq = np.clip(self.dq + ddq * dt, -kin.dq_max, kin.dq_max)
        q = self.q + dq * dt
        dq[(q < kin.q_min) | (q > kin.q_max)] = 0.0
        self.q, self.dq = np.clip(q, kin.q_min, kin.q_max), dq


@pytest.mark.parametrize("lag_s", [0.005, 0.0])
def test_simulated_arm_kernel_is_bit_identical_to_numpy(kin, lag_s):
    """Smooth commands that run into the position limits, now and then too fast or a step (the reflexes): the
    compiled arm gives the same joints, bit for bit, and the same reflex messages."""
    rng = np.random.default_rng(0)
    q0 = 0.5 * (kin.q_min + kin.q_max) + 0.3 * (kin.q_max - kin.q_min) * rng.uniform(-1, 1, 7)
    arm, ref = SimulatedRobot(kin, q0, lag_s=lag_s), _NumPyArm(kin, q0, lag_s)
    amp, w, ph = rng.uniform(0.2, 1.1, 7) * kin.dq_max, rng.uniform(0.5, 3.0, 7), rng.uniform(0, 6.3, 7)
    reasons, moving = set(), 0
    for k in range(6000):
        if k % 1500 == 0:  # resume from rest
            arm.resume()
            arm.hold()
            ref.stop_reason, ref.cmd, ref.cmd_acc, start = "", np.zeros(7), np.zeros(7), k
        t = (k - start) * 1e-3
        cmd = min(t / 0.5, 1.0) ** 3 * amp * np.sin(w * t + ph) + (0.2 if k % 1500 == 900 else 0.0)
        arm.command_joint_velocity(cmd)
        ref.command(cmd)
        assert arm.stop_reason == ref.stop_reason, k
        reasons.add(arm.stop_reason)
        moving += not arm.stopped
        arm.step()
        ref.step()
        state = arm.read_state()
        assert np.array_equal(state.q, ref.q) and np.array_equal(state.dq, ref.dq), k
    assert moving > 1000 and any("position" in r for r in reasons) and any("above its limit" in r for r in reasons)
