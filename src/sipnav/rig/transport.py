"""Two processes over Zenoh, in the layout a ROS 2 graph running ``rmw_zenoh`` sees.

Each sipnav process opens one Zenoh session (:class:`ZenohNode`: one ROS 2 node
of one context) and publishes ROS 2 messages serialised in CDR
(:mod:`sipnav.ros2.messages`) on the key expressions ``rmw_zenoh_cpp`` uses:

* data: ``<domain_id>/<topic without the leading slash>/<DDS type name>/<type hash>``,
  e.g. ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_...``;
* every sample carries ``rmw_zenoh``'s attachment: sequence number (int64),
  source time stamp (int64 ns) and the publisher's 16-byte GID, serialised
  with Zenoh's own serialiser (32 bytes);
* graph discovery: a liveliness token per node (``NN``), publisher (``MP``) and
  subscription (``MS``):
  ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``
  with ``/`` in names written as ``%`` and the default QoS as ``::,:,:,:,,``.

So ``ros2 topic list`` / ``ros2 topic echo`` on a machine running
``rmw_zenoh`` (its router at ``tcp/localhost:7447``) see sipnav's topics.
Without a ROS install, one sipnav process can itself be the Zenoh router
(``ZenohConfig.router = True``), so the rig needs nothing but pip packages.

References: ros2/rmw_zenoh ``docs/design.md`` and ``liveliness_utils.cpp``
(key expressions), ``attachment_helpers.cpp`` (the attachment).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

__all__ = [
    "ATTACHMENT_BYTES",
    "DEFAULT_QOS",
    "Attachment",
    "ZenohConfig",
    "ZenohNode",
    "dds_type_name",
    "decode_attachment",
    "encode_attachment",
    "liveliness_keyexpr",
    "mangle",
    "topic_keyexpr",
]

log = logging.getLogger(__name__)

#: The QoS part of a liveliness token when every policy is the default (reliable, volatile, keep last 10).
DEFAULT_QOS = "::,:,:,:,,"
#: Size of ``rmw_zenoh``'s attachment: int64 sequence number, int64 time stamp [ns], 16-byte GID.
ATTACHMENT_BYTES = 32


def _check_name(owner: str, key: str, name: str) -> None:
    if not isinstance(name, str) or not name.startswith("/") or "//" in name or name.endswith("/") and name != "/" \
            or any(c.isspace() for c in name):
        raise ValueError(f"{owner}: {key}={name!r} must be an absolute ROS 2 name such as '/joint_states'")


def topic_keyexpr(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """Zenoh key expression of a ROS 2 topic, as ``rmw_zenoh_cpp`` builds it.

    ``topic``: fully qualified name (``/ns/name``); ``ros_type``: ``pkg/msg/Name``;
    ``type_hash``: ``RIHS01_<64 hex>``.
    """
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise ValueError(f"topic_keyexpr: domain_id={domain_id!r} must be an integer in [0, 232]")
    _check_name("topic_keyexpr", "topic", topic)
    if not (isinstance(type_hash, str) and type_hash.startswith("RIHS01_") and len(type_hash) == 71):
        raise ValueError(f"topic_keyexpr: type_hash={type_hash!r} must be 'RIHS01_' and 64 hex digits")
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type name ROS 2 puts on the wire)."""
    parts = ros_type.split("/") if isinstance(ros_type, str) else []
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise ValueError(f"dds_type_name: ros_type={ros_type!r} must look like 'pkg/msg/Name'")
    return f"{parts[0]}::msg::dds_::{parts[2]}_"


def mangle(name: str) -> str:
    """A ROS name as one key-expression chunk: ``/`` -> ``%`` (an empty name is ``%``)."""
    return name.replace("/", "%") if name else "%"


