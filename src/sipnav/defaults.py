"""The numbers sipnav takes from the paper, and the project's targets: one place, units in the names.

Every other module takes its default from here, so a value is changed once.
The configuration objects that carry these values (per part, validated) are
:class:`sipnav.nav.NavigationSpec` and the dataclasses it holds; this module
imports nothing from sipnav and sits at the bottom of the import graph.

Sources: Ma et al., *Guiding the Last Centimeter*, IEEE T-ASE (arXiv 2406.11523).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "CONTROL_DT_S",
    "DEMO_OFFSET_FRAC",
    "DESIRED_FORCE_N",
    "IMAGE_EVERY_STEPS",
    "LASER_EVERY_STEPS",
    "NAVIGATION_S",
    "OFFSET_FRAC",
    "PERCEPTION_LATENCY_STEPS",
    "TARGETS",
    "TEMPLATE_SPACE",
    "TIE_MM",
    "TRIALS_PER_SUBJECT",
    "Targets",
]

#: Desired contact force of the force loop (Sec. II-C, Eq. 9) [N].
DESIRED_FORCE_N = 3.5
#: Base step of the control loop: 1 kHz (Sec. III) [s].
CONTROL_DT_S = 1e-3
#: Image period in base steps: 33 ms, 30.3 Hz (the paper's 30 Hz images at a whole multiple of the base step).
IMAGE_EVERY_STEPS = 33
#: Laser (A-SEE) period in base steps: 20 ms, 50 Hz.
LASER_EVERY_STEPS = 20
#: Delay from image capture to features, in base steps (perception time).
PERCEPTION_LATENCY_STEPS = 10
#: Navigation time per trial (Sec. III-B) [s].
NAVIGATION_S = 5.0
#: Start deviation along probe x as a fraction of the subject's rib spacing (Sec. III-B: d_rib / 2).
OFFSET_FRAC = 0.5
#: Start deviation of ``sipnav demo`` [rib spacings]: inside the capture range. At the paper's d_rib / 2 the probe
#: is as far from the reference SIP as from its neighbour one rib space over (the watershed), so which of the two
#: it reaches is close to a coin toss; 0.4 d_rib shows the navigation reaching the reference.
DEMO_OFFSET_FRAC = 0.4
#: Trials per subject (Table II).
TRIALS_PER_SUBJECT = 5
#: Intercostal space of the phantom's SIP used as the generic template (0 = the SIP's own space).
TEMPLATE_SPACE = 1
#: Eq. 5 near-ties within this cost [mm] go to the most rigid pairing (0: Eq. 5 as printed).
TIE_MM = 3.0


@dataclass(frozen=True)
class Targets:
    """What counts as having reached the SIP, and the project's other targets.

    Attributes
    ----------
    trans_mm, rot_deg: final pose error below both = at the SIP.
    converge_s: the error must stay within the targets from this time on.
    rms_force_n: RMS force error target.
    """

    trans_mm: float = 2.0
    rot_deg: float = 2.0
    converge_s: float = 4.0
    rms_force_n: float = 0.5

    def __post_init__(self) -> None:
        for key, v in vars(self).items():
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"Targets: {key}={v!r} must be a number > 0")

    def reached(self, trans_mm: float, rot_deg: float) -> bool:
        """True if a pose error of ``trans_mm`` [mm] and ``rot_deg`` [deg] is within the targets."""
        return bool(trans_mm < self.trans_mm and rot_deg < self.rot_deg)


#: The targets every report uses.
TARGETS = Targets()
