"""Every rule of the safety supervisor, on synthetic inputs (fast, no images)."""

import logging
import math

import numpy as np
import pytest

from sipnav.frames import make_T
from sipnav.robot import PandaKinematics
from sipnav.robot.interface import RobotState
from sipnav.servo import State, Supervisor, SupervisorLimits
from sipnav.servo import IBVS, ForceRegulation, NormalPositioning, ServoController
from sipnav.servo.controller import JointVelocityCommand, StopCommand
from sipnav.servo.types import Stamped
from sipnav.sim import UltrasoundWorld, get_subject

DT = 0.001


class _Law0:
    twist = np.zeros(6)


LAW0 = _Law0()


@pytest.fixture(scope="module")
def setup():
    kin = PandaKinematics()
    world = UltrasoundWorld(get_subject("human1"), seed=0)
    T = world.sip_pose(3.5)
    q = kin.inverse_kinematics(T)
    return kin, world, T, q


class Feed:
    """Steps a supervisor with controllable inputs at 1 kHz."""

    def __init__(self, setup, limits=None, ex_mm=2.0):
        self.kin, self.world, self.T, self.q = setup
        self.sup = Supervisor(ServoController(self.kin, NormalPositioning(), ForceRegulation(), IBVS()), limits)
        self.t = 0.0
        self.lasers_value = self.world.true_laser_distances(self.T)
        self.force_value = 3.5
        self.feats = {"pl": (np.array([ex_mm / 1000, 0, 0.03]), np.array([0.0, 0, 0.03])),
                      "rs": (np.array([ex_mm / 1000 + 0.012, 0, 0.035]), np.array([0.012, 0, 0.035]))}
        self.frame_t = 0.0
        self.images = True
        self.q_now = self.q
        self.rng = np.random.default_rng(0)

    def step(self, n=1, **over):
        cmd = None
        for _ in range(n):
            if self.images and (round(self.t / DT) % 33 == 0):
                self.frame_t = self.t
            state = over.get("state", RobotState(self.t, self.q_now, np.zeros(7)))
            # a live sensor has noise (an exactly repeated reading is a stuck one)
            lasers = over.get("lasers", Stamped(self.t, np.array(self.lasers_value) + 1e-6 * self.rng.standard_normal(4)))
            force = over.get("force", Stamped(self.t, self.force_value + 1e-6 * self.rng.standard_normal()))
            features = over.get("features", Stamped(self.frame_t, self.feats))
            cmd = self.sup.step(self.t, state, lasers, force, features)
            self.t += DT
        return cmd


def twist_of(cmd):
    """The twist the step asked for (the executed one follows it through the jerk limiter)."""
    assert isinstance(cmd, JointVelocityCommand)
    return cmd.twist_target


def is_retreat(cmd, sup):
    """An abort's command: back away along the probe axis (at least at the retreat speed), nothing else."""
    tw = cmd.twist_target if isinstance(cmd, JointVelocityCommand) else None
    return tw is not None and np.allclose(tw[[0, 1, 3, 4, 5]], 0) and tw[2] <= -sup.limits.retreat_speed_m_s


def test_approach_until_contact_then_servo(setup):
    f = Feed(setup)
    f.force_value = 0.3
    cmd = f.step()
    assert f.sup.state == State.APPROACH
    tw = twist_of(cmd)
    assert tw[2] == pytest.approx(f.sup.limits.approach_speed_m_s) and np.allclose(tw[[0, 1, 3, 4, 5]], 0)
    f.force_value = 2.5
    f.step()
    assert f.sup.state == State.SERVO and "contact established" in f.sup.transitions[-1].reason


def test_approach_aborts_when_no_contact_within_reach(setup):
    kin, world, T, q = setup
    f = Feed(setup)
    f.force_value = 0.1
    f.step()
    f.q_now = kin.inverse_kinematics(T @ make_T(p=np.array([0.0, 0.0, 0.016])), q0=q)
    cmd = f.step()
    assert is_retreat(cmd, f.sup) and f.sup.state == State.ABORT
    assert "contact not made" in f.sup.reason


def test_servo_moves_in_plane_and_done_when_converged(setup):
    f = Feed(setup)
    cmd = f.step(50)
    assert f.sup.state == State.SERVO and abs(twist_of(cmd)[0]) > 1e-3  # IBVS drives x
    f.feats = {k: (v[1].copy(), v[1]) for k, v in f.feats.items()}  # query on the template
    f.step(400)
    assert f.sup.state == State.DONE


