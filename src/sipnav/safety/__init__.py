"""Safety: the supervisor state machine, fault injection and the fault campaign."""

from .supervisor import State, Supervisor, SupervisorLimits, Transition

__all__ = ["State", "Supervisor", "SupervisorLimits", "Transition"]