def liveliness_keyexpr(domain_id: int, zid: str, nid: int, eid: int, kind: str, namespace: str, node: str,
                       topic: str | None = None, ros_type: str | None = None, type_hash: str | None = None,
                       enclave: str = "/", qos: str = DEFAULT_QOS) -> str:
    """Liveliness token of a node (``NN``), publisher (``MP``) or subscription (``MS``) in ``rmw_zenoh``'s graph."""
    if kind not in ("NN", "MP", "MS"):
        raise ValueError(f"liveliness_keyexpr: kind={kind!r}, expected 'NN', 'MP' or 'MS'")
    parts = ["@ros2_lv", str(domain_id), zid, str(nid), str(eid), kind, mangle(enclave), mangle(namespace), mangle(node)]
    if kind != "NN":
        if topic is None or ros_type is None or type_hash is None:
            raise ValueError(f"liveliness_keyexpr: a {kind} token needs topic, ros_type and type_hash")
        parts += [mangle(topic), mangle(dds_type_name(ros_type)), type_hash, qos]
    return "/".join(parts)


@dataclass(frozen=True)
class Attachment:
    """``rmw_zenoh``'s per-sample metadata: ``sequence_number``, ``source_timestamp_ns``, ``gid`` (16 bytes)."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(a: Attachment) -> bytes:
    """32 bytes: the two int64 little-endian, then the GID (Zenoh's serialiser writes a fixed array unprefixed)."""
    if len(a.gid) != 16:
        raise ValueError(f"encode_attachment: gid has {len(a.gid)} bytes, expected 16")
    return int(a.sequence_number).to_bytes(8, "little", signed=True) + \
        int(a.source_timestamp_ns).to_bytes(8, "little", signed=True) + bytes(a.gid)


def decode_attachment(data: bytes | None) -> Attachment | None:
    """The attachment of a sample, or None if it has none or not the right size."""
    if data is None or len(data) != ATTACHMENT_BYTES:
        return None
    return Attachment(int.from_bytes(data[:8], "little", signed=True), int.from_bytes(data[8:16], "little", signed=True),
                      bytes(data[16:]))


@dataclass(frozen=True)
class ZenohConfig:
    """How a sipnav process joins the Zenoh network.

    Attributes
    ----------
    domain_id: ROS domain (``ROS_DOMAIN_ID``).
    connect: endpoints to connect to (``rmw_zenoh``'s router listens on ``tcp/localhost:7447``).
    listen: endpoints this session listens on (the router's, when ``router``).
    router: open this session as the Zenoh router (a stand-in for ``rmw_zenohd`` when no ROS runs).
    namespace: ROS namespace of the node (``""``: none).
    multicast: Zenoh multicast scouting (off, as in ``rmw_zenoh``'s default session config).
    """

    domain_id: int = 0
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    router: bool = False
    namespace: str = ""
    multicast: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.domain_id, bool) or not isinstance(self.domain_id, int) or not 0 <= self.domain_id <= 232:
            raise ValueError(f"ZenohConfig: domain_id={self.domain_id!r} must be an integer in [0, 232]")
        for key in ("connect", "listen"):
            eps = getattr(self, key)
            if not isinstance(eps, tuple) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"ZenohConfig: {key}={eps!r} must be a tuple of endpoints such as 'tcp/127.0.0.1:7447'")
        if self.router and not self.listen:
            raise ValueError("ZenohConfig: router=True needs a listen endpoint")
        if self.namespace:
            _check_name("ZenohConfig", "namespace", self.namespace)

    def to_json5(self) -> str:
        conf = {"mode": "router" if self.router else "peer",
                "connect": {"endpoints": [] if self.router else list(self.connect)},
                "listen": {"endpoints": list(self.listen)},
                "scouting": {"multicast": {"enabled": bool(self.multicast)}}}
        return json.dumps(conf)


@dataclass
class TopicStats:
    """What one subscription received: messages, and messages lost (gaps in the publisher's sequence numbers)."""

    messages: int = 0
    lost: int = 0
    last_seq: int | None = None


