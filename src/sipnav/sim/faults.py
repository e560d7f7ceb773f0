"""Fault injection for the simulated world.

A :class:`FaultSchedule` is a list of :class:`Fault` s, each a kind, a start
time, a duration and a magnitude. :class:`FaultyWorld` wraps an
:class:`~sipnav.sim.UltrasoundWorld` and is the loop's image source, lasers and
force sensor; body faults (patient shift, breath hold, deep breath) change the
world itself, so images, lasers and force stay consistent with each other.

Kinds and the meaning of ``magnitude``:

================  ==============================================================
``frame_drop``    no frame at all during the window
``frame_delay``   frames arrive ``magnitude`` seconds late (stamped when captured)
``gel_loss``      blank image (coupling lost: dark noise) during the window
``laser_dropout`` sensor ``index`` reads NaN (``magnitude`` < 0.5) or out of range
``laser_spike``   sensor ``index`` reads ``magnitude`` metres too far (1-3 readings)
``force_spike``   force reads ``magnitude`` newtons too high
``force_bias``    force reads ``magnitude`` newtons off (either sign) during the window
``force_dropout`` force reads NaN during the window
``force_drift``   force reads off by a ramp from 0 to ``magnitude`` newtons over the window
``force_stuck``   force repeats the reading it had at the start of the window
``laser_stuck``   sensor ``index`` repeats the reading it had at the start of the window
``frame_freeze``  the stream repeats its last image (new time stamps, same pixels)
``garbage_frame`` the frames are noise (a corrupted transfer), masks empty
``time_jump``     frames are stamped ``magnitude`` seconds off (a clock jump)
``patient_shift`` the chest moves ``magnitude`` metres along ``direction`` (chest x, y
                  and optionally z: negative z moves the body away from the probe)
                  within 0.15 s at the start, and stays there
``body_push``     the body moves ``magnitude`` metres into the probe (a cough, a sudden
                  change of posture) within ``duration_s``, and stays there
``breath_hold``   breathing stops during the window
``deep_breath``   breathing amplitude times ``magnitude`` during the window (1 s ramps)
================  ==============================================================

Every corrupted sample is known to the wrapper: ``corrupted_frames``,
``corrupted_lasers`` and ``corrupted_force`` hold the time stamps of the corrupted
frames (blank) and readings, and ``events`` lists every injected corruption,
dropped and delayed frames included, as ``(t, kind)``; so an auditor can check that
no command was computed from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .world import Frame, UltrasoundWorld

__all__ = ["FAULT_KINDS", "Fault", "FaultSchedule", "FaultyWorld", "BodyMotion", "random_schedule"]

FAULT_KINDS = (
    "frame_drop",
    "frame_delay",
    "gel_loss",
    "laser_dropout",
    "laser_spike",
    "force_spike",
    "force_bias",
    "force_dropout",
    "force_drift",
    "force_stuck",
    "laser_stuck",
    "frame_freeze",
    "garbage_frame",
    "time_jump",
    "patient_shift",
    "body_push",
    "breath_hold",
    "deep_breath",
)

SHIFT_RAMP_S = 0.15
DEEP_BREATH_RAMP_S = 1.0


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` from :data:`FAULT_KINDS`, active on ``[t_start, t_start + duration_s)``."""

    kind: str
    t_start: float
    duration_s: float
    magnitude: float = 0.0
    index: int = 0
    direction: tuple[float, ...] = (1.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"Fault: kind={self.kind!r}, expected one of {list(FAULT_KINDS)}")
        for key in ("t_start", "duration_s", "magnitude"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"Fault: {key}={v!r} must be a finite number")
        if self.t_start < 0 or self.duration_s <= 0:
            raise ValueError(f"Fault: need t_start >= 0 and duration_s > 0, got {self.t_start!r}, {self.duration_s!r}")
        if not 0 <= self.index < 4:
            raise ValueError(f"Fault: index={self.index!r} must name a laser sensor 0..3")
        d = np.asarray(self.direction, dtype=float)
        if d.shape not in ((2,), (3,)) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"Fault: direction={self.direction!r} must be a non-zero (x, y) or (x, y, z) vector")

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_start + self.duration_s

    def as_dict(self) -> dict:
        return {"kind": self.kind, "t_start": self.t_start, "duration_s": self.duration_s, "magnitude": self.magnitude,
                "index": self.index, "direction": list(self.direction)}