def test_force_soft_limit_holds_backing_off_then_resumes(setup):
    f = Feed(setup)
    f.step(40)
    for v in np.arange(3.5, 9.01, 0.5):  # a plausible ramp, 0.5 N per ms
        f.force_value = float(v)
        cmd = f.step()
    assert f.sup.state == State.HOLD and "soft limit" in f.sup.reason
    tw = twist_of(cmd)
    assert tw[2] < 0 and np.allclose(tw[[0, 1, 3, 4, 5]], 0)  # only the force loop, pulling back
    for v in np.arange(9.0, 5.4, -0.5):
        f.force_value = float(v)
        f.step()
    assert f.sup.state == State.SERVO and "force back" in f.sup.transitions[-1].reason


def test_force_hard_limit_aborts_and_abort_is_latched(setup):
    f = Feed(setup)
    f.step(40)
    for v in np.arange(3.5, 15.01, 1.0):  # three readings above 12 N
        f.force_value = float(v)
        cmd = f.step()
    assert f.sup.state == State.ABORT and "hard limit" in f.sup.reason and is_retreat(cmd, f.sup)
    f.force_value = 3.5
    cmd = f.step(10)
    assert f.sup.state == State.ABORT and is_retreat(cmd, f.sup)  # nothing leaves abort
    f.sup.reset()  # not even a reset (it restarts the laws and the limiter only)
    cmd = f.step()
    assert f.sup.state == State.ABORT and "hard limit" in f.sup.reason and is_retreat(cmd, f.sup)


def test_implausible_force_jump_pauses_a_real_new_level_is_accepted_noise_aborts(setup):
    f = Feed(setup)
    f.step(40)
    f.force_value = 7.5  # 4 N above the last accepted reading, below the soft limit: a spike?
    cmd = f.step()
    assert isinstance(cmd, StopCommand) and not cmd.latched and "implausible" in cmd.reason
    f.force_value = 3.5
    assert isinstance(f.step(), JointVelocityCommand) and f.sup.state == State.SERVO  # a 1 ms spike: no harm
    f.force_value = 7.5  # now it stays there: the body pressed in, a real step
    cmds = [f.step() for _ in range(f.sup.limits.force_level_readings)]
    assert all(isinstance(c, StopCommand) for c in cmds[:-1]) and isinstance(cmds[-1], JointVelocityCommand)
    assert f.sup.state == State.SERVO and twist_of(f.step())[2] < 0  # accepted: the force loop backs off
    g = Feed(setup)
    g.step(40)
    for k in range(60):  # a sensor that jumps about: never two readings at one level
        g.force_value = (7.5, 0.1)[k % 2]
        g.step()
    assert g.sup.state == State.ABORT and "no plausible reading" in g.sup.reason


def test_over_force_backs_off_before_the_plausibility_gate(setup):
    f = Feed(setup)
    f.step(40)
    f.force_value = 9.0  # a jump of 5.5 N: implausible, but above the soft limit, so the limit acts first
    cmd = f.step()
    assert f.sup.state == State.HOLD and "soft limit" in f.sup.reason
    lim = f.sup.limits
    speed = lim.backoff_speed_m_s + lim.backoff_gain_m_s_per_n * (9.0 - lim.force_soft_n)  # follows the push
    assert np.allclose(twist_of(cmd), [0, 0, -speed, 0, 0, 0])
    assert twist_of(cmd)[2] < 0 and cmd.twist_probe[2] < 0  # executed at once, along the probe axis, away
    f.force_value = 5.0
    f.step()
    assert f.sup.state == State.SERVO and "force back" in f.sup.transitions[-1].reason