class ZenohNode:
    """One ROS 2 node on Zenoh: publishers and subscriptions of CDR payloads, visible in ``rmw_zenoh``'s graph.

    Parameters
    ----------
    name: ROS node name.
    config: :class:`ZenohConfig`.
    clock: time source [s] for the attachments' time stamps (``time.time``: every rig stamp).
    """

    _gids = itertools.count(1)

    def __init__(self, name: str, config: ZenohConfig | None = None, clock: Callable[[], float] = time.time) -> None:
        import zenoh

        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"ZenohNode: name={name!r} must be a non-empty ROS node name without '/'")
        self.name, self.config, self.clock = name, config or ZenohConfig(), clock
        try:
            self.session = zenoh.open(zenoh.Config.from_json5(self.config.to_json5()))
        except Exception as exc:  # zenoh raises its own ZError for a bad or busy endpoint
            raise ConnectionError(f"ZenohNode {name!r}: cannot open a Zenoh session ({exc})") from exc
        self.zid = str(self.session.zid())
        self._eids = itertools.count(1)
        self._tokens = [self.session.liveliness().declare_token(
            liveliness_keyexpr(self.config.domain_id, self.zid, 0, 0, "NN", self.config.namespace, name))]
        self._publishers: list = []
        self._subscribers: list = []
        self._lock = threading.Lock()
        self.closed = False

    def _topic(self, topic: str) -> str:
        _check_name("ZenohNode", "topic", topic)
        return (self.config.namespace + topic) if self.config.namespace else topic

    def _endpoint(self, topic: str, ros_type: str, kind: str) -> tuple[str, str]:
        """``(fully qualified topic, data key expression)`` of a new publisher (``MP``) or subscription (``MS``),
        announced to the graph with its liveliness token."""
        from ..ros2.messages import type_hash

        fq, h = self._topic(topic), type_hash(ros_type)
        self._tokens.append(self.session.liveliness().declare_token(liveliness_keyexpr(
            self.config.domain_id, self.zid, 0, next(self._eids), kind, self.config.namespace, self.name, fq,
            ros_type, h)))
        return fq, topic_keyexpr(self.config.domain_id, fq, ros_type, h)

    def publisher(self, topic: str, ros_type: str) -> "Publisher":
        """A publisher of ``ros_type`` messages (CDR bytes) on ``topic``."""
        fq, key = self._endpoint(topic, ros_type, "MP")
        pub = Publisher(self, self.session.declare_publisher(key), key, fq, ros_type)
        self._publishers.append(pub)
        return pub

    def subscribe(self, topic: str, ros_type: str, callback: Callable[[bytes, Attachment | None], None]) -> TopicStats:
        """Call ``callback(payload, attachment)`` for every message on ``topic`` (in Zenoh's thread).

        A callback that raises is logged and the subscription goes on. Returns the
        subscription's live statistics (messages, sequence gaps)."""
        fq, key = self._endpoint(topic, ros_type, "MS")
        stats = TopicStats()

        def handler(sample) -> None:
            att = decode_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
            with self._lock:
                stats.messages += 1
                if att is not None:
                    if stats.last_seq is not None and att.sequence_number > stats.last_seq + 1:
                        stats.lost += att.sequence_number - stats.last_seq - 1
                    if stats.last_seq is None or att.sequence_number > stats.last_seq:
                        stats.last_seq = att.sequence_number
            try:
                callback(sample.payload.to_bytes(), att)
            except Exception:  # a bad message must not kill the subscription
                log.exception("subscription %s: callback failed", fq)

        self._subscribers.append(self.session.declare_subscriber(key, handler))
        return stats

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for t in self._tokens:
            t.undeclare()
        self.session.close()

    def __enter__(self) -> "ZenohNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Publisher:
    """Publishes CDR payloads with ``rmw_zenoh``'s attachment (made by :meth:`ZenohNode.publisher`)."""

    def __init__(self, node: ZenohNode, pub, key: str, topic: str, ros_type: str) -> None:
        self.node, self._pub, self.key, self.topic, self.ros_type = node, pub, key, topic, ros_type
        self.gid = next(ZenohNode._gids).to_bytes(8, "little") + bytes.fromhex(node.zid.rjust(16, "0")[-16:])
        self.seq = 0

    def put(self, payload: bytes) -> None:
        """Send one message (the attachment's time stamp is the node's clock now)."""
        self.seq += 1
        now = self.node.clock()
        ts = int(now * 1e9) if math.isfinite(now) else 0
        self._pub.put(payload, attachment=encode_attachment(Attachment(self.seq, ts, self.gid)))


