"""Robot arm: Panda kinematics (pinocchio), the Robot interface and the simulated arm."""

from .interface import Robot, RobotState
from .panda import PANDA_ACCEL_LIMITS, PANDA_READY_Q, PandaKinematics, panda_urdf_path
from .sim_robot import SimulatedRobot

__all__ = [
    "PANDA_ACCEL_LIMITS",
    "PANDA_READY_Q",
    "PandaKinematics",
    "Robot",
    "RobotState",
    "SimulatedRobot",
    "panda_urdf_path",
]
