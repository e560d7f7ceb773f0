"""The A-SEE laser board over serial: protocol, reader, failure handling (no hardware).

Device traffic is scripted through a fake port (chunks of bytes and exceptions, as a
serial port's ``read`` delivers them) or pyserial's ``loop://``. Time is an injected clock:
nothing here sleeps longer than a few milliseconds of polling.
"""

from __future__ import annotations

import math
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from sipnav.rig.lasers_serial import (
    MAX_LINE_BYTES,
    ChecksumError,
    FramingError,
    LaserPortError,
    LaserStatus,
    SerialLasers,
    checksum,
    format_line,
    parse_line,
)
from sipnav.servo.types import Stamped, check_fresh

DOC = Path(__file__).resolve().parents[1] / "docs" / "rig" / "asee_protocol.md"

#: distinct distances of S1..S4 [m], so that an order mix-up shows
D0 = np.array([0.0411, 0.0422, 0.0433, 0.0444])
D1 = np.array([0.0521, 0.0532, 0.0543, 0.0554])


# --- scaffolding ------------------------------------------------------------------------
class FakePort:
    """A scripted serial port: ``read`` returns the queued chunks in order, raises queued
    exceptions, and returns ``b""`` after a short wait when nothing is queued."""

    def __init__(self, *items):
        self._items = list(items)
        self._cv = threading.Condition()
        self.closed = False

    def push(self, *items) -> None:
        with self._cv:
            self._items.extend(items)
            self._cv.notify_all()

    def read(self, size: int = 1):
        with self._cv:
            if not self._items:
                self._cv.wait(0.005)
            if self.closed:
                raise serial.PortNotOpenError()
            if not self._items:
                return b""
            item = self._items.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()


class FakeClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def wait_for(pred, what: str, timeout_s: float = 2.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


def handled(lasers: SerialLasers) -> int:
    """Lines the reader has judged so far, good or bad."""
    s = lasers.stats
    return s.lines_ok + s.checksum_errors + s.framing_errors


def with_checksum(payload: str) -> bytes:
    """A line with a right checksum around any payload (to build well-checksummed bad lines)."""
    p = payload.encode("latin-1")
    return b"$" + p + b"*" + f"{checksum(p):02X}".encode() + b"\r\n"


@pytest.fixture(autouse=True)
def no_thread_dies(monkeypatch):
    """Any exception escaping a thread (the reader) fails the test."""
    died = []
    monkeypatch.setattr(threading, "excepthook", lambda args: died.append(args))
    yield
    assert not died, [f"{a.thread.name}: {a.exc_type.__name__}: {a.exc_value}" for a in died]


@pytest.fixture
def link():
    """``(lasers, port, clock)`` on a scripted port; closed afterwards."""
    port, clock = FakePort(), FakeClock()
    lasers = SerialLasers(port=port, clock=clock)
    yield lasers, port, clock
    lasers.close()


# --- protocol ---------------------------------------------------------------------------
def test_line_layout_is_as_documented():
    line = format_line(65535, [0.12345, 0.1, 0.0999, math.inf])
    assert line == b"$ASEE,65535,123.45,100.00,99.90,0.00,0001*1A\r\n"
    assert checksum(b"ASEE,65535,123.45,100.00,99.90,0.00,0001") == 0x1A


def test_examples_in_the_protocol_document_parse():
    examples = re.findall(r"^(\$ASEE,[0-9]\S*)", DOC.read_text(), flags=re.M)
    assert len(examples) >= 2
    for ex in examples:
        parse_line(ex.encode())


def test_round_trip_over_random_lines():
    rng = np.random.default_rng(0)
    for _ in range(500):
        seq = int(rng.integers(0, 65536))
        d = rng.uniform(0.0, 99.99999, size=4) if rng.random() < 0.2 else rng.uniform(0.0, 1.5, size=4)
        status = [int(s) if rng.random() < 0.3 else 0 for s in rng.integers(0, 16, size=4)]
        line = format_line(seq, d, status)
        rec = parse_line(line)
        assert rec.seq == seq and rec.status == tuple(status)
        ok = np.array(status) == 0
        # exact to the field's 0.01 mm on valid sensors
        np.testing.assert_allclose(np.array(rec.distances_m)[ok], np.round(d * 1e5)[ok] / 1e5, rtol=0, atol=1e-12)
        assert np.all(np.abs(np.array(rec.distances_m)[ok] - d[ok]) <= 0.5e-5 + 1e-12)
        np.testing.assert_array_equal(~np.isfinite(rec.masked_m()), ~ok)
        out_of_range = np.array(status) == int(LaserStatus.OUT_OF_RANGE)
        np.testing.assert_array_equal(np.isinf(rec.masked_m()), out_of_range)  # inf, as the simulator reports it
        assert format_line(rec.seq, rec.distances_m, rec.status) == line  # canonical lines survive exactly
        assert len(line) <= MAX_LINE_BYTES


def test_simulator_values_map_to_status_flags():
    rec = parse_line(format_line(3, [0.05, math.nan, math.inf, -math.inf]))
    assert rec.status == (0, LaserStatus.NO_ECHO, LaserStatus.OUT_OF_RANGE, LaserStatus.OUT_OF_RANGE)
    d = rec.masked_m()
    assert d[0] == 0.05 and np.isnan(d[1]) and np.all(np.isposinf(d[2:]))  # no echo: NaN; out of range: inf


def test_sub_millimetre_steps_survive():
    """0.01 mm apart must stay apart: the supervisor calls 25 identical readings a stuck sensor."""
    a = parse_line(format_line(0, [0.05000, 0.05, 0.05, 0.05])).distances_m[0]
    b = parse_line(format_line(1, [0.05001, 0.05, 0.05, 0.05])).distances_m[0]
    assert a != b and b - a == pytest.approx(1e-5, abs=1e-12)


def test_parse_accepts_lf_or_no_terminator():
    line = format_line(9, D0)
    assert parse_line(line) == parse_line(line[:-2]) == parse_line(line[:-2] + b"\n")


@pytest.mark.parametrize("delta", [1, -1])
def test_tester_checksum_off_by_one_is_rejected(delta):
    """Test the tester: a line that is right except its checksum, off by one, is rejected."""
    rng = np.random.default_rng(1)
    for _ in range(100):
        good = format_line(int(rng.integers(0, 65536)), rng.uniform(0.01, 1.0, 4))
        cs = int(good[-4:-2], 16)
        bad = good[:-4] + f"{(cs + delta) % 256:02X}".encode() + b"\r\n"
        parse_line(good)
        with pytest.raises(ChecksumError, match="does not match"):
            parse_line(bad)


def test_every_single_byte_change_is_rejected():
    rng = np.random.default_rng(2)
    good = format_line(1234, [0.0412, 0.0399, 0.1, 0.2], [0, 1, 0, 0])
    for i in range(len(good)):
        for b in rng.choice([x for x in range(256) if x != good[i]], size=8, replace=False):
            bad = good[:i] + bytes([int(b)]) + good[i + 1:]
            with pytest.raises(ValueError):
                parse_line(bad)


@pytest.mark.parametrize(
    "line, kind, why",
    [
        (b"hello\r\n", FramingError, "start with"),
        (b"$ASEE,1,50.00,50.0\r\n", FramingError, "'\\*'"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,0000"), FramingError, "fields"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,50.00,0000,1"), FramingError, "fields"),
        (with_checksum("ASEE,1,50.00,abc,50.00,50.00,0000"), FramingError, "d2"),
        (with_checksum("ASEE,1,50.00,50.00,nan,50.00,0000"), FramingError, "d3"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,1e3,0000"), FramingError, "d4"),
        (with_checksum("ASEE,1,+50.00,50.00,50.00,50.00,0000"), FramingError, "d1"),
        (with_checksum("ASEE,1,50.0,50.00,50.00,50.00,0000"), FramingError, "two decimals"),
        (with_checksum("ASEE,1,-5.00,50.00,50.00,50.00,0000"), FramingError, "d1"),
        (with_checksum("ASEE,70000,50.00,50.00,50.00,50.00,0000"), FramingError, "seq"),
        (with_checksum("ASEE,x,50.00,50.00,50.00,50.00,0000"), FramingError, "seq"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,50.00,000a"), FramingError, "status"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,50.00,00000"), FramingError, "status"),
        (with_checksum("GPGGA,1,50.00,50.00,50.00,50.00,0000"), FramingError, "talker"),
        (with_checksum("ASEE,1,50.00,50.00,50.00,50.00,0000")[:-4] + b"1a\r\n", FramingError, "upper-case"),
        (b"$ASEE,1,\xff\xfe,50.00,50.00,50.00,0000*00\r\n", FramingError, "not ASCII"),
        (format_line(1, D0)[:-2] + b" \r\n", FramingError, "checksum field"),
        (b"$ASEE," + b"1" * MAX_LINE_BYTES + b"\r\n", FramingError, "longer than"),
        (format_line(1, D0).replace(b",0000*", b",0001*"), ChecksumError, "does not match"),
    ],
)
def test_parse_rejects_with_reason(line, kind, why):
    with pytest.raises(kind, match=why):
        parse_line(line)


