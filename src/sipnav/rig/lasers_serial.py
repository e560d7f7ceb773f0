"""The A-SEE laser board as a serial device: its line protocol and a reader for it.

The board ranges the four lasers of the A-SEE ring (:mod:`sipnav.end_effector`) and sends
one ASCII line per measurement cycle over a serial link (USB CDC or UART, default
115200 baud, 8N1)::

    $ASEE,<seq>,<d1>,<d2>,<d3>,<d4>,<status>*<XX>\\r\\n

``seq``
    line counter, decimal ``0``..``65535``, +1 per line, wrapping to 0 after 65535; the host
    counts gaps as dropped lines.
``d1``..``d4``
    distances [mm] of sensors S1..S4, always with exactly two decimals (``123.45``;
    ``0.00``..``99999.99``). Sub-millimetre resolution matters: the supervisor takes a
    reading repeated exactly ``laser_stuck_readings`` (25) times for a stuck sensor, so
    the board must not round to whole millimetres.
``status``
    four hex digits, one per sensor in the order S1 S2 S3 S4, each a set of flags
    (:class:`LaserStatus`): ``1`` out of range, ``2`` no echo (signal too weak), ``4``
    sensor fault, ``8`` reserved. ``0`` is a valid reading; any other digit makes that
    sensor's distance invalid (its field is then ignored, the board writes ``0.00``).
``XX``
    NMEA-style checksum: XOR of every byte strictly between ``$`` and ``*``, two
    upper-case hex digits.

Sensor order is the library's (:class:`sipnav.end_effector.ASeeLayout`, Eq. (1) of the
paper): S1 at probe ``-y``, S2 at ``+x``, S3 at ``+y``, S4 at ``-x``; field ``d<k>`` is
index ``k - 1`` of the ``(4,)`` array. Inside the library distances are metres; a
sensor flagged out of range (status ``1``) is ``inf``, as the simulator reports a beam that hits
nothing; any other flag is ``NaN``; both make the supervisor pause A-SEE.

The full document, with examples, is ``docs/rig/asee_protocol.md``. :func:`format_line`
and :func:`parse_line` are the protocol's single definition: a board simulator writes
with the first, :class:`SerialLasers` reads with the second.

:class:`SerialLasers` implements :class:`sipnav.nav.session.LaserSensors`: a background
thread reads the port, every complete good line becomes the latest reading stamped
with the host receive time (``clock()``, :func:`time.time` by default, as every stamp
in the rig). Nothing the link does raises out of the reader: corrupt lines, sequence
gaps and port failures become invalid readings and counters (:attr:`SerialLasers.stats`).
"""

from __future__ import annotations

import enum
import logging
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from ..servo.types import Stamped

__all__ = [
    "ChecksumError",
    "DEFAULT_BAUDRATE",
    "FramingError",
    "LaserLine",
    "LaserPortError",
    "LaserStatus",
    "LinkStats",
    "MAX_LINE_BYTES",
    "ProtocolError",
    "SerialLasers",
    "checksum",
    "format_line",
    "parse_line",
]

logger = logging.getLogger(__name__)

#: Talker field of every line.
TALKER = "ASEE"
#: Default serial speed [baud].
DEFAULT_BAUDRATE = 115200
#: The sequence counter counts modulo this.
SEQ_MODULO = 65536
#: Longest acceptable line, terminator included [bytes]; the longest legal one is 57.
MAX_LINE_BYTES = 96
#: Number of lasers and of distance fields.
N_SENSORS = 4
#: Largest distance a field can carry [hundredths of mm] (``99999.99``).
_MAX_CENTI_MM = 9_999_999
#: Serial read timeout of ports this module opens [s]: how often the reader checks for close().
_READ_POLL_S = 0.02

_SEQ_RE = re.compile(r"[0-9]{1,5}")
_DIST_RE = re.compile(r"([0-9]{1,5})\.([0-9]{2})")
_STATUS_RE = re.compile(r"[0-9A-F]{4}")
_CHECKSUM_RE = re.compile(r"[0-9A-F]{2}")


