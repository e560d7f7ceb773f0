"""The embedded simulator: virtual chests, convex-probe B-mode images, A-SEE lasers and contact force."""

from .bmode import BModeSettings, BModeSimulator
from .chest import Chest, SpeckleField, speckle_field
from .faults import FAULT_KINDS, BodyMotion, Fault, FaultSchedule, FaultyWorld, random_schedule
from .probe import ConvexProbe, ImageGeometry, ScanConverter
from .sensors import OUT_OF_RANGE, ForceModel, LaserModel
from .subject import Subject, SubjectError, default_subjects_path, get_subject, load_subjects
from .world import DEFAULT_T_BASE_CHEST, Frame, PoseError, UltrasoundWorld, WorldConfig

__all__ = [
    "FAULT_KINDS",
    "BModeSettings",
    "BodyMotion",
    "Fault",
    "FaultSchedule",
    "FaultyWorld",
    "random_schedule",
    "BModeSimulator",
    "Chest",
    "ConvexProbe",
    "DEFAULT_T_BASE_CHEST",
    "ForceModel",
    "Frame",
    "ImageGeometry",
    "LaserModel",
    "OUT_OF_RANGE",
    "PoseError",
    "ScanConverter",
    "SpeckleField",
    "Subject",
    "SubjectError",
    "UltrasoundWorld",
    "WorldConfig",
    "default_subjects_path",
    "get_subject",
    "load_subjects",
    "speckle_field",
]
