"""ROS 2 messages in CDR: every encoder round-trips, stamps to the nanosecond, bad input named, rosbags agrees."""

import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from sipnav import ros2
from sipnav.ros2 import messages as m

RNG_SEED = 20240611
N = 60  # random draws per property


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


def random_t(rng) -> float:
    """A time [s]: sim-sized, epoch-sized or negative, with a random fraction."""
    scale = rng.choice([1.0, 1e3, 1.7e9, -10.0])
    return float(scale * rng.random())


def stamp(data: bytes, kind: str) -> tuple[int, int]:
    msg = m.deserialize(data, m.TYPES[kind])
    s = msg.stamp if kind == "log" else (msg.transforms[0].header.stamp if kind == "transform" else msg.header.stamp)
    return s.sec, s.nanosec


# --- time stamps ------------------------------------------------------------------------------
def test_stamps_round_trip_to_the_nanosecond(rng):
    for _ in range(500):
        t = random_t(rng)
        data = ros2.encode_twist(t, np.zeros(6), "probe")
        sec, nanosec = stamp(data, "twist")
        assert 0 <= nanosec < 1_000_000_000
        assert sec * 1_000_000_000 + nanosec == ros2.stamp_ns(t)
        assert abs((sec + nanosec * 1e-9) - t) <= 0.5e-9 + math.ulp(t)  # the nearest nanosecond
        t_back = ros2.decode_twist(data)[0]
        assert ros2.stamp_ns(t_back) == ros2.stamp_ns(t)  # decode then encode: the same stamp
        assert ros2.encode_twist(t_back, np.zeros(6), "probe") == data


def test_integer_nanoseconds_are_kept_exactly(rng):
    for _ in range(500):
        sec, nanosec = int(rng.integers(-2**31, 2**31)), int(rng.integers(0, 10**9))
        t = sec + nanosec * 1e-9
        if abs(sec) < 2**22:  # a float holds the nanosecond exactly below ~4e6 s
            assert stamp(ros2.encode_lasers(t, np.zeros(4)), "lasers") == (sec, nanosec)
    assert stamp(ros2.encode_log(1.999999999, "info", "n", "x"), "log") == (1, 999999999)
    assert stamp(ros2.encode_log(1.9999999999, "info", "n", "x"), "log") == (2, 0)  # rounds up into the next second
    assert stamp(ros2.encode_log(-0.5, "info", "n", "x"), "log") == (-1, 500_000_000)


@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf, 2.0**31, -(2.0**31) - 1, "1.0", None, True])
def test_bad_stamps_are_refused(t):
    with pytest.raises(ValueError, match="t="):
        ros2.encode_twist(t, np.zeros(6), "probe")


# --- round trips --------------------------------------------------------------------------------
def test_image_round_trip(rng):
    for _ in range(N // 3):
        h, w = (int(v) for v in rng.integers(1, 300, 2))
        image = rng.integers(0, 256, (h, w), dtype=np.uint8)
        t = random_t(rng)
        data = ros2.encode_image(t, image)
        t2, image2 = ros2.decode_image(data)
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t) and image2.dtype == np.uint8 and np.array_equal(image2, image)
        msg = m.deserialize(data, "sensor_msgs/msg/Image")
        assert (msg.encoding, msg.step, msg.height, msg.width, msg.header.frame_id) == ("mono8", w, h, w, "probe")
    view = rng.integers(0, 256, (40, 60), dtype=np.uint8)[::2, ::3]  # not contiguous
    assert np.array_equal(ros2.decode_image(ros2.encode_image(0.0, view))[1], view)


def test_twist_and_wrench_round_trip_nan_included(rng):
    for _ in range(N):
        t = random_t(rng)
        v = rng.normal(size=6)
        v[rng.random(6) < 0.2] = np.nan
        t2, v2, frame = ros2.decode_twist(ros2.encode_twist(t, v, "probe"))
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t) and frame == "probe"
        np.testing.assert_array_equal(v2, v)  # NaN where NaN, bit-exact elsewhere
        f, tq = rng.normal(size=3) * 10, rng.normal(size=3)
        f[0] = np.nan
        t3, f2, tq2, frame = ros2.decode_wrench(ros2.encode_wrench(t, f, tq, "flange"))
        assert ros2.stamp_ns(t3) == ros2.stamp_ns(t) and frame == "flange"
        np.testing.assert_array_equal(f2, f)
        np.testing.assert_array_equal(tq2, tq)


