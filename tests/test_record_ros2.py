"""The ROS 2 profile of the recorder: a rosbag2 bag that rosbags and the mcap library read, the same run as the Foxglove file."""

import math
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from ruamel.yaml import YAML

from sipnav import ros2
from sipnav.eval.faults import EpisodeConfig, run_episode
from sipnav.nav import PerceptionSpec, make_resources
from sipnav.record import TOPICS, McapRecorder, read_recording, recording
from sipnav.record.ros2_mcap import FOXGLOVE_TO_ROS2, ROS2_TOPICS

DURATION_S = 1.0
FLUSH_S = 0.25  # the single-file recorder flushes every 0.25 s of simulated time: its crash copy holds >= 0.75 s


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 1 s supervised oracle navigation with a 0.2 s frame drop, recorded three ways at once; plus a crash copy."""
    d = tmp_path_factory.mktemp("rec2")
    fox = McapRecorder(d / "fox.mcap", {"subject": "human1"})
    bag = McapRecorder(d / "bag", {"subject": "human1"}, profile="ros2")
    one = McapRecorder(d / "one.mcap", {"subject": "human1"}, profile="ros2", flush_every_s=FLUSH_S)
    from sipnav.sim.faults import Fault, FaultSchedule

    row = run_episode(0, 0, make_resources(PerceptionSpec("oracle")), EpisodeConfig(duration_s=DURATION_S),
                      schedule=FaultSchedule((Fault("frame_drop", 0.4, 0.2),)), subject_name="human1",
                      observers=[fox, bag, one])
    shutil.copy(d / "one.mcap", d / "crashed.mcap")  # the process dies here: no footer, no final chunk
    for r in (fox, bag, one):
        r.close()
    return d, row, fox, bag, one


def counts(d):
    return {topic: len(v) for topic, v in read_recording(d).messages.items()}


def test_the_bag_layout(run):
    d, row, fox, bag, one = run
    assert bag.bag_dir == d / "bag" and bag.path == d / "bag" / "bag_0.mcap"
    assert sorted(p.name for p in (d / "bag").iterdir()) == ["bag_0.mcap", "metadata.yaml"]
    assert one.bag_dir is None and one.path == d / "one.mcap"
    assert not (d / "metadata.yaml").exists()


def test_message_counts_match_the_run_and_the_foxglove_file(run):
    d, row, fox, bag, one = run
    n_fox = counts(d / "fox.mcap")
    assert set(n_fox) == set(TOPICS) and set(FOXGLOVE_TO_ROS2) == set(TOPICS)
    expected = {FOXGLOVE_TO_ROS2[topic]: n for topic, n in n_fox.items()}
    assert counts(d / "bag") == expected and counts(d / "one.mcap") == expected
    assert set(expected) == set(ROS2_TOPICS)
    steps = round(DURATION_S * 1000)
    assert expected["/tf"] == expected["/joint_states"] == expected["/probe/wrench"] == steps // 10  # 100 Hz
    assert expected["/us/image"] == math.ceil(steps / 33) - 6  # 30.3 Hz, 6 frames dropped in 0.2 s
    assert expected["/supervisor/log"] >= 3  # contact, hold (image watchdog), images back
    assert bag.messages == fox.messages == sum(expected.values())


def test_rosbags_reads_the_bag_folder_and_the_single_file(run):
    d, row, fox, bag, one = run
    n_fox = counts(d / "fox.mcap")
    expected = {FOXGLOVE_TO_ROS2[topic]: n for topic, n in n_fox.items()}
    for path in (d / "bag", d / "one.mcap"):
        with AnyReader([path]) as reader:  # the folder's type hashes are checked against the definitions
            seen = {}
            for conn, t_ns, raw in reader.messages():
                msg = reader.deserialize(raw, conn.msgtype)
                assert msg.__msgtype__ == conn.msgtype == ros2.TYPES[ROS2_TOPICS[conn.topic]]
                seen[conn.topic] = seen.get(conn.topic, 0) + 1
            assert seen == expected
    with Reader(d / "bag") as reader:
        assert reader.message_count == sum(expected.values())
        assert {t: info.msgcount for t, info in reader.topics.items()} == expected
        for conn in reader.connections:
            assert conn.digest == ros2.type_hash(conn.msgtype)
            qos = conn.ext.offered_qos_profiles
            assert len(qos) == 1 and qos[0].reliability.name == "RELIABLE" and qos[0].durability.name == "VOLATILE"


def test_metadata_yaml_is_rosbag2_jazzy(run):
    d, row, fox, bag, one = run
    info = YAML(typ="safe").load((d / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["ros_distro"] == "jazzy"
    assert info["relative_file_paths"] == ["bag_0.mcap"] and info["files"][0]["path"] == "bag_0.mcap"
    assert info["custom_data"] == {"subject": "human1"}
    topics = {x["topic_metadata"]["name"]: x for x in info["topics_with_message_count"]}
    assert set(topics) == set(ROS2_TOPICS)
    for name, x in topics.items():
        meta = x["topic_metadata"]
        assert meta["type"] == ros2.TYPES[ROS2_TOPICS[name]] and meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == ros2.type_hash(meta["type"])
    assert info["message_count"] == sum(x["message_count"] for x in topics.values()) == info["files"][0]["message_count"]
    assert info["duration"]["nanoseconds"] == round((DURATION_S - 0.01) * 1e9)  # first to last log time


def test_the_mcap_file_follows_the_ros2_profile(run):
    d, row, fox, bag, one = run
    with (d / "bag" / "bag_0.mcap").open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert schema.name == ros2.TYPES[ROS2_TOPICS[ch.topic]]
            assert schema.data.decode() == ros2.msgdef(schema.name)[0]
            assert ch.metadata["topic_type_hash"] == ros2.type_hash(schema.name)
            assert "reliability: reliable" in ch.metadata["offered_qos_profiles"]
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    assert records["sipnav"] == {"subject": "human1"}
    embedded = YAML(typ="safe").load(records["rosbag2"]["serialized_metadata"])  # what `ros2 bag info FILE.mcap` reads
    in_yaml = YAML(typ="safe").load((d / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert embedded == in_yaml


def test_the_mcap_ros2_decoder_reads_it(run):
    decoder = pytest.importorskip("mcap_ros2.decoder")
    d, row, fox, bag, one = run
    seen = {}
    with (d / "one.mcap").open("rb") as fh:
        for schema, ch, msg, decoded in make_reader(fh, decoder_factories=[decoder.DecoderFactory()]).iter_decoded_messages():
            seen[ch.topic] = seen.get(ch.topic, 0) + 1
            if ch.topic == "/us/image":
                assert (decoded.encoding, decoded.step) == ("mono8", decoded.width)
    assert seen == counts(d / "one.mcap")


def test_the_ros2_messages_carry_the_foxglove_values(run):
    d, row, fox, bag, one = run
    a, b = read_recording(d / "fox.mcap"), read_recording(d / "bag")
    assert b.complete and b.error == "" and b.metadata == {"subject": "human1"}
    # frames: the pixels, stamped with the acquisition time (the Foxglove file's log time)
    for (t_fox, im_fox), (t_ros, msg) in zip(a.images(), b.messages["/us/image"]):
        assert np.array_equal(np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width), im_fox)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == round(t_fox * 1e9)
    assert [np.array_equal(x[1], y[1]) for x, y in zip(a.images("/us/mask_pl"), b.images("/us/mask_pl"))] == [True] * len(b.images("/us/mask_pl"))
    for (_, fx), (_, msg) in zip(a.messages["/perception/features"], b.messages["/perception/features"]):
        assert list(fx["features"]) == list(msg.classes) and fx["error"] == msg.error
        for c, p, s in zip(msg.classes, msg.points, msg.targets):
            assert fx["features"][c]["p"] == [p.x, p.y, p.z] and fx["features"][c]["p_star"] == [s.x, s.y, s.z]
    # the 100 Hz series
    for (_, js_fox), (_, js) in zip(a.messages["/robot/joint_states"], b.messages["/joint_states"]):
        assert [j.name for j in js_fox.joints] == list(js.name)
        assert [j.position for j in js_fox.joints] == list(js.position) and [j.velocity for j in js_fox.joints] == list(js.velocity)
    for (_, tw_fox), (_, tw) in zip(a.messages["/probe/twist"], b.messages["/probe/twist"]):
        lin = tw.twist.linear
        assert tw_fox["linear"] == [lin.x, lin.y, lin.z] and tw.header.frame_id == "probe"
    for (_, f_fox), (_, w) in zip(a.messages["/sensors/force"], b.messages["/probe/wrench"]):
        f = w.wrench.force
        assert (f.x, f.y) == (0.0, 0.0) and (f.z == f_fox["measured_n"] or (f_fox["measured_n"] is None and math.isnan(f.z)))
    for (_, l_fox), (_, las) in zip(a.messages["/sensors/lasers"], b.messages["/sensors/lasers"]):
        assert [None if math.isnan(v) else v for v in las.distances] == l_fox["distances_m"]
    for (_, tf_fox), (_, tf) in zip(a.messages["/tf"], b.messages["/tf"]):
        tr = tf.transforms[0]
        assert (tr.header.frame_id, tr.child_frame_id) == ("base", "probe")
        assert [tr.transform.translation.x, tr.transform.translation.y] == [tf_fox.translation.x, tf_fox.translation.y]
    # the supervisor
    states = [(m["state"], m["reason"]) for _, m in a.messages["/supervisor/state"]]
    assert [ros2.decode_supervisor_state(ros2.encode_supervisor_state(0.0, s, r))[1:] for s, r in states] == states
    diag = [(next(kv.value for kv in m.status[0].values if kv.key == "state"), m.status[0].message)
            for _, m in b.messages["/supervisor/state"]]
    assert diag == states and states[-1][0] == row["state"]
    assert [m.msg for _, m in b.messages["/supervisor/log"]] == [m.message for _, m in a.messages["/supervisor/log"]]
    assert any(m.level == 30 and "hold: image watchdog" in m.msg for _, m in b.messages["/supervisor/log"])


def test_a_crash_leaves_a_readable_part(run):
    d, row, fox, bag, one = run
    r = read_recording(d / "crashed.mcap")
    assert not r.complete and ("truncated" in r.error or "footer" in r.error)
    last = max(t for v in r.messages.values() for t, _ in v)
    assert last >= DURATION_S - 0.001 - FLUSH_S and len(r.messages["/tf"]) >= 75
    assert len(r.messages["/us/image"]) >= 20 and r.messages["/us/image"][-1][1].encoding == "mono8"


def test_bad_profile_and_path(tmp_path):
    with pytest.raises(ValueError, match="profile='rosbag'"):
        McapRecorder(tmp_path / "x.mcap", profile="rosbag")
    (tmp_path / "afile").write_text("")
    with pytest.raises(ValueError, match="path=.*afile.*is a file"):
        McapRecorder(tmp_path / "afile", profile="ros2")


def test_recording_context_takes_the_profile(tmp_path):
    with recording(tmp_path / "ctx", {"k": "v"}, profile="ros2") as recorders:
        (rec,) = recorders
        assert rec.profile == "ros2"
    assert (tmp_path / "ctx" / "metadata.yaml").is_file()
    with AnyReader([tmp_path / "ctx"]) as reader:  # an empty bag is still a bag
        assert reader.message_count == 0 and {c.topic for c in reader.connections} == set(ROS2_TOPICS)


def test_non_finite_features_are_recorded_as_an_error(tmp_path, caplog):
    from types import SimpleNamespace

    rec = McapRecorder(tmp_path / "f.mcap", profile="ros2")
    frame = SimpleNamespace(t=0.5, image=np.zeros((4, 6), np.uint8))
    with caplog.at_level("WARNING", logger="sipnav.record.ros2_mcap"):
        rec.on_frame(0.5, frame, None, {"pl": (np.array([np.nan, 0, 0]), np.zeros(3)), "rs": (np.zeros(3), np.ones(3))}, "")
    rec.close()
    assert "non-finite feature points" in caplog.text
    ((t, msg),) = read_recording(tmp_path / "f.mcap").messages["/perception/features"]
    assert t == 0.5 and msg.classes == [] and msg.error == "non-finite feature points: pl"
