"""Twist fusion (paper Eq. 10), base-frame mapping (Eq. 11) and joint velocities (Eq. 12)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import LawOutput

__all__ = ["FusionLimits", "fuse_twists", "probe_twist_to_base", "paper_eq11", "joint_velocity"]


@dataclass(frozen=True)
class FusionLimits:
    """Speed limits and damping of the joint-space mapping.

    Attributes
    ----------
    max_linear_m_s: probe linear speed limit (the twist is scaled down to it).
    max_angular_rad_s: probe angular speed limit.
    dls_epsilon: smallest singular value of J below which damping starts.
    dls_lambda_max: damping at a singularity.
    axial_owner: who commands the probe's z velocity: ``"force"`` (the force
        loop alone; IBVS's v_z is dropped so the two loops do not fight over
        depth when the template's anatomy is at another depth than the
        subject's) or ``"sum"`` (Eq. 10 literally).
    """

    max_linear_m_s: float = 0.04
    max_angular_rad_s: float = 0.5
    dls_epsilon: float = 0.05
    dls_lambda_max: float = 0.05
    axial_owner: str = "force"

    def __post_init__(self) -> None:
        for key in ("max_linear_m_s", "max_angular_rad_s", "dls_epsilon", "dls_lambda_max"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FusionLimits: {key}={v!r} must be > 0")
        if self.axial_owner not in ("force", "sum"):
            raise ValueError(f"FusionLimits: axial_owner={self.axial_owner!r}, expected 'force' or 'sum'")


def fuse_twists(normal: LawOutput, ibvs: LawOutput, force: LawOutput, axial_owner: str = "force") -> np.ndarray:
    """Eq. (10): out-of-plane rotation (A-SEE w_x) + in-plane rotation (A-SEE w_y + IBVS)
    + IBVS in-plane translation + force v_z. Returns the ``(6,)`` probe-frame twist.

    Invalid inputs must be handled by the caller (see :class:`~sipnav.servo.controller.ServoController`).
    """
    out = np.zeros(6)
    out[3] = normal.twist[3]
    out[4] = normal.twist[4] + ibvs.twist[4]
    out[0] = ibvs.twist[0]
    out[2] = force.twist[2] + (ibvs.twist[2] if axial_owner == "sum" else 0.0)
    return out


def probe_twist_to_base(T_base_probe: np.ndarray, twist_p: np.ndarray) -> np.ndarray:
    """Eq. (11) in sipnav's convention: probe-frame twist -> base axes, same point (probe origin).

    ``[v^b; w^b] = diag(R, R) [v^p; w^p]``, matching the LOCAL_WORLD_ALIGNED
    Jacobian of :class:`sipnav.robot.PandaKinematics`.
    """
    R = T_base_probe[:3, :3]
    return np.concatenate([R @ twist_p[:3], R @ twist_p[3:]])


def paper_eq11(T_base_probe: np.ndarray, twist_p: np.ndarray) -> np.ndarray:
    """Eq. (11) as printed: ``[[R, [p]], [0, R]] [v^p; w^p]`` (kept for comparison only).

    The correct twist referred to the base origin is ``[[R, [p] R], [0, R]]``
    (the adjoint); the printed block ``[p]`` omits ``R``. Neither matches a
    LOCAL_WORLD_ALIGNED Jacobian, whose reference point is the probe origin.
    """
    import pinocchio as pin

    R = T_base_probe[:3, :3]
    p = T_base_probe[:3, 3]
    M = np.zeros((6, 6))
    M[:3, :3] = R
    M[:3, 3:] = pin.skew(p)
    M[3:, 3:] = R
    return M @ twist_p


def _damping(J: np.ndarray, epsilon: float, lambda_max: float, JJt: np.ndarray | None = None) -> float:
    """``lambda^2 = lambda_max^2 (1 - (s_min / epsilon)^2)`` when ``s_min < epsilon``, else 0 (``JJt``: ``J J^T``
    if the caller has it)."""
    s_min2 = max(float(np.linalg.eigvalsh(J @ J.T if JJt is None else JJt)[0]), 0.0)
    return lambda_max**2 * (1.0 - s_min2 / epsilon**2) if s_min2 < epsilon**2 else 0.0


def limit_twist(twist: np.ndarray, limits: FusionLimits) -> np.ndarray:
    """Scale linear and angular parts down to the speed limits (direction kept)."""
    out = twist.copy()
    v, w = math.sqrt(float(out[:3] @ out[:3])), math.sqrt(float(out[3:] @ out[3:]))
    if v > limits.max_linear_m_s:
        out[:3] *= limits.max_linear_m_s / v
    if w > limits.max_angular_rad_s:
        out[3:] *= limits.max_angular_rad_s / w
    return out


def joint_velocity(J: np.ndarray, twist_b: np.ndarray, dq_max: np.ndarray, limits: FusionLimits) -> np.ndarray:
    """Eq. (12) with damping: ``dq = J^+ twist_b`` scaled uniformly into the joint velocity limits.

    ``J^+ = J^T (J J^T + lambda^2 I)^-1`` with ``lambda^2 = lambda_max^2 (1 - (s_min / epsilon)^2)``
    when the smallest singular value ``s_min < epsilon`` (Nakamura / Chiaverini), else the
    plain Moore-Penrose pseudo-inverse.
    """
    JJt = J @ J.T
    lam2 = _damping(J, limits.dls_epsilon, limits.dls_lambda_max, JJt)
    if lam2 > 0:
        JJt = JJt + lam2 * np.eye(JJt.shape[0])
    dq = J.T @ np.linalg.solve(JJt, twist_b)
    ratio = float((np.abs(dq) / dq_max).max())
    if ratio > 1.0:
        dq = dq / ratio
    return dq
