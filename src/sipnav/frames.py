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

import math

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T",
    "inv_T",
    "rot_x",
    "rot_y",
    "rot_z",
    "skew",
    "adjoint",
    "pose_error",
    "pose_distance",
]


def make_T(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform from a rotation ``R: (3, 3)`` and translation ``p: (3,)`` [m]."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a homogeneous transform ``T: (4, 4)``."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about x by ``angle`` [rad]."""
    return Rotation.from_rotvec([angle, 0.0, 0.0]).as_matrix()


def rot_y(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about y by ``angle`` [rad]."""
    return Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix()


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about z by ``angle`` [rad]."""
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


def skew(p: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[p]`` with ``[p] @ q == cross(p, q)``."""
    x, y, z = p
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """Twist adjoint ``(6, 6)`` mapping a body twist of ``b`` to frame ``a``.

    For a twist ``[v; w]`` of frame ``b`` expressed in ``b`` (velocity of the
    origin of ``b``), ``adjoint(T_a_b) @ twist`` is the same motion expressed
    in ``a`` with the velocity of the point at ``a``'s origin (spatial twist).
    """
    R = T_a_b[:3, :3]
    p = T_a_b[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(p) @ R
    Ad[3:, 3:] = R
    return Ad


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation [m] and rotation angle [rad] between two poses ``(4, 4)``."""
    dp = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    cos = 0.5 * (float(np.trace(T_b[:3, :3] @ T_a[:3, :3].T)) - 1.0)
    return dp, math.acos(min(1.0, max(-1.0, cos)))


def pose_error(T_ref: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation [m] and rotation-vector [rad] error of ``T`` from ``T_ref``.

    Both are expressed in the frame the poses are given in (e.g. base):
    ``dp = p - p_ref`` and ``dr`` the rotation vector of ``R @ R_ref.T``.
    Returns ``(dp: (3,), dr: (3,))``.
    """
    dp = T[:3, 3] - T_ref[:3, 3]
    dr = Rotation.from_matrix(T[:3, :3] @ T_ref[:3, :3].T).as_rotvec()
    return dp, dr
