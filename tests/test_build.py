"""The one navigation builder and the spec it reads: parts as described, validation, independence."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.defaults import DESIRED_FORCE_N, IMAGE_EVERY_STEPS, TARGETS
from sipnav.eval.experiment import ExperimentConfig
from sipnav.eval.faults import EpisodeConfig
from sipnav.frames import pose_distance
from sipnav.nav import (
    ControlSpec,
    NavigationSpec,
    PerceptionSpec,
    StartPose,
    TimingSpec,
    WorldSpec,
    build_navigation,
    make_resources,
)
from sipnav.servo import ForceGains, ServoController, Supervisor, SupervisorLimits
from sipnav.sim import Fault, FaultSchedule, FaultyWorld, get_subject


@pytest.fixture(scope="module")
def oracle():
    return make_resources(PerceptionSpec("oracle"))


def spec(**kw) -> NavigationSpec:
    world = kw.pop("world", WorldSpec(get_subject("human2"), seed=3, breathing_phase_rad=0.7, noise_seed=11))
    return NavigationSpec(world=world, perception=PerceptionSpec("oracle"), **kw)


def test_the_built_parts_are_the_ones_described(oracle):
    limits = SupervisorLimits(force_soft_n=7.5)
    s = spec(start=StartPose(offset_x_mm=-12.0), control=ControlSpec(force=ForceGains(target_n=4.0)), supervisor=limits,
             timing=TimingSpec(image_every_steps=40, laser_every_steps=25, perception_latency_steps=5, record_every_steps=7))
    nav = build_navigation(s, oracle)
    assert isinstance(nav.controller, Supervisor) and nav.supervisor.limits is limits
    assert nav.controller.controller.force.gains.target_n == 4.0 == s.force_n
    assert nav.world is nav.truth and nav.truth.seed == 3 and nav.truth.noise_seed == 11
    assert nav.truth.chest.breathing_phase == pytest.approx(0.7)
    # the reference pose is the SIP pressed to the spec's force, the arm stands at the start pose
    np.testing.assert_allclose(nav.T_ref, nav.truth.sip_pose(4.0, t=0.0))
    dp, dr = pose_distance(nav.T_ref, nav.T_start)
    assert dp == pytest.approx(0.012, abs=1e-9) and dr < 1e-9
    assert (np.linalg.inv(nav.T_ref) @ nav.T_start)[0, 3] == pytest.approx(-0.012)
    dp, dr = pose_distance(nav.T_start, nav.kin.probe_pose(nav.robot.read_state().q))
    assert dp < 1e-5 and dr < 1e-4
    loop = nav.loop
    assert (loop.image_every, loop.laser_every, loop.latency, loop.record_every) == (40, 25, 5, 7)
    assert loop.features_fn is oracle.perception and loop.template is oracle.template


def test_unsupervised_and_faulty_worlds(oracle):
    bare = build_navigation(spec(supervisor=None), oracle)
    assert type(bare.controller) is ServoController and bare.supervisor is None
    faults = FaultSchedule((Fault("frame_drop", 0.1, 0.1),))
    world = WorldSpec(get_subject("human1"), faults=faults, fault_seed=5)
    nav = build_navigation(spec(world=world), oracle)
    assert isinstance(nav.world, FaultyWorld) and nav.world.world is nav.truth and nav.world.schedule is faults


def test_two_navigations_of_one_spec_share_no_state(oracle):
    """Built twice from one spec, the runs are identical; a third with another seed is not."""
    runs = []
    for seed in (3, 3, 4):
        nav = build_navigation(spec(world=WorldSpec(get_subject("human2"), seed=seed), start=StartPose(8.0)), oracle)
        trace = nav.run(0.3)
        runs.append((np.array(trace.T_base_probe), np.array(trace.force_n)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][1], runs[2][1])


def test_the_experiment_and_the_campaign_describe_their_navigations_as_specs():
    human1 = get_subject("human1")
    s = ExperimentConfig(force_n=4.0, offset_frac=0.4, offset_sign=-1.0).navigation_spec(human1, trial=2, seed=1)
    assert s.force_n == 4.0 and s.start.offset_x_mm == pytest.approx(-0.4 * human1.rib_spacing_mm)
    assert s.keep_frames and s.timing.image_every_steps == IMAGE_EVERY_STEPS and s.supervisor == SupervisorLimits()
    assert ExperimentConfig(supervised=False).navigation_spec(human1, 0, 0).supervisor is None
    # trials differ in breathing phase and noise, not in tissue
    a, b = (ExperimentConfig().navigation_spec(human1, k, 5).world for k in (0, 1))
    assert a.seed == b.seed == 5 and (a.breathing_phase_rad, a.noise_seed) != (b.breathing_phase_rad, b.noise_seed)
    e = EpisodeConfig(max_offset_frac=0.3).navigation_spec(7, 0)
    assert e.world.faults is not None and len(e.world.faults.faults) in (1, 2)
    assert abs(e.start.offset_x_mm) <= 0.3 * e.world.subject.rib_spacing_mm + 1e-9
    assert EpisodeConfig().navigation_spec(7, 0) == EpisodeConfig().navigation_spec(7, 0)  # seeded by (seed, episode)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: WorldSpec("human1"), "subject"),
        (lambda: WorldSpec(get_subject("human1"), seed=-1), "seed"),
        (lambda: WorldSpec(get_subject("human1"), breathing_phase_rad=math.nan), "breathing_phase_rad"),
        (lambda: WorldSpec(get_subject("human1"), faults=[Fault("frame_drop", 0.1, 0.1)]), "faults"),
        (lambda: StartPose(offset_x_mm=math.inf), "offset_x_mm"),
        (lambda: PerceptionSpec("truth"), "kind"),
        (lambda: PerceptionSpec(tie_mm=-1.0), "tie_mm"),
        (lambda: PerceptionSpec(threads=0), "threads"),
        (lambda: ControlSpec(force=3.5), "force"),
        (lambda: TimingSpec(image_every_steps=0), "image_every_steps"),
        (lambda: TimingSpec(perception_latency_steps="fast"), "perception_latency_steps"),
        (lambda: TimingSpec(perception_latency_steps=-1), "perception_latency_steps"),
        (lambda: NavigationSpec(world=None), "world"),
        (lambda: NavigationSpec(WorldSpec(get_subject("human1")), supervisor={"force_soft_n": 8}), "supervisor"),
        (lambda: ExperimentConfig(force_n=-1.0), "target_n"),
        (lambda: ExperimentConfig(perception="gt"), "kind"),
        (lambda: ExperimentConfig(offset_mm=math.nan), "offset_mm"),
        (lambda: EpisodeConfig(kinds=("meteor",)), "kinds"),
        (lambda: EpisodeConfig(max_offset_frac=2.0), "max_offset_frac"),
    ],
)
def test_bad_configuration_is_an_error_that_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_build_navigation_refuses_what_is_not_a_spec(oracle):
    with pytest.raises(ValueError, match="spec="):
        build_navigation({"subject": "human1"}, oracle)


def test_targets_come_from_one_place():
    assert TARGETS.reached(1.9, 1.9) and not TARGETS.reached(2.0, 0.1) and not TARGETS.reached(0.1, 2.0)
    assert ForceGains().target_n == DESIRED_FORCE_N == ExperimentConfig().force_n
    assert ExperimentConfig().targets is TARGETS and EpisodeConfig().targets is TARGETS


@pytest.mark.parametrize("subject", ["human1", "human4"])
def test_demo_starts_at_the_chosen_subjects_own_demo_offset(tmp_path, capsys, subject):
    from sipnav.defaults import DEMO_OFFSET_FRAC

    out = tmp_path / subject
    assert main(["demo", "--subject", subject, "--duration-s", "0.1", "--perception", "oracle", "--no-record",
                 "--out", str(out)]) == 0
    start = DEMO_OFFSET_FRAC * get_subject(subject).rib_spacing_mm
    assert f"offset {start:.1f} mm ({DEMO_OFFSET_FRAC:.2f} d_rib)" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    # the probe starts 0.4 d_rib from the SIP, along probe x (metrics record the first pose error)
    assert metrics["final_trans_mm_static"] == pytest.approx(start, abs=1.5)
    # and the paper's d_rib/2 start says it lies on the watershed
    assert main(["demo", "--subject", subject, "--duration-s", "0.1", "--perception", "oracle", "--no-record",
                 "--offset-frac", "0.5", "--out", str(out)]) == 0
    assert "watershed" in capsys.readouterr().out


class _SlowPerception:
    """The oracle, taking ``seconds`` of wall time per frame (a heavier network)."""

    def __init__(self, inner, seconds):
        self.inner, self.seconds = inner, seconds

    def __call__(self, frame):
        import time

        t0 = time.perf_counter()
        out = self.inner(frame)
        while time.perf_counter() - t0 < self.seconds:
            pass
        return out


def _arrivals(loop, steps):
    """``(capture step, arrival step)`` of each frame's features over ``steps`` steps."""
    out, last = [], None
    for k in range(steps):
        loop.step()
        f = loop._features
        if f is not None and f is not last:
            out.append((round(f.t / loop.robot.dt), k))
            last = f
    return out


def test_perception_latency_is_configured_or_the_measured_compute_charged_to_simulated_time(oracle):
    from dataclasses import replace

    fixed = build_navigation(spec(timing=TimingSpec(perception_latency_steps=10)), oracle).loop
    for capture, arrival in _arrivals(fixed, 200):
        assert arrival - capture == 10
    assert fixed.trace.busy_frames == 0
    slow = replace(oracle, perception=_SlowPerception(oracle.perception, 0.045))  # 45 ms: longer than a 33 ms frame
    loop = build_navigation(spec(timing=TimingSpec(perception_latency_steps="measured")), slow).loop
    got = _arrivals(loop, 400)
    assert got and all(arrival - capture >= 45 for capture, arrival in got)
    assert loop.trace.busy_frames > 0  # the frames captured while it worked were skipped
    assert all(s >= 0.045 for s in loop.trace.perception_s)
    quick = build_navigation(spec(timing=TimingSpec(perception_latency_steps="measured")), oracle).loop
    got = _arrivals(quick, 200)
    assert got and all(1 <= arrival - capture < 33 for capture, arrival in got) and quick.trace.busy_frames == 0
