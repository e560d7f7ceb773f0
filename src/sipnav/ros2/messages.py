"""sipnav's data as ROS 2 messages, serialized in CDR (what a ROS 2 node publishes and rosbag2 stores).

One typestore, :data:`TYPESTORE`: rosbags' ROS 2 **Jazzy** store with sipnav's own messages
registered from their ``.msg`` text (:data:`SIPNAV_MSGS`). Jazzy, not Humble, because

* it carries type hashes (``RIHS01_...``, REP 2016, since Iron): rosbag2 stores them per topic
  (metadata version 9, MCAP channel key ``topic_type_hash``) and rmw_zenoh puts them in its key
  expressions; Humble has no type hashes;
* it is the current LTS (supported to 2029; Humble to 2027).

For the standard messages used here (``std_msgs/Header``, ``sensor_msgs/Image``,
``sensor_msgs/JointState``, ``geometry_msgs/TwistStamped`` and ``WrenchStamped``,
``tf2_msgs/TFMessage``, ``rcl_interfaces/Log``, ``diagnostic_msgs/DiagnosticArray``) the
definitions, hence the CDR bytes and the hashes, are the same in Humble and Jazzy.

====================  =======================================  =================================================================
kind (:data:`TYPES`)  ROS 2 type                               encoder / decoder
====================  =======================================  =================================================================
``image``             ``sensor_msgs/msg/Image`` (mono8)        :func:`encode_image` / :func:`decode_image`
``twist``             ``geometry_msgs/msg/TwistStamped``       :func:`encode_twist` / :func:`decode_twist`
``wrench``            ``geometry_msgs/msg/WrenchStamped``      :func:`encode_wrench` / :func:`decode_wrench`
``joint_state``       ``sensor_msgs/msg/JointState``           :func:`encode_joint_state` / :func:`decode_joint_state`
``features``          ``sipnav_msgs/msg/AnatomyFeatures``      :func:`encode_features` / :func:`decode_features`
``lasers``            ``sipnav_msgs/msg/LaserDistances``       :func:`encode_lasers` / :func:`decode_lasers`
``transform``         ``tf2_msgs/msg/TFMessage``               :func:`encode_transform` / :func:`decode_transform`
``log``               ``rcl_interfaces/msg/Log``               :func:`encode_log` / :func:`decode_log`
``supervisor``        ``diagnostic_msgs/msg/DiagnosticArray``  :func:`encode_supervisor_state` / :func:`decode_supervisor_state`
====================  =======================================  =================================================================

The four A-SEE distances get their own message, ``sipnav_msgs/msg/LaserDistances`` (a header and
``float64[4]``): one stamp for the four readings taken together. ``sensor_msgs/Range`` holds one
sensor (four topics, four stamps for one sample) in float32 (no exact round trip);
``sensor_msgs/LaserScan`` assumes a planar fan of evenly spaced beams, which the four lasers around
the probe are not; ``std_msgs/Float64MultiArray`` has no stamp; ``sensor_msgs/LaserEcho`` is the
echoes of one beam, without a header.

Times: ``t`` [s] as a float goes to ``builtin_interfaces/Time`` (``sec``, ``nanosec``) rounded to
the nearest nanosecond, and back as ``sec + nanosec * 1e-9``; :func:`stamp_ns` gives the same
nanoseconds as an integer (the MCAP log time). NaN in a measurement (a laser without a reading, a
force dropout) goes through as NaN; feature points must be finite.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

__all__ = [
    "DISTRO",
    "SIPNAV_MSGS",
    "SUPERVISOR_DIAGNOSTIC",
    "TYPES",
    "TYPESTORE",
    "decode_features",
    "decode_image",
    "decode_joint_state",
    "decode_lasers",
    "decode_log",
    "decode_supervisor_state",
    "decode_transform",
    "decode_twist",
    "decode_wrench",
    "deserialize",
    "encode_features",
    "encode_image",
    "encode_joint_state",
    "encode_lasers",
    "encode_log",
    "encode_supervisor_state",
    "encode_transform",
    "encode_twist",
    "encode_wrench",
    "make_typestore",
    "msgdef",
    "stamp_ns",
    "type_hash",
]

#: the ROS 2 distribution whose message definitions :data:`TYPESTORE` holds
DISTRO = "jazzy"

#: sipnav's own message types, ``{type name: .msg text}``
SIPNAV_MSGS = {
    "sipnav_msgs/msg/AnatomyFeatures": """\