# --- loopback benchmark: round trip and loss between two processes ----------------------------------------------

BENCH_TOPICS = {"image": ("/sipnav_bench/image", "sensor_msgs/msg/Image"),
                "state": ("/sipnav_bench/joint_states", "sensor_msgs/msg/JointState")}


def _echo_main(config: ZenohConfig, seconds: float) -> None:
    """The far end of :func:`loopback_latency`: republish every bench message unchanged on ``<topic>_echo``."""
    node = ZenohNode("sipnav_bench_echo", config)
    pubs = {k: node.publisher(t + "_echo", ty) for k, (t, ty) in BENCH_TOPICS.items()}
    for k, (t, ty) in BENCH_TOPICS.items():
        node.subscribe(t, ty, lambda payload, att, k=k: pubs[k].put(payload))
    time.sleep(seconds)
    node.close()


def loopback_latency(seconds: float = 10.0, image_hz: float = 30.0, state_hz: float = 1000.0,
                     image_shape: tuple[int, int] = (256, 256), port: int | None = None) -> dict:
    """Round trip and loss of ROS 2 messages between two processes on this machine over Zenoh.

    This process is the router and publishes ``sensor_msgs/Image`` (``image_shape``, mono8) at ``image_hz``
    and ``sensor_msgs/JointState`` (7 joints) at ``state_hz``; a second process republishes each; round trip
    = receive time - the message's own stamp (one clock). Loss = sent - echoed, after a 0.5 s drain.
    """
    import multiprocessing as mp
    import socket

    import numpy as np

    from ..ros2 import messages as m

    if port is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    node = ZenohNode("sipnav_bench", ZenohConfig(connect=(ep,), listen=(ep,), router=True))
    rtts: dict[str, list[float]] = {"image": [], "state": []}

    def on_image(payload, att):
        rtts["image"].append(time.time() - m.decode_image(payload)[0])

    def on_state(payload, att):
        rtts["state"].append(time.time() - m.decode_joint_state(payload)[0])

    for k, cb in (("image", on_image), ("state", on_state)):
        t, ty = BENCH_TOPICS[k]
        node.subscribe(t + "_echo", ty, cb)
    pubs = {k: node.publisher(t, ty) for k, (t, ty) in BENCH_TOPICS.items()}
    child = mp.get_context("spawn").Process(target=_echo_main, args=(ZenohConfig(connect=(ep,)), seconds + 5.0))
    child.start()
    time.sleep(2.0)  # the echo's session and subscriptions come up
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, image_shape, dtype=np.uint8)
    names = tuple(f"panda_joint{i}" for i in range(1, 8))
    sent = {"image": 0, "state": 0}
    start = time.time()
    next_state, next_image = start, start
    while True:
        now = time.time()
        if now - start >= seconds:
            break
        if now >= next_image:
            pubs["image"].put(m.encode_image(time.time(), image))
            sent["image"] += 1
            next_image += 1.0 / image_hz
        if now >= next_state:
            q = rng.normal(size=7)
            pubs["state"].put(m.encode_joint_state(time.time(), names, q, q))
            sent["state"] += 1
            next_state += 1.0 / state_hz
        time.sleep(max(0.0, min(next_state, next_image) - time.time()))
    time.sleep(0.5)
    node.close()
    child.join(timeout=10)
    if child.is_alive():
        child.terminate()
    out: dict = {"seconds": seconds, "image_hz": image_hz, "state_hz": state_hz,
                 "image_bytes": int(np.prod(image_shape))}
    for k in ("image", "state"):
        r = np.array(rtts[k]) * 1e3
        out[f"{k}_sent"] = sent[k]
        out[f"{k}_lost"] = sent[k] - len(r)
        if len(r):
            out[f"{k}_rtt_ms_median"] = round(float(np.median(r)), 3)
            out[f"{k}_rtt_ms_p99"] = round(float(np.percentile(r, 99)), 3)
            out[f"{k}_rtt_ms_max"] = round(float(r.max()), 3)
    out["achieved_state_hz"] = round(sent["state"] / seconds, 1)
    return out