class LaserStatus(enum.IntFlag):
    """Flags of one sensor in the ``status`` field (one hex digit per sensor)."""

    OK = 0
    OUT_OF_RANGE = 1  #: nothing within the sensor's range
    NO_ECHO = 2  #: return signal too weak to range
    FAULT = 4  #: sensor not answering or not initialised
    RESERVED = 8  #: not used; set means invalid too


class ProtocolError(ValueError):
    """A line that is not a valid A-SEE line; the message says why."""


class FramingError(ProtocolError):
    """Malformed line: not ASCII, wrong start, field count or field format, too long."""


class ChecksumError(ProtocolError):
    """Well-framed line whose checksum does not match its content."""


class LaserPortError(ConnectionError):
    """The serial port of the laser board cannot be opened."""


@dataclass(frozen=True)
class LaserLine:
    """One decoded line of the board.

    Attributes
    ----------
    seq: line counter ``0``..``65535``.
    distances_m: ``(4,)`` distances of S1..S4 as sent [m] (meaningless where ``status`` is not 0).
    status: ``(4,)`` :class:`LaserStatus` flags of S1..S4 (0: valid).
    """

    seq: int
    distances_m: tuple[float, float, float, float]
    status: tuple[int, int, int, int]

    @property
    def valid(self) -> np.ndarray:
        """``(4,)`` bool: True where the sensor's status is 0."""
        return np.array([s == 0 for s in self.status])

    def masked_m(self) -> np.ndarray:
        """``(4,)`` float distances [m]: ``inf`` on a sensor flagged only out of range (nothing hit, as the
        simulator's lasers report it), ``NaN`` on any other flag (no echo, fault)."""
        d = np.array(self.distances_m, dtype=float)
        status = np.array(self.status)
        d[~self.valid] = np.nan
        d[status == int(LaserStatus.OUT_OF_RANGE)] = np.inf
        return d


def checksum(payload: bytes) -> int:
    """XOR of the bytes of ``payload`` (the text strictly between ``$`` and ``*``), ``0``..``255``."""
    x = 0
    for b in payload:
        x ^= b
    return x


def _centi_mm(d_m: float) -> int:
    """Distance [m] -> integer hundredths of a millimetre (exact round trip with :func:`parse_line`)."""
    return int(round(d_m * 100_000.0))


def format_line(seq: int, distances_m: Sequence[float] | np.ndarray, status: Sequence[int] | None = None) -> bytes:
    """One protocol line, ``$ASEE,...*XX\\r\\n``, as the board sends it.

    Parameters
    ----------
    seq: line counter, ``0``..``65535`` (wrap it yourself: ``seq % 65536``).
    distances_m: ``(4,)`` distances of S1..S4 [m]; each is written in mm with two decimals.
    status: ``(4,)`` :class:`LaserStatus` flags per sensor (``0``..``15``). ``None``: from the
        distances, as the simulator reports them: ``NaN`` -> ``NO_ECHO``, ``+-inf`` ->
        ``OUT_OF_RANGE``, else 0. A flagged sensor whose distance cannot be written
        (non-finite, negative, over 99999.99 mm) is written ``0.00``.

    Raises
    ------
    ValueError: ``seq`` out of range, not 4 distances or flags, a flag out of ``0..15``, or an
        unflagged distance that is non-finite, negative or too large for the field.
    """
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= seq < SEQ_MODULO:
        raise ValueError(f"format_line: seq={seq!r} must be an int in 0..{SEQ_MODULO - 1}")
    try:
        d = np.asarray(distances_m, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"format_line: distances_m={distances_m!r} must be 4 numbers [m] ({exc})") from None
    if d.shape != (N_SENSORS,):
        raise ValueError(f"format_line: distances_m must have shape (4,), got shape {d.shape}")
    if status is None:
        flags = [0 if math.isfinite(v) else (LaserStatus.NO_ECHO if math.isnan(v) else LaserStatus.OUT_OF_RANGE) for v in d]
    else:
        flags = list(status)
        if len(flags) != N_SENSORS:
            raise ValueError(f"format_line: status={status!r} must have 4 flags, got {len(flags)}")
        for k, f in enumerate(flags):
            if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or not 0 <= f <= 15:
                raise ValueError(f"format_line: status[{k}]={f!r} must be an int in 0..15 (LaserStatus flags)")
    fields = []
    for k, (v, f) in enumerate(zip(d, flags)):
        centi = _centi_mm(v) if math.isfinite(v) else -1
        if not 0 <= centi <= _MAX_CENTI_MM:
            if f == 0:
                raise ValueError(
                    f"format_line: distances_m[{k}]={v!r} is not a distance the field can carry "
                    f"(0..{_MAX_CENTI_MM / 100_000:.5f} m) and sensor {k + 1} is not flagged invalid"
                )
            centi = 0
        fields.append(f"{centi // 100}.{centi % 100:02d}")
    payload = ",".join([TALKER, str(int(seq)), *fields, "".join(f"{int(f):X}" for f in flags)]).encode("ascii")
    return b"$" + payload + b"*" + f"{checksum(payload):02X}".encode("ascii") + b"\r\n"