std_msgs/Header header          # stamp: the frame's acquisition time
string[] classes                # anatomy class per feature ("pl", "rs", ...)
geometry_msgs/Point[] points    # p: matched feature, probe frame [m]
geometry_msgs/Point[] targets   # p*: template feature, probe frame [m]
string error                    # why the frame gave no features ("" when it did)
""",
    "sipnav_msgs/msg/LaserDistances": """\
std_msgs/Header header          # stamp: when the four distances were read; frame_id: the probe frame
float64[4] distances            # A-SEE laser i along its beam [m]; NaN: no reading (out of range, dropout)
""",
}

#: topic kind -> ROS 2 type name
TYPES = {
    "image": "sensor_msgs/msg/Image",
    "twist": "geometry_msgs/msg/TwistStamped",
    "wrench": "geometry_msgs/msg/WrenchStamped",
    "joint_state": "sensor_msgs/msg/JointState",
    "features": "sipnav_msgs/msg/AnatomyFeatures",
    "lasers": "sipnav_msgs/msg/LaserDistances",
    "transform": "tf2_msgs/msg/TFMessage",
    "log": "rcl_interfaces/msg/Log",
    "supervisor": "diagnostic_msgs/msg/DiagnosticArray",
}

_INT32 = 2**31


def make_typestore():
    """A fresh rosbags typestore: ROS 2 Jazzy's messages and :data:`SIPNAV_MSGS`."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in SIPNAV_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


#: the typestore every encoder and decoder here uses (do not register into it: :func:`make_typestore` gives your own)
TYPESTORE = make_typestore()
_T = TYPESTORE.types


def msgdef(typename: str) -> tuple[str, str]:
    """``(text, encoding)``: the full definition of ``typename`` for an MCAP schema / rosbag2.

    ``text`` is the type's ``.msg`` followed, for every type it uses, by a section
    ``"=" * 80 + "\\nMSG: pkg/Type\\n"`` and that type's ``.msg``; ``encoding`` is ``"ros2msg"``.
    """
    _check_type(typename)
    text, _ = TYPESTORE.generate_msgdef(typename, ros_version=2)
    if typename in SIPNAV_MSGS:  # keep the commented .msg text of sipnav's own types
        sep = "=" * 80 + "\n"
        _, found, deps = text.partition(sep)
        text = SIPNAV_MSGS[typename] + (sep + deps if found else "")
    return text, "ros2msg"


def type_hash(typename: str) -> str:
    """The ROS 2 type hash of ``typename``, ``"RIHS01_<64 hex digits>"`` (REP 2016, as ``ros2 topic info -v`` shows it)."""
    _check_type(typename)
    return TYPESTORE.hash_rihs01(typename)


def deserialize(data: bytes | memoryview, typename: str) -> object:
    """CDR bytes -> rosbags message object of ``typename``."""
    _check_type(typename)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"data: expected CDR bytes, got {type(data).__name__}")
    try:
        return TYPESTORE.deserialize_cdr(data, typename)
    except SerdeError as exc:
        raise ValueError(f"data: not a CDR {typename} ({exc})") from exc


def _check_type(typename: str) -> None:
    if typename not in TYPESTORE.fielddefs:
        raise ValueError(f"typename={typename!r} is not a ROS 2 {DISTRO} or sipnav message type")


# --- time ----------------------------------------------------------------------------------
def _sec_nanosec(t: float) -> tuple[int, int]:
    if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
        raise ValueError(f"t={t!r}: expected a time in seconds (float)")
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"t={t!r}: the time stamp must be finite")
    sec = math.floor(t)
    nanosec = round((t - sec) * 1e9)  # t - floor(t) is exact: no rounding of large t * 1e9
    if nanosec == 1_000_000_000:
        sec, nanosec = sec + 1, 0
    if not -_INT32 <= sec < _INT32:
        raise ValueError(f"t={t!r}: outside builtin_interfaces/Time's int32 seconds")
    return sec, nanosec


def stamp_ns(t: float) -> int:
    """``t`` [s] -> integer nanoseconds, exactly the stamp :func:`encode_image` and the others write."""
    sec, nanosec = _sec_nanosec(t)
    return sec * 1_000_000_000 + nanosec


def _header(t: float, frame_id: str):
    if not isinstance(frame_id, str):
        raise ValueError(f"frame_id={frame_id!r}: expected a string")
    sec, nanosec = _sec_nanosec(t)
    return _T["std_msgs/msg/Header"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _vector(name: str, value, n: int, finite: bool = False) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected ({n},) numbers, got {value!r}") from exc
    if v.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {v.shape}")
    if finite and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}={v.tolist()}: must be finite")
    return v


