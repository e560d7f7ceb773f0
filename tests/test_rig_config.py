"""The rig file: every part by name, sim by default, and a clear error naming the key before anything moves."""

from __future__ import annotations

import socket
import tomllib
from pathlib import Path

import pytest

from sipnav.cli import main
from sipnav.rig.config import RigConfig, RigError, load_rig, parse_rig
from sipnav.rig.runtime import preflight

DOCS = Path(__file__).resolve().parents[1] / "docs" / "rig"


def test_an_empty_file_is_the_all_simulated_rig():
    rig = parse_rig({})
    assert rig == RigConfig() and rig.all_simulated and rig.transport.kind == "local"


def test_the_papers_rig_file_parses():
    rig = load_rig(DOCS / "paper_rig.toml")
    assert (rig.image.source, rig.robot.kind, rig.lasers.kind, rig.force.kind, rig.transport.kind) == \
        ("igtl", "franka", "serial", "franka", "zenoh")
    assert rig.robot.ip and rig.lasers.port


def test_the_simulated_two_process_rig_file_parses():
    rig = load_rig(DOCS / "sim_two_process.toml")
    assert rig.all_simulated and rig.transport.kind == "zenoh" and rig.transport.zenoh.router


@pytest.mark.parametrize("data, key", [
    ({"robot": {"kind": "franka"}}, "robot.ip"),
    ({"robot": {"kind": "ur5"}}, "robot.kind"),
    ({"robot": {"kind": "sim", "speed": 3}}, "robot.speed"),
    ({"lasers": {"kind": "serial"}, "transport": {"kind": "zenoh"}}, "lasers.port"),
    ({"image": {"source": "igtl", "port": 70000}, "transport": {"kind": "zenoh"}}, "image.port"),
    ({"image": {"source": "clip", "path": "/no/such/clip.mp4"}, "transport": {"kind": "zenoh"}}, "image.path"),
    ({"image": {"source": "igtl", "calibration": {"x_min_mm": 1.0}}, "transport": {"kind": "zenoh"}},
     "image.calibration"),
    ({"limits": {"hold_timeout_s": "long"}}, "limits.hold_timeout_s"),
    ({"limits": {"no_such_limit": 1.0}}, "limits.no_such_limit"),
    ({"limits": {"hold_timeout_s": -1.0}}, "hold_timeout_s"),
    ({"transport": {"kind": "zenoh", "domain_id": 999}}, "domain_id"),
    ({"transport": {"kind": "zenoh", "connect": "tcp/x:1"}}, "transport.connect"),
    ({"run": {"duration_s": 0}}, "duration_s"),
    ({"speed": {}}, "rig.speed"),
    ({"robot": "franka"}, "robot"),
    ({"image": {"source": "igtl"}}, "transport.kind='local'"),  # hardware needs the two-process transport
    ({"image": {"source": "sim"}, "robot": {"kind": "franka", "ip": "1.2.3.4"}, "lasers": {"kind": "serial", "port": "x"},
      "force": {"kind": "franka"}, "transport": {"kind": "zenoh"}}, "image.source='sim'"),
    ({"force": {"kind": "franka"}, "transport": {"kind": "zenoh"}}, "force.kind='franka'"),
    ({"perception": {"kind": "oracle"}, "image": {"source": "igtl"}, "robot": {"kind": "franka", "ip": "x"},
      "lasers": {"kind": "serial", "port": "x"}, "force": {"kind": "franka"}, "transport": {"kind": "zenoh"}},
     "perception.kind='oracle'"),
])
def test_a_bad_rig_names_the_key(data, key):
    with pytest.raises(RigError, match=key.replace(".", r"\.").replace("(", r"\(").replace("[", r"\[")):
        parse_rig(data)


def test_a_missing_or_broken_file_is_named(tmp_path):
    with pytest.raises(RigError, match="no such file"):
        load_rig(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nkind = 1")
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(bad)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_preflight_names_the_part_that_does_not_answer(tmp_path):
    port = _closed_port()
    rig = parse_rig({"image": {"source": "igtl", "port": port}, "robot": {"kind": "sim"},
                     "lasers": {"kind": "sim"}, "transport": {"kind": "zenoh"}})
    with pytest.raises(ConnectionError, match=f"image.host/image.port=127.0.0.1:{port}"):
        preflight(rig, timeout_s=0.5)
    assert preflight(parse_rig({"transport": {"kind": "zenoh"}})) == []  # nothing real to check


def test_run_with_a_franka_and_no_robot_fails_with_one_clear_line(tmp_path, capsys, monkeypatch):
    """The CLI refuses before anything starts: with franky missing it says how to install it; with franky
    there but no arm at the address, it names the address (a fake franky stands in for the real one)."""
    import sipnav.rig.franka as franka

    text = (DOCS / "paper_rig.toml").read_text()
    data = tomllib.loads(text)
    data["robot"]["ip"] = "127.0.0.1"
    rig = tmp_path / "rig.toml"
    lines = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            if isinstance(v, dict):
                continue
            lines.append(f"{k} = {v!r}".replace("'", '"').replace("True", "true").replace("False", "false"))
    rig.write_text("\n".join(lines) + "\n")
    monkeypatch.setattr(franka, "FCI_PORT", _closed_port())
    monkeypatch.setattr(franka, "import_franky", lambda: object())
    assert main(["run", "--rig", str(rig), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot.ip='127.0.0.1'" in err[0] and "cannot reach the Franka" in err[0], err
    assert not (tmp_path / "out").exists()  # nothing started

    def missing():
        raise franka.FrankyNotInstalled("FrankaRobot needs franky: install sipnav[franka]")

    monkeypatch.setattr(franka, "import_franky", missing)
    assert main(["run", "--rig", str(rig), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sipnav[franka]" in err[0]


def test_run_on_the_simulated_rig_is_the_demo(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text('[perception]\nkind = "oracle"\n[sim]\nsubject = "human1"\noffset_frac = 0.25\n[run]\nduration_s = 1.0\n')
    assert main(["run", "--rig", str(rig), "--out", str(tmp_path / "out"), "--no-record"]) == 0
    out = capsys.readouterr().out
    assert "subject human1" in out and "ORACLE" in out and "1.0 s navigation" in out
    assert (tmp_path / "out" / "metrics.json").is_file()