def parse_line(line: bytes) -> LaserLine:
    """Decode one line of the board (with or without its ``\\r\\n`` / ``\\n``).

    Raises
    ------
    ChecksumError: the line is well framed but its checksum does not match.
    FramingError: anything else wrong (both subclass :class:`ProtocolError`, a ``ValueError``);
        the message says what.
    TypeError: ``line`` is not bytes.
    """
    if not isinstance(line, (bytes, bytearray, memoryview)):
        raise TypeError(f"parse_line: line must be bytes, got {type(line).__name__}")
    raw = bytes(line)
    if len(raw) > MAX_LINE_BYTES:
        raise FramingError(f"line of {len(raw)} bytes is longer than {MAX_LINE_BYTES}")
    body = raw[:-1] if raw.endswith(b"\n") else raw
    body = body[:-1] if body.endswith(b"\r") else body
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise FramingError(f"byte 0x{body[exc.start]:02X} at {exc.start} is not ASCII") from None
    if not text.startswith("$"):
        raise FramingError(f"line does not start with '$': {text[:20]!r}")
    star = text.find("*")
    if star < 0:
        raise FramingError("no '*' before the checksum (truncated line?)")
    payload, cs = text[1:star], text[star + 1:]
    if not _CHECKSUM_RE.fullmatch(cs):
        raise FramingError(f"checksum field {cs!r} is not two upper-case hex digits")
    expected = checksum(payload.encode("ascii"))
    if int(cs, 16) != expected:
        raise ChecksumError(f"checksum {cs} does not match the line's {expected:02X}")
    fields = payload.split(",")
    if len(fields) != 3 + N_SENSORS:
        raise FramingError(f"expected {3 + N_SENSORS} fields, got {len(fields)}")
    if fields[0] != TALKER:
        raise FramingError(f"talker {fields[0]!r} is not {TALKER!r}")
    if not _SEQ_RE.fullmatch(fields[1]) or int(fields[1]) >= SEQ_MODULO:
        raise FramingError(f"seq {fields[1]!r} is not an integer in 0..{SEQ_MODULO - 1}")
    distances = []
    for k, f in enumerate(fields[2:2 + N_SENSORS]):
        m = _DIST_RE.fullmatch(f)
        if m is None:
            raise FramingError(f"d{k + 1} {f!r} is not a distance in mm with two decimals")
        distances.append((int(m.group(1)) * 100 + int(m.group(2))) / 100_000.0)
    st = fields[2 + N_SENSORS]
    if not _STATUS_RE.fullmatch(st):
        raise FramingError(f"status {st!r} is not four upper-case hex digits")
    return LaserLine(int(fields[1]), tuple(distances), tuple(int(c, 16) for c in st))


