"""Zenoh transport in rmw_zenoh's layout: key expressions on the strings, the attachment, CDR that rosbags reads."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from sipnav.rig.transport import (
    Attachment,
    ZenohConfig,
    ZenohNode,
    dds_type_name,
    decode_attachment,
    encode_attachment,
    liveliness_keyexpr,
    mangle,
    topic_keyexpr,
)
from sipnav.ros2 import messages as m

zenoh = pytest.importorskip("zenoh")

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def test_topic_key_expression_is_rmw_zenohs():
    # rmw_zenoh's documented example: the talker's /chatter of std_msgs/String on domain 0
    assert m.type_hash("std_msgs/msg/String") == STRING_HASH
    assert topic_keyexpr(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == \
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    # namespaces keep their slashes in the data key; domain first
    assert topic_keyexpr(7, "/robot1/joint_states", "sensor_msgs/msg/JointState", STRING_HASH).startswith(
        "7/robot1/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_")


def test_liveliness_tokens_follow_rmw_zenohs_layout():
    node = liveliness_keyexpr(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", "", "talker")
    assert node == "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/talker"
    pub = liveliness_keyexpr(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 11, "MP", "", "talker", "/chatter",
                             "std_msgs/msg/String", STRING_HASH)
    assert pub == ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/11/MP/%/%/talker/%chatter/"
                   "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,:,:,:,,")
    assert mangle("/robot1/ns") == "%robot1%ns" and mangle("") == "%"
    assert dds_type_name("sipnav_msgs/msg/AnatomyFeatures") == "sipnav_msgs::msg::dds_::AnatomyFeatures_"


@pytest.mark.parametrize("bad", [("topic", "joint_states"), ("topic", "/a//b"), ("domain_id", 300),
                                 ("type_hash", "RIHS02_x"), ("ros_type", "sensor_msgs/Image")])
def test_bad_names_are_refused_by_name(bad):
    key, value = bad
    args = {"domain_id": 0, "topic": "/x", "ros_type": "std_msgs/msg/String", "type_hash": STRING_HASH, key: value}
    with pytest.raises(ValueError, match=key.split("_")[0]):
        topic_keyexpr(**args)


def test_attachment_is_32_bytes_as_zenohs_serialiser_writes_it():
    from zenoh.ext import Int64, UInt8, z_serialize

    a = Attachment(5, 1_797_000_000_123_456_789, bytes(range(16)))
    ours = encode_attachment(a)
    theirs = z_serialize((Int64(5), Int64(1_797_000_000_123_456_789), tuple(UInt8(i) for i in range(16)))).to_bytes()
    assert ours == theirs and len(ours) == 32
    assert decode_attachment(ours) == a
    assert decode_attachment(ours[:-1]) is None and decode_attachment(None) is None


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="domain_id"):
        ZenohConfig(domain_id=-1)
    with pytest.raises(ValueError, match="router=True needs a listen"):
        ZenohConfig(router=True)
    with pytest.raises(ValueError, match="connect"):
        ZenohConfig(connect=["tcp/127.0.0.1:7447"])  # a list, not a tuple


def test_messages_cross_two_sessions_and_decode_with_rosbags_as_the_named_type():
    ep = free_endpoint()
    router = ZenohNode("sipnav_test_router", ZenohConfig(connect=(ep,), listen=(ep,), router=True))
    peer = ZenohNode("sipnav_test_peer", ZenohConfig(connect=(ep,)))
    got: dict[str, list] = {}
    raw = {}

    def keep(topic):
        def cb(payload, att):
            got.setdefault(topic, []).append(att)
            raw[topic] = payload
        return cb

    from sipnav.rig.runtime import TOPICS

    names = [f"panda_joint{i}" for i in range(1, 8)]
    payload = {  # one message of every type the rig sends, made by the encoders the rig uses
        "/joint_states": m.encode_joint_state(1.5, names, np.arange(7.0), np.zeros(7)),
        "/joint_commands": m.encode_joint_state(1.5, names, np.full(7, np.nan), np.ones(7)),
        "/probe/twist": m.encode_twist(2.0, np.arange(6.0) / 10),
        "/probe/wrench": m.encode_wrench(2.0, np.array([0.0, 0.0, 3.5]), np.zeros(3)),
        "/sensors/lasers": m.encode_lasers(2.0, np.array([0.05, 0.051, np.inf, np.nan])),
        "/perception/features": m.encode_features(3.25, {"pl": (np.array([0.001, 0, 0.02]), np.array([0, 0, 0.021]))}),
        "/us/image": m.encode_image(4.0, np.full((32, 48), 7, np.uint8)),
    }
    assert set(payload) == set(TOPICS), "a rig topic without a test message"
    topics = {t: (TOPICS[t], payload[t]) for t in TOPICS}
    try:
        for topic, (ros_type, _) in topics.items():
            router.subscribe(topic, ros_type, keep(topic))
        pubs = {t: peer.publisher(t, ty) for t, (ty, _) in topics.items()}
        time.sleep(1.0)
        for _ in range(3):
            for t, (_, payload) in topics.items():
                pubs[t].put(payload)
        deadline = time.time() + 5
        while time.time() < deadline and not all(len(got.get(t, [])) == 3 for t in topics):
            time.sleep(0.05)
    finally:
        peer.close()
        router.close()
    for topic, (ros_type, payload) in topics.items():
        assert len(got[topic]) == 3, topic
        assert [a.sequence_number for a in got[topic]] == [1, 2, 3]
        assert raw[topic] == payload
        msg = m.TYPESTORE.deserialize_cdr(raw[topic], ros_type)  # rosbags' own decoder
        assert type(msg).__msgtype__ == ros_type
    assert list(m.decode_joint_state(raw["/joint_states"])[2]) == list(range(7))


def test_the_graph_sees_the_nodes_publishers_and_subscriptions():
    ep = free_endpoint()
    router = ZenohNode("sipnav_test_router", ZenohConfig(connect=(ep,), listen=(ep,), router=True))
    peer = ZenohNode("sipnav_perception", ZenohConfig(connect=(ep,)))
    try:
        peer.publisher("/perception/features", "sipnav_msgs/msg/AnatomyFeatures")
        peer.subscribe("/joint_states", "sensor_msgs/msg/JointState", lambda p, a: None)
        time.sleep(0.5)
        keys = {str(r.ok.key_expr) for r in router.session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok}
    finally:
        peer.close()
        router.close()
    mine = [k for k in keys if f"/{peer.zid}/" in k]
    assert any(k.endswith("/NN/%/%/sipnav_perception") for k in mine), mine
    assert any("/MP/%/%/sipnav_perception/%perception%features/sipnav_msgs::msg::dds_::AnatomyFeatures_/RIHS01_" in k
               for k in mine), mine
    assert any("/MS/%/%/sipnav_perception/%joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_" in k
               for k in mine), mine


def test_the_shipped_ros2_package_defines_the_messages_sipnav_sends():
    """A ROS 2 graph decodes sipnav's own types from docs/rig/sipnav_msgs (colcon build it): the same text."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "docs" / "rig" / "sipnav_msgs"
    for name, text in m.SIPNAV_MSGS.items():
        assert (root / "msg" / f"{name.split('/')[-1]}.msg").read_text() == text, name
        assert f'"msg/{name.split("/")[-1]}.msg"' in (root / "CMakeLists.txt").read_text()