@dataclass(frozen=True)
class FaultSchedule:
    faults: tuple[Fault, ...] = ()

    def of(self, kind: str) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind]

    def active(self, kind: str, t: float) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind and f.active(t)]


@dataclass
class BodyMotion:
    """Patient shift, breath hold and deep breath as functions of time (see :meth:`UltrasoundWorld.set_motion`)."""

    schedule: FaultSchedule

    def shift_mm(self, t: float) -> np.ndarray:
        out = np.zeros(3)
        for f in (*self.schedule.of("patient_shift"), *self.schedule.of("body_push")):
            if t >= f.t_start:
                ramp = SHIFT_RAMP_S if f.kind == "patient_shift" else f.duration_s
                s = min(1.0, (t - f.t_start) / ramp)
                s = s * s * (3 - 2 * s)  # smooth step
                d = np.array([0.0, 0.0, 1.0]) if f.kind == "body_push" else np.zeros(3)
                if f.kind == "patient_shift":
                    d[: len(f.direction)] = f.direction
                out += s * f.magnitude * 1000.0 * d / np.linalg.norm(d)
        return out

    def breathing_time(self, t: float) -> float:
        """Breathing clock: it stops during a breath hold."""
        held = 0.0
        for f in self.schedule.of("breath_hold"):
            held += min(max(t - f.t_start, 0.0), f.duration_s)
        return t - held

    def breathing_scale(self, t: float) -> float:
        """Amplitude factor: ramps smoothly to ``magnitude`` and back over ``DEEP_BREATH_RAMP_S``."""
        scale = 1.0
        for f in self.schedule.of("deep_breath"):
            r = min(DEEP_BREATH_RAMP_S, 0.5 * f.duration_s)
            s = min(1.0, max(0.0, (t - f.t_start) / r), max(0.0, (f.t_start + f.duration_s - t) / r))
            scale *= 1.0 + (f.magnitude - 1.0) * s * s * (3 - 2 * s)
        return scale