@dataclass(frozen=True)
class LinkStats:
    """Counters of a :class:`SerialLasers` link since it was made.

    Attributes
    ----------
    lines_ok: good lines accepted.
    checksum_errors: well-framed lines with a wrong checksum.
    framing_errors: malformed lines and garbage (not ASCII, wrong fields, truncated, overlong).
    dropped: lines missing from the sequence (lost on the wire or rejected above), from seq gaps.
    seq_resets: lines whose seq went backwards or repeated (a board restart): not counted as dropped.
    port_errors: failures of the port itself (read raised, device gone).
    connected: True while the reader holds an open port.
    """

    lines_ok: int = 0
    checksum_errors: int = 0
    framing_errors: int = 0
    dropped: int = 0
    seq_resets: int = 0
    port_errors: int = 0
    connected: bool = False


class PortLike(Protocol):
    """What :class:`SerialLasers` needs of a port (a :class:`serial.Serial` has it).

    ``read(size)`` returns up to ``size`` bytes, or ``b""`` after its own timeout; it should
    not block for long (a ``timeout`` of some 10 ms) so that ``close()`` is prompt.
    ``in_waiting`` (optional) is the number of bytes ready.
    """

    def read(self, size: int = 1) -> bytes: ...

    def close(self) -> None: ...


def _nan4() -> np.ndarray:
    return np.full(N_SENSORS, np.nan)


