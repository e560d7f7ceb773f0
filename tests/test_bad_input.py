"""Bad input in the loop: a clear error before motion, or a defined hold; never a crash mid-motion."""

from dataclasses import replace

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.nav import make_perception, make_template
from sipnav.lusnet.infer import Segmenter
from sipnav.lusnet.weights import WeightsError
from sipnav.nav.perception import LUSNetPerception, PerceptionResult
from sipnav.nav.session import ClosedLoop, check_frame
from sipnav.robot import PandaKinematics, SimulatedRobot
from sipnav.servo import State, Supervisor, SupervisorLimits
from sipnav.servo import IBVS, ForceRegulation, NormalPositioning, ServoController
from sipnav.servo.controller import JointVelocityCommand
from sipnav.sim import UltrasoundWorld, get_subject


@pytest.fixture(scope="module")
def parts():
    kin = PandaKinematics()
    perception = make_perception("oracle")
    template, _ = make_template(perception)
    return kin, perception, template


class BadImages:
    """An image source whose frames turn bad after ``t_bad``."""

    def __init__(self, world, t_bad, spoil):
        self.world, self.t_bad, self.spoil = world, t_bad, spoil

    def render(self, T, t):
        frame = self.world.render(T, t)
        return self.spoil(frame) if t >= self.t_bad else frame


def supervised_loop(parts, image_source=None, perception=None, limits=None, offset_m=0.006):
    kin, oracle, template = parts
    world = UltrasoundWorld(get_subject("human1"), seed=0)
    T0 = world.sip_pose() @ np.array([[1, 0, 0, offset_m], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    robot = SimulatedRobot(kin, kin.inverse_kinematics(T0))
    sup = Supervisor(ServoController(kin, NormalPositioning(), ForceRegulation(), IBVS()), limits)
    cmds = []

    class Keep:
        def on_step(self, loop, t, state, T, lasers, force, features, cmd):
            cmds.append((t, cmd))

    loop = ClosedLoop(world, kin, robot, sup, features=perception or oracle, template=template,
                      image_source=image_source(world) if image_source else None, observers=[Keep()])
    return loop, sup, cmds


@pytest.mark.parametrize(
    ("spoil", "why"),
    [
        (lambda f: replace(f, image=f.image.astype(np.float32)), "expected dtype uint8, got float32"),
        (lambda f: replace(f, image=f.image[:128]), "expected shape (256, 256), got (128, 256)"),
        (lambda f: replace(f, image=None), "expected a numpy array"),
    ],
)
def test_bad_frames_hold_the_navigation(parts, spoil, why):
    loop, sup, cmds = supervised_loop(parts, lambda w: BadImages(w, 0.3, spoil))
    loop.run(0.9)
    assert loop.trace.perception_errors and why in loop.trace.perception_errors[0][1]
    assert sup.state == State.HOLD and "image watchdog" in sup.reason
    # after the watchdog fired, nothing moved in-plane
    late = [c for t, c in cmds if t > 0.3 + sup.limits.image_timeout_s + 0.001 and isinstance(c, JointVelocityCommand)]
    assert late and all(not np.any(c.laws["ibvs"].twist) for c in late)


def test_perception_that_raises_gives_a_hold_not_a_crash(parts):
    def broken(frame):
        if frame.t > 0.2:
            raise ValueError("weights produce garbage")
        return parts[1](frame)

    loop, sup, cmds = supervised_loop(parts, perception=broken)
    loop.run(0.7)
    assert "perception: weights produce garbage" in loop.trace.perception_errors[0][1]
    assert sup.state == State.HOLD


def test_masks_with_no_foreground_hold_then_abort(parts):
    def nothing(frame):
        empty = np.zeros(frame.image.shape, bool)
        return PerceptionResult({"pl": np.zeros((0, 2)), "rs": np.zeros((0, 2))}, empty, empty)

    loop, sup, cmds = supervised_loop(parts, perception=nothing, limits=SupervisorLimits(anatomy_abort_s=0.6))
    loop.run(1.5)
    holds = [t for t in sup.transitions if t.target == State.HOLD]
    assert holds and "anatomy lost" in holds[0].reason
    assert sup.state == State.ABORT and loop.robot.stopped


def test_check_frame_accepts_a_good_frame():
    world = UltrasoundWorld(get_subject("human2"), seed=0)
    assert check_frame(world.render(world.sip_pose()), (256, 256)) == ""


def test_corrupt_and_mismatched_weights_fail_before_any_motion(tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(WeightsError, match="not a readable safetensors file"):
        LUSNetPerception(Segmenter(weights=junk, backend="torch"))
    from safetensors.numpy import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": np.zeros((3, 3), np.float32)}, str(other), metadata={"format": "pt"})
    with pytest.raises(WeightsError, match="not a sipnav LUS-Net file"):
        Segmenter(weights=other, backend="torch")
    # the command line says so in one line, exit status 2
    rec = tmp_path / "x.mcap"
    rec.write_bytes(b"\x89MCAP0\r\n")
    assert main(["replay", str(rec), "--weights", str(junk)]) == 2


def test_subject_file_with_wrong_types_is_refused_before_any_run(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text('[x]\nbmi = "heavy"\nchest_wall_thickness_mm = 15.0\nrib_spacing_mm = 30.0\nrib_width_mm = 15.0\n')
    assert main(["experiment", "--subjects-file", str(bad), "--out", str(tmp_path / "o")]) == 2
