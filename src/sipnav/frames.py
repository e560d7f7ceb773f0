"""Coordinate frames and rigid-body helpers used everywhere in sipnav.

Every pose is a 4x4 homogeneous matrix named ``T_a_b``: the pose of frame ``b``
expressed in frame ``a``, so ``p_a = T_a_b @ p_b`` and
``T_base_probe = T_base_flange @ T_flange_probe`` reads right. Units are SI
(metres, radians) inside the library; millimetres and degrees only appear at the
edges (config files, CLI, reports) and carry ``_mm`` / ``_deg`` in their names.

Frames
------
base   ``{F_b}``  Franka Panda base (link0). z up, x forward, y to the left.
flange ``{F_f}``  Panda link8 flange, where the end-effector is mounted.
probe  ``{F_p}``  Ultrasound probe tip: origin at the centre of the convex face
                  (apex of the arc, on the beam axis). z along the central beam,
                  into the body; x along the transducer array (the image's
                  lateral axis, "in-plane"); y = z x x, the elevation axis
                  ("out-of-plane").
chest  ``{F_c}``  Virtual subject: origin on the skin at the standardized imaging
                  plane (SIP), centred in an intercostal space. x (``u``) along
                  the cranio-caudal axis, y (``v``) lateral along the ribs, z
                  out of the body (the outward skin normal at the origin).
image             Pixel grid of the scan-converted B-mode image: column index
                  grows with probe x, row index grows with probe z (depth). See
                  :class:`sipnav.sim.probe.ImageGeometry` for the exact mapping.

Twists are ``(6,)`` arrays ordered ``[vx, vy, vz, wx, wy, wz]`` in m/s and rad/s;
every function that takes one says in which frame and about which point.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = [
    "make_T",
    "inv_T",
    "rot_x",
    "rot_y",
    "rot_z",
    "pose_error",
    "pose_distance",
]

# Rigid-body algebra is pinocchio's (``pin.SE3``, ``pin.log3``, ``pin.skew``, ``SE3.action`` for the
# twist adjoint); these helpers only keep the library's 4x4-array convention at the call sites.


def make_T(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform ``(4, 4)`` from a rotation ``R: (3, 3)`` and translation ``p: (3,)`` [m]."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse ``(4, 4)`` of a homogeneous transform ``T: (4, 4)`` (``pin.SE3.inverse``)."""
    return pin.SE3(np.asarray(T, dtype=float)).inverse().homogeneous


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about x by ``angle`` [rad]."""
    return pin.utils.rotate("x", float(angle))


def rot_y(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about y by ``angle`` [rad]."""
    return pin.utils.rotate("y", float(angle))


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about z by ``angle`` [rad]."""
    return pin.utils.rotate("z", float(angle))


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation [m] and rotation angle [rad] between two poses ``(4, 4)``."""
    dp = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    return dp, float(np.linalg.norm(pin.log3(T_b[:3, :3] @ T_a[:3, :3].T)))


def pose_error(T_ref: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation [m] and rotation-vector [rad] error of ``T`` from ``T_ref``.

    Both are expressed in the frame the poses are given in (e.g. base):
    ``dp = p - p_ref`` and ``dr = log3(R @ R_ref.T)``, the rotation vector.
    Returns ``(dp: (3,), dr: (3,))``.
    """
    dp = T[:3, 3] - T_ref[:3, 3]
    return dp, pin.log3(T[:3, :3] @ T_ref[:3, :3].T)