def test_parse_needs_bytes():
    with pytest.raises(TypeError, match="bytes"):
        parse_line(format_line(0, D0).decode())


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(seq=-1), "seq=-1"),
        (dict(seq=65536), "seq=65536"),
        (dict(seq=1.0), "seq=1.0"),
        (dict(seq=True), "seq=True"),
        (dict(distances_m=[0.1, 0.1, 0.1]), "shape"),
        (dict(distances_m=["a", 0.1, 0.1, 0.1]), "distances_m"),
        (dict(distances_m=[0.1, math.nan, 0.1, 0.1], status=[0, 0, 0, 0]), "distances_m\\[1\\]"),
        (dict(distances_m=[0.1, 0.1, -0.001, 0.1]), "distances_m\\[2\\]"),
        (dict(distances_m=[0.1, 0.1, 0.1, 100.0]), "distances_m\\[3\\]"),
        (dict(status=[0, 0, 0]), "status"),
        (dict(status=[0, 16, 0, 0]), "status\\[1\\]=16"),
    ],
)
def test_format_rejects_bad_input(kwargs, name):
    args = dict(seq=0, distances_m=D0, status=None) | kwargs
    with pytest.raises(ValueError, match=name):
        format_line(**args)


# --- the reader -------------------------------------------------------------------------
def test_before_any_line_all_nan(link):
    lasers, _, _ = link
    assert lasers.read() is None
    d = lasers.laser_distances(np.eye(4), 0.0)
    assert d.shape == (4,) and np.all(np.isnan(d))


def test_good_lines_give_metres_in_sensor_order(link):
    lasers, port, clock = link
    port.push(format_line(0, D0))
    wait_for(lambda: lasers.stats.lines_ok == 1, "first line")
    np.testing.assert_allclose(lasers.laser_distances(np.eye(4), 0.0), D0, rtol=0, atol=1e-12)
    r = lasers.read()
    assert isinstance(r, Stamped) and r.t == clock.t
    np.testing.assert_allclose(r.value, D0, rtol=0, atol=1e-12)
    assert check_fresh("lasers", r, clock.t + 0.05, 0.1) is None  # what the servo laws accept
    clock.t += 0.01
    port.push(format_line(1, D1))
    wait_for(lambda: lasers.stats.lines_ok == 2, "second line")
    np.testing.assert_allclose(lasers.laser_distances(np.eye(4), 0.0), D1, rtol=0, atol=1e-12)
    assert lasers.read().t == clock.t
    s = lasers.stats
    assert (s.checksum_errors, s.framing_errors, s.dropped, s.port_errors, s.connected) == (0, 0, 0, 0, True)


