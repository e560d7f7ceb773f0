"""The rig's 1 kHz loop on its own: never a command from missing data, the simulated arm in wall time."""

from __future__ import annotations

import numpy as np
import pytest

from sipnav.nav.build import build_controller
from sipnav.robot import SimulatedRobot
from sipnav.rig.config import parse_rig
from sipnav.rig.runtime import FeatureInbox, RealTimeSimRobot, RigController, _sim_parts
from sipnav.servo import SupervisorLimits
from sipnav.servo.controller import StopCommand


@pytest.fixture(scope="module")
def parts():
    return _sim_parts(parse_rig({"sim": {"subject": "human1", "offset_frac": 0.25}}))


def test_the_simulated_arm_follows_wall_time_and_skips_a_long_stall(parts):
    _, _, T_start, kin = parts
    robot = RealTimeSimRobot(SimulatedRobot(kin, kin.inverse_kinematics(T_start)), now=100.0)
    assert robot.advance(100.0105) == 10 and robot.read_state().t == pytest.approx(100.010)
    robot.command_joint_velocity(np.full(7, 1e-3))
    q0 = robot.read_state().q
    assert robot.advance(105.0) > RealTimeSimRobot.MAX_CATCH_UP_STEPS  # a 5 s stall
    moved = robot.read_state().q - q0
    assert np.all(np.abs(moved) <= 1e-3 * RealTimeSimRobot.MAX_CATCH_UP_STEPS * 1e-3 + 1e-12)  # at most 0.1 s of motion


def test_without_features_ibvs_never_moves_the_probe_and_the_supervisor_holds(parts):
    truth, T_ref, T_start, kin = parts
    robot = RealTimeSimRobot(SimulatedRobot(kin, kin.inverse_kinematics(T_start)), now=0.0)
    inbox = FeatureInbox()
    loop = RigController(robot, kin, build_controller(kin, None, SupervisorLimits()), truth, truth, inbox)
    t, cmds = 0.0, []
    for _ in range(400):  # 0.4 s with no image at all
        t += 1e-3
        cmds.append(loop.step(t))
    moving = [c for c in cmds if not isinstance(c, StopCommand)]
    # force and A-SEE act, but IBVS contributes nothing without features
    assert moving and all(not np.any(c.laws["ibvs"].twist) for c in moving)
    assert loop.controller.state.value == "hold" and "image watchdog" in loop.controller.reason


def test_feature_messages_with_an_error_or_an_older_stamp_are_not_taken():
    from sipnav.ros2 import messages as m

    inbox = FeatureInbox()
    f = {"pl": (np.array([0.001, 0, 0.02]), np.array([0, 0, 0.02]))}
    inbox.on_message(m.encode_features(10.0, f), None)
    assert inbox.get().t == 10.0
    inbox.on_message(m.encode_features(9.0, f), None)  # out of order
    inbox.on_message(m.encode_features(11.0, None, "stream: frozen"), None)  # perception refused the frame
    assert inbox.get().t == 10.0 and inbox.errors == 1 and inbox.received == 3


def test_the_perception_process_refuses_a_frozen_or_broken_stream():
    from sipnav.nav.build import make_perception, make_template
    from sipnav.rig.runtime import FrameWorker
    from sipnav.rig.sources import scanner_frame
    from sipnav.sim import UltrasoundWorld, get_subject

    per = make_perception("lusnet", threads=1)
    worker = FrameWorker(per, make_template(per)[0])
    w = UltrasoundWorld(get_subject("human1"), seed=0)
    T = w.surface_pose(0.0, 0.0, w.indentation_for_force(3.5, 0.0))
    a, b = w.render(T, 0.0), w.render(T, 0.033)
    feats, error = worker(scanner_frame(a.image, 0.0, a.geometry))
    assert error == "" and set(feats) == {"pl", "rs"}
    feats, error = worker(scanner_frame(a.image, 0.033, a.geometry))  # the same pixels again: frozen
    assert feats is None and "frozen" in error
    feats, error = worker(scanner_frame(b.image, 0.066, b.geometry))  # live again
    assert error == "" and feats
    black = scanner_frame(np.zeros_like(b.image), 0.1, b.geometry)  # no coupling: perception finds nothing
    feats, error = worker(black)
    assert not feats


def test_both_rig_paths_start_at_the_same_default_offset():
    """A rig file without [sim] offset_* starts the two-process (wall-time) path where the simulated-time
    path (sipnav run / demo) starts: the paper's d_rib/2."""
    from sipnav.defaults import OFFSET_FRAC
    from sipnav.nav.spec import StartPose
    from sipnav.sim import get_subject

    truth, T_ref, T_start, _ = _sim_parts(parse_rig({"sim": {"subject": "human2"}}))
    offset = (np.linalg.inv(T_ref) @ T_start)[0, 3] * 1000.0
    assert offset == pytest.approx(OFFSET_FRAC * get_subject("human2").rib_spacing_mm)
    assert np.allclose(T_start, T_ref @ StartPose(offset).T_sip_start())


def test_the_controller_keeps_a_bounded_window_of_cycle_times():
    """A rig left running for hours must not grow its statistics without end."""
    from sipnav.rig.runtime import STATS_WINDOW, FeatureInbox

    inbox = FeatureInbox()
    assert inbox.latencies_s.maxlen == STATS_WINDOW
    for k in range(STATS_WINDOW + 50):
        inbox.latencies_s.append(float(k))
    assert len(inbox.latencies_s) == STATS_WINDOW and inbox.latencies_s[0] == 50.0