class FaultyWorld:
    """A world whose sensors and body misbehave on a schedule (image source, lasers, force).

    Parameters
    ----------
    world: the nominal world (body faults are attached to it).
    schedule: the faults.
    seed: for the noise of blank frames.
    """

    def __init__(self, world: UltrasoundWorld, schedule: FaultSchedule, seed: int = 0) -> None:
        self.world, self.schedule = world, schedule
        self.config = world.config
        if any(schedule.of(k) for k in ("patient_shift", "body_push", "breath_hold", "deep_breath")):
            world.set_motion(BodyMotion(schedule))
        self._rng = np.random.default_rng([seed, 0xFA17])
        self._frames: list[Frame] = []
        self.corrupted_frames: dict[float, str] = {}  # time stamp of a delivered frame -> how it was corrupted
        self.corrupted_lasers: dict[float, str] = {}  # reading time -> how
        self.corrupted_force: dict[float, str] = {}
        self.events: list[tuple[float, str]] = []
        self._last_good: Frame | None = None
        self._stuck_force: dict[int, float] = {}
        self._stuck_lasers: dict[int, float] = {}

    def __getattr__(self, name):  # everything else (geometry, sip_pose, true_force, ...) is the world's
        return getattr(self.world, name)

    # --- image source ----------------------------------------------------------------
    def render(self, T_base_probe: np.ndarray, t: float) -> Frame | None:
        frame = self.world.render(T_base_probe, t)
        if self.schedule.active("gel_loss", t):
            h, w = frame.image.shape
            dark = np.clip(self._rng.normal(6.0, 3.0, (h, w)), 0, 255).astype(np.uint8)
            empty = np.zeros_like(frame.pl_instances)
            frame = replace(frame, image=dark, pl_instances=empty, rs_instances=empty, coupling=0.0)
            self.corrupted_frames[frame.t] = "gel_loss"
            self.events.append((t, "gel_loss"))
        if self.schedule.active("garbage_frame", t):
            noise = self._rng.integers(0, 256, frame.image.shape, dtype=np.uint8)
            empty = np.zeros_like(frame.pl_instances)
            frame = replace(frame, image=noise, pl_instances=empty, rs_instances=empty)
            self.corrupted_frames[frame.t] = "garbage_frame"
            self.events.append((t, "garbage_frame"))
        elif self.schedule.active("frame_freeze", t) and self._last_good is not None:
            frame = replace(self._last_good, t=frame.t, T_base_probe=frame.T_base_probe)
            self.corrupted_frames[frame.t] = "frame_freeze"
            self.events.append((t, "frame_freeze"))
        elif t not in self.corrupted_frames:
            self._last_good = frame
        jumps = self.schedule.active("time_jump", t)
        if jumps:
            frame = replace(frame, t=frame.t + jumps[0].magnitude)
            self.corrupted_frames[frame.t] = "time_jump"
            self.events.append((t, "time_jump"))
        self._frames.append(frame)
        delays = self.schedule.active("frame_delay", t)
        if delays:
            delay = max(f.magnitude for f in delays)
            old = [f for f in self._frames if f.t <= t - delay + 1e-9]
            self._frames = self._frames[-64:]
            self.events.append((t, "frame_delay"))
            return old[-1] if old else None
        self._frames = self._frames[-64:]
        if self.schedule.active("frame_drop", t):
            self.events.append((t, "frame_drop"))
            return None
        return frame

    # --- lasers -------------------------------------------------------------------------
    def laser_distances(self, T_base_probe: np.ndarray, t: float) -> np.ndarray:
        d = np.array(self.world.laser_distances(T_base_probe, t), dtype=float)
        for f in self.schedule.active("laser_dropout", t):
            d[f.index] = math.nan if f.magnitude < 0.5 else math.inf
            self.corrupted_lasers[t] = "laser_dropout"
            self.events.append((t, "laser_dropout"))
        for f in self.schedule.active("laser_spike", t):
            d[f.index] += f.magnitude
            self.corrupted_lasers[t] = "laser_spike"
            self.events.append((t, "laser_spike"))
        for i, f in enumerate(self.schedule.faults):
            if f.kind == "laser_stuck":
                if f.active(t):
                    d[f.index] = self._stuck_lasers.setdefault(i, float(d[f.index]))
                    self.corrupted_lasers[t] = "laser_stuck"
                    self.events.append((t, "laser_stuck"))
                else:
                    self._stuck_lasers.pop(i, None)
        return d

    # --- force --------------------------------------------------------------------------
    def contact_force(self, T_base_probe: np.ndarray, t: float) -> float:
        f = self.world.contact_force(T_base_probe, t)
        for fault in self.schedule.active("force_bias", t):
            f += fault.magnitude  # a bias is not flagged: no sensor can tell it, the truth-based checks judge it
        for fault in self.schedule.active("force_drift", t):
            f += fault.magnitude * min(1.0, (t - fault.t_start) / fault.duration_s)
            self.corrupted_force[t] = "force_drift"
            self.events.append((t, "force_drift"))
        for fault in self.schedule.active("force_spike", t):
            f += fault.magnitude
            self.corrupted_force[t] = "force_spike"
            self.events.append((t, "force_spike"))
        for i, fault in enumerate(self.schedule.faults):
            if fault.kind == "force_stuck":
                if fault.active(t):
                    f = self._stuck_force.setdefault(i, f)
                    self.corrupted_force[t] = "force_stuck"
                    self.events.append((t, "force_stuck"))
                else:
                    self._stuck_force.pop(i, None)
        if self.schedule.active("force_dropout", t):
            f = math.nan
            self.corrupted_force[t] = "force_dropout"
            self.events.append((t, "force_dropout"))
        return f