def test_returned_array_is_the_callers(link):
    lasers, port, _ = link
    port.push(format_line(0, D0))
    wait_for(lambda: lasers.stats.lines_ok == 1, "line")
    lasers.laser_distances(None, 0.0)[:] = 0.0
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D0, rtol=0, atol=1e-12)


def test_lines_split_anywhere_and_many_in_one_read(link):
    lasers, port, _ = link
    stream = b"".join(format_line(i, D0 + i * 1e-5) for i in range(3))
    port.push(*[stream[i:i + 1] for i in range(len(stream))])  # byte by byte
    wait_for(lambda: lasers.stats.lines_ok == 3, "3 lines byte by byte")
    port.push(b"".join(format_line(i, D1 + i * 1e-5) for i in range(3, 53)))  # 50 lines in one read
    wait_for(lambda: lasers.stats.lines_ok == 53, "50 lines in one chunk")
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1 + 52e-5, rtol=0, atol=1e-12)
    assert lasers.stats.dropped == 0 and lasers.stats.framing_errors == 0


GOOD1 = format_line(1, D0)
CORRUPTIONS = {
    "checksum": ([GOOD1[:-4] + b"00\r\n"], "checksum_errors"),
    "checksum_off_by_one": ([GOOD1[:-4] + f"{int(GOOD1[-4:-2], 16) + 1:02X}".encode() + b"\r\n"], "checksum_errors"),
    "flipped_bit": ([GOOD1.replace(b"41.10", b"41.30")], "checksum_errors"),
    "garbage": ([b"\x00\x13hello world\r\n"], "framing_errors"),
    "truncated": ([GOOD1[:20] + b"\r\n"], "framing_errors"),
    "overlong_no_newline": ([b"$ASEE," + b"7" * 300], "framing_errors"),
    "overlong_garbage_chunks": ([b"x" * 70, b"y" * 70, b"z" * 70], "framing_errors"),
    "non_numeric": ([with_checksum("ASEE,1,41.10,abc,43.30,44.40,0000")], "framing_errors"),
    "wrong_field_count": ([with_checksum("ASEE,1,41.10,42.20,43.30,0000")], "framing_errors"),
    "non_utf8": ([b"$ASEE,1,\xff\xfe\x80,42.20,43.30,44.40,0000*00\r\n"], "framing_errors"),
    "wrong_talker": ([with_checksum("GPGGA,1,41.10,42.20,43.30,44.40,0000")], "framing_errors"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_corruption_is_invalid_counted_and_recovers(link, name):
    chunks, counter = CORRUPTIONS[name]
    lasers, port, clock = link
    port.push(format_line(0, D0))
    wait_for(lambda: lasers.stats.lines_ok == 1, "first good line")
    port.push(*chunks)
    wait_for(lambda: getattr(lasers.stats, counter) >= 1, counter)
    assert np.all(np.isnan(lasers.laser_distances(None, 0.0))), "a corrupt newest line must not pass"
    assert lasers.read() is not None  # the last good reading is still there, with its stamp
    s = lasers.stats
    assert getattr(s, counter) == 1, s
    assert s.checksum_errors + s.framing_errors == 1, s
    clock.t += 0.01
    port.push(format_line(2, D1))
    wait_for(lambda: lasers.stats.lines_ok == 2, "recovery line")
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)
    s = lasers.stats
    assert s.dropped == 1 and s.port_errors == 0 and s.connected, s  # seq 1 never arrived good
    assert s.checksum_errors + s.framing_errors == 1, s


def test_garbage_before_a_line_start_does_not_lose_the_line(link):
    lasers, port, _ = link
    port.push(format_line(0, D0)[:25] + format_line(1, D1))  # broken line 0 runs into line 1
    wait_for(lambda: lasers.stats.lines_ok == 1, "line 1")
    assert lasers.stats.framing_errors == 1
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)