def test_a_fast_sustained_rise_backs_off_before_the_soft_limit(setup):
    """A body pushing in: the force rises smoothly at 200 N/s; the supervisor backs off on the predicted force."""
    f = Feed(setup)
    f.step(40)
    lim = f.sup.limits
    for k in range(30):
        f.force_value = 3.5 + 0.2 * k  # 0.2 N per 1 ms reading
        cmd = f.step()
        if f.sup.state == State.HOLD:
            break
    assert f.sup.state == State.HOLD and "rising" in f.sup.reason, f.sup.reason
    assert f.force_value < lim.force_soft_n - 2.0  # well before the reading reaches the soft limit
    assert twist_of(cmd)[2] <= -lim.backoff_speed_m_s and np.allclose(twist_of(cmd)[[0, 1, 3, 4, 5]], 0)
    for _ in range(10):  # the body stops: the prediction falls back to the reading, below the resume level
        cmd = f.step()
    assert f.sup.state == State.SERVO and "force back" in f.sup.reason


@pytest.mark.parametrize("pattern", ["step", "spike", "slow"])
def test_steps_spikes_and_slow_rises_are_not_a_push(setup, pattern):
    """Only a sustained fast rise is predicted on: a sensor step (it rises in one reading), a two-reading spike
    and breathing's slow rise (20 N/s) leave the navigation servoing."""
    f = Feed(setup)
    f.step(40)
    for k in range(40):
        if pattern == "step":
            f.force_value = 5.9  # +2.4 N at once (plausible), and it stays there
        elif pattern == "spike":
            f.force_value = 3.5 + (2.5 if k in (3, 4) else 0.0)
        else:
            f.force_value = 3.5 + 0.02 * k
        f.step()
        assert f.sup.state == State.SERVO, (k, f.sup.reason)
        assert f.sup.predicted_force(f.force_value) < f.sup.limits.force_soft_n


@pytest.mark.parametrize(
    "force, why",
    [(None, "missing"), (Stamped(0.0, math.nan), "non-finite"), ("stale", "stale"), (Stamped(0.0, "x"), "not a number")],
)
def test_invalid_force_reading_aborts(setup, force, why):
    f = Feed(setup)
    f.step(20)
    if force == "stale":
        force = Stamped(f.t - 0.05, 3.5)
    elif force is not None:
        force = Stamped(f.t, force.value)
    cmd = f.step(force=force)
    assert is_retreat(cmd, f.sup) and f.sup.state == State.ABORT and why in f.sup.reason


@pytest.mark.parametrize("value, why", [(math.nan, "NaN"), (math.inf, "out of range")])
def test_bad_lasers_pause_normal_positioning_only(setup, value, why):
    f = Feed(setup)
    f.step(40)
    f.lasers_value = np.array(f.lasers_value)
    f.lasers_value[1] = value
    cmd = f.step(5)
    assert f.sup.state == State.SERVO and why in f.sup.normal_paused
    assert not np.any(cmd.laws["normal"].twist) and abs(cmd.twist_probe[0]) > 0  # IBVS still drives
    f.lasers_value[1] = f.world.true_laser_distances(f.T)[1]
    f.step()
    assert f.sup.normal_paused == ""


def test_laser_spike_is_rejected_and_a_lasting_level_accepted(setup):
    f = Feed(setup)
    f.step(40)
    good = np.array(f.lasers_value)
    f.lasers_value = good + np.array([0.0, 0.0, 0.05, 0.0])
    cmd = f.step()
    assert "implausible jump" in f.sup.normal_paused and not np.any(cmd.laws["normal"].twist)
    f.step(120)  # the new level persists beyond laser_jump_s: accepted
    assert f.sup.normal_paused == ""


def test_missing_lasers_pause_normal_positioning(setup):
    f = Feed(setup)
    f.step(10)
    cmd = f.step(lasers=None)
    assert f.sup.state == State.SERVO and "missing" in f.sup.normal_paused and not np.any(cmd.laws["normal"].twist)


def test_image_watchdog_holds_and_resumes(setup):
    f = Feed(setup)
    f.step(40)
    f.images = False
    f.step(260)
    assert f.sup.state == State.HOLD and "image watchdog" in f.sup.reason
    cmd = f.step()
    assert not np.any(cmd.laws["ibvs"].twist)  # no in-plane motion from old features
    f.images = True
    last = f.frame_t
    while f.frame_t == last:  # up to the first frame after the gap
        f.step()
    f.step(5)
    assert f.sup.state == State.HOLD  # one frame after a gap may be stale content under a new stamp
    f.step(40)  # the second frame in a row confirms the stream
    assert f.sup.state == State.SERVO and f.sup.transitions[-1].reason == "images back"


