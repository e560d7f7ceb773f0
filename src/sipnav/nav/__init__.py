"""Navigation: the closed loop, perception in it, and the one builder that puts a navigation together.

:class:`NavigationSpec` describes a navigation as data; :func:`build_navigation`
(the composition root) builds world, arm, perception, template, controller,
supervisor and :class:`ClosedLoop` from it.
"""

from .build import (
    Navigation,
    Resources,
    build_controller,
    build_navigation,
    build_world,
    make_perception,
    make_resources,
    make_template,
)
from .perception import LUSNetPerception, OraclePerception, PerceptionResult
from .session import ClosedLoop, FeatureSource, ForceSensor, ImageSource, LaserSensors, LoopTrace
from .spec import PERCEPTION_KINDS, ControlSpec, NavigationSpec, PerceptionSpec, StartPose, TargetPrior, TimingSpec, WorldSpec

__all__ = [
    "PERCEPTION_KINDS",
    "ClosedLoop",
    "ControlSpec",
    "FeatureSource",
    "ForceSensor",
    "ImageSource",
    "LUSNetPerception",
    "LaserSensors",
    "LoopTrace",
    "Navigation",
    "NavigationSpec",
    "OraclePerception",
    "PerceptionResult",
    "PerceptionSpec",
    "Resources",
    "StartPose",
    "TargetPrior",
    "TimingSpec",
    "WorldSpec",
    "build_controller",
    "build_navigation",
    "build_world",
    "make_perception",
    "make_resources",
    "make_template",
]
