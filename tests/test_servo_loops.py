"""Each law closes its own loop in the simulator; bad inputs stop the arm."""

import math

import numpy as np
import pytest

from sipnav.frames import make_T, rot_x, rot_y
from sipnav.nav import ClosedLoop, OraclePerception
from sipnav.perception import AnatomicalFeatureMap
from sipnav.robot import PandaKinematics, SimulatedRobot
from sipnav.servo import IBVS, ForceRegulation, NormalPositioning, ServoController, Stamped, StopCommand


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def _angle_to_normal(world, T):
    R, p = world.probe_in_chest(T)
    n = world.chest.skin_normal(p[0], p[1])
    return math.degrees(math.acos(np.clip(-R[:, 2] @ n, -1, 1)))


@pytest.mark.parametrize("axis", [rot_x, rot_y])
def test_normal_positioning_from_10_deg(world, kin, axis):
    T0 = world.sip_pose() @ make_T(axis(math.radians(10)))
    robot = SimulatedRobot(kin, kin.inverse_kinematics(T0))
    ctl = ServoController(kin, normal=NormalPositioning(), force=ForceRegulation())
    tr = ClosedLoop(world, kin, robot, ctl).run(3.0)
    assert _angle_to_normal(world, tr.T_base_probe[0]) == pytest.approx(10.0, abs=0.1)
    final = np.mean([_angle_to_normal(world, T) for T in tr.T_base_probe[-50:]])
    assert final < 1.0
    assert not tr.stops


def test_force_regulation_from_half_newton(world, kin):
    delta = world.indentation_for_force(0.5)
    robot = SimulatedRobot(kin, kin.inverse_kinematics(world.surface_pose(0.0, 0.0, delta)))
    ctl = ServoController(kin, normal=NormalPositioning(), force=ForceRegulation())
    tr = ClosedLoop(world, kin, robot, ctl).run(3.0)
    f = np.asarray(tr.true_force_n)
    assert f[0] == pytest.approx(0.5, abs=0.05)
    last = f[-100:]  # the last second, with breathing
    assert abs(last.mean() - 3.5) < 0.2
    assert np.max(np.abs(last - 3.5)) < 0.35


def test_in_plane_ibvs_on_ground_truth_features(world, kin):
    """ORACLE features (simulator masks) from a d_rib/2 offset back to the SIP."""
    off = world.subject.rib_spacing_mm / 2
    T0 = world.surface_pose(off, 0.0, world.indentation_for_force(3.5, off))
    oracle = OraclePerception()
    template = AnatomicalFeatureMap(oracle(world.render(world.sip_pose())).centroids)
    robot = SimulatedRobot(kin, kin.inverse_kinematics(T0))
    ctl = ServoController(kin, normal=NormalPositioning(), force=ForceRegulation(), ibvs=IBVS())
    tr = ClosedLoop(world, kin, robot, ctl, features=oracle, template=template).run(4.0)
    u = [world.probe_in_chest(T)[1][0] for T in tr.T_base_probe]
    assert u[0] == pytest.approx(off, abs=0.5)
    assert abs(u[-1]) < 1.0
    assert all(reason.startswith("ibvs: features: missing") for _, reason in tr.stops)  # only before the first image


def test_bad_inputs_stop_never_move(world, kin):
    q = kin.inverse_kinematics(world.sip_pose())
    robot = SimulatedRobot(kin, q)
    ctl = ServoController(kin, normal=NormalPositioning(), force=ForceRegulation())
    state = robot.read_state()
    lasers = Stamped(0.0, np.full(4, 0.03))
    good = ctl.step(0.0, state, lasers, Stamped(0.0, 3.0))
    assert not isinstance(good, StopCommand)
    cases = {
        "force missing": (lasers, None, False),
        "force NaN": (lasers, Stamped(0.0, np.nan), True),
        "force stale": (lasers, Stamped(-0.05, 3.0), False),
        "lasers NaN": (Stamped(0.0, np.array([0.03, np.nan, 0.03, 0.03])), Stamped(0.0, 3.0), True),
        "lasers out of range": (Stamped(0.0, np.array([0.03, np.inf, 0.03, 0.03])), Stamped(0.0, 3.0), True),
        "lasers missing": (None, Stamped(0.0, 3.0), False),
    }
    for name, (las, frc, latched) in cases.items():
        cmd = ctl.step(0.0, state, las, frc)
        assert isinstance(cmd, StopCommand), name
        assert cmd.latched == latched, name
    bad_state = type(state)(t=0.0, q=state.q * np.nan, dq=state.dq)
    assert isinstance(ctl.step(0.0, bad_state, lasers, Stamped(0.0, 3.0)), StopCommand)
    assert isinstance(ctl.step(0.5, state, lasers, Stamped(0.5, 3.0)), StopCommand)  # stale joint state


def test_a_force_reading_that_is_not_one_number_stops_with_a_fault(kin):
    """A wrench (or any vector) where the axial force belongs: a latched stop that says so, not a crash."""
    from sipnav.robot import PANDA_READY_Q
    from sipnav.robot.interface import RobotState

    ctl = ServoController(kin, force=ForceRegulation())
    state = RobotState(t=0.0, q=PANDA_READY_Q.copy(), dq=np.zeros(7))
    cmd = ctl.step(0.0, state, None, Stamped(0.0, np.array([0.1, 0.2, 3.5, 0.0, 0.0, 0.0])))
    assert isinstance(cmd, StopCommand) and cmd.latched and "one axial force" in cmd.reason and "(6,)" in cmd.reason
    assert not isinstance(ctl.step(0.0, state, None, Stamped(0.0, np.array([3.5]))), StopCommand)  # one number


def test_loop_with_a_nan_force_stops_the_arm(world, kin):
    class NanForceWorld:
        def __init__(self, w):
            self.w = w

        def __getattr__(self, name):
            return getattr(self.w, name)

        def contact_force(self, T, t):
            return np.nan if t >= 0.2 else self.w.contact_force(T, t)

    delta = world.indentation_for_force(1.0)
    robot = SimulatedRobot(kin, kin.inverse_kinematics(world.surface_pose(0.0, 0.0, delta)))
    ctl = ServoController(kin, normal=NormalPositioning(), force=ForceRegulation())
    loop = ClosedLoop(NanForceWorld(world), kin, robot, ctl)
    loop.run(0.5, stop_on_stop=False)
    assert robot.stopped and "force" in robot.stop_reason
    q_stop = robot.read_state().q
    loop.run(0.3, stop_on_stop=False)
    np.testing.assert_allclose(robot.read_state().q, q_stop, atol=1e-5)  # coasts to rest, then still