def test_a_frozen_source_after_a_gap_and_a_clock_jump_give_no_in_plane_motion(setup):
    """The two holes the 500-episode campaign on seed 2 found: the first frame after a dropout is a frozen
    source's stale image (its repeat is caught only on the next frame), and a frame stamped in the future
    whose stamp later comes due."""
    f = Feed(setup)
    f.step(70)
    assert f.sup.state == State.SERVO
    stale = Stamped(f.t + 0.3, f.feats)  # seen first 0.3 s ahead of the clock
    for _ in range(300):
        cmd = f.step(features=stale)
        assert not np.any(cmd.laws.get("ibvs", LAW0).twist) if hasattr(cmd, "laws") else True
    assert f.t > stale.t  # its stamp has come due: still never used
    g = Feed(setup)
    g.step(70)
    g.images = False
    g.step(300)  # a dropout
    frozen = Stamped(g.t, g.feats)  # the first frame after it; the source then repeats it (no new features)
    for _ in range(60):
        cmd = g.step(features=frozen)
        assert not np.any(cmd.laws["ibvs"].twist) if hasattr(cmd, "laws") else True
    assert g.sup.state == State.HOLD


def test_anatomy_lost_holds_then_aborts(setup):
    f = Feed(setup, SupervisorLimits(hold_timeout_s=10.0))
    f.step(40)
    f.feats = {}
    f.step(33 * 11)
    assert f.sup.state == State.HOLD and "anatomy lost" in f.sup.reason
    f.step(3100)
    assert f.sup.state == State.ABORT and "anatomy lost for more than" in f.sup.reason


def test_anatomy_found_again_resumes(setup):
    f = Feed(setup)
    f.step(40)
    feats = f.feats
    f.feats = {}
    f.step(33 * 11)
    assert f.sup.state == State.HOLD
    f.feats = feats
    f.step(40)
    assert f.sup.state == State.SERVO and "anatomy found again" in f.sup.transitions[-1].reason


def test_hold_times_out_into_abort(setup):
    f = Feed(setup, SupervisorLimits(hold_timeout_s=0.5))
    f.step(40)
    f.images = False
    f.step(800)
    assert f.sup.state == State.ABORT and "holds for more than" in f.sup.reason


def test_alternating_holds_count_as_one(setup):
    """Image hold, then over-force hold, then image hold again: the timeout runs across kinds."""
    f = Feed(setup, SupervisorLimits(hold_timeout_s=0.5))
    f.step(40)
    f.images = False
    f.step(250)  # image watchdog hold from ~0.24 s
    assert f.sup.state == State.HOLD and f.sup._hold_kind == "image"
    for _ in range(3):
        f.force_value = 8.5
        f.step(30)
        assert f.sup.state == State.HOLD and f.sup._hold_kind == "force"
        f.force_value = 3.5
        f.step(30)
    f.step(300)  # 0.54 s of holds in all, the last one only 0.33 s long
    assert f.sup.state == State.ABORT and "holds for more than 0.5 s" in f.sup.reason


def test_contact_lost_reapproaches_and_resumes(setup):
    f = Feed(setup)
    f.step(40)
    for v in np.arange(3.0, 0.19, -0.5):  # the probe lifts off (a plausible 0.5 N per ms)
        f.force_value = float(v)
        f.step()
    f.force_value = 0.2
    cmd = f.step(40)
    assert f.sup.state == State.APPROACH and "contact lost" in f.sup.transitions[-1].reason
    assert twist_of(cmd)[2] > 0  # along the probe axis, into the body
    for v in (1.0, 1.8, 2.2):
        f.force_value = v
        f.step()
    assert f.sup.state == State.SERVO


def test_non_finite_or_malformed_state_aborts(setup):
    f = Feed(setup)
    f.step(5)
    q = f.q.copy()
    q[2] = math.nan
    cmd = f.step(state=RobotState(f.t, q, np.zeros(7)))
    assert isinstance(cmd, StopCommand) and cmd.latched and "non-finite" in f.sup.reason
    g = Feed(setup)
    g.step(state=RobotState(0.0, np.zeros(6), np.zeros(6)))
    assert g.sup.state == State.ABORT and "expected 7 joints" in g.sup.reason


