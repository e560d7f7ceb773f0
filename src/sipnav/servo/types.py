"""Small types shared by the control laws: stamped measurements and law outputs."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LawOutput", "Stamped", "ZERO_OUTPUT", "check_fresh", "check_stamp"]

_F64 = np.dtype(float)


@dataclass(frozen=True)
class Stamped:
    """A measurement with the time it was taken.

    Attributes
    ----------
    t: acquisition time [s].
    value: the measurement (float or array).
    """

    t: float
    value: object


@dataclass(frozen=True)
class LawOutput:
    """Result of one control-law update.

    Attributes
    ----------
    twist: ``(6,)`` probe-frame twist ``[vx, vy, vz, wx, wy, wz]`` [m/s, rad/s]
        (zeros when not ``valid``).
    valid: False when the inputs were missing, stale or bad; no motion command
        may then be produced from this law.
    reason: why it is invalid, or a status note.
    fault: True when the input was present but bad (non-finite, malformed):
        a sensor fault, as opposed to data that is merely missing or stale.
    waiting: a valid zero output because the law waits for another one (IBVS while A-SEE settles):
        no motion from it, and not a sign of convergence.
    """

    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    valid: bool = True
    reason: str = ""
    fault: bool = False
    waiting: bool = False

    @staticmethod
    def invalid(reason: str, fault: bool = False) -> "LawOutput":
        return LawOutput(np.zeros(6), False, reason, fault)

    @staticmethod
    def _of(twist: np.ndarray) -> "LawOutput":
        """``LawOutput(twist)`` (valid, no reason), built without the frozen dataclass's per-field
        ``object.__setattr__``: the same object, for the 1 kHz laws."""
        out = object.__new__(LawOutput)
        d = out.__dict__
        d["twist"], d["valid"], d["reason"], d["fault"], d["waiting"] = twist, True, "", False, False
        return out


def _zero_output() -> LawOutput:
    twist = np.zeros(6)
    twist.setflags(write=False)
    return LawOutput._of(twist)


#: The valid zero output of a law that is disabled or not used in a step (one shared object: its twist is read-only).
ZERO_OUTPUT = _zero_output()


def check_fresh(name: str, m: Stamped | None, now: float, max_age: float) -> LawOutput | None:
    """``None`` if ``m`` is present, finite and not older than ``max_age`` [s]; else an invalid output."""
    if m is None:
        return LawOutput.invalid(f"{name}: missing")
    bad = check_stamp(name, m.t, now, max_age)
    if bad is not None:
        return bad
    v = m.value
    # fast paths (the 1 kHz loop's own values): a float, or a short float64 vector whose entries are all at most
    # 1e300 in magnitude, has a finite sum; anything else takes the general path below
    if isinstance(v, float):
        if math.isfinite(v):
            return None
    elif type(v) is np.ndarray and v.dtype is _F64 and v.ndim == 1 and v.size <= 16:
        for x in v.tolist():
            if not abs(x) <= 1e300:
                break
        else:
            return None
    try:
        v = np.asarray(m.value, dtype=float)
    except (TypeError, ValueError):
        return LawOutput.invalid(f"{name}: value {m.value!r} is not a number", fault=True)
    if not math.isfinite(float(v.sum())):  # NaN and +-inf propagate through the sum
        return LawOutput.invalid(f"{name}: non-finite value {v!r}", fault=True)
    return None


def check_stamp(name: str, t: float, now: float, max_age: float) -> LawOutput | None:
    """The time part of :func:`check_fresh`: ``None`` if the stamp ``t`` is finite, not older than ``max_age``
    [s] and not in the future; else an invalid output (the same as :func:`check_fresh` gives)."""
    if not math.isfinite(t):
        return LawOutput.invalid(f"{name}: time stamp {t!r} is not finite", fault=True)
    age = now - t
    if age > max_age:
        return LawOutput.invalid(f"{name}: stale ({age * 1e3:.1f} ms old, limit {max_age * 1e3:.1f} ms)")
    if age < -1e-9:
        return LawOutput.invalid(f"{name}: time stamp {t:.4f} s is in the future (now {now:.4f} s)", fault=True)
    return None
