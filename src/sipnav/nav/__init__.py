"""Navigation: the closed loop of world, robot, perception and servo."""

from .perception import LUSNetPerception, OraclePerception, PerceptionResult
from .session import ClosedLoop, FeatureSource, ForceSensor, ImageSource, LaserSensors, LoopTrace

__all__ = [
    "ClosedLoop",
    "FeatureSource",
    "ForceSensor",
    "ImageSource",
    "LUSNetPerception",
    "LaserSensors",
    "LoopTrace",
    "OraclePerception",
    "PerceptionResult",
]