class SerialLasers:
    """The four A-SEE lasers read from the board's serial line (a :class:`~sipnav.nav.session.LaserSensors`).

    Parameters
    ----------
    url: serial port or pyserial URL (``/dev/ttyACM0``, ``COM3``, ``loop://``,
        ``socket://host:port``), opened with :func:`serial.serial_for_url`. Give ``url`` or
        ``port``, not both. A port opened from a URL is reopened, every ``reconnect_s``,
        after it fails (a USB board unplugged and plugged back).
    port: an already open port object (:class:`PortLike`), e.g. a scripted port in tests.
        It is read as it is (``baudrate`` is not applied) and closed by :meth:`close`;
        after it fails the reader stops.
    baudrate: serial speed [baud] for ``url``.
    timeout_s: a reading older than this [s] is stale (the supervisor's
        ``laser_timeout_s`` is 0.1 s).
    clock: host time [s], :func:`time.time` by default; stamps readings on receipt and
        judges their age. Called from the reader thread too.
    reconnect_s: period of reopen attempts after a URL port failed [s].

    Raises
    ------
    ValueError: a bad argument (named, with its value and what was expected), or a ``url``
        pyserial does not understand.
    LaserPortError: the port cannot be opened (a :class:`ConnectionError`, naming the port).
    RuntimeError: ``url`` given but pyserial is not installed.
    """

    def __init__(
        self,
        url: str | None = None,
        *,
        port: PortLike | None = None,
        baudrate: int = DEFAULT_BAUDRATE,
        timeout_s: float = 0.1,
        clock: Callable[[], float] = time.time,
        reconnect_s: float = 0.5,
    ) -> None:
        if (url is None) == (port is None):
            raise ValueError(
                f"SerialLasers: give exactly one of url= (a serial port or pyserial URL) and port= (an open port); "
                f"got url={url!r}, port={port!r}"
            )
        if url is not None and (not isinstance(url, str) or not url.strip()):
            raise ValueError(f"SerialLasers: url={url!r} must be a non-empty string (e.g. '/dev/ttyACM0' or 'loop://')")
        if port is not None and not (callable(getattr(port, "read", None)) and callable(getattr(port, "close", None))):
            raise ValueError(f"SerialLasers: port={port!r} must have read(size) and close() methods")
        if isinstance(baudrate, bool) or not isinstance(baudrate, (int, np.integer)) or baudrate <= 0:
            raise ValueError(f"SerialLasers: baudrate={baudrate!r} must be a positive int (e.g. {DEFAULT_BAUDRATE})")
        for name, value in (("timeout_s", timeout_s), ("reconnect_s", reconnect_s)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not (math.isfinite(value) and value > 0):
                raise ValueError(f"SerialLasers: {name}={value!r} must be a finite number of seconds > 0")
        if not callable(clock):
            raise ValueError(f"SerialLasers: clock={clock!r} must be a callable returning seconds (e.g. time.time)")
        self._url = url
        self._baudrate = int(baudrate)
        self._timeout_s = float(timeout_s)
        self._reconnect_s = float(reconnect_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._buf = b""
        self._skipping = False  # after an overlong line: drop bytes up to the next '\n' or '$'
        self._last_seq: int | None = None
        self._latest: Stamped | None = None
        self._newest_ok = False  # the newest thing the link delivered was a good line
        self._counts = dict(lines_ok=0, checksum_errors=0, framing_errors=0, dropped=0, seq_resets=0, port_errors=0)
        self._warned: set[str] = set()
        self._port: PortLike | None = self._open() if url is not None else port
        self._name = url if url is not None else type(port).__name__
        self._thread = threading.Thread(target=self._run, name=f"asee-reader[{self._name}]", daemon=True)
        self._thread.start()

    # --- public -----------------------------------------------------------------------
    def laser_distances(self, T_base_probe: np.ndarray | None = None, t: float | None = None) -> np.ndarray:
        """Latest distances ``(4,)`` [m] of S1..S4; ``NaN`` where invalid.

        The pose and ``t`` are ignored (the board measures the real body); the age of the
        reading is judged with ``clock()``. All NaN when no good line has arrived, the
        newest line was corrupt, the port failed, or the latest reading is older than
        ``timeout_s``; ``inf`` / NaN on each sensor its status flags (see :meth:`LaserLine.masked_m`).
        """
        with self._lock:
            latest, ok = self._latest, self._newest_ok
        if latest is None or not ok:
            return _nan4()
        age = self._clock() - latest.t
        if not -1e-9 <= age <= self._timeout_s:
            return _nan4()
        return np.array(latest.value, dtype=float)

    def read(self) -> Stamped | None:
        """The latest good reading: ``Stamped(t, (4,) [m])``, ``t`` its host receive time
        (``clock()``), ``inf`` / NaN on flagged sensors; ``None`` before the first. Not judged for
        age (use :func:`sipnav.servo.types.check_fresh`)."""
        with self._lock:
            return self._latest

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link's counters."""
        with self._lock:
            return LinkStats(**self._counts, connected=self._port is not None and not self._closed)

    @property
    def connected(self) -> bool:
        """True while the reader holds an open port."""
        return self.stats.connected

    @property
    def port(self) -> PortLike | None:
        """The port being read (e.g. to write commands to the board), ``None`` while disconnected."""
        return self._port

    @property
    def timeout_s(self) -> float:
        """Age [s] past which a reading is stale."""
        return self._timeout_s

    def close(self) -> None:
        """Stop the reader and close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._close_port(self._port)  # unblocks a read in progress
        self._thread.join(timeout=1.0)
        if self._thread.is_alive():
            logger.warning("A-SEE reader %s did not stop within 1 s (its port's read blocks)", self._name)
        self._close_port(self._port)
        self._port = None

    def __enter__(self) -> "SerialLasers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SerialLasers({self._name!r}, timeout_s={self._timeout_s}, {self.stats})"

    # --- port -------------------------------------------------------------------------
    def _open(self) -> PortLike:
        try:
            import serial
        except ImportError as exc:
            raise RuntimeError(f"SerialLasers: url={self._url!r} needs pyserial (pip install pyserial)") from exc
        try:
            return serial.serial_for_url(self._url, baudrate=self._baudrate, timeout=_READ_POLL_S)
        except ValueError as exc:
            raise ValueError(f"SerialLasers: url={self._url!r} is not a serial port or pyserial URL ({exc})") from exc
        except (serial.SerialException, OSError) as exc:
            raise LaserPortError(f"SerialLasers: cannot open the A-SEE laser board at {self._url!r}: {exc}") from exc

    @staticmethod
    def _close_port(port: PortLike | None) -> None:
        if port is None:
            return
        try:
            port.close()
        except Exception:  # noqa: BLE001 - a port that fails to close is gone anyway
            logger.debug("closing the A-SEE port raised", exc_info=True)

    def _port_failed(self, port: PortLike, exc: BaseException) -> None:
        with self._lock:
            self._counts["port_errors"] += 1
            self._newest_ok = False
            self._port = None
            self._buf, self._skipping, self._last_seq = b"", False, None  # a new link starts a new sequence
        what = f"reopening every {self._reconnect_s:g} s" if self._url is not None else "no URL to reopen: the reader stops"
        logger.warning("A-SEE laser port %s failed (%s: %s); readings invalid, %s", self._name, type(exc).__name__, exc, what)
        self._close_port(port)

    def _reopen(self) -> None:
        try:
            port = self._open()
        except Exception as exc:  # noqa: BLE001 - keep trying until close()
            logger.debug("A-SEE laser port %s: reopen failed: %s", self._name, exc)
            return
        if self._stop.is_set():
            self._close_port(port)
            return
        self._port = port
        logger.info("A-SEE laser port %s reopened", self._name)

    def _run(self) -> None:
        """Reader thread: never raises; every failure becomes a counter and invalid readings."""
        while not self._stop.is_set():
            port = self._port
            if port is None:
                if self._url is None or self._stop.wait(self._reconnect_s):
                    return
                self._reopen()
                continue
            try:
                waiting = getattr(port, "in_waiting", 0) or 0
                data = port.read(max(1, min(int(waiting), 4096)))
            except Exception as exc:  # noqa: BLE001 - SerialException, OSError, a vanished device...
                if self._stop.is_set():
                    return
                self._port_failed(port, exc)
                continue
            if not data:
                self._stop.wait(0.001)  # a port with timeout=0 must not spin
                continue
            try:
                self._feed(bytes(data), float(self._clock()))
            except Exception as exc:  # noqa: BLE001 - a bad clock or a port returning non-bytes
                with self._lock:
                    self._counts["framing_errors"] += 1
                    self._newest_ok = False
                logger.exception("A-SEE reader: could not take %r (%s); dropped", data[:32], exc)

    # --- decoding ---------------------------------------------------------------------
    def _feed(self, data: bytes, t: float) -> None:
        """Split the byte stream into lines (received at ``t``) and take each."""
        buf = self._buf + data
        while buf:
            if self._skipping:
                cut = [i for i in (buf.find(b"\n"), buf.find(b"$")) if i >= 0]
                if not cut:
                    buf = b""
                    break
                i = min(cut)
                buf = buf[i + 1:] if buf[i:i + 1] == b"\n" else buf[i:]
                self._skipping = False
                continue
            j = buf.find(b"\n")
            if j < 0:
                if len(buf) > MAX_LINE_BYTES:
                    self._bad("framing_errors", f"{len(buf)} bytes without a line end (longer than {MAX_LINE_BYTES})")
                    buf, self._skipping = buf[1:], True
                    continue
                break
            line, buf = buf[:j + 1], buf[j + 1:]
            self._take(line, t)
        self._buf = buf

    def _take(self, line: bytes, t: float) -> None:
        if not line.strip():
            return  # blank line: nothing sent
        k = line.rfind(b"$")
        if k > 0:  # a line start inside: what came before it is the rest of a broken line
            self._bad("framing_errors", f"{k} bytes of garbage before '$'")
            line = line[k:]
        try:
            rec = parse_line(line)
        except ChecksumError as exc:
            self._bad("checksum_errors", str(exc))
        except ProtocolError as exc:
            self._bad("framing_errors", str(exc))
        else:
            self._good(rec, t)

    def _bad(self, counter: str, why: str) -> None:
        with self._lock:
            self._counts[counter] += 1
            self._newest_ok = False
        level = logging.WARNING if counter not in self._warned else logging.DEBUG
        self._warned.add(counter)
        logger.log(level, "A-SEE line rejected (%s): %s", counter, why)

    def _good(self, rec: LaserLine, t: float) -> None:
        value = rec.masked_m()
        value.setflags(write=False)
        with self._lock:
            if self._last_seq is not None:
                gap = (rec.seq - self._last_seq - 1) % SEQ_MODULO
                if gap < SEQ_MODULO // 2:
                    self._counts["dropped"] += gap
                else:
                    self._counts["seq_resets"] += 1
                    logger.info("A-SEE seq went from %d to %d: board restarted?", self._last_seq, rec.seq)
            self._last_seq = rec.seq
            self._counts["lines_ok"] += 1
            self._latest = Stamped(t, value)
            self._newest_ok = True
