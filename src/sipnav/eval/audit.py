"""The fault campaign's auditor: counts limit breaches and commands computed from invalid data.

It watches every 1 kHz step of a navigation (a :class:`~sipnav.nav.session.LoopObserver`),
separately from the supervisor:

* **limit breaches**: true contact force above the hard limit, probe speed (from
  the measured joint velocities) above the speed limits, the probe outside the
  workspace bound, a joint outside its position or velocity limits;
* **commands from invalid data**: a motion command while the force reading
  was non-finite, stale or an injected spike, or with a law contributing whose
  input was missing, stale, non-finite or injected-corrupt.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from ..frames import pose_distance
from ..robot import PandaKinematics
from ..servo import JointVelocityCommand, SupervisorLimits
from ..sim.faults import FaultyWorld

__all__ = ["Auditor"]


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
