"""An in-plane law of your own in sipnav: centre the matched anatomy on the template along the probe's x axis.

It takes IBVS's slot (Eq. 6-8) and nothing else changes: LUS-Net and the anatomical feature map give the
features, A-SEE keeps the probe normal, the force loop holds 3.5 N, the supervisor watches. Run it with::

    sipnav experiment --law docs/examples/centring_law.py:CentringLaw --out results/centring
    sipnav baselines --law docs/examples/centring_law.py:CentringLaw --out results/baselines_centring

or in Python: ``ControlSpec(image_law="docs/examples/centring_law.py:CentringLaw")`` (the Gymnasium policy,
``sipnav.envs.SipNavPolicy``, takes the same spec). See ``sipnav.servo.laws`` for the interface.
"""

import numpy as np

from sipnav.servo.types import LawOutput, check_stamp


class CentringLaw:
    """``v_x = gain * mean over classes of (p_x - p*_x)``: a point feature ``p`` in the probe frame moves by
    ``-v`` when the probe moves by ``v``, so this drives the mean x error to zero at the rate ``gain``. No
    rotation, no depth: A-SEE and the force loop do those.

    Parameters
    ----------
    context: the :class:`sipnav.servo.laws.LawContext` of the navigation (unused here: this law needs no image).
    gain_per_s: convergence rate [1/s].
    max_speed_m_s: largest |v_x| it commands [m/s].
    """

    def __init__(self, context, gain_per_s: float = 1.5, max_speed_m_s: float = 0.01, max_age_s: float = 0.1) -> None:
        if not (gain_per_s > 0 and max_speed_m_s > 0 and max_age_s > 0):
            raise ValueError(f"CentringLaw: gain_per_s={gain_per_s!r}, max_speed_m_s={max_speed_m_s!r} and "
                             f"max_age_s={max_age_s!r} must be > 0")
        self.gain, self.max_speed, self.max_age = gain_per_s, max_speed_m_s, max_age_s

    def reset(self) -> None:
        """No state to clear."""

    def update(self, features, now: float) -> LawOutput:
        """``features``: a :class:`sipnav.servo.types.Stamped` of ``{class: (p (3,), p* (3,))}`` [m, probe frame]
        (``.t`` when the frame was taken), or None; ``now`` [s]. Old or missing features move nothing."""
        if features is None or not features.value:
            return LawOutput.invalid("centring: no anatomy matched to the template")
        stale = check_stamp("features", features.t, now, self.max_age)
        if stale is not None:
            return stale
        e_x = float(np.mean([p[0] - p_star[0] for p, p_star in features.value.values()]))
        if not np.isfinite(e_x):
            return LawOutput.invalid("centring: a non-finite feature", fault=True)
        twist = np.zeros(6)
        twist[0] = np.clip(self.gain * e_x, -self.max_speed, self.max_speed)
        return LawOutput(twist)
