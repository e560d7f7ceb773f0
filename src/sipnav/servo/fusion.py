"""Twist fusion (paper Eq. 10), base-frame mapping (Eq. 11) and joint velocities (Eq. 12)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _kernels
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


def _fuse(normal: LawOutput, ibvs: LawOutput, force: LawOutput, axial_owner: str = "force") -> list[float]:
    """:func:`fuse_twists` as a list of 6 floats (the same additions)."""
    n, i, f = normal.twist, ibvs.twist, force.twist
    return [float(i[0]), 0.0, float(f[2]) + (float(i[2]) if axial_owner == "sum" else 0.0), float(n[3]),
            float(n[4]) + float(i[4]), 0.0]


def _limit(tw: list[float], limits: FusionLimits) -> list[float]:
    """:func:`limit_twist` on a list of 6 floats, in place (the same scalings); returns it."""
    v = math.sqrt(tw[0] * tw[0] + tw[1] * tw[1] + tw[2] * tw[2])
    w = math.sqrt(tw[3] * tw[3] + tw[4] * tw[4] + tw[5] * tw[5])
    if v > limits.max_linear_m_s:
        k = limits.max_linear_m_s / v
        tw[0], tw[1], tw[2] = tw[0] * k, tw[1] * k, tw[2] * k
    if w > limits.max_angular_rad_s:
        k = limits.max_angular_rad_s / w
        tw[3], tw[4], tw[5] = tw[3] * k, tw[4] * k, tw[5] * k
    return tw


_I4 = np.eye(4)


def joint_velocity(J: np.ndarray, twist_b: np.ndarray, dq_max: np.ndarray, limits: FusionLimits) -> np.ndarray:
    """Eq. (12) with damping: ``dq = J^+ twist_b`` scaled uniformly into the joint velocity limits.

    ``J^+ = J^T (J J^T + lambda^2 I)^-1`` with ``lambda^2 = lambda_max^2 (1 - (s_min / epsilon)^2)``
    when the smallest singular value ``s_min < epsilon`` (Nakamura / Chiaverini), else the
    plain Moore-Penrose pseudo-inverse.
    """
    J = np.asarray(J, dtype=float)
    twist_b = np.asarray(twist_b, dtype=float)
    dq_max = np.asarray(dq_max, dtype=float)
    if J.ndim != 2 or J.shape[0] != 6 or twist_b.shape != (6,) or dq_max.shape != (J.shape[1],):
        return _joint_velocity_np(J, twist_b, dq_max, limits)  # the general form (any shapes NumPy takes)
    return _joint_velocity_probe(np.ascontiguousarray(J), _I4, twist_b.tolist(), np.ascontiguousarray(dq_max),
                                 limits)[0]


def _joint_velocity_probe(J: np.ndarray, T_base_probe: np.ndarray, twist_p: list[float], dq_max: np.ndarray,
                          limits: FusionLimits) -> tuple[np.ndarray, bool | None]:
    """:func:`joint_velocity` of the base twist that :func:`probe_twist_to_base` makes of ``twist_p`` (6 floats), in
    one kernel (float64 ``J (6, n)``, ``T_base_probe (4, 4)``, ``dq_max (n,)``), and whether all of it is finite
    (None: not known, the NumPy form answered)."""
    out = np.empty(J.shape[1])
    code = _kernels.joint_velocity_kernel(J, T_base_probe, *twist_p, dq_max, limits.dls_epsilon**2,
                                          limits.dls_lambda_max**2, out)
    if code == _kernels.JV_OK:
        return out, True
    if code == _kernels.JV_NONFINITE_DQ:
        return out, False
    if code == _kernels.JV_NONFINITE_JJT:
        raise np.linalg.LinAlgError("Eigenvalues did not converge")  # as NumPy's eigvalsh on a non-finite J J^T
    return _joint_velocity_np(J, probe_twist_to_base(T_base_probe, np.array(twist_p)), dq_max, limits), None


def _joint_velocity_np(J: np.ndarray, twist_b: np.ndarray, dq_max: np.ndarray, limits: FusionLimits) -> np.ndarray:
    """:func:`joint_velocity` in NumPy (any shapes)."""
    JJt = J @ J.T
    lam2 = _damping(J, limits.dls_epsilon, limits.dls_lambda_max, JJt)
    if lam2 > 0:
        JJt = JJt + lam2 * np.eye(JJt.shape[0])
    dq = J.T @ np.linalg.solve(JJt, twist_b)
    ratio = float((np.abs(dq) / dq_max).max())
    if ratio > 1.0:
        dq = dq / ratio
    return dq
