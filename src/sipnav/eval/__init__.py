"""Evaluation: the paper's metrics and the navigation experiments."""

from .metrics import (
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
    "mutual_information",
    "ncc",
    "nssd",
    "nssd_series",
    "pixel_distance",
    "pose_error_mm_deg",
    "rms_force_error",
    "ssd",
]