def test_speed_limits_scale_the_command(setup):
    kin = setup[0]
    lim = SupervisorLimits(max_linear_m_s=0.001, max_angular_rad_s=0.01)
    f = Feed(setup, lim, ex_mm=15.0)
    cmd = f.step(60)
    _, J = kin.pose_and_jacobian(f.q)
    v = J @ cmd.dq
    assert np.linalg.norm(v[:3]) <= 0.001 + 1e-9 and np.linalg.norm(v[3:]) <= 0.01 + 1e-9
    assert np.linalg.norm(v) > 0


def test_workspace_bound_blocks_outward_motion(setup):
    kin, world, T, q = setup
    f = Feed(setup, SupervisorLimits(workspace_m=0.002), ex_mm=10.0)
    f.step()  # start pose = T
    # the probe is now 2.5 mm along +x and IBVS pushes further that way (error +x -> v_x > 0)
    f.q_now = kin.inverse_kinematics(T @ make_T(p=np.array([0.0025, 0.0, 0.0])), q0=q)
    f.step()
    assert f.sup.state == State.HOLD and "workspace" in f.sup.reason
    speeds = [np.abs(f.step().dq).max() for _ in range(40)]  # the command decelerates to rest within the limits
    assert speeds[-1] < 1e-6 and all(b <= a + 1e-7 for a, b in zip(speeds, speeds[1:]))  # (the force loop runs on)


def test_joint_limits_in_the_envelope(setup):
    kin, world, T, q = setup
    sup = Supervisor(ServoController(kin))
    state = RobotState(0.0, q.copy(), np.zeros(7))
    fast = JointVelocityCommand(dq=10 * kin.dq_max, twist_probe=np.zeros(6))
    dq, blocked = sup._envelope(state, fast)
    assert np.all(np.abs(dq) <= sup.limits.joint_velocity_fraction * kin.dq_max + 1e-12)
    q_edge = q.copy()
    q_edge[3] = kin.q_min[3] + 0.001
    down = np.zeros(7)
    down[3] = -0.1
    dq, blocked = sup._envelope(RobotState(0.0, q_edge, np.zeros(7)), JointVelocityCommand(dq=down, twist_probe=np.zeros(6)))
    assert "joint 4" in blocked and not np.any(dq)
    dq, blocked = sup._envelope(RobotState(0.0, q_edge, np.zeros(7)), JointVelocityCommand(dq=-down, twist_probe=np.zeros(6)))
    assert blocked == "" and dq[3] > 0  # moving away from the limit is allowed


def test_transitions_are_logged_with_reasons(setup, caplog):
    f = Feed(setup)
    with caplog.at_level(logging.INFO, logger="sipnav.safety"):
        f.step(40)
        f.images = False
        f.step(260)
    assert any("servo -> hold: image watchdog" in r.getMessage() for r in caplog.records)
    assert [t.target for t in f.sup.transitions] == [State.SERVO, State.HOLD]
    assert f.sup.ended.startswith("hold: image watchdog")


@pytest.mark.parametrize(
    "kw, match",
    [({"force_soft_n": -1.0}, "force_soft_n=-1.0"), ({"force_soft_n": 20.0}, "force_soft_n < force_hard_n"),
     ({"anatomy_lost_frames": 2.5}, "anatomy_lost_frames"), ({"hold_timeout_s": math.nan}, "hold_timeout_s")],
)
def test_bad_limits_are_clear_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        SupervisorLimits(**kw)


def test_a_stream_too_slow_to_confirm_ends_in_an_image_hold(setup):
    """Frames 150 ms apart (a 7 Hz source) never confirm one another: the watchdog holds instead of the run
    servoing blind until its end."""
    f = Feed(setup)
    f.step(70)
    assert f.sup.state == State.SERVO
    f.images = False
    frame_t = f.t
    for _ in range(400):
        if f.t - frame_t >= 0.15:
            frame_t = f.t
        f.step(features=Stamped(frame_t, f.feats))
    assert f.sup.state in (State.HOLD, State.ABORT) and "image watchdog" in " ".join(t.reason for t in f.sup.transitions)


def test_future_stamps_are_remembered_once_each(setup):
    f = Feed(setup)
    f.step(40)
    for k in range(300):  # 300 distinct future frames, each seen for 33 steps
        stamp = f.t + 0.5
        for _ in range(3):
            f.step(features=Stamped(stamp, f.feats))
    assert len(set(f.sup._future_stamps)) == len(f.sup._future_stamps)
