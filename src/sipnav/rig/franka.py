"""A real Franka arm behind :class:`sipnav.robot.Robot`, driven through franky (``franky-control``).

:class:`FrankaRobot` turns sipnav's joint-velocity interface into franky motions;
:class:`FrankaWrenchForce` is a :class:`~sipnav.nav.session.ForceSensor` made from the arm's
own external-wrench estimate, for a rig with no separate force sensor.

How franky moves the arm (franky-control 1.0 to 2.0, checked on the installed modules)
--------------------------------------------------------------------------------------
* ``franky.Robot(ip, relative_dynamics_factor=..., realtime_config=...)`` connects to the
  Franka Control Interface (FCI, TCP port 1337). libfranka waits up to 60 s for an address
  that does not answer, so :class:`FrankaRobot` first tries the port itself with a short
  timeout (:func:`check_reachable`).
* ``robot.move(motion, asynchronous=True)`` returns at once; a motion sent while another
  runs takes over from the arm's current desired state (it must be the same control
  type: here always joint velocity). An error in the control thread (a reflex, a lost
  connection) is stored and raised by the next ``move``, ``poll_motion`` or
  ``join_motion``, as ``franky.ControlException`` for reflexes ("motion aborted by
  reflex"); franky has no ``ReflexException``.
* A joint-velocity waypoint motion reaches each target velocity with Ruckig, limited in
  acceleration and jerk by the arm's limits times the relative dynamics factor (the
  velocity itself is not scaled). sipnav sends each command as two waypoints: the
  commanded velocity, held for the *command window*, then zero; if no new command comes
  in time the arm decelerates to rest by itself and the motion (and franky's control
  loop) ends. ``franky.JointVelocityStopMotion`` is the same deceleration on its own.
* ``robot.state`` is a ``franky.RobotState`` (libfranka's): ``q``, ``dq``,
  ``O_F_ext_hat_K``, ``robot_mode``. While no motion runs, reading it waits for two
  packets from the arm (about 2 ms); during a motion it is the control thread's copy.
* ``robot.recover_from_errors()`` runs the arm's automatic error recovery (True on
  success); ``robot.stop()`` aborts the control loop with a ``ControlException`` (the
  arm brakes on its own): :class:`FrankaRobot` stops with a stop motion instead.

Wheels: the PyPI wheels of franky-control are built on libfranka 0.15 (1.0.0), 0.18
(1.1.x) and 0.21 (2.0.0), which serve the Franka Research 3. A Panda (system 4.x)
needs libfranka 0.9.2: franky's release ``libfranka_0-9-2_wheels.zip`` on GitHub, or
the connection fails with ``IncompatibleVersionException`` (reported as such).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from types import ModuleType
from typing import Any, Callable

import numpy as np

from ..robot.interface import Robot, RobotState

__all__ = [
    "FCI_PORT",
    "FRANKY_API",
    "FRANKY_KEYWORDS",
    "FRANKY_REQUIREMENT",
    "FrankaRobot",
    "FrankaWrenchForce",
    "FrankyNotInstalled",
    "RobotUnreachable",
    "check_reachable",
    "import_franky",
    "joint_velocity_motion",
    "probe_axial_force",
]

log = logging.getLogger(__name__)

#: The franky releases this driver is written for (the ``franka`` extra of sipnav).
FRANKY_REQUIREMENT = "franky-control>=1.0,<3"

#: libfranka's command port on the arm's controller (``research_interface::robot::kCommandPort``).
FCI_PORT = 1337

N_JOINTS = 7

#: Exceptions franky raises from a motion, a state read or a command (franky 1.x has no common base class).
_FRANKY_ERRORS = (
    "ControlException", "CommandException", "NetworkException", "InvalidOperationException",
    "InvalidMotionTypeException", "ProtocolException", "RealtimeException", "IncompatibleVersionException",
    "ModelException", "ReactionRecursionException",
)

#: Every franky name the driver uses: module attribute -> the attributes of it the driver reads.
#: The contract tests hold the fake franky to this list and, where franky is installed, the real one.
FRANKY_API: dict[str, tuple[str, ...]] = {
    "Robot": ("move", "stop", "join_motion", "poll_motion", "recover_from_errors", "state", "is_in_control",
              "joint_velocity_limit"),
    "RobotState": ("q", "dq", "O_F_ext_hat_K", "robot_mode"),
    "RobotMode": ("Reflex", "UserStopped"),
    "RealtimeConfig": ("Enforce", "Ignore"),
    "VectorDynamicsLimit": ("get",),
    "Duration": (),
    "JointVelocityWaypoint": (),
    "JointVelocityWaypointMotion": (),
    "JointVelocityStopMotion": (),
    **{name: () for name in _FRANKY_ERRORS},
}

#: Keyword arguments the driver passes, per franky callable (they appear in franky's signatures).
FRANKY_KEYWORDS: dict[str, tuple[str, ...]] = {
    "Robot": ("relative_dynamics_factor", "realtime_config"),
    "Robot.move": ("asynchronous",),
    "Robot.join_motion": ("timeout",),
    "JointVelocityWaypoint": ("hold_target_duration", "max_total_duration"),
}

_INSTALL_HINT = (
    f"install sipnav[franka] ({FRANKY_REQUIREMENT}); on a Panda (system 4.x) use franky's "
    "libfranka 0.9.2 wheels from its GitHub releases instead of the PyPI build"
)


class FrankyNotInstalled(ImportError):
    """franky (``franky-control``) is not installed: :class:`FrankaRobot` cannot talk to an arm."""


class RobotUnreachable(ConnectionError):
    """No usable connection to the arm at an address; the message is one line naming it."""


def import_franky() -> ModuleType:
    """The ``franky`` module, or :class:`FrankyNotInstalled` saying how to install it."""
    try:
        import franky
    except ImportError:
        raise FrankyNotInstalled(f"FrankaRobot needs franky: {_INSTALL_HINT}") from None
    return franky


def _one_line(exc: BaseException | str) -> str:
    """An exception's message on one line (libfranka's messages carry newlines)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _whole_ms(seconds: object) -> int | None:
    """``seconds`` as whole milliseconds in [1, 1000], or None when it is not one."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        return None
    ms = round(seconds * 1000)
    return int(ms) if 1 <= ms <= 1000 and abs(ms - seconds * 1000) <= 1e-6 else None


def check_reachable(host: str, port: int = FCI_PORT, timeout_s: float = 2.0) -> None:
    """Open and close a TCP connection to ``host:port`` within ``timeout_s`` [s].

    Raises :class:`RobotUnreachable` (one line, naming the address) when nothing answers,
    the connection is refused or the host name is unknown.
    """
    where = f"the Franka at {host} (FCI port {port})"
    hint = "is the arm on, FCI enabled in Desk and this computer on the arm's network?"
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except socket.timeout:
        raise RobotUnreachable(f"cannot reach {where}: no answer within {timeout_s:g} s; {hint}") from None
    except ConnectionRefusedError:
        raise RobotUnreachable(f"cannot reach {where}: connection refused; {hint}") from None
    except socket.gaierror as exc:
        raise RobotUnreachable(f"cannot reach {where}: unknown host ({_one_line(exc)})") from None
    except OSError as exc:
        raise RobotUnreachable(f"cannot reach {where}: {_one_line(exc)}; {hint}") from None


def joint_velocity_motion(franky: Any, dq: np.ndarray, window_ms: int) -> Any:
    """The franky motion for one command: ``dq (7,)`` [rad/s] held ``window_ms`` [ms], then zero.

    ``max_total_duration`` bounds the first waypoint to the window even while the target
    is still being reached, so the arm starts decelerating at most ``window_ms`` after the
    motion took over, unless a newer motion replaces it first.
    """
    window = franky.Duration(int(window_ms))
    return franky.JointVelocityWaypointMotion([
        franky.JointVelocityWaypoint(np.asarray(dq, dtype=float), hold_target_duration=window,
                                     max_total_duration=window),
        franky.JointVelocityWaypoint(np.zeros(N_JOINTS)),
    ])


class FrankaRobot(Robot):
    """A Franka arm commanded in joint velocity through franky.

    Parameters
    ----------
    ip: the arm's FCI address (host name or IP).
    relative_dynamics_factor: in (0, 1]; scales the acceleration and jerk franky uses to
        reach each commanded velocity and to stop (not the velocity). sipnav's own limiter
        already keeps the command stream inside 0.9 of the arm's limits; below 1 franky's
        per-joint Ruckig profile reshapes and delays that stream (the direction mixing
        :mod:`sipnav.servo.limiter` is written to avoid) and lengthens every stop.
    command_window_s: how long each command stays valid [s], a whole number of
        milliseconds in [0.001, 1]. Commands normally come every 1 ms; when they stop
        (the loop stalls or dies) the arm keeps the last velocity for at most this long,
        then decelerates to rest within its limits. The default 50 ms outlasts a
        perception call in the loop (LUS-Net: 8-16 ms on a CPU) and, at 20 mm/s (the
        supervisor's retreat speed), adds at most 1 mm of travel before braking.
    connect_timeout_s: the FCI port must answer within this [s] (:func:`check_reachable`)
        before franky connects; ``None`` skips the check (libfranka then waits up to 60 s).
    enforce_realtime: franky refuses to run without real-time scheduling (a PREEMPT_RT
        kernel and rtprio permissions); ``False`` only for a simulator (franky-sim).
    franky_module: the franky module to use (tests pass a fake); default: ``import franky``.
    clock: host time [s], :func:`time.time` by default (every rig stamp); stamps each state.

    Semantics (the model is :class:`~sipnav.robot.SimulatedRobot`)
    ---------------------------------------------------------------
    A reflex or any other franky error, from a command or from reading the state, latches
    a stop with :attr:`stop_reason` ``"reflex: <franky's message>"`` (a ``ControlException``)
    or ``"robot error: <type>: <message>"``; nothing raises out of
    :meth:`command_joint_velocity`. A command above franky's joint velocity limits is
    not sent: it latches ``"reflex: joint j commanded velocity ... above its limit ..."``,
    as the simulator does (acceleration and jerk are franky's to smooth). The arm found in
    ``Reflex`` or ``UserStopped`` mode latches too. :meth:`hold` and :meth:`stop` start a
    deceleration and return at once; the arm is at rest some tens of milliseconds later
    (watch ``read_state().dq``). One thread drives a ``FrankaRobot``.

    Attributes
    ----------
    ip, relative_dynamics_factor, command_window_s: as given.
    dq_limit: ``(7,)`` franky's joint velocity limits [rad/s], read at connection.
    stop_reason: why the latched stop happened (``""`` while not stopped); the first
        reason of a latched stop is kept.

    Raises
    ------
    ValueError: a bad argument (named, with its value).
    FrankyNotInstalled: no franky (an ``ImportError``).
    RobotUnreachable: no connection (a ``ConnectionError``), one line naming the address.
    """

    #: Longest wait [s] for a deceleration to end before :meth:`resume` recovers or :meth:`close` returns.
    SETTLE_TIMEOUT_S = 2.0

    def __init__(
        self,
        ip: str,
        relative_dynamics_factor: float = 1.0,
        *,
        command_window_s: float = 0.05,
        connect_timeout_s: float | None = 2.0,
        enforce_realtime: bool = True,
        franky_module: ModuleType | Any | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not isinstance(ip, str) or not ip.strip():
            raise ValueError(f"FrankaRobot: ip={ip!r} must be the arm's address (e.g. '172.16.0.2')")
        if isinstance(relative_dynamics_factor, bool) or not isinstance(relative_dynamics_factor, (int, float)) \
                or not 0 < relative_dynamics_factor <= 1:
            raise ValueError(f"FrankaRobot: relative_dynamics_factor={relative_dynamics_factor!r} must lie in (0, 1]")
        window_ms = _whole_ms(command_window_s)
        if window_ms is None:
            raise ValueError(
                f"FrankaRobot: command_window_s={command_window_s!r} must be a whole number of milliseconds in [0.001, 1] s"
            )
        if connect_timeout_s is not None and (isinstance(connect_timeout_s, bool)
                                              or not isinstance(connect_timeout_s, (int, float))
                                              or not (math.isfinite(connect_timeout_s) and connect_timeout_s > 0)):
            raise ValueError(f"FrankaRobot: connect_timeout_s={connect_timeout_s!r} must be > 0 s or None")
        if not callable(clock):
            raise ValueError(f"FrankaRobot: clock={clock!r} must be a callable returning seconds (e.g. time.time)")
        self.ip = ip.strip()
        self.relative_dynamics_factor = float(relative_dynamics_factor)
        self.command_window_s = window_ms / 1000.0
        self._window_ms = window_ms
        self._clock = clock
        self._franky = franky_module if franky_module is not None else import_franky()
        F = self._franky
        self._errors: tuple[type[BaseException], ...] = tuple(
            e for e in (getattr(F, name, None) for name in _FRANKY_ERRORS) if isinstance(e, type)
        ) + (RuntimeError,)  # franky's own checks (a velocity limit, the motion planner) raise std::runtime_error
        self._halt_modes = tuple(getattr(F.RobotMode, name) for name in ("Reflex", "UserStopped"))
        self._stopped = False
        self._holding = False
        self.stop_reason = ""

        if connect_timeout_s is not None:
            check_reachable(self.ip, FCI_PORT, float(connect_timeout_s))
        realtime = F.RealtimeConfig.Enforce if enforce_realtime else F.RealtimeConfig.Ignore
        try:
            self._robot = F.Robot(self.ip, relative_dynamics_factor=self.relative_dynamics_factor,
                                  realtime_config=realtime)
            self.dq_limit = np.asarray(self._robot.joint_velocity_limit.get(), dtype=float).reshape(N_JOINTS)
            state = self._robot.state
            self._last = RobotState(self._clock(), np.array(state.q, dtype=float).reshape(N_JOINTS),
                                    np.array(state.dq, dtype=float).reshape(N_JOINTS))
            self._wrench = np.array(state.O_F_ext_hat_K, dtype=float).reshape(6)
        except self._errors as exc:
            raise RobotUnreachable(self._connect_message(exc)) from None
        log.info("FrankaRobot: connected to %s (relative dynamics %.3g, command window %d ms)",
                 self.ip, self.relative_dynamics_factor, self._window_ms)

    def _connect_message(self, exc: BaseException) -> str:
        F, msg = self._franky, _one_line(exc).rstrip(".")
        if isinstance(exc, getattr(F, "IncompatibleVersionException", ())):
            return (f"cannot use the Franka at {self.ip}: franky's libfranka does not match the arm's system "
                    f"version ({msg}); a Panda (system 4.x) needs franky's libfranka 0.9.2 wheels")
        if isinstance(exc, getattr(F, "RealtimeException", ())):
            return (f"cannot control the Franka at {self.ip}: no real-time scheduling ({msg}); run a PREEMPT_RT "
                    f"kernel with rtprio permissions (enforce_realtime=False only for a simulator)")
        return (f"cannot connect to the Franka at {self.ip}: {msg}; is the arm on, its brakes open, "
                f"FCI enabled in Desk?")

    # --- Robot interface ----------------------------------------------------------------
    def read_state(self) -> RobotState:
        """Latest measured state, stamped ``clock()``; a franky error latches a stop and
        returns the last good state (with its own, older stamp)."""
        robot = self._robot
        try:
            robot.poll_motion()  # raises an error the control thread stored (a reflex between commands)
        except self._errors as exc:
            self._latch(exc)
        try:
            state = robot.state
            q = np.array(state.q, dtype=float).reshape(N_JOINTS)
            dq = np.array(state.dq, dtype=float).reshape(N_JOINTS)
            wrench = np.array(state.O_F_ext_hat_K, dtype=float).reshape(6)
            mode = state.robot_mode
        except self._errors as exc:
            self._latch(exc)
            return self._last
        if not self._stopped and any(mode == m for m in self._halt_modes):
            self._set_latched(f"reflex: the arm is in mode {getattr(mode, 'name', mode)}")
        self._last = RobotState(self._clock(), q, dq)
        self._wrench = wrench
        return self._last

    def command_joint_velocity(self, dq: np.ndarray) -> None:
        """Send ``dq: (7,)`` [rad/s], valid for :attr:`command_window_s`, then the arm decelerates
        to rest by itself. Non-finite or wrongly shaped: ``ValueError``; ignored while stopped."""
        dq = np.asarray(dq, dtype=float)
        if dq.shape != (N_JOINTS,) or not np.all(np.isfinite(dq)):
            raise ValueError(f"command_joint_velocity: dq must be a finite ({N_JOINTS},) vector [rad/s], got {dq!r}")
        if self._stopped:
            return
        over = np.abs(dq) > self.dq_limit
        if over.any():
            j = int(np.argmax(np.abs(dq) / self.dq_limit))
            self.stop(f"reflex: joint {j + 1} commanded velocity {abs(dq[j]):.3g} above its limit {self.dq_limit[j]:.3g}")
            return
        motion = joint_velocity_motion(self._franky, dq, self._window_ms)
        try:
            self._robot.move(motion, asynchronous=True)
        except self._errors as exc:
            self._latch(exc)
            return
        self._holding = False

    def hold(self) -> None:
        """Decelerate to rest within the arm's limits (franky's stop motion), not latched.
        Sent once per hold; nothing is sent while no motion runs (the arm is at rest)."""
        if self._stopped or self._holding:
            return
        self._holding = True
        self._decelerate()

    def stop(self, reason: str = "") -> None:
        """Decelerate to rest and latch; the first reason of a latched stop is kept."""
        if self._stopped:
            if reason and reason != self.stop_reason:
                log.info("FrankaRobot: already stopped (%s); also: %s", self.stop_reason, reason)
            return
        self._set_latched(reason)
        if not self._holding:
            self._holding = True
            self._decelerate()

    def resume(self) -> None:
        """Wait for a running deceleration, run the arm's error recovery, release the latch.

        Raises ``RuntimeError`` (the stop stays latched) when the recovery fails, e.g. while
        the user stop is still pressed.
        """
        robot = self._robot
        try:
            if robot.is_in_control:
                robot.join_motion(timeout=self.SETTLE_TIMEOUT_S)
            robot.poll_motion()  # clear an error the control thread stored
        except self._errors as exc:
            log.info("FrankaRobot.resume: cleared %s", _one_line(exc))
        try:
            recovered = robot.recover_from_errors()
        except self._errors as exc:
            raise RuntimeError(f"FrankaRobot.resume: error recovery on the Franka at {self.ip} failed: "
                               f"{_one_line(exc)}; the stop stays latched ({self.stop_reason})") from None
        if recovered is False:
            raise RuntimeError(f"FrankaRobot.resume: the Franka at {self.ip} still reports errors after recovery "
                               f"(is the user stop released?); the stop stays latched ({self.stop_reason})")
        log.info("FrankaRobot: resumed after %s", self.stop_reason or "a stop")
        self._stopped = False
        self._holding = False
        self.stop_reason = ""

    @property
    def stopped(self) -> bool:
        return self._stopped

    # --- beyond the interface -----------------------------------------------------------
    def external_wrench_base(self) -> np.ndarray:
        """``(6,)`` ``[fx, fy, fz, tx, ty, tz]`` [N, Nm]: libfranka's ``O_F_ext_hat_K`` from the
        last :meth:`read_state` (the instant of its joints), base axes, the wrench the arm
        exerts on its surroundings (positive pushing out), all zero near a singularity."""
        return self._wrench.copy()

    def close(self) -> None:
        """Decelerate to rest and wait for it (at most :attr:`SETTLE_TIMEOUT_S`); errors are logged."""
        try:
            if self._robot.is_in_control:
                self._robot.move(self._franky.JointVelocityStopMotion(), asynchronous=True)
                self._robot.join_motion(timeout=self.SETTLE_TIMEOUT_S)
        except self._errors as exc:
            log.warning("FrankaRobot.close: %s", _one_line(exc))

    def __enter__(self) -> "FrankaRobot":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- internals ----------------------------------------------------------------------
    def _decelerate(self) -> None:
        """Start franky's joint-velocity stop motion if a motion runs."""
        try:
            if self._robot.is_in_control:
                self._robot.move(self._franky.JointVelocityStopMotion(), asynchronous=True)
        except self._errors as exc:
            self._latch(exc)

    def _set_latched(self, reason: str) -> None:
        self._stopped = True
        self.stop_reason = reason
        log.warning("FrankaRobot: stop latched: %s", reason)

    def _latch(self, exc: BaseException) -> None:
        """A franky error: the arm stopped itself; latch with the reason (the first one is kept)."""
        control = getattr(self._franky, "ControlException", None)
        if isinstance(control, type) and isinstance(exc, control):
            reason = f"reflex: {_one_line(exc)}"
        else:
            reason = f"robot error: {type(exc).__name__}: {_one_line(exc)}"
        self._holding = False  # franky's control loop ended with the error
        if self._stopped:
            log.info("FrankaRobot: already stopped (%s); also: %s", self.stop_reason, reason)
            return
        self._set_latched(reason)


def probe_axial_force(wrench_base: np.ndarray, T_base_probe: np.ndarray) -> float:
    """Force [N] along the probe's +z (its beam, into the body) of a base-frame wrench.

    ``wrench_base: (6,)`` or ``(3,)`` with the force first, in base axes, as the arm
    exerts it (libfranka's sign); ``T_base_probe: (4, 4)``. Pressing the probe into the body
    gives a positive value, as :meth:`sipnav.sim.UltrasoundWorld.contact_force`.
    """
    w = np.asarray(wrench_base, dtype=float)
    T = np.asarray(T_base_probe, dtype=float)
    if w.shape not in ((6,), (3,)) or not np.all(np.isfinite(w)):
        raise ValueError(f"probe_axial_force: wrench_base must be a finite (6,) or (3,) vector [N, Nm], got {w!r}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"probe_axial_force: T_base_probe must be a finite (4, 4) pose, got {T!r}")
    return float(T[:3, 2] @ w[:3])  # z_probe in base axes . force = (R_base_probe^T f)_z


class FrankaWrenchForce:
    """Contact force along the probe axis from the arm's external-wrench estimate (a
    :class:`~sipnav.nav.session.ForceSensor`), for a rig without a force sensor.

    ``O_F_ext_hat_K`` is estimated by the arm from its joint torque sensors through a
    dynamic model shared by all arms (not identified per arm), so it is an estimate:
    offsets of the order of 1 N that change with the pose and with joint friction,
    noise of a few tenths of a newton, more in ill-conditioned poses, and exactly zero
    near a singularity (returned here as ``NaN``: the supervisor treats a non-finite
    force as missing and aborts). The simulator's force model is cleaner (0.05 N noise,
    0.05 N drifting bias). Enter the probe and mount (mass, centre of mass) as the end
    effector in Desk, or their weight shows up as a pose-dependent bias; :meth:`tare`
    out of contact, in the scanning orientation, removes what is left for that pose.

    Parameters
    ----------
    robot: the :class:`FrankaRobot` (anything with ``external_wrench_base()``); the force
        is that of its last :meth:`~FrankaRobot.read_state`, i.e. of the joints the loop's
        ``T_base_probe`` came from.
    bias_n: subtracted from every reading [N].
    """

    def __init__(self, robot: FrankaRobot | Any, bias_n: float = 0.0) -> None:
        if not callable(getattr(robot, "external_wrench_base", None)):
            raise ValueError(f"FrankaWrenchForce: robot={robot!r} must have external_wrench_base() (a FrankaRobot)")
        if isinstance(bias_n, bool) or not isinstance(bias_n, (int, float)) or not math.isfinite(bias_n):
            raise ValueError(f"FrankaWrenchForce: bias_n={bias_n!r} must be a finite force [N]")
        self.robot = robot
        self.bias_n = float(bias_n)
        self._warned_singular = False

    def raw_force(self, T_base_probe: np.ndarray) -> float:
        """Axial force [N] before the bias; ``NaN`` while the arm reports no estimate (all zero)."""
        wrench = np.asarray(self.robot.external_wrench_base(), dtype=float)
        if wrench.shape == (6,) and not np.any(wrench):
            if not self._warned_singular:
                log.warning("FrankaWrenchForce: the arm reports no wrench estimate (near a singularity): force is NaN")
                self._warned_singular = True
            return math.nan
        self._warned_singular = False
        return probe_axial_force(wrench, T_base_probe)

    def contact_force(self, T_base_probe: np.ndarray, t: float | None = None) -> float:
        """Force [N] pressing the probe into the body along its axis (``t`` is not used)."""
        return self.raw_force(T_base_probe) - self.bias_n

    def tare(self, T_base_probe: np.ndarray) -> float:
        """Take the present reading (probe out of contact, after a :meth:`FrankaRobot.read_state`)
        as zero; returns the new :attr:`bias_n` [N]."""
        raw = self.raw_force(T_base_probe)
        if not math.isfinite(raw):
            raise ValueError("FrankaWrenchForce.tare: the arm reports no wrench estimate here (near a singularity)")
        self.bias_n = raw
        return raw