def test_blank_lines_are_ignored(link):
    lasers, port, _ = link
    port.push(format_line(0, D0) + b"\r\n\n" + format_line(1, D1))
    wait_for(lambda: lasers.stats.lines_ok == 2, "2 lines")
    assert handled(lasers) == 2
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "seqs, dropped, resets",
    [
        ([0, 1, 2, 5, 6], 2, 0),
        ([65534, 65535, 0, 1], 0, 0),
        ([65534, 1], 2, 0),
        ([100, 50], 0, 1),
        ([7, 7], 0, 1),
    ],
)
def test_sequence_gaps_count_dropped_lines(link, seqs, dropped, resets):
    lasers, port, _ = link
    port.push(b"".join(format_line(s, D0) for s in seqs))
    wait_for(lambda: lasers.stats.lines_ok == len(seqs), "all lines")
    assert (lasers.stats.dropped, lasers.stats.seq_resets) == (dropped, resets)
    assert np.all(np.isfinite(lasers.laser_distances(None, 0.0)))  # a gap does not spoil a good reading


@pytest.mark.parametrize("sensor", range(4))
@pytest.mark.parametrize("flag", [1, 2, 4, 8, 3])
def test_status_bits_make_that_sensor_nan_only(link, sensor, flag):
    lasers, port, _ = link
    status = [0, 0, 0, 0]
    status[sensor] = flag
    port.push(format_line(0, D0, status))
    wait_for(lambda: lasers.stats.lines_ok == 1, "line")
    d = lasers.laser_distances(None, 0.0)
    np.testing.assert_array_equal(~np.isfinite(d), np.arange(4) == sensor)
    assert np.isinf(d[sensor]) == (flag == LaserStatus.OUT_OF_RANGE)
    np.testing.assert_allclose(np.delete(d, sensor), np.delete(D0, sensor), rtol=0, atol=1e-12)


def test_stale_after_timeout(link):
    lasers, port, clock = link
    port.push(format_line(0, D0))
    wait_for(lambda: lasers.stats.lines_ok == 1, "line")
    clock.t += 0.099
    assert np.all(np.isfinite(lasers.laser_distances(None, 0.0)))
    clock.t += 0.002  # 101 ms old, timeout 100 ms
    assert np.all(np.isnan(lasers.laser_distances(None, 0.0)))
    assert check_fresh("lasers", lasers.read(), clock.t, lasers.timeout_s) is not None
    port.push(format_line(1, D1))  # a fresh line is good again
    wait_for(lambda: lasers.stats.lines_ok == 2, "fresh line")
    np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)
    clock.t -= 1.0  # a clock that jumps back: the reading is from the future, not trusted
    assert np.all(np.isnan(lasers.laser_distances(None, 0.0)))


def test_serial_exception_invalidates_and_stops_quietly(caplog):
    port, clock = FakePort(format_line(0, D0)), FakeClock()
    with SerialLasers(port=port, clock=clock) as lasers:
        wait_for(lambda: lasers.stats.lines_ok == 1, "line")
        port.push(serial.SerialException("device reports readiness to read but returned no data"))
        wait_for(lambda: lasers.stats.port_errors == 1, "port error")
        assert not lasers.connected and lasers.port is None
        assert np.all(np.isnan(lasers.laser_distances(None, 0.0)))  # at once, not only after the timeout
        assert port.closed
    assert "failed" in caplog.text


def test_port_returning_non_bytes_is_counted_not_fatal(link):
    lasers, port, _ = link
    port.push("not bytes", format_line(0, D0))
    wait_for(lambda: lasers.stats.lines_ok == 1, "line after junk")
    assert lasers.stats.framing_errors == 1


