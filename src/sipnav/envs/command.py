"""A commanded probe twist as the fused output of the servo laws, so the real :class:`~sipnav.servo.Supervisor` wraps it.

The supervisor fuses the laws by ownership (Eq. 10): the in-plane ``v_x`` and ``w_y``
come from IBVS's slot, the out-of-plane ``w_x`` from A-SEE's, the axial ``v_z`` from
the force loop's. :class:`TwistCommandController` is a
:class:`~sipnav.servo.ServoController` whose laws are replaced by one commanded twist
(a reinforcement-learning agent's action), split into those slots. Each slot is valid
only while its owner's input is, by the same freshness rules as the law it stands in
for, so the supervisor's data rules (pause A-SEE on bad lasers, no in-plane motion
without a fresh confirmed frame, holds, aborts) act on the command exactly as on the
paper's laws. The Jacobian pseudo-inverse, the joint-command limiter and the speed
limits are the controller's own (inherited unchanged).
"""

from __future__ import annotations

import math

import numpy as np

from ..nav.spec import ControlSpec
from ..robot.panda import PandaKinematics
from ..servo.controller import ServoController
from ..servo.types import LawOutput, Stamped, check_fresh

__all__ = ["SLOT_OF_AXIS", "TwistCommandController"]

#: Which law's slot carries each twist component (index into ``[vx, vy, vz, wx, wy, wz]``);
#: ``None``: no law owns it (Eq. 10), the supervisor's fusion never executes it.
SLOT_OF_AXIS = ("ibvs", None, "force", "normal", "ibvs", None)


class TwistCommandController(ServoController):
    """A servo controller whose fused twist is a commanded probe twist.

    Same interface as :class:`~sipnav.servo.ServoController` (``step``, ``laws``,
    ``command``, ``executed``, ``limits``), meant to run under
    :class:`~sipnav.servo.Supervisor`. The twist set by :meth:`command_twist` is held
    until the next call.

    ``laws(now, lasers, force, features)`` returns, for the twist ``[vx, vy, vz, wx, wy, wz]``
    (probe frame, m/s and rad/s):

    ========  ==============  ===========================================================
    slot      components      valid while
    ========  ==============  ===========================================================
    ibvs      ``vx``, ``wy``  features (a frame's stamp) present and at most
                              ``control.ibvs.max_age_s`` old; the supervisor passes them
                              only when fresh and confirmed
    normal    ``wx``          lasers present, 4 finite readings at most
                              ``control.normal.max_age_s`` old
    force     ``vz``          force reading present, finite, at most ``control.force.max_age_s`` old
    ========  ==============  ===========================================================

    ``vy`` and ``wz`` belong to no law and are dropped. A non-finite commanded twist
    makes every slot an invalid *fault* (the supervisor aborts on an invalid force
    slot); no joint command is ever computed from it.

    Parameters
    ----------
    kinematics: the arm model.
    control: gains and limits; only the freshness limits of the laws and ``control.fusion``
        (speed limits, damping, the axial owner) are used.
    """

    def __init__(self, kinematics: PandaKinematics, control: ControlSpec | None = None) -> None:
        control = control or ControlSpec()
        if not isinstance(control, ControlSpec):
            raise ValueError(f"TwistCommandController: control={control!r} must be a ControlSpec")
        super().__init__(kinematics, limits=control.fusion)
        self.max_age_s = {"ibvs": control.ibvs.max_age_s, "normal": control.normal.max_age_s,
                          "force": control.force.max_age_s}
        self._twist = np.zeros(6)

    @property
    def twist(self) -> np.ndarray:
        """``(6,)`` the commanded probe twist [m/s, rad/s] (a copy)."""
        return self._twist.copy()

    def command_twist(self, twist: np.ndarray) -> None:
        """Hold ``twist: (6,)`` [m/s, rad/s], probe frame, from now on (non-finite values are kept: a fault)."""
        t = np.asarray(twist, dtype=float)
        if t.shape != (6,):
            raise ValueError(f"TwistCommandController.command_twist: twist must have shape (6,), got {t.shape}")
        self._twist = t.copy()

    def reset(self) -> None:
        super().reset()
        self._twist = np.zeros(6)

    def laws(
        self, now: float, lasers: Stamped | None, force: Stamped | None, features: Stamped | None
    ) -> dict[str, LawOutput]:
        """The commanded twist split into the laws' slots (see the class docstring)."""
        a = self._twist
        if not math.isfinite(float(a.sum())):
            bad = LawOutput.invalid(f"commanded twist: non-finite {np.array2string(a, precision=3)}", fault=True)
            return {"normal": bad, "force": bad, "ibvs": bad}
        out = {}
        for slot, reading in (("normal", lasers), ("force", force), ("ibvs", features)):
            name = {"normal": "lasers", "force": "force", "ibvs": "features"}[slot]
            if slot == "ibvs" and reading is not None:
                reading = Stamped(reading.t, 0.0)  # only the frame's stamp counts, not the anatomy
            bad = check_fresh(name, reading, now, self.max_age_s[slot])
            if bad is None and slot == "normal" and np.shape(reading.value) != (4,):
                bad = LawOutput.invalid(f"lasers: expected 4 readings, got shape {np.shape(reading.value)}", fault=True)
            if bad is not None:
                out[slot] = bad
                continue
            twist = np.zeros(6)
            for i, owner in enumerate(SLOT_OF_AXIS):
                if owner == slot:
                    twist[i] = a[i]
            out[slot] = LawOutput(twist)
        return out
