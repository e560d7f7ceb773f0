"""The robot interface every arm implements (simulated here, a real Panda driver later)."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

__all__ = ["Robot", "RobotState"]


@dataclass(frozen=True)
class RobotState:
    """Measured robot state.

    Attributes
    ----------
    t: time stamp [s].
    q: ``(7,)`` joint positions [rad].
    dq: ``(7,)`` joint velocities [rad/s].
    """

    t: float
    q: np.ndarray
    dq: np.ndarray


class Robot(abc.ABC):
    """A 7-DOF arm commanded in joint velocity.

    ``command_joint_velocity`` takes effect until the next command; the command
    stream must respect the arm's velocity, acceleration and jerk limits (a Panda
    stops with a reflex error otherwise). ``hold`` brings the arm to rest within
    its own limits without latching: the next command starts from rest. ``stop``
    brings it to rest and latches: further motion commands are refused until
    :meth:`resume` (so a stop cannot be overridden by a stale command).
    """

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """Latest measured state."""

    @abc.abstractmethod
    def command_joint_velocity(self, dq: np.ndarray) -> None:
        """Command joint velocities ``dq: (7,)`` [rad/s]; non-finite values are refused."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Decelerate to rest within the arm's limits (not latched)."""

    @abc.abstractmethod
    def stop(self, reason: str = "") -> None:
        """Bring the arm to rest and latch the stop."""

    @abc.abstractmethod
    def resume(self) -> None:
        """Release a latched stop."""

    @property
    @abc.abstractmethod
    def stopped(self) -> bool:
        """Whether a stop is latched."""