def test_joint_state_round_trip(rng):
    for _ in range(N):
        n = int(rng.integers(0, 9))
        names = [f"panda_joint{i}" for i in range(1, n + 1)]
        q, dq = rng.normal(size=n), rng.normal(size=n)
        if n:
            dq[0] = np.nan
        effort = rng.normal(size=n) if rng.random() < 0.5 else None
        t = random_t(rng)
        data = ros2.encode_joint_state(t, names, q, dq, effort)
        t2, names2, q2, dq2 = ros2.decode_joint_state(data)
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t) and names2 == names
        np.testing.assert_array_equal(q2, q)
        np.testing.assert_array_equal(dq2, dq)
        eff = m.deserialize(data, "sensor_msgs/msg/JointState").effort
        np.testing.assert_array_equal(eff, np.zeros(0) if effort is None else effort)


def test_features_round_trip(rng):
    for _ in range(N):
        classes = [c for c in ("pl", "rs", "rs2", "b_line") if rng.random() < 0.6]
        feats = {c: (rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05) for c in classes}
        error = "" if feats else str(rng.choice(["", "no anatomy", "perception: bad frame"]))
        t = random_t(rng)
        t2, feats2, error2 = ros2.decode_features(ros2.encode_features(t, feats, error))
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t) and error2 == error and list(feats2) == classes
        for c in classes:
            np.testing.assert_array_equal(feats2[c][0], feats[c][0])
            np.testing.assert_array_equal(feats2[c][1], feats[c][1])
    for empty in (None, {}):
        t, feats, error = ros2.decode_features(ros2.encode_features(1.0, empty, "perception: no frame"))
        assert feats == {} and error == "perception: no frame"
        msg = m.deserialize(ros2.encode_features(1.0, empty), "sipnav_msgs/msg/AnatomyFeatures")
        assert msg.classes == [] and msg.points == [] and msg.targets == []


def test_lasers_round_trip(rng):
    for _ in range(N):
        d = rng.uniform(0.0, 0.2, 4)
        d[rng.random(4) < 0.25] = np.nan  # no reading
        t = random_t(rng)
        t2, d2 = ros2.decode_lasers(ros2.encode_lasers(t, d))
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t)
        np.testing.assert_array_equal(d2, d)


