"""Recorded sessions: MCAP with Foxglove schemas, crash safety, replay."""

import shutil

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.faults import EpisodeConfig, run_episode
from sipnav.nav import make_resources
from sipnav.record import TOPICS, McapRecorder, RecordingError, read_recording
from sipnav.sim.faults import Fault, FaultSchedule


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 1.5 s supervised LUS-Net navigation with a frame drop, recorded; plus a copy taken before close (a crash)."""
    d = tmp_path_factory.mktemp("rec")
    rec = McapRecorder(d / "run.mcap", {"subject": "human1"})
    row = run_episode(0, 0, make_resources(), EpisodeConfig(duration_s=1.5),
                      schedule=FaultSchedule((Fault("frame_drop", 0.4, 0.4),)), subject_name="human1", observers=[rec])
    shutil.copy(d / "run.mcap", d / "crashed.mcap")  # the process dies here: no footer, no final chunk
    rec.close()
    return d, row, rec


def test_every_topic_is_recorded_with_foxglove_schemas(recording):
    d, row, rec = recording
    r = read_recording(d / "run.mcap")
    assert r.complete and r.error == "" and r.metadata == {"subject": "human1"}
    assert set(r.messages) == set(TOPICS)
    assert len(r.messages["/robot/joint_states"]) == 150  # 100 Hz for 1.5 s
    t, js = r.messages["/robot/joint_states"][0]
    assert [j.name for j in js.joints] == [f"panda_joint{i}" for i in range(1, 8)]
    t, tf = r.messages["/tf"][-1]
    assert tf.parent_frame_id == "base" and tf.child_frame_id == "probe"
    assert abs(np.linalg.norm([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]) - 1) < 1e-9
    images = r.images()
    assert len(images) == 46 - 12 and images[0][1].shape == (256, 256)  # 12 frames dropped in 0.4 s
    logs = [m.message for _, m in r.messages["/supervisor/log"]]
    assert any("hold: image watchdog" in m for m in logs) and any(m.startswith("servo: images back") for m in logs)
    states = [m["state"] for _, m in r.messages["/supervisor/state"]]
    assert "hold" in states and states[-1] == row["state"]


def test_a_crash_loses_at_most_the_last_second(recording):
    d, row, rec = recording
    r = read_recording(d / "crashed.mcap")
    assert not r.complete and "truncated" in r.error or "footer" in r.error
    last = max(t for v in r.messages.values() for t, _ in v)
    assert last >= 1.5 - 0.001 - 1.0 and len(r.messages["/tf"]) >= 50


def test_truncated_and_corrupt_files_give_the_readable_part(recording, tmp_path):
    d, row, rec = recording
    data = (d / "run.mcap").read_bytes()
    (tmp_path / "half.mcap").write_bytes(data[: len(data) // 2])
    r = read_recording(tmp_path / "half.mcap")
    assert not r.complete and "truncated or corrupt" in r.error and 0 < len(r.messages["/tf"]) < 150
    bad = bytearray(data)
    bad[len(data) // 2 : len(data) // 2 + 4096] = bytes(4096)  # a 4 kB hole: inside a chunk, whatever the layout
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    r = read_recording(tmp_path / "bad.mcap")
    assert not r.complete and r.messages
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_recording(tmp_path / "junk.mcap")
    with pytest.raises(RecordingError, match="does not exist"):
        read_recording(tmp_path / "none.mcap")


def test_replay_command_reruns_perception(recording, tmp_path, capsys):
    d, row, rec = recording
    assert main(["replay", str(d / "run.mcap"), "--out", str(tmp_path / "rp")]) == 0
    out = capsys.readouterr().out
    assert "Dice vs recorded masks PL 1.000 RS 1.000" in out and "final state" in out
    assert (tmp_path / "rp" / "replay.png").is_file() and (tmp_path / "rp" / "replay.json").is_file()
    data = (d / "run.mcap").read_bytes()
    (tmp_path / "half.mcap").write_bytes(data[: len(data) // 2])
    assert main(["replay", str(tmp_path / "half.mcap"), "--out", str(tmp_path / "rp2")]) == 1
    captured = capsys.readouterr()
    assert "truncated or corrupt" in captured.err and "reporting the readable part" in captured.err
    assert (tmp_path / "rp2" / "replay.json").is_file()
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    assert main(["replay", str(tmp_path / "junk.mcap")]) == 2


def test_bad_recorder_arguments():
    with pytest.raises(ValueError, match="step_every=0"):
        McapRecorder("/tmp/x.mcap", step_every=0)


def test_the_reader_catches_only_format_errors(recording, monkeypatch):
    d, row, rec = recording
    import json as _json

    def broken(*args, **kwargs):
        raise TypeError("a bug in a decoder")

    monkeypatch.setattr(_json, "loads", broken)
    with pytest.raises(TypeError, match="a bug"):
        read_recording(d / "run.mcap")
