"""Evaluation, above the runtime: the paper's metrics, the navigation experiment, the fault campaign, reports.

``metrics``     NCC, NSSD, MI, pose error, pixel distance, RMS force error, Dice (pure functions)
``experiment``  the paper's protocol (Sec. III-A/B) and Table II
``faults``      the audited fault campaign; ``audit`` its independent auditor
``parallel``    trials and episodes in one process per core
``report``      figures and tables of trials, experiments and campaigns; ``figures`` the simulator and real-frame figures
``replay``      a recorded session read back and re-run through perception
"""

from .metrics import (
    dice,
    mutual_information,
    ncc,
    nssd,
    nssd_series,
    pixel_distance,
    pose_error_mm_deg,
    rms_force_error,
    ssd,
)

__all__ = [
    "dice",
    "mutual_information",
    "ncc",
    "nssd",
    "nssd_series",
    "pixel_distance",
    "pose_error_mm_deg",
    "rms_force_error",
    "ssd",
]