def test_transform_log_and_supervisor_round_trip(rng):
    from scipy.spatial.transform import Rotation

    for _ in range(N // 3):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        t = random_t(rng)
        t2, T2, parent, child = ros2.decode_transform(ros2.encode_transform(t, T, "base", "probe"))
        assert ros2.stamp_ns(t2) == ros2.stamp_ns(t) and (parent, child) == ("base", "probe")
        np.testing.assert_allclose(T2, T, atol=1e-12)
    for level in ("debug", "info", "warn", "error", "fatal"):
        assert ros2.decode_log(ros2.encode_log(2.5, level, "sipnav.safety", "hold: x"))[1:] == (level, "sipnav.safety", "hold: x")
    for state, level in (("servo", 0), ("hold", 1), ("abort", 2), ("done", 0)):
        data = ros2.encode_supervisor_state(3.25, state, "because")
        assert ros2.decode_supervisor_state(data) == (3.25, state, "because")
        assert m.deserialize(data, "diagnostic_msgs/msg/DiagnosticArray").status[0].level == level


# --- bad input ------------------------------------------------------------------------------------
BAD = [
    (ros2.encode_image, (0.0, np.zeros((4, 4), np.float32)), "image: expected an \\(H, W\\) uint8"),
    (ros2.encode_image, (0.0, np.zeros((4, 4, 3), np.uint8)), "image: .*shape \\(4, 4, 3\\)"),
    (ros2.encode_image, (0.0, [[1, 2]]), "image: .*list"),
    (ros2.encode_image, (0.0, np.zeros((2, 2), np.uint8), 7), "frame_id=7"),
    (ros2.encode_twist, (0.0, np.zeros(5), "probe"), "twist: expected shape \\(6,\\)"),
    (ros2.encode_twist, (0.0, ["a"] * 6, "probe"), "twist: expected \\(6,\\) numbers"),
    (ros2.encode_wrench, (0.0, np.zeros(2), np.zeros(3), "probe"), "force: expected shape \\(3,\\)"),
    (ros2.encode_wrench, (0.0, np.zeros(3), np.zeros(4), "probe"), "torque: expected shape \\(3,\\)"),
    (ros2.encode_joint_state, (0.0, ["a", "b"], np.zeros(3), np.zeros(2)), "q: expected shape \\(2,\\)"),
    (ros2.encode_joint_state, (0.0, ["a", "b"], np.zeros(2), np.zeros(1)), "dq: expected shape \\(2,\\)"),
    (ros2.encode_joint_state, (0.0, ["a"], np.zeros(1), np.zeros(1), np.zeros(2)), "effort: expected shape \\(1,\\)"),
    (ros2.encode_joint_state, (0.0, "ab", np.zeros(2), np.zeros(2)), "names='ab'"),
    (ros2.encode_features, (0.0, {"pl": (np.array([0, np.nan, 0]), np.zeros(3))}), "features\\['pl'\\] p=.*must be finite"),
    (ros2.encode_features, (0.0, {"rs": (np.zeros(3), np.array([np.inf, 0, 0]))}), "features\\['rs'\\] p_star=.*finite"),
    (ros2.encode_features, (0.0, {"pl": (np.zeros(2), np.zeros(3))}), "features\\['pl'\\] p: expected shape \\(3,\\)"),
    (ros2.encode_features, (0.0, {"pl": np.zeros(3)}), "features\\['pl'\\]: expected \\(p"),
    (ros2.encode_features, (0.0, {"": (np.zeros(3), np.zeros(3))}), "features: class name ''"),
    (ros2.encode_features, (0.0, [1, 2]), "features: expected"),
    (ros2.encode_features, (0.0, None, None), "error=None"),
    (ros2.encode_lasers, (0.0, np.zeros(3)), "distances_m: expected shape \\(4,\\)"),
    (ros2.encode_transform, (0.0, np.eye(3)), "T_parent_child: expected a finite \\(4, 4\\)"),
    (ros2.encode_log, (0.0, "warning", "n", "x"), "level='warning'"),
    (ros2.encode_supervisor_state, (0.0, "", "x"), "state=''"),
    (ros2.msgdef, ("sipnav_msgs/msg/Nope",), "typename='sipnav_msgs/msg/Nope'"),
    (ros2.type_hash, ("Image",), "typename='Image'"),
]


@pytest.mark.parametrize("fn, args, match", BAD, ids=[f"{b[0].__name__}-{i}" for i, b in enumerate(BAD)])
def test_bad_input_names_the_argument(fn, args, match):
    with pytest.raises(ValueError, match=match):
        fn(*args)


@pytest.mark.parametrize("decode", [ros2.decode_image, ros2.decode_twist, ros2.decode_wrench, ros2.decode_joint_state,
                                    ros2.decode_features, ros2.decode_lasers, ros2.decode_transform, ros2.decode_log,
                                    ros2.decode_supervisor_state])
def test_bad_data_is_refused(decode):
    for data in (b"", b"\x00\x01\x00\x00", b"\x07\x07\x00\x00" + bytes(64), b"\x00\x01\x00\x00" + b"\xff" * 64):
        with pytest.raises(ValueError, match="data"):
            decode(data)
    with pytest.raises(ValueError, match="data: expected CDR bytes"):
        decode("not bytes")


def test_decoders_check_what_the_schema_cannot():
    rgb = m.TYPESTORE.types["sensor_msgs/msg/Image"](
        header=m._header(0.0, "probe"), height=2, width=2, encoding="rgb8", is_bigendian=0, step=6, data=np.zeros(12, np.uint8))
    with pytest.raises(ValueError, match="data: expected a mono8 image.*'rgb8'"):
        ros2.decode_image(bytes(m.TYPESTORE.serialize_cdr(rgb, "sensor_msgs/msg/Image")))
    P = m.TYPESTORE.types["geometry_msgs/msg/Point"]
    odd = m.TYPESTORE.types["sipnav_msgs/msg/AnatomyFeatures"](
        header=m._header(0.0, "probe"), classes=["pl", "rs"], points=[P(x=0.0, y=0.0, z=0.0)], targets=[], error="")
    with pytest.raises(ValueError, match="data: 2 classes, 1 points and 0 targets"):
        ros2.decode_features(bytes(m.TYPESTORE.serialize_cdr(odd, "sipnav_msgs/msg/AnatomyFeatures")))


# --- what other tools see ---------------------------------------------------------------------
def samples():
    """One message of every kind, ``{kind: bytes}``."""
    return {
        "image": ros2.encode_image(1.0, np.arange(12, dtype=np.uint8).reshape(3, 4)),
        "twist": ros2.encode_twist(1.0, np.arange(6.0), "probe"),
        "wrench": ros2.encode_wrench(1.0, [0, 0, 3.5], [0, 0, 0], "probe"),
        "joint_state": ros2.encode_joint_state(1.0, ["j1", "j2"], [0.1, 0.2], [0.0, np.nan]),
        "features": ros2.encode_features(1.0, {"pl": (np.ones(3), np.zeros(3)), "rs": (np.zeros(3), np.ones(3))}),
        "lasers": ros2.encode_lasers(1.0, [0.01, 0.02, np.nan, 0.04]),
        "transform": ros2.encode_transform(1.0, np.eye(4)),
        "log": ros2.encode_log(1.0, "warn", "sipnav.safety", "hold: x"),
        "supervisor": ros2.encode_supervisor_state(1.0, "hold", "x"),
    }


def test_every_kind_has_an_encoder_and_a_sample():
    assert set(samples()) == set(ros2.TYPES)


def test_rosbags_decodes_every_message_from_the_definition_text_alone():
    """An independent typestore, built the way rosbags' AnyReader builds one from a bag's schemas."""
    store = get_typestore(Stores.EMPTY)
    types = {}
    for typename in ros2.TYPES.values():
        text, encoding = ros2.msgdef(typename)
        assert encoding == "ros2msg"
        types.update(get_types_from_msg(text, typename))
    store.register(types)
    for kind, data in samples().items():
        typename = ros2.TYPES[kind]
        msg = store.deserialize_cdr(data, typename)
        assert msg.__msgtype__ == typename
        assert store.hash_rihs01(typename) == ros2.type_hash(typename)  # the hash a reader checks against
        assert bytes(store.serialize_cdr(msg, typename)) == data  # and it writes the same bytes back


def test_msgdef_is_ros2msg_with_a_section_per_dependency():
    text, _ = ros2.msgdef("sipnav_msgs/msg/AnatomyFeatures")
    sep = "=" * 80 + "\n"
    sections = text.split(sep)
    assert sections[0] == ros2.SIPNAV_MSGS["sipnav_msgs/msg/AnatomyFeatures"]  # the commented .msg as written
    assert sorted(s.split("\n", 1)[0] for s in sections[1:]) == [
        "MSG: builtin_interfaces/Time", "MSG: geometry_msgs/Point", "MSG: std_msgs/Header"]
    text, _ = ros2.msgdef("sensor_msgs/msg/Image")
    assert text.startswith("std_msgs/Header header\nuint32 height\n") and f"{sep}MSG: std_msgs/Header\n" in text


def test_type_hashes_are_ros2s():
    # published by ROS 2 itself (rosidl golden hashes, `ros2 topic info -v`)
    assert ros2.type_hash("sensor_msgs/msg/Image") == "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    assert ros2.type_hash("std_msgs/msg/Header") == "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"
    assert ros2.type_hash("sensor_msgs/msg/JointState") == "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    for typename in ros2.TYPES.values():
        assert len(ros2.type_hash(typename)) == len("RIHS01_") + 64
    # comments are not part of the type: the hash of the bare definition is the same
    bare = get_typestore(Stores.ROS2_JAZZY)
    bare.register(get_types_from_msg(
        "std_msgs/Header header\nstring[] classes\ngeometry_msgs/Point[] points\ngeometry_msgs/Point[] targets\nstring error\n",
        "sipnav_msgs/msg/AnatomyFeatures"))
    assert bare.hash_rihs01("sipnav_msgs/msg/AnatomyFeatures") == ros2.type_hash("sipnav_msgs/msg/AnatomyFeatures")


def test_the_standard_types_are_the_same_in_humble():
    humble = get_typestore(Stores.ROS2_HUMBLE)
    for kind, typename in ros2.TYPES.items():
        if not typename.startswith("sipnav_msgs/"):
            assert humble.hash_rihs01(typename) == ros2.type_hash(typename), typename
            assert bytes(humble.serialize_cdr(humble.deserialize_cdr(samples()[kind], typename), typename)) == samples()[kind]


def test_make_typestore_gives_an_independent_store():
    a, b = ros2.make_typestore(), ros2.make_typestore()
    assert a is not b and a is not ros2.TYPESTORE
    assert set(ros2.SIPNAV_MSGS) <= set(a.fielddefs)
