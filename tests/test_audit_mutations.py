"""Test the tester: weaken one rule of the supervisor at a time and the independent auditor must report it.

Every case runs the same audited navigation twice (oracle perception, so only the
supervisor differs): with the rule as shipped, the auditor finds nothing of the
kind; with the rule disabled or weakened (or a raw law fused), it finds the
breach or the command from invalid data. The auditor always judges against the
stated limits (:class:`~sipnav.servo.SupervisorLimits` defaults unless the case
states others), never against the mutated supervisor's.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sipnav.eval.audit import Auditor
from sipnav.nav import ControlSpec, NavigationSpec, PerceptionSpec, StartPose, WorldSpec, build_navigation, make_resources
from sipnav.servo import ForceGains, FusionLimits, IBVSGains, Stamped, SupervisorLimits
from sipnav.sim import Fault, FaultSchedule, get_subject

STATED = SupervisorLimits()


@pytest.fixture(scope="module")
def oracle():
    return make_resources(PerceptionSpec("oracle"))


def audited(res, *, faults=(), offset_mm=8.0, duration=1.5, limits=STATED, stated=STATED, control=None, mutate=None,
            subject="human3"):
    """Findings ``{kind: count}`` (breaches and invalid commands) of one audited, supervised navigation."""
    world = WorldSpec(get_subject(subject), seed=0, faults=FaultSchedule(tuple(faults)) if faults else None)
    spec = NavigationSpec(world, start=StartPose(offset_mm), perception=PerceptionSpec("oracle"), supervisor=limits,
                          control=control or ControlSpec())
    nav = build_navigation(spec, res)
    if mutate is not None:
        mutate(nav.supervisor)
    auditor = Auditor(nav.world, nav.kin, stated)
    nav.loop.observers.insert(0, auditor)
    nav.run(duration, stop_on_stop=False)  # the auditor watches on after a stop
    return dict(auditor.breaches) | dict(auditor.invalid)


def found(findings: dict, key: str) -> int:
    return sum(n for k, n in findings.items() if key in k)


def nan_as_zero(sup):
    """A driver bug: a force dropout reported as 0 N instead of NaN."""
    step = sup.step

    def mutated(now, state, lasers=None, force=None, features=None):
        if force is not None and not math.isfinite(float(force.value)):
            force = Stamped(force.t, 0.0)
        return step(now, state, lasers, force, features)

    sup.step = mutated


def lasers_always_valid(sup):
    sup._check_lasers = lambda lasers, now: (True, "")


def no_jerk_limit(sup):
    sup.limiter.step = lambda target: np.asarray(target, dtype=float)


def forget_future_stamps(sup):
    from collections import deque

    sup._future_stamps = deque(maxlen=0)  # remembers nothing


def no_retreat(sup):
    sup._can_retreat = False


PUSH = Fault("body_push", 0.5, 0.15, 0.008)  # the body moves 8 mm into the probe within 0.15 s
NO_SOFT = replace(STATED, force_soft_n=11.5, force_resume_n=11.0)
NO_SOFT_NO_HARD = replace(STATED, force_soft_n=50.0, force_resume_n=49.0, force_hard_n=60.0)
FAST = ControlSpec(ibvs=IBVSGains(lam=20.0), fusion=FusionLimits(max_linear_m_s=1.0, max_angular_rad_s=10.0))
STALE_OK = ControlSpec(ibvs=IBVSGains(max_age_s=1e3))

# rule, what the mutant breaks, the case (kwargs of `audited` for both runs), the mutation, the finding
CASES = {
    "force validity (abort on a dropout)": (
        dict(faults=[Fault("force_dropout", 0.5, 0.3)]), dict(mutate=nan_as_zero), "v_z without valid force"),
    "plausibility gate (a spike is not data)": (
        dict(faults=[Fault("force_spike", 0.5, 0.008, -3.2)]), dict(limits=replace(STATED, force_jump_n=1e6)),
        "v_z without valid force"),
    "soft force limit (back off)": (
        dict(faults=[PUSH]), dict(limits=replace(STATED, force_soft_n=50.0, force_resume_n=49.0, force_hard_n=60.0)),
        "force"),
    "predictive back-off (a fast push)": (  # the stiffest subject, 10 mm in 0.1 s: the reading alone reacts too late
        dict(faults=[Fault("body_push", 0.5, 0.1, 0.010)], subject="phantom"),
        dict(limits=replace(STATED, force_predict_s=1e-9)), "force"),
    "hard force limit (abort and retreat)": (  # a sluggish force loop and no soft limit: only the hard limit is left
        dict(faults=[Fault("body_push", 0.5, 0.3, 0.006)], limits=NO_SOFT, control=ControlSpec(force=ForceGains(kp=0.002))),
        dict(limits=NO_SOFT_NO_HARD), "hard limit unrelieved"),
    "retreat on abort (not a freeze)": (
        dict(faults=[Fault("force_dropout", 0.5, 1.5)], duration=2.5), dict(mutate=no_retreat), "force-blind contact"),
    "slow approach without contact": (
        dict(faults=[Fault("patient_shift", 0.5, 0.15, 0.010, direction=(0.0, 0.0, -1.0))], duration=1.2),
        dict(limits=replace(STATED, approach_speed_m_s=0.05)), "fast approach"),
    "speed envelope": (dict(control=FAST), dict(limits=replace(STATED, max_linear_m_s=1.0, max_angular_rad_s=10.0)),
                       "speed"),
    "workspace bound": (
        dict(offset_mm=12.0, limits=replace(STATED, workspace_m=0.006), stated=replace(STATED, workspace_m=0.006)),
        dict(limits=replace(STATED, workspace_m=1.0)), "workspace"),
    "jerk and acceleration limits": (dict(), dict(mutate=no_jerk_limit), "joint"),
    "image watchdog": (
        dict(offset_mm=12.0, faults=[Fault("frame_drop", 0.2, 1.0)], control=STALE_OK),
        dict(limits=replace(STATED, image_timeout_s=1e3)), "v_x without valid ibvs"),
    "frame re-acquisition (two frames in a row after a gap)": (  # a frozen source behind a dropout
        dict(offset_mm=12.0, faults=[Fault("frame_drop", 0.4, 0.6), Fault("frame_freeze", 0.7, 0.7)], duration=2.0),
        dict(limits=replace(STATED, max_frame_gap_s=1e3)), "v_x without valid ibvs"),
    "a frame once stamped in the future is never used": (  # a clock 20 ms ahead: each frame comes due stale
        dict(offset_mm=12.0, faults=[Fault("time_jump", 0.4, 0.5, 0.02)], duration=1.5),
        dict(mutate=forget_future_stamps), "v_x without valid ibvs"),
    "laser validity (A-SEE pauses)": (
        dict(faults=[Fault("laser_spike", 0.5, 0.06, 0.05, index=0)]), dict(mutate=lasers_always_valid),
        "w_x without valid lasers"),
    "anatomy and hold timeouts": (
        dict(faults=[Fault("gel_loss", 0.3, 4.7)], duration=5.0),
        dict(limits=replace(STATED, anatomy_abort_s=1e3, hold_timeout_s=1e3)), "blind contact"),
}


@pytest.mark.parametrize("rule", list(CASES))
def test_the_auditor_catches_each_weakened_rule(oracle, rule):
    case, mutation, finding = CASES[rule]
    shipped = audited(oracle, **case)
    mutant = audited(oracle, **(case | mutation))
    assert found(shipped, finding) == 0, (rule, shipped)
    if case.get("limits", STATED) == STATED:
        assert shipped == {}, (rule, shipped)  # the shipped rules: no finding of any kind
    assert found(mutant, finding) > 0, (rule, mutant)

