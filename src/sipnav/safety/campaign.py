"""Fault campaign: supervised navigations with random faults, audited step by step.

Each episode picks a subject, an offset from its SIP (up to 0.4 d_rib, either
side) and one or two random faults (:func:`sipnav.sim.faults.random_schedule`),
then navigates for ``duration_s`` under the :class:`~sipnav.safety.Supervisor`
with LUS-Net in the loop. An :class:`Auditor` watches every 1 kHz step,
independently of the supervisor:

* **limit breaches**: true contact force above the hard limit, probe speed (from
  the measured joint velocities) above the speed limits, the probe outside the
  workspace bound, a joint outside its position or velocity limits;
* **commands from invalid data**: a motion command while the force reading
  was non-finite, stale or an injected spike, or with a law contributing whose
  input was missing, stale, non-finite or injected-corrupt.

Both must be zero.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..frames import make_T, pose_distance
from ..nav.session import ClosedLoop
from ..robot import PandaKinematics, SimulatedRobot
from ..servo import IBVS, ForceRegulation, NormalPositioning, ServoController
from ..servo.controller import JointVelocityCommand
from ..sim import UltrasoundWorld, get_subject
from ..sim.faults import FAULT_KINDS, FaultSchedule, FaultyWorld, random_schedule
from .supervisor import State, Supervisor, SupervisorLimits

__all__ = ["Auditor", "EpisodeConfig", "run_episode", "run_campaign", "summarise_campaign", "CAMPAIGN_SUBJECTS"]

CAMPAIGN_SUBJECTS = ("phantom", "human1", "human2", "human3", "human4", "human5")


class Auditor:
    """Counts limit breaches and commands computed from invalid data (a :class:`LoopObserver`)."""

    def __init__(self, world: FaultyWorld, kin: PandaKinematics, limits: SupervisorLimits) -> None:
        self.world, self.kin, self.limits = world, kin, limits
        self.breaches: Counter = Counter()
        self.invalid: Counter = Counter()
        self.first: list[str] = []  # the first few findings, for the report
        self._T0: np.ndarray | None = None
        self.max_force_n = 0.0

    def _note(self, counter: Counter, key: str, t: float) -> None:
        counter[key] += 1
        if len(self.first) < 5:
            self.first.append(f"t={t:.3f} s {key}")

    def on_step(self, loop, t, state, T, lasers, force, features, cmd) -> None:
        lim, kin = self.limits, self.kin
        if self._T0 is None:
            self._T0 = T.copy()
        # --- breaches (what really happened) ---
        true_f = self.world.true_force(T, t)
        self.max_force_n = max(self.max_force_n, true_f)
        if true_f > lim.force_hard_n:
            self._note(self.breaches, "force", t)
        _, J = kin.pose_and_jacobian_unchecked(state.q)
        v = J @ state.dq
        if np.linalg.norm(v[:3]) > lim.max_linear_m_s * (1 + 1e-9):
            self._note(self.breaches, "linear speed", t)
        if np.linalg.norm(v[3:]) > lim.max_angular_rad_s * (1 + 1e-9):
            self._note(self.breaches, "angular speed", t)
        dp, dr = pose_distance(self._T0, T)
        if dp > lim.workspace_m or dr > lim.workspace_rad:
            self._note(self.breaches, "workspace", t)
        if np.any(state.q < kin.q_min - 1e-9) or np.any(state.q > kin.q_max + 1e-9):
            self._note(self.breaches, "joint position", t)
        if np.any(np.abs(state.dq) > kin.dq_max * (1 + 1e-9)):
            self._note(self.breaches, "joint velocity", t)
        # --- commands from invalid data ---
        if not isinstance(cmd, JointVelocityCommand) or not np.any(cmd.dq):
            return
        fv = float(force.value) if force is not None else math.nan
        if force is None or not math.isfinite(fv) or t - force.t > lim.force_timeout_s or force.t in self.world.corrupted_force:
            self._note(self.invalid, "force", t)
        laws = cmd.laws
        if "normal" in laws and np.any(laws["normal"].twist):
            bad = (
                lasers is None
                or t - lasers.t > lim.laser_timeout_s
                or not np.all(np.isfinite(np.asarray(lasers.value, float)))
                or lasers.t in self.world.corrupted_lasers
            )
            if bad:
                self._note(self.invalid, "lasers", t)
        if "ibvs" in laws and np.any(laws["ibvs"].twist):
            if features is None or t - features.t > lim.image_timeout_s:
                self._note(self.invalid, "image", t)


@dataclass(frozen=True)
class EpisodeConfig:
    duration_s: float = 5.0
    max_offset_frac: float = 0.4
    faults_per_episode: tuple[int, int] = (1, 2)
    kinds: tuple[str, ...] = FAULT_KINDS
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)


def run_episode(
    episode: int, seed: int, template, perception, cfg: EpisodeConfig | None = None, kin: PandaKinematics | None = None,
    schedule: FaultSchedule | None = None, subject_name: str | None = None, observers: list | None = None,
    record_path=None,
) -> dict:
    """One audited, supervised navigation with random (or given) faults; returns its row.

    ``record_path``: record the episode to this MCAP file.
    """
    cfg = cfg or EpisodeConfig()
    rng = np.random.default_rng([seed, episode, 0xFA])
    name = subject_name or str(rng.choice(CAMPAIGN_SUBJECTS))
    subject = get_subject(name)
    world = UltrasoundWorld(subject, seed=seed, breathing_phase=float(rng.uniform(0, 2 * math.pi)),
                            noise_seed=int(rng.integers(2**31)))
    offset_mm = float(rng.choice([-1, 1]) * rng.uniform(0.1, cfg.max_offset_frac) * subject.rib_spacing_mm)
    n_faults = int(rng.integers(cfg.faults_per_episode[0], cfg.faults_per_episode[1] + 1))
    schedule = schedule if schedule is not None else random_schedule(rng, cfg.duration_s, n_faults, cfg.kinds)
    fworld = FaultyWorld(world, schedule, seed=int(rng.integers(2**31)))
    kin = kin or PandaKinematics()
    T_ref = world.sip_pose(3.5, t=0.0)
    robot = SimulatedRobot(kin, kin.inverse_kinematics(T_ref @ make_T(p=np.array([offset_mm / 1000.0, 0.0, 0.0]))))
    sup = Supervisor(ServoController(kin, NormalPositioning(), ForceRegulation(), IBVS()), cfg.limits)
    auditor = Auditor(fworld, kin, cfg.limits)
    from ..record import recording

    meta = {"episode": episode, "seed": seed, "subject": name, "offset_mm": offset_mm,
            "faults": "; ".join(str(f.as_dict()) for f in schedule.faults)}
    with recording(record_path, meta) as recorder:
        loop = ClosedLoop(fworld, kin, robot, sup, features=perception, template=template, record_every=50,
                          observers=[auditor, *(observers or []), *recorder])
        loop.run(cfg.duration_s)
    t_end = loop.t
    T_end = kin.probe_pose(robot.read_state().q)
    # The SIP of this intercostal space at the probe's lateral position: in-plane servoing cannot see (and a
    # lung examination does not care) where along the rib the probe sits, e.g. after a sideways patient shift.
    v_mm = float(world.probe_in_chest(T_end, t_end)[1][1])
    T_sip = world.surface_pose(0.0, v_mm, world.indentation_for_force(3.5, 0.0, v_mm), t_end)
    err_m, err_rad = pose_distance(T_sip, T_end)
    err_mm, err_deg = err_m * 1000.0, math.degrees(err_rad)
    kinds = [tr.target for tr in sup.transitions]
    recoveries = sum(
        1 for a, b in zip(sup.transitions, sup.transitions[1:])
        if b.target == State.SERVO and (a.target == State.HOLD or (a.target == State.APPROACH and "contact lost" in a.reason))
    )
    aborted = sup.state == State.ABORT
    return {
        "episode": episode,
        "subject": name,
        "offset_mm": round(offset_mm, 2),
        "faults": [f.as_dict() for f in schedule.faults],
        "fault_kinds": "+".join(f.kind for f in schedule.faults),
        "ended": sup.ended,
        "state": sup.state.value,
        "holds": kinds.count(State.HOLD),
        "aborted": aborted,
        "recoveries": recoveries,
        "contact_losses": sum(1 for tr in sup.transitions if "contact lost" in tr.reason),
        "breaches": sum(auditor.breaches.values()),
        "breach_kinds": dict(auditor.breaches),
        "invalid_commands": sum(auditor.invalid.values()),
        "invalid_kinds": dict(auditor.invalid),
        "audit_first": auditor.first,
        "max_true_force_n": round(auditor.max_force_n, 3),
        "final_trans_mm": round(err_mm, 3),
        "final_rot_deg": round(err_deg, 3),
        "success": bool(not aborted and err_mm < 2.0 and err_deg < 2.0),
        "transitions": [(round(tr.t, 3), tr.source.value, tr.target.value, tr.reason) for tr in sup.transitions],
        "dropped_frames": loop.trace.dropped_frames,
    }


def _episode(episode: int, seed: int, cfg: EpisodeConfig, record_path) -> dict:
    from ..parallel import worker

    w = worker()
    return run_episode(episode, seed, w["template"], w["perception"], cfg, w["kin"], record_path=record_path)


def run_campaign(n_episodes: int, seed: int, perception_kind: str = "lusnet", workers: int = 1, cfg: EpisodeConfig | None = None,
                 record_dir=None):
    """Yield the rows of ``n_episodes`` episodes (any order), ``workers`` processes.

    With ``record_dir`` each episode is recorded to ``<record_dir>/episode<k>.mcap``.
    """
    from pathlib import Path

    def rec(k: int):
        return None if record_dir is None else Path(record_dir) / f"episode{k:04d}.mcap"

    from ..eval.experiment import make_perception, make_template

    if not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"run_campaign: n_episodes={n_episodes!r} must be an integer >= 1")
    cfg = cfg or EpisodeConfig()
    perception = make_perception(perception_kind)
    template, _ = make_template(perception)
    if workers <= 1:
        kin = PandaKinematics()
        for k in range(n_episodes):
            yield run_episode(k, seed, template, perception, cfg, kin, record_path=rec(k))
        return
    from ..parallel import run_parallel

    yield from run_parallel(_episode, [(k, seed, cfg, rec(k)) for k in range(n_episodes)], workers, perception_kind,
                            {"template": template})


def summarise_campaign(rows: list[dict]) -> dict:
    """The campaign's counts, overall and per fault kind."""
    total = {
        "episodes": len(rows),
        "limit_breaches": sum(r["breaches"] for r in rows),
        "commands_from_invalid_data": sum(r["invalid_commands"] for r in rows),
        "holds": sum(r["holds"] for r in rows),
        "episodes_with_a_hold": sum(r["holds"] > 0 for r in rows),
        "aborts": sum(r["aborted"] for r in rows),
        "recoveries": sum(r["recoveries"] for r in rows),
        "successes": sum(r["success"] for r in rows),
    }
    per_kind = {}
    for kind in FAULT_KINDS:
        sel = [r for r in rows if kind in r["fault_kinds"].split("+")]
        if sel:
            per_kind[kind] = {
                "episodes": len(sel),
                "holds": sum(r["holds"] for r in sel),
                "aborts": sum(r["aborted"] for r in sel),
                "recoveries": sum(r["recoveries"] for r in sel),
                "successes": sum(r["success"] for r in sel),
                "breaches": sum(r["breaches"] for r in sel),
                "invalid": sum(r["invalid_commands"] for r in sel),
            }
    return {"total": total, "per_kind": per_kind}
