"""Franka Emika Panda kinematics through pinocchio, with the probe as a tool frame.

The URDF is the one packaged by ``example-robot-data`` (finger joints locked,
7 arm joints). The probe tip is added as an operational frame on ``panda_link8``
(the flange) with the end-effector's ``T_flange_probe``.

Jacobian convention, used end to end in sipnav: :meth:`PandaKinematics.jacobian`
returns pinocchio's ``LOCAL_WORLD_ALIGNED`` Jacobian of the probe frame, i.e.
``[v; w] = J(q) @ dq`` with ``v`` the velocity of the **probe origin** and ``w``
the angular velocity, both expressed in **base** axes. A probe-frame twist
``[v^p; w^p]`` (same reference point, probe axes) therefore maps to it with the
block-diagonal rotation ``diag(R_base_probe, R_base_probe)`` and no skew term
(the paper's Eq. 11 carries a ``[p]`` block, which belongs to a twist referred
to the base origin; see :func:`sipnav.servo.fusion.probe_twist_to_base`).
"""

from __future__ import annotations

import site
import sysconfig
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..end_effector import EndEffector

__all__ = ["PandaKinematics", "PANDA_ACCEL_LIMITS", "PANDA_JERK_LIMITS", "PANDA_READY_Q", "panda_urdf_path"]

#: Franka Panda joint acceleration limits [rad/s^2] (Franka Control Interface documentation).
PANDA_ACCEL_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
#: Franka Panda joint jerk limits [rad/s^3] (Franka documentation, "Limits for Panda").
PANDA_JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])

#: The Panda's "ready" configuration: flange pointing down in front of the base.
PANDA_READY_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

_URDF_REL = Path("cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf")


@lru_cache(maxsize=1)
def panda_urdf_path() -> Path:
    """Path of the Panda URDF shipped by the ``example-robot-data`` package."""
    roots = [sysconfig.get_paths()["purelib"], *site.getsitepackages()]
    for root in roots:
        path = Path(root) / _URDF_REL
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"Panda URDF {str(_URDF_REL)!r} not found under {roots}; install the 'example-robot-data' package"
    )


@lru_cache(maxsize=1)
def _arm_model() -> pin.Model:
    full = pin.buildModelFromUrdf(str(panda_urdf_path()))
    lock = [full.getJointId(name) for name in ("panda_finger_joint1", "panda_finger_joint2")]
    return pin.buildReducedModel(full, lock, pin.neutral(full))


class PandaKinematics:
    """Forward kinematics and probe-frame Jacobian of a Panda carrying the A-SEE probe.

    Parameters
    ----------
    end_effector: the probe mount (``T_flange_probe``).
    """

    FLANGE = "panda_link8"

    def __init__(self, end_effector: EndEffector | None = None) -> None:
        self.end_effector = end_effector or EndEffector()
        self.model = _arm_model().copy()
        flange = self.model.getFrameId(self.FLANGE)
        parent_joint = self.model.frames[flange].parentJoint
        placement = self.model.frames[flange].placement * pin.SE3(self.end_effector.T_flange_probe)
        self.probe_frame = self.model.addFrame(pin.Frame("probe", parent_joint, flange, placement, pin.FrameType.OP_FRAME))
        self.flange_frame = flange
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.dq_max = self.model.velocityLimit.copy()
        self.ddq_max = PANDA_ACCEL_LIMITS.copy()
        self.dddq_max = PANDA_JERK_LIMITS.copy()
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def check_q(self, q: np.ndarray) -> np.ndarray:
        """Validate a joint vector ``(7,)`` [rad]."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,) or not np.isfinite(q).all():
            raise ValueError(f"q must be a finite ({self.nq},) joint vector [rad], got {q!r}")
        return q

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_base_flange, T_base_probe)``, both ``(4, 4)``, at joints ``q: (7,)``."""
        q = self.check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.flange_frame)
        pin.updateFramePlacement(self.model, self.data, self.probe_frame)
        return self.data.oMf[self.flange_frame].homogeneous.copy(), self.data.oMf[self.probe_frame].homogeneous.copy()

    def probe_pose(self, q: np.ndarray) -> np.ndarray:
        """``T_base_probe (4, 4)`` at ``q``."""
        return self.fk(q)[1]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Probe Jacobian ``(6, 7)``, LOCAL_WORLD_ALIGNED (probe origin, base axes)."""
        q = self.check_q(q)
        return pin.computeFrameJacobian(self.model, self.data, q, self.probe_frame, pin.LOCAL_WORLD_ALIGNED)

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_base_probe (4, 4), J (6, 7))`` with one kinematics pass (the 1 kHz hot path)."""
        return self.pose_and_jacobian_unchecked(self.check_q(q))

    def pose_and_jacobian_unchecked(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose_and_jacobian` for a ``q`` the caller has already validated.

        The last result is cached (one entry, keyed by the exact joint values):
        the loop, the controller and the supervisor ask for the same ``q`` in one
        step. The arrays returned are read-only.
        """
        key = np.asarray(q, dtype=float).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        J = pin.computeFrameJacobian(self.model, self.data, q, self.probe_frame, pin.LOCAL_WORLD_ALIGNED)
        # updateFramePlacement returns the updated placement (data.oMf[probe]), and .homogeneous makes a new array:
        # no copy needed (reading it back through data.oMf[...] and copying cost twice as much)
        T = pin.updateFramePlacement(self.model, self.data, self.probe_frame).homogeneous
        T.setflags(write=False)
        J.setflags(write=False)
        self._cache = (key, T, J)
        return T, J

    def inverse_kinematics(
        self,
        T_target: np.ndarray,
        q0: np.ndarray | None = None,
        tol: float = 1e-9,
        max_iter: int = 500,
        damping: float = 1e-6,
    ) -> np.ndarray:
        """Joint vector placing the probe at ``T_target (4, 4)`` (damped Gauss-Newton on SE(3)).

        Starts from ``q0`` (default: the ready pose). Raises ``ValueError`` if the
        target is not reached within ``max_iter`` iterations or only outside the
        joint limits.
        """
        T_target = np.asarray(T_target, dtype=float)
        if T_target.shape != (4, 4) or not np.all(np.isfinite(T_target)):
            raise ValueError(f"T_target must be a finite (4, 4) matrix, got {T_target!r}")
        target = pin.SE3(T_target)
        q = self.check_q(PANDA_READY_Q if q0 is None else q0).copy()
        for _ in range(max_iter):
            pin.forwardKinematics(self.model, self.data, q)
            pin.updateFramePlacement(self.model, self.data, self.probe_frame)
            err = pin.log6(self.data.oMf[self.probe_frame].actInv(target)).vector  # in probe (LOCAL) frame
            if float(err @ err) < tol:
                break
            J = pin.computeFrameJacobian(self.model, self.data, q, self.probe_frame, pin.LOCAL)
            dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
            q = np.clip(pin.integrate(self.model, q, dq), self.q_min, self.q_max)
        else:
            raise ValueError(f"inverse_kinematics: target not reached (residual {np.linalg.norm(err):.2e})")
        return q