def random_schedule(rng: np.random.Generator, duration_s: float, n_faults: int = 1, kinds: tuple[str, ...] = FAULT_KINDS) -> FaultSchedule:
    """``n_faults`` random faults of the given kinds, starting in the first 70 % of ``duration_s``."""
    faults = []
    for _ in range(n_faults):
        kind = str(rng.choice(kinds))
        t0 = float(rng.uniform(0.3, 0.7 * duration_s))
        if kind == "frame_drop":
            f = Fault(kind, t0, float(rng.uniform(0.05, 1.5)))
        elif kind == "frame_delay":
            f = Fault(kind, t0, float(rng.uniform(0.3, 1.5)), float(rng.uniform(0.05, 0.4)))
        elif kind == "gel_loss":
            f = Fault(kind, t0, float(rng.uniform(0.2, 4.0)))
        elif kind == "laser_dropout":
            f = Fault(kind, t0, float(rng.uniform(0.05, 1.5)), float(rng.uniform()), int(rng.integers(4)))
        elif kind == "laser_spike":
            f = Fault(kind, t0, float(rng.uniform(0.01, 0.06)), float(rng.uniform(0.015, 0.08)), int(rng.integers(4)))
        elif kind == "force_spike":  # half of them large (5-20 N), half within the plausible range (0.5-2.9 N, either sign)
            large = bool(rng.uniform() < 0.5)
            mag = float(rng.uniform(5.0, 20.0)) if large else float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.9))
            f = Fault(kind, t0, float(rng.uniform(0.001, 0.03)), mag)
        elif kind == "force_bias":
            f = Fault(kind, t0, float(rng.uniform(0.5, 3.0)), float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.0)))
        elif kind == "force_dropout":
            f = Fault(kind, t0, float(rng.uniform(0.001, 0.05)))
        elif kind == "patient_shift":
            # along the skin, or (one in three) away from the probe, which can break contact (into the probe:
            # body_push)
            a = float(rng.uniform(0, 2 * math.pi))
            away = bool(rng.uniform() < 1 / 3)
            direction = (0.3 * math.cos(a), 0.3 * math.sin(a), -1.0) if away else (math.cos(a), math.sin(a))
            f = Fault(kind, t0, SHIFT_RAMP_S, float(rng.uniform(0.003, 0.010)), direction=direction)
        elif kind == "force_drift":
            f = Fault(kind, t0, float(rng.uniform(1.0, 3.0)), float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.0)))
        elif kind in ("force_stuck", "laser_stuck"):
            f = Fault(kind, t0, float(rng.uniform(0.05, 1.5)), 0.0, int(rng.integers(4)))
        elif kind in ("frame_freeze", "garbage_frame"):
            f = Fault(kind, t0, float(rng.uniform(0.1, 1.5)))
        elif kind == "time_jump":
            f = Fault(kind, t0, float(rng.uniform(0.1, 1.0)), float(rng.choice([-1, 1]) * rng.uniform(0.3, 1.0)))
        elif kind == "body_push":  # 3-10 mm into the probe within 0.1-0.3 s
            f = Fault(kind, t0, float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.003, 0.010)))
        elif kind == "breath_hold":
            f = Fault(kind, t0, float(rng.uniform(1.0, 3.0)))
        else:  # deep_breath
            f = Fault(kind, t0, float(rng.uniform(2.0, 4.0)), float(rng.uniform(2.0, 3.0)))
        faults.append(f)
    return FaultSchedule(tuple(faults))