def _vec3(msg_type: str, v: np.ndarray):
    return _T[msg_type](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _xyz(m) -> np.ndarray:
    return np.array([m.x, m.y, m.z], dtype=float)


def _serialize(msg, kind: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, TYPES[kind]))


def _deserialize(data, kind: str):
    return deserialize(data, TYPES[kind])  # rosbags' SerdeError (bad encapsulation, short buffer) -> ValueError


# --- sensor_msgs/msg/Image -----------------------------------------------------------------
def encode_image(t: float, image: np.ndarray, frame_id: str = "probe") -> bytes:
    """A B-mode frame ``image: (H, W) uint8`` acquired at ``t`` [s] -> ``sensor_msgs/msg/Image`` (mono8, step W)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
        desc = f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"image: expected an (H, W) uint8 array, got {desc}")
    h, w = image.shape
    msg = _T["sensor_msgs/msg/Image"](header=_header(t, frame_id), height=h, width=w, encoding="mono8", is_bigendian=0,
                                      step=w, data=np.ascontiguousarray(image).reshape(-1))
    return _serialize(msg, "image")


def decode_image(data: bytes) -> tuple[float, np.ndarray]:
    """``sensor_msgs/msg/Image`` (mono8) -> ``(t [s], image (H, W) uint8)``."""
    m = _deserialize(data, "image")
    if m.encoding != "mono8" or m.step != m.width or m.data.size != m.height * m.width:
        raise ValueError(f"data: expected a mono8 image with step = width, got encoding {m.encoding!r}, "
                         f"{m.width}x{m.height}, step {m.step}, {m.data.size} bytes")
    return _seconds(m.header.stamp), m.data.reshape(m.height, m.width).copy()


# --- geometry_msgs/msg/TwistStamped, WrenchStamped ----------------------------------------
def encode_twist(t: float, twist: np.ndarray, frame_id: str = "probe") -> bytes:
    """``twist: (6,) [vx vy vz wx wy wz]`` [m/s, rad/s] in frame ``frame_id`` at ``t`` [s] -> ``geometry_msgs/msg/TwistStamped``."""
    v = _vector("twist", twist, 6)
    tw = _T["geometry_msgs/msg/Twist"](linear=_vec3("geometry_msgs/msg/Vector3", v[:3]),
                                       angular=_vec3("geometry_msgs/msg/Vector3", v[3:]))
    return _serialize(_T["geometry_msgs/msg/TwistStamped"](header=_header(t, frame_id), twist=tw), "twist")


def decode_twist(data: bytes) -> tuple[float, np.ndarray, str]:
    """``geometry_msgs/msg/TwistStamped`` -> ``(t [s], twist (6,) [vx vy vz wx wy wz], frame_id)``."""
    m = _deserialize(data, "twist")
    return _seconds(m.header.stamp), np.concatenate([_xyz(m.twist.linear), _xyz(m.twist.angular)]), m.header.frame_id


def encode_wrench(t: float, force: np.ndarray, torque: np.ndarray, frame_id: str = "probe") -> bytes:
    """``force: (3,)`` [N] and ``torque: (3,)`` [N m] in frame ``frame_id`` at ``t`` [s] -> ``geometry_msgs/msg/WrenchStamped``."""
    f, tq = _vector("force", force, 3), _vector("torque", torque, 3)
    w = _T["geometry_msgs/msg/Wrench"](force=_vec3("geometry_msgs/msg/Vector3", f), torque=_vec3("geometry_msgs/msg/Vector3", tq))
    return _serialize(_T["geometry_msgs/msg/WrenchStamped"](header=_header(t, frame_id), wrench=w), "wrench")


def decode_wrench(data: bytes) -> tuple[float, np.ndarray, np.ndarray, str]:
    """``geometry_msgs/msg/WrenchStamped`` -> ``(t [s], force (3,) [N], torque (3,) [N m], frame_id)``."""
    m = _deserialize(data, "wrench")
    return _seconds(m.header.stamp), _xyz(m.wrench.force), _xyz(m.wrench.torque), m.header.frame_id


# --- sensor_msgs/msg/JointState ------------------------------------------------------------
def encode_joint_state(t: float, names: Sequence[str], q: np.ndarray, dq: np.ndarray, effort: np.ndarray | None = None) -> bytes:
    """Joints ``names`` at ``t`` [s] -> ``sensor_msgs/msg/JointState``.

    ``q: (n,)`` [rad], ``dq: (n,)`` [rad/s], ``effort: (n,)`` [N m] or ``None`` (an empty ``effort``).
    """
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"names={names!r}: expected a sequence of joint names (strings)")
    n = len(names)
    q, dq = _vector("q", q, n), _vector("dq", dq, n)
    eff = np.zeros(0) if effort is None else _vector("effort", effort, n)
    msg = _T["sensor_msgs/msg/JointState"](header=_header(t, ""), name=list(names), position=q, velocity=dq, effort=eff)
    return _serialize(msg, "joint_state")


def decode_joint_state(data: bytes) -> tuple[float, list[str], np.ndarray, np.ndarray]:
    """``sensor_msgs/msg/JointState`` -> ``(t [s], names, q (n,) [rad], dq (n,) [rad/s])``."""
    m = _deserialize(data, "joint_state")
    return _seconds(m.header.stamp), list(m.name), np.array(m.position, dtype=float), np.array(m.velocity, dtype=float)


# --- sipnav_msgs/msg/AnatomyFeatures --------------------------------------------------------
def encode_features(t: float, features: Mapping[str, tuple[np.ndarray, np.ndarray]] | None, error: str = "",
                    frame_id: str = "probe") -> bytes:
    """Matched features of the frame acquired at ``t`` [s] -> ``sipnav_msgs/msg/AnatomyFeatures``.

    ``features``: ``{class: (p (3,), p_star (3,))}`` [m] in the probe frame, finite (``None`` or ``{}``: none);
    ``error``: why the frame gave no features (``""`` when it did).
    """
    if not isinstance(error, str):
        raise ValueError(f"error={error!r}: expected a string")
    if features is not None and not isinstance(features, Mapping):
        raise ValueError(f"features: expected {{class: (p, p_star)}} or None, got {type(features).__name__}")
    classes, points, targets = [], [], []
    for name, value in (features or {}).items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"features: class name {name!r} must be a non-empty string")
        if not isinstance(value, (tuple, list)) or len(value) != 2:
            raise ValueError(f"features[{name!r}]: expected (p (3,), p_star (3,)), got {value!r}")
        classes.append(name)
        points.append(_vec3("geometry_msgs/msg/Point", _vector(f"features[{name!r}] p", value[0], 3, finite=True)))
        targets.append(_vec3("geometry_msgs/msg/Point", _vector(f"features[{name!r}] p_star", value[1], 3, finite=True)))
    msg = _T["sipnav_msgs/msg/AnatomyFeatures"](header=_header(t, frame_id), classes=classes, points=points,
                                                targets=targets, error=error)
    return _serialize(msg, "features")


def decode_features(data: bytes) -> tuple[float, dict[str, tuple[np.ndarray, np.ndarray]], str]:
    """``sipnav_msgs/msg/AnatomyFeatures`` -> ``(t [s], {class: (p (3,), p_star (3,))} [m], error)``."""
    m = _deserialize(data, "features")
    if not len(m.classes) == len(m.points) == len(m.targets):
        raise ValueError(f"data: {len(m.classes)} classes, {len(m.points)} points and {len(m.targets)} targets; "
                         "expected one of each per feature")
    feats = {c: (_xyz(p), _xyz(s)) for c, p, s in zip(m.classes, m.points, m.targets)}
    return _seconds(m.header.stamp), feats, m.error


# --- sipnav_msgs/msg/LaserDistances --------------------------------------------------------
def encode_lasers(t: float, distances_m: np.ndarray, frame_id: str = "probe") -> bytes:
    """The four A-SEE distances ``distances_m: (4,)`` [m] (NaN: no reading) read at ``t`` [s] -> ``sipnav_msgs/msg/LaserDistances``."""
    d = _vector("distances_m", distances_m, 4)
    return _serialize(_T["sipnav_msgs/msg/LaserDistances"](header=_header(t, frame_id), distances=d), "lasers")


def decode_lasers(data: bytes) -> tuple[float, np.ndarray]:
    """``sipnav_msgs/msg/LaserDistances`` -> ``(t [s], distances (4,) [m])``."""
    m = _deserialize(data, "lasers")
    return _seconds(m.header.stamp), np.array(m.distances, dtype=float)


# --- tf2_msgs/msg/TFMessage ----------------------------------------------------------------
def encode_transform(t: float, T_parent_child: np.ndarray, parent: str = "base", child: str = "probe") -> bytes:
    """The pose ``T_parent_child: (4, 4)`` of frame ``child`` in frame ``parent`` at ``t`` [s] -> ``tf2_msgs/msg/TFMessage``.

    One ``geometry_msgs/TransformStamped``: ``header.frame_id = parent``, ``child_frame_id = child``.
    """
    T = np.asarray(T_parent_child, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_parent_child: expected a finite (4, 4) homogeneous transform, got shape {T.shape}")
    if not isinstance(child, str):
        raise ValueError(f"child={child!r}: expected a string")
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    tf = _T["geometry_msgs/msg/Transform"](
        translation=_vec3("geometry_msgs/msg/Vector3", T[:3, 3]),
        rotation=_T["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz), w=float(qw)))
    ts = _T["geometry_msgs/msg/TransformStamped"](header=_header(t, parent), child_frame_id=child, transform=tf)
    return _serialize(_T["tf2_msgs/msg/TFMessage"](transforms=[ts]), "transform")


def decode_transform(data: bytes) -> tuple[float, np.ndarray, str, str]:
    """``tf2_msgs/msg/TFMessage`` with one transform -> ``(t [s], T_parent_child (4, 4), parent, child)``."""
    m = _deserialize(data, "transform")
    if len(m.transforms) != 1:
        raise ValueError(f"data: expected one transform, got {len(m.transforms)}")
    ts = m.transforms[0]
    r = ts.transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    T[:3, 3] = _xyz(ts.transform.translation)
    return _seconds(ts.header.stamp), T, ts.header.frame_id, ts.child_frame_id


# --- rcl_interfaces/msg/Log ----------------------------------------------------------------
_LOG_LEVELS = {"debug": 10, "info": 20, "warn": 30, "error": 40, "fatal": 50}


def encode_log(t: float, level: str, name: str, message: str) -> bytes:
    """A log line from logger ``name`` at ``t`` [s] -> ``rcl_interfaces/msg/Log`` (the ``/rosout`` type).

    ``level``: one of debug, info, warn, error, fatal.
    """
    if level not in _LOG_LEVELS:
        raise ValueError(f"level={level!r}: expected one of {list(_LOG_LEVELS)}")
    for key, value in (("name", name), ("message", message)):
        if not isinstance(value, str):
            raise ValueError(f"{key}={value!r}: expected a string")
    sec, nanosec = _sec_nanosec(t)
    msg = _T["rcl_interfaces/msg/Log"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                       level=_LOG_LEVELS[level], name=name, msg=message, file="", function="", line=0)
    return _serialize(msg, "log")


def decode_log(data: bytes) -> tuple[float, str, str, str]:
    """``rcl_interfaces/msg/Log`` -> ``(t [s], level, name, message)``."""
    m = _deserialize(data, "log")
    level = {v: k for k, v in _LOG_LEVELS.items()}.get(m.level, str(m.level))
    return _seconds(m.stamp), level, m.name, m.msg


# --- diagnostic_msgs/msg/DiagnosticArray ---------------------------------------------------
#: supervisor state -> diagnostic level (0 OK, 1 WARN, 2 ERROR)
_STATE_LEVEL = {"hold": 1, "abort": 2}
SUPERVISOR_DIAGNOSTIC = "sipnav/supervisor"


def encode_supervisor_state(t: float, state: str, reason: str) -> bytes:
    """The supervisor's ``state`` ("approach", "servo", "hold", ...) and ``reason`` at ``t`` [s] -> ``diagnostic_msgs/msg/DiagnosticArray``.

    One status named ``sipnav/supervisor``: level WARN in hold, ERROR in abort, else OK; message = reason;
    the state is also the value of the key ``state``.
    """
    for key, value in (("state", state), ("reason", reason)):
        if not isinstance(value, str):
            raise ValueError(f"{key}={value!r}: expected a string")
    if not state:
        raise ValueError("state='': expected the supervisor's state")
    status = _T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=_STATE_LEVEL.get(state, 0), name=SUPERVISOR_DIAGNOSTIC, message=reason, hardware_id="",
        values=[_T["diagnostic_msgs/msg/KeyValue"](key="state", value=state)])
    return _serialize(_T["diagnostic_msgs/msg/DiagnosticArray"](header=_header(t, ""), status=[status]), "supervisor")


def decode_supervisor_state(data: bytes) -> tuple[float, str, str]:
    """``diagnostic_msgs/msg/DiagnosticArray`` from :func:`encode_supervisor_state` -> ``(t [s], state, reason)``."""
    m = _deserialize(data, "supervisor")
    status = [s for s in m.status if s.name == SUPERVISOR_DIAGNOSTIC]
    if len(status) != 1:
        raise ValueError(f"data: expected one {SUPERVISOR_DIAGNOSTIC!r} status, got {len(status)}")
    values = {kv.key: kv.value for kv in status[0].values}
    if "state" not in values:
        raise ValueError(f"data: the {SUPERVISOR_DIAGNOSTIC!r} status has no 'state' value")
    return _seconds(m.header.stamp), values["state"], status[0].message
