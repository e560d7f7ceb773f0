"""Navigation: the closed loop of world, robot, perception and servo."""

from .session import ClosedLoop, FeatureSource, LoopTrace, oracle_centroids

__all__ = ["ClosedLoop", "FeatureSource", "LoopTrace", "oracle_centroids"]
