"""One rig description: which image source, robot, lasers, force sensor and transport, with limits and calibration.

A rig file is TOML (read only by the CLI, :func:`load_rig`); every part is
picked by name and ``"sim"`` is the default of each, so an empty file is the
all-simulated rig that ``sipnav demo`` runs. Every key is checked before
anything moves: an unknown key, a missing key that a kind needs, or a value
of the wrong kind is a :class:`RigError` that names the key (``robot.ip``)::

    [image]                 # sim | igtl | clip | capture | screen (region = [left, top, width, height])
    source = "igtl"
    host = "127.0.0.1"      # igtl: the server (PLUS streaming a Clarius)
    port = 18944
    device = "Image_Reference"
    depth_mm = 120.0        # geometry from the fan when the stream has no IJK-to-probe matrix

    [image.calibration]     # optional: pixel <-> probe-frame mm of the frames
    x_min_mm = -60.0
    x_max_mm = 60.0
    z_min_mm = -2.0
    z_max_mm = 118.0

    [robot]                 # sim | franka
    kind = "franka"
    ip = "172.16.0.2"
    relative_dynamics_factor = 1.0

    [lasers]                # sim | serial (the A-SEE board, docs/rig/asee_protocol.md)
    kind = "serial"
    port = "/dev/ttyACM0"

    [force]                 # sim | franka (the arm's external wrench estimate)
    kind = "franka"

    [transport]             # local (one process, simulated time: all-sim only) | zenoh (two processes, wall time)
    kind = "zenoh"
    domain_id = 0
    connect = ["tcp/127.0.0.1:7447"]
    router = false          # true: the controller's session is the Zenoh router (no rmw_zenohd running)

    [perception]            # the trained network in the loop (oracle: the simulator's truth; all-sim only)
    kind = "lusnet"
    threads = 1

    [limits]                # any field of sipnav.servo.SupervisorLimits
    hold_timeout_s = 3.0

    [sim]                   # the simulated body and arm (parts whose kind is "sim")
    subject = "human4"
    seed = 0
    offset_mm = 14.0        # start: the SIP shifted along probe x (default: offset_frac x d_rib)

    [run]
    duration_s = 30.0
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..servo import SupervisorLimits
from ..sim.probe import ImageGeometry
from .transport import ZenohConfig

__all__ = [
    "ForceConfig",
    "ImageConfig",
    "LasersConfig",
    "PerceptionConfig",
    "RigConfig",
    "RigError",
    "RobotConfig",
    "RunConfig",
    "SimConfig",
    "TransportConfig",
    "load_rig",
    "parse_rig",
]

IMAGE_SOURCES = ("sim", "igtl", "clip", "capture", "screen")
ROBOTS = ("sim", "franka")
LASERS = ("sim", "serial")
FORCES = ("sim", "franka")
TRANSPORTS = ("local", "zenoh")


class RigError(ValueError):
    """A rig file that cannot run: names the key, the value and what was expected."""


def _take(table: dict, section: str, key: str, kinds, default=None, required: bool = False):
    if key not in table:
        if required:
            raise RigError(f"{section}.{key}: required here and missing")
        return default
    value = table[key]
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):  # TOML true is no number
        raise RigError(f"{section}.{key}={value!r}: expected {'/'.join(k.__name__ for k in kinds)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise RigError(f"{section}.{key}={value!r}: expected a finite number")
    return value


def _only(table: dict, section: str, allowed: set[str]) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise RigError(f"{section}.{extra[0]}: unknown key (known: {', '.join(sorted(allowed))})")


def _kind(table: dict, section: str, key: str, choices: tuple[str, ...]) -> str:
    kind = _take(table, section, key, str, choices[0])
    if kind not in choices:
        raise RigError(f"{section}.{key}={kind!r}: expected one of {', '.join(choices)}")
    return kind


NUM = (int, float)


@dataclass(frozen=True)
class ImageConfig:
    source: str = "sim"
    host: str = "127.0.0.1"
    port: int = 18944
    device: str | int = "Image_Probe"
    path: str | None = None
    fps: float = 30.0
    depth_mm: float | None = None
    face_radius_mm: float | None = None
    latency_s: float = 0.0
    calibration: dict | None = None
    region: tuple[int, int, int, int] | None = None

    def geometry(self, shape: tuple[int, int] | None = None) -> ImageGeometry | None:
        """The calibration as an :class:`ImageGeometry` for frames of ``shape`` (None without a calibration)."""
        if self.calibration is None or shape is None:
            return None
        c = self.calibration
        return ImageGeometry(width=int(shape[1]), height=int(shape[0]), x_min_mm=c["x_min_mm"], x_max_mm=c["x_max_mm"],
                             z_min_mm=c["z_min_mm"], z_max_mm=c["z_max_mm"])


@dataclass(frozen=True)
class RobotConfig:
    kind: str = "sim"
    ip: str | None = None
    relative_dynamics_factor: float = 1.0


@dataclass(frozen=True)
class LasersConfig:
    kind: str = "sim"
    port: str | None = None
    baud: int = 115200
    timeout_s: float = 0.1


@dataclass(frozen=True)
class ForceConfig:
    kind: str = "sim"


@dataclass(frozen=True)
class TransportConfig:
    kind: str = "local"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)


@dataclass(frozen=True)
class PerceptionConfig:
    kind: str = "lusnet"
    threads: int = 1


@dataclass(frozen=True)
class SimConfig:
    subject: str = "human4"
    seed: int = 0
    offset_mm: float | None = None
    offset_frac: float | None = None


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = 5.0
    control_hz: float = 1000.0


@dataclass(frozen=True)
class RigConfig:
    """A whole rig (see the module docstring); made by :func:`parse_rig`, which checks every key."""

    image: ImageConfig = field(default_factory=ImageConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    lasers: LasersConfig = field(default_factory=LasersConfig)
    force: ForceConfig = field(default_factory=ForceConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)
    sim: SimConfig = field(default_factory=SimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    @property
    def all_simulated(self) -> bool:
        return (self.image.source, self.robot.kind, self.lasers.kind, self.force.kind) == ("sim",) * 4

    @property
    def simulated_body(self) -> bool:
        """Whether any part reads the simulated body (then the arm must be the simulated one too)."""
        return "sim" in (self.image.source, self.lasers.kind, self.force.kind)


def _image(t: dict) -> ImageConfig:
    s = "image"
    _only(t, s, {"source", "host", "port", "device", "path", "fps", "depth_mm", "face_radius_mm", "latency_s",
                 "calibration", "region"})
    source = _kind(t, s, "source", IMAGE_SOURCES)
    cal = _take(t, s, "calibration", dict)
    if cal is not None:
        keys = {"x_min_mm", "x_max_mm", "z_min_mm", "z_max_mm"}
        _only(cal, "image.calibration", keys)
        for k in sorted(keys):
            _take(cal, "image.calibration", k, NUM, required=True)
        if not (cal["x_max_mm"] > cal["x_min_mm"] and cal["z_max_mm"] > cal["z_min_mm"]):
            raise RigError(f"image.calibration: empty extent {cal!r}")
        cal = {k: float(v) for k, v in cal.items()}
    port = _take(t, s, "port", int, 18944)
    if not 0 < port < 65536:
        raise RigError(f"image.port={port!r}: expected an integer in [1, 65535]")
    cfg = ImageConfig(
        source=source, host=_take(t, s, "host", str, "127.0.0.1"), port=port,
        device=_take(t, s, "device", (str, int), 0 if source == "capture" else "Image_Probe"),
        path=_take(t, s, "path", str, required=source == "clip"), fps=float(_take(t, s, "fps", NUM, 30.0)),
        depth_mm=_take(t, s, "depth_mm", NUM), face_radius_mm=_take(t, s, "face_radius_mm", NUM),
        latency_s=float(_take(t, s, "latency_s", NUM, 0.0)), calibration=cal,
        region=_region(_take(t, s, "region", list, required=source == "screen")))
    for key in ("fps", "depth_mm", "face_radius_mm"):
        v = getattr(cfg, key)
        if v is not None and not v > 0:
            raise RigError(f"image.{key}={v!r}: expected a number > 0")
    if source == "clip" and not Path(cfg.path).exists():
        raise RigError(f"image.path={cfg.path!r}: no such clip or folder")
    return cfg


def _region(v: list | None) -> tuple[int, int, int, int] | None:
    if v is None:
        return None
    if len(v) != 4 or not all(isinstance(x, int) and not isinstance(x, bool) for x in v) or min(v[2:]) < 16:
        raise RigError(f"image.region={v!r}: expected [left, top, width, height] in px, each side >= 16")
    return tuple(v)


def _robot(t: dict) -> RobotConfig:
    s = "robot"
    _only(t, s, {"kind", "ip", "relative_dynamics_factor"})
    kind = _kind(t, s, "kind", ROBOTS)
    rdf = float(_take(t, s, "relative_dynamics_factor", NUM, 1.0))
    if not 0 < rdf <= 1:
        raise RigError(f"robot.relative_dynamics_factor={rdf!r}: expected a number in (0, 1]")
    return RobotConfig(kind=kind, ip=_take(t, s, "ip", str, required=kind == "franka"), relative_dynamics_factor=rdf)


def _lasers(t: dict) -> LasersConfig:
    s = "lasers"
    _only(t, s, {"kind", "port", "baud", "timeout_s"})
    kind = _kind(t, s, "kind", LASERS)
    cfg = LasersConfig(kind=kind, port=_take(t, s, "port", str, required=kind == "serial"),
                       baud=_take(t, s, "baud", int, 115200), timeout_s=float(_take(t, s, "timeout_s", NUM, 0.1)))
    if cfg.baud <= 0 or not cfg.timeout_s > 0:
        raise RigError(f"lasers: baud={cfg.baud!r} and timeout_s={cfg.timeout_s!r} must be > 0")
    return cfg


def _transport(t: dict) -> TransportConfig:
    s = "transport"
    _only(t, s, {"kind", "domain_id", "connect", "listen", "router", "namespace"})
    kind = _kind(t, s, "kind", TRANSPORTS)
    eps = {}
    for key in ("connect", "listen"):
        v = _take(t, s, key, list)
        if v is not None and not all(isinstance(e, str) for e in v):
            raise RigError(f"transport.{key}={v!r}: expected a list of endpoint strings")
        eps[key] = v
    router = _take(t, s, "router", bool, False)
    connect = tuple(eps["connect"]) if eps["connect"] is not None else ("tcp/127.0.0.1:7447",)
    listen = tuple(eps["listen"]) if eps["listen"] is not None else (connect if router else ())
    try:
        z = ZenohConfig(domain_id=_take(t, s, "domain_id", int, 0), connect=connect, listen=listen, router=router,
                        namespace=_take(t, s, "namespace", str, ""))
    except ValueError as exc:
        raise RigError(f"transport: {exc}") from exc
    return TransportConfig(kind=kind, zenoh=z)


def _limits(t: dict) -> SupervisorLimits:
    defaults = SupervisorLimits()
    _only(t, "limits", {f.name for f in fields(SupervisorLimits)})
    for k, v in t.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise RigError(f"limits.{k}={v!r}: expected a number")
    try:
        return SupervisorLimits(**{k: type(getattr(defaults, k))(v) for k, v in t.items()})
    except ValueError as exc:
        raise RigError(f"limits: {exc}") from exc


def parse_rig(data: dict, base: Path | None = None) -> RigConfig:
    """A :class:`RigConfig` from a parsed rig file (``base``: the file's folder, for relative paths)."""
    if not isinstance(data, dict):
        raise RigError(f"rig: expected a table, got {type(data).__name__}")
    sections = {"image", "robot", "lasers", "force", "transport", "perception", "limits", "sim", "run"}
    _only(data, "rig", sections)
    for sec in data:
        if not isinstance(data[sec], dict):
            raise RigError(f"{sec}: expected a table [{sec}], got {data[sec]!r}")
    image_t = dict(data.get("image", {}))
    if base is not None and isinstance(image_t.get("path"), str) and not Path(image_t["path"]).is_absolute():
        image_t["path"] = str(base / image_t["path"])
    image = _image(image_t)
    robot = _robot(data.get("robot", {}))
    lasers = _lasers(data.get("lasers", {}))
    ft = data.get("force", {})
    _only(ft, "force", {"kind"})
    force = ForceConfig(kind=_kind(ft, "force", "kind", FORCES))
    transport = _transport(data.get("transport", {}))
    pt = data.get("perception", {})
    _only(pt, "perception", {"kind", "threads"})
    perception = PerceptionConfig(kind=_kind(pt, "perception", "kind", ("lusnet", "oracle")),
                                  threads=_take(pt, "perception", "threads", int, 1))
    if perception.threads < 1:
        raise RigError(f"perception.threads={perception.threads!r}: expected an integer >= 1")
    st = data.get("sim", {})
    _only(st, "sim", {"subject", "seed", "offset_mm", "offset_frac"})
    sim = SimConfig(subject=_take(st, "sim", "subject", str, "human4"), seed=_take(st, "sim", "seed", int, 0),
                    offset_mm=_take(st, "sim", "offset_mm", NUM), offset_frac=_take(st, "sim", "offset_frac", NUM))
    if sim.seed < 0:
        raise RigError(f"sim.seed={sim.seed!r}: expected an integer >= 0")
    rt = data.get("run", {})
    _only(rt, "run", {"duration_s", "control_hz"})
    run = RunConfig(duration_s=float(_take(rt, "run", "duration_s", NUM, 5.0)),
                    control_hz=float(_take(rt, "run", "control_hz", NUM, 1000.0)))
    if not (run.duration_s > 0 and run.control_hz > 0):
        raise RigError(f"run: duration_s={run.duration_s!r} and control_hz={run.control_hz!r} must be > 0")
    rig = RigConfig(image=image, robot=robot, lasers=lasers, force=force, transport=transport, perception=perception,
                    limits=_limits(data.get("limits", {})), sim=sim, run=run)
    if rig.simulated_body and robot.kind != "sim":
        part = next(k for k, v in (("image.source", image.source), ("lasers.kind", lasers.kind),
                                   ("force.kind", force.kind)) if v == "sim")
        raise RigError(f"{part}='sim' reads the simulated body, which only the simulated arm touches: "
                       f"robot.kind={robot.kind!r} needs a real {part.split('.')[0]} too")
    if force.kind == "franka" and robot.kind != "franka":
        raise RigError(f"force.kind='franka' is the Franka arm's wrench estimate: it needs robot.kind='franka', "
                       f"got {robot.kind!r}")
    if transport.kind == "local" and not rig.all_simulated:
        raise RigError("transport.kind='local' runs the all-simulated rig in simulated time; a rig with hardware "
                       "runs perception and control as two processes: set transport.kind = 'zenoh'")
    if perception.kind == "oracle" and image.source != "sim":
        raise RigError(f"perception.kind='oracle' reads the simulator's ground truth: image.source={image.source!r} "
                       "has none")
    return rig


def load_rig(path: str | Path | None) -> RigConfig:
    """Read and check a rig file (None: the all-simulated rig)."""
    if path is None:
        return RigConfig()
    path = Path(path)
    if not path.is_file():
        raise RigError(f"--rig={str(path)!r}: no such file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RigError(f"--rig={str(path)!r}: not valid TOML ({exc})") from exc
    if not data:
        raise RigError(f"--rig={str(path)!r}: the file is empty (leave --rig out for the all-simulated rig)")
    return parse_rig(data, path.parent)
