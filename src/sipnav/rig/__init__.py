"""Hardware and deployment: what connects sipnav to a real rig.

* :mod:`~sipnav.rig.config`: the rig file (``sipnav run --rig rig.toml``), every part by name, checked first;
* :mod:`~sipnav.rig.igtl`, :mod:`~sipnav.rig.sources`: image sources (OpenIGTLink, clips, capture devices,
  the screen) with their geometry;
* :mod:`~sipnav.rig.franka`: the Franka arm on franky (optional extra ``sipnav[franka]``) and its wrench
  estimate as a force sensor;
* :mod:`~sipnav.rig.lasers_serial`: the A-SEE laser board on a serial port;
* :mod:`~sipnav.rig.transport`: Zenoh in ``rmw_zenoh``'s layout, ROS 2 messages in CDR;
* :mod:`~sipnav.rig.runtime`: the perception, control and simulated-scanner processes in wall time.
"""

from .config import RigConfig, RigError, load_rig, parse_rig
from .igtl import IGTLImageServer, IGTLImageSource
from .lasers_serial import SerialLasers
from .sources import CaptureSource, ClipSource, ScreenSource, geometry_from_fan, scanner_frame
from .transport import ZenohConfig, ZenohNode, topic_keyexpr

__all__ = [
    "CaptureSource",
    "ClipSource",
    "IGTLImageServer",
    "IGTLImageSource",
    "RigConfig",
    "RigError",
    "ScreenSource",
    "SerialLasers",
    "ZenohConfig",
    "ZenohNode",
    "geometry_from_fan",
    "load_rig",
    "parse_rig",
    "scanner_frame",
    "topic_keyexpr",
]