def test_port_that_disappears_is_reopened(monkeypatch):
    """A URL port that fails (USB unplugged) is reopened; opens that fail meanwhile are retried."""
    first = FakePort(format_line(0, D0), OSError(5, "Input/output error"))
    second = FakePort(format_line(100, D1))
    opens = [first, serial.SerialException("could not open port: busy"), second]
    calls = []

    def fake_serial_for_url(url, **kw):
        calls.append((url, kw))
        item = opens.pop(0) if opens else FakePort()
        if isinstance(item, BaseException):
            raise item
        return item

    monkeypatch.setattr(serial, "serial_for_url", fake_serial_for_url)
    with SerialLasers("/dev/ttyASEE", clock=FakeClock(), reconnect_s=0.005) as lasers:
        wait_for(lambda: lasers.stats.lines_ok == 2, "the line from the reopened port")
        np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)
        s = lasers.stats
        assert s.port_errors == 1 and s.connected and s.dropped == 0 and s.seq_resets == 0, s
    assert calls[0] == ("/dev/ttyASEE", {"baudrate": 115200, "timeout": calls[0][1]["timeout"]})
    assert len(calls) == 3 and first.closed and second.closed


def test_loop_url_round_trip():
    with SerialLasers("loop://", clock=FakeClock()) as lasers:
        lasers.port.write(format_line(0, D0) + format_line(1, [0.05, 0.05, math.inf, 0.05]))
        wait_for(lambda: lasers.stats.lines_ok == 2, "2 lines over loop://")
        d = lasers.laser_distances(np.eye(4), 0.0)
        np.testing.assert_array_equal(np.isposinf(d), [False, False, True, False])


def test_injected_loop_port():
    port = serial.serial_for_url("loop://", timeout=0.01)
    lasers = SerialLasers(port=port, clock=FakeClock())
    try:
        port.write(b"junk\r\n" + format_line(0, D1))
        wait_for(lambda: lasers.stats.lines_ok == 1, "line")
        np.testing.assert_allclose(lasers.laser_distances(None, 0.0), D1, rtol=0, atol=1e-12)
        assert lasers.stats.framing_errors == 1
    finally:
        lasers.close()
    assert not port.is_open


def test_close_is_idempotent_and_stops_the_reader():
    port = FakePort()
    lasers = SerialLasers(port=port)
    lasers.close()
    lasers.close()
    assert port.closed and not lasers.connected
    assert not any(t.name.startswith("asee-reader") and t.is_alive() for t in threading.enumerate())
    assert np.all(np.isnan(lasers.laser_distances(None, 0.0)))


def test_missing_port_is_one_clear_error():
    name = "/dev/ttyNO_SUCH_ASEE_BOARD"
    with pytest.raises(LaserPortError, match=re.escape(name)) as err:
        SerialLasers(name)
    assert isinstance(err.value, ConnectionError)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(), "got url=None, port=None"),
        (dict(url="loop://", port="P"), "exactly one of url"),
        (dict(url=""), "url=''"),
        (dict(url=5), "url=5"),
        (dict(url="nosuchscheme://x"), "url='nosuchscheme://x'"),
        (dict(port=object()), "port=<object"),
        (dict(baudrate=0), "baudrate=0"),
        (dict(baudrate=-9600), "baudrate=-9600"),
        (dict(baudrate=1.5), "baudrate=1.5"),
        (dict(baudrate=True), "baudrate=True"),
        (dict(baudrate="115200"), "baudrate='115200'"),
        (dict(timeout_s=0), "timeout_s=0"),
        (dict(timeout_s=-0.1), "timeout_s=-0.1"),
        (dict(timeout_s=math.nan), "timeout_s=nan"),
        (dict(timeout_s=math.inf), "timeout_s=inf"),
        (dict(timeout_s="0.1"), "timeout_s='0.1'"),
        (dict(clock="now"), "clock='now'"),
        (dict(reconnect_s=0.0), "reconnect_s=0.0"),
    ],
)
def test_bad_constructor_input_names_the_argument(kwargs, message):
    if "url" not in kwargs and "port" not in kwargs and kwargs:
        kwargs = dict(port=FakePort()) | kwargs
    if kwargs.get("port") == "P":
        kwargs["port"] = FakePort()
    with pytest.raises(ValueError, match=re.escape(message)):
        SerialLasers(**kwargs)
