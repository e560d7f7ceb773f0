"""Fused numeric kernels of the 1 kHz control step (numba, compiled on first use and cached on disk).

Each kernel computes exactly what the NumPy code it replaces computed, in the same order of
operations where the order decides the result (element-wise scalings, maxima, comparisons); sums
and products of small matrices may differ from NumPy's BLAS in the last bits. The calling code
validates shapes and writes the messages; these only do arithmetic on float64 arrays:

- :func:`joint_velocity_kernel`: Eq. (11) base mapping, Eq. (12) damped pseudo-inverse, the uniform
  scaling into the joint velocity limits (:func:`sipnav.servo.fusion.joint_velocity`).
- :func:`limiter_kernel`: one sample of :class:`sipnav.servo.limiter.JointMotionLimiter`.
- :func:`envelope_kernel`: the supervisor's envelope (joint velocity, probe speed, joint positions,
  workspace) (:meth:`sipnav.servo.supervisor.Supervisor._envelope`).
- :func:`probe_twist_kernel`: the probe-frame twist a joint velocity realises at a pose.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["bounded2", "envelope_kernel", "joint_velocity_kernel", "limiter_kernel", "log3", "probe_twist_kernel"]

_EPS = float(np.finfo(float).eps)
#: pinocchio's TaylorSeriesExpansion<double>::precision<2>(): eps^(1/3).
_PREC2 = math.pow(_EPS, 1.0 / 3.0)

# Return codes of joint_velocity_kernel
JV_OK, JV_NONFINITE_JJT, JV_NONFINITE_DQ, JV_SHAPES = 0, 1, 2, 3
# limiter_kernel
LIM_OK, LIM_NONFINITE, LIM_SHAPES = 0, 1, 2
# envelope_kernel: -1 passes, 0..n-1 the first joint at its position limit, WORKSPACE the workspace bound
ENVELOPE_OK, ENVELOPE_WORKSPACE, ENVELOPE_SHAPES = -1, 1000, 1001


@numba.njit(cache=True, nogil=True)
def _cholesky_inplace(A, n):
    """Lower Cholesky factor of ``A (n, n)`` in place; False if ``A`` is not (numerically) positive definite."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:  # also NaN
            return False
        d = math.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / d
    return True


@numba.njit(cache=True, nogil=True, inline="always")
def _matvec(A, x, out):
    """``out = A x`` (each entry summed over the columns in order)."""
    for i in range(A.shape[0]):
        s = 0.0
        for k in range(A.shape[1]):
            s += A[i, k] * x[k]
        out[i] = s


@numba.njit(cache=True, nogil=True)
def joint_velocity_kernel(J, T, v0, v1, v2, w0, w1, w2, dq_max, eps2, lam_max2, out):
    """``out (n,)`` = ``J^+ diag(R, R) [v; w]`` (damped when ``s_min^2 = lambda_min(J J^T) < eps2``), scaled
    uniformly into ``dq_max``, for ``J (6, n)`` and the probe-frame twist ``[v; w]``; ``R`` of ``T_base_probe
    (4, 4)``. Returns :data:`JV_OK`; :data:`JV_NONFINITE_JJT` (``out`` untouched) where ``J J^T`` is not finite
    (NumPy's eigvalsh raises there); :data:`JV_NONFINITE_DQ` where an entry of ``out`` is not finite;
    :data:`JV_SHAPES` (``out`` untouched) where ``J`` is not ``(6, n)`` or ``dq_max``, ``out`` not ``(n,)``."""
    m, n = J.shape
    if m != 6 or dq_max.shape[0] != n or out.shape[0] != n:
        return JV_SHAPES
    tb = np.empty(m)
    for i in range(3):
        tb[i] = T[i, 0] * v0 + T[i, 1] * v1 + T[i, 2] * v2
        tb[3 + i] = T[i, 0] * w0 + T[i, 1] * w1 + T[i, 2] * w2
    A = np.empty((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            A[i, j] = s
            A[j, i] = s
    for i in range(m):
        for j in range(m):
            if not math.isfinite(A[i, j]):
                return JV_NONFINITE_JJT
    # damping: lambda^2 = lambda_max^2 (1 - s_min^2 / eps^2) where s_min^2 < eps^2. J J^T - eps^2 I positive
    # definite <=> s_min^2 > eps^2 (no damping); only otherwise is the smallest eigenvalue itself needed.
    C = A.copy()
    for i in range(m):
        C[i, i] -= eps2
    lam2 = 0.0
    if not _cholesky_inplace(C, m):
        s_min2 = max(np.linalg.eigvalsh(A)[0], 0.0)
        if s_min2 < eps2:
            lam2 = lam_max2 * (1.0 - s_min2 / eps2)
    if lam2 > 0:
        for i in range(m):
            A[i, i] = A[i, i] + lam2
    # solve (J J^T + lambda^2 I) y = twist_b: symmetric positive definite (lambda_min >= eps^2 in both cases)
    if not _cholesky_inplace(A, m):  # not reached for a finite J; as a guard, a non-finite answer
        for k in range(n):
            out[k] = math.nan
        return JV_NONFINITE_DQ
    y = np.empty(m)
    for i in range(m):
        s = tb[i]
        for k in range(i):
            s -= A[i, k] * y[k]
        y[i] = s / A[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= A[k, i] * y[k]
        y[i] = s / A[i, i]
    ratio = -math.inf
    for k in range(n):
        s = 0.0
        for i in range(m):
            s += J[i, k] * y[i]
        out[k] = s
        r = abs(s) / dq_max[k]
        if r > ratio or r != r:  # NaN propagates, as in NumPy's max
            ratio = r
    if ratio > 1.0:
        for k in range(n):
            out[k] = out[k] / ratio
    for k in range(n):
        if not math.isfinite(out[k]):
            return JV_NONFINITE_DQ
    return JV_OK


@numba.njit(cache=True, nogil=True)
def limiter_kernel(target, dq, ddq, dq_max, ddq_max, dddq_max, dt, tau, snap, out):
    """One :meth:`JointMotionLimiter.step`: updates ``dq``, ``ddq`` in place and writes the command to ``out``.
    Returns :data:`LIM_OK`, or (nothing changed) :data:`LIM_NONFINITE` where ``target`` is not finite,
    :data:`LIM_SHAPES` where the arrays do not all have ``target``'s length."""
    n = target.shape[0]
    if (dq.shape[0] != n or ddq.shape[0] != n or dq_max.shape[0] != n or ddq_max.shape[0] != n
            or dddq_max.shape[0] != n or out.shape[0] != n):
        return LIM_SHAPES
    for k in range(n):
        if not math.isfinite(target[k]):
            return LIM_NONFINITE
    tgt = np.empty(n)
    over = -math.inf
    for k in range(n):
        tgt[k] = target[k]
        over = max(over, abs(target[k]) / dq_max[k])
    if over > 1.0:
        for k in range(n):
            tgt[k] = tgt[k] / over
    a_des = np.empty(n)
    s = 1.0
    for k in range(n):
        a_des[k] = (tgt[k] - dq[k]) / tau
        s = max(s, abs(a_des[k]) / ddq_max[k])
    step = np.empty(n)
    r = 1.0
    for k in range(n):
        a_des[k] = a_des[k] / s
        step[k] = a_des[k] - ddq[k]
        r = max(r, abs(step[k]) / (dddq_max[k] * dt))
    gap, acc = 0.0, 0.0
    for k in range(n):
        ddq[k] = ddq[k] + step[k] / r
        dq[k] = dq[k] + ddq[k] * dt
        gap = max(gap, abs(dq[k] - tgt[k]))
        acc = max(acc, abs(ddq[k]) / ddq_max[k])
    if gap < snap and acc < 1e-3:
        for k in range(n):
            dq[k] = tgt[k]
            ddq[k] = 0.0
    for k in range(n):
        out[k] = dq[k]
    return LIM_OK


@numba.njit(cache=True, nogil=True)
def probe_twist_kernel(J, T, dq, out):
    """``out (6,)``: the probe-frame twist ``[R^T v; R^T w]`` of ``[v; w] = J dq`` (``R`` of ``T (4, 4)``)."""
    v = np.empty(J.shape[0])
    _matvec(J, dq, v)
    for i in range(3):
        out[i] = T[0, i] * v[0] + T[1, i] * v[1] + T[2, i] * v[2]
        out[3 + i] = T[0, i] * v[3] + T[1, i] * v[4] + T[2, i] * v[5]


@numba.njit(cache=True, nogil=True)
def _theta_axis(i0, val, R, axis):
    """pinocchio's internal::compute_theta_axis<i0> (log3 near pi)."""
    i1, i2 = (i0 + 1) % 3, (i0 + 2) % 3
    s = math.sqrt(val + _EPS + _EPS * _EPS) * (1.0 if R[i2, i1] >= R[i1, i2] else -1.0)
    axis[i0] = s / 2.0
    axis[i1] = 1.0 / (2.0 * s) * (R[i1, i0] + R[i0, i1])
    axis[i2] = 1.0 / (2.0 * s) * (R[i2, i0] + R[i0, i2])
    w = 1.0 / (2.0 * s) * (R[i2, i1] - R[i1, i2])
    nrm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    angle = 2.0 * math.atan2(nrm, w)
    for k in range(3):
        axis[k] = axis[k] / nrm
    return angle


@numba.njit(cache=True, nogil=True)
def log3(R, out):
    """``out (3,)``: pinocchio's ``log3(R)`` of a rotation ``R (3, 3)`` (its algorithm: renormalised ``R``,
    Taylor expansions near 0, the diagonal form near pi)."""
    Rn = np.empty((3, 3))
    n0 = math.sqrt(R[0, 0] * R[0, 0] + R[1, 0] * R[1, 0] + R[2, 0] * R[2, 0])
    n1 = math.sqrt(R[0, 1] * R[0, 1] + R[1, 1] * R[1, 1] + R[2, 1] * R[2, 1])
    for i in range(3):
        Rn[i, 0] = R[i, 0] / n0
        Rn[i, 1] = R[i, 1] / n1
    # col2 = col0 x col1; col0 = col1 x col2
    Rn[0, 2] = Rn[1, 0] * Rn[2, 1] - Rn[2, 0] * Rn[1, 1]
    Rn[1, 2] = Rn[2, 0] * Rn[0, 1] - Rn[0, 0] * Rn[2, 1]
    Rn[2, 2] = Rn[0, 0] * Rn[1, 1] - Rn[1, 0] * Rn[0, 1]
    c0, c1, c2 = (Rn[1, 1] * Rn[2, 2] - Rn[2, 1] * Rn[1, 2], Rn[2, 1] * Rn[0, 2] - Rn[0, 1] * Rn[2, 2],
                  Rn[0, 1] * Rn[1, 2] - Rn[1, 1] * Rn[0, 2])
    Rn[0, 0], Rn[1, 0], Rn[2, 0] = c0, c1, c2
    tr = Rn[0, 0] + Rn[1, 1] + Rn[2, 2]
    cos_value = (tr - 1.0) / 2.0
    prec = _PREC2
    if cos_value >= -1.0 + prec:
        acos_expansion = math.sqrt(2.0 * (1.0 - cos_value) + _EPS * _EPS)
        if tr <= 3.0 - prec:
            theta = math.acos(cos_value) if tr >= -1.0 + prec else math.pi - acos_expansion
        else:
            theta = acos_expansion
        a0 = 0.5 * (Rn[2, 1] - Rn[1, 2])
        a1 = 0.5 * (Rn[0, 2] - Rn[2, 0])
        a2 = 0.5 * (Rn[1, 0] - Rn[0, 1])
        n2 = a0 * a0 + a1 * a1 + a2 * a2
        t = theta / math.sin(theta) if theta >= prec else 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0
        out[0], out[1], out[2] = t * a0, t * a1, t * a2
        return
    val = np.empty(3)
    for k in range(3):
        val[k] = 2.0 * Rn[k, k] - tr + 1.0
    i0 = (0 if val[0] >= val[2] else 2) if val[0] >= val[1] else (1 if val[1] >= val[2] else 2)
    axis = np.empty(3)
    theta = _theta_axis(i0, val[i0], Rn, axis)
    for k in range(3):
        out[k] = theta * axis[k]


@numba.njit(cache=True, nogil=True)
def envelope_kernel(dq_in, J, T, q, dq_max, q_min, q_max, T_start, params, workspace, out):
    """The supervisor's envelope on ``dq_in (n,)`` at ``q`` (``T``, ``J`` its pose and Jacobian): ``out`` gets the
    scaled joint velocities. Returns :data:`ENVELOPE_OK`, the index of the first joint at its position limit
    (``out`` then undefined), :data:`ENVELOPE_WORKSPACE`, or :data:`ENVELOPE_SHAPES` where ``J`` is not
    ``(6, n)`` or a vector not ``(n,)``.

    ``params``: ``[joint_velocity_fraction, max_linear, max_angular, horizon_s, joint_margin_rad, workspace_m,
    workspace_rad]``; ``workspace``: check the workspace bound around ``T_start``."""
    jvf, max_linear, max_ang, h, margin, ws_m, ws_rad = (params[0], params[1], params[2], params[3], params[4],
                                                         params[5], params[6])
    m, n = J.shape
    if (m != 6 or dq_in.shape[0] != n or q.shape[0] != n or dq_max.shape[0] != n or q_min.shape[0] != n
            or q_max.shape[0] != n or out.shape[0] != n):
        return ENVELOPE_SHAPES
    ratio = -math.inf
    for k in range(n):
        r = abs(dq_in[k]) / (jvf * dq_max[k])
        if r > ratio or r != r:
            ratio = r
    for k in range(n):
        out[k] = dq_in[k] / ratio if ratio > 1.0 else dq_in[k]
    v = np.empty(m)
    _matvec(J, out, v)
    a = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) / max_linear
    b = math.sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5]) / max_ang
    scale = a  # Python's max(a, b, 1.0): the first of the largest, NaN kept only in front
    if b > scale:
        scale = b
    if 1.0 > scale:
        scale = 1.0
    for k in range(n):
        out[k] = out[k] / scale
    for k in range(n):
        q_next = q[k] + out[k] * h
        if (q_next < q_min[k] + margin and out[k] < 0) or (q_next > q_max[k] - margin and out[k] > 0):
            return k
    if workspace:
        _matvec(J, out, v)  # the scaled command's twist
        Rba = np.empty((3, 3))  # R_b R_a^T
        for i in range(3):
            for j in range(3):
                Rba[i, j] = T[i, 0] * T_start[j, 0] + T[i, 1] * T_start[j, 1] + T[i, 2] * T_start[j, 2]
        w = np.empty(3)
        log3(Rba, w)
        now_r = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        d0, d1, d2 = T[0, 3] - T_start[0, 3], T[1, 3] - T_start[1, 3], T[2, 3] - T_start[2, 3]
        now_t = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        e0, e1, e2 = d0 + v[0] * h, d1 + v[1] * h, d2 + v[2] * h
        next_t = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if now_r > 1e-9:
            if now_r > 1e-12:
                rate = (w[0] / now_r) * v[3] + (w[1] / now_r) * v[4] + (w[2] / now_r) * v[5]
            else:
                rate = 0.0
        else:
            rate = math.sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5])
        next_r = now_r + rate * h
        if (next_t > ws_m and next_t > now_t) or (next_r > ws_rad and next_r > now_r):
            return ENVELOPE_WORKSPACE
    return ENVELOPE_OK


@numba.njit(cache=True, nogil=True)
def bounded2(a, b):
    """Whether every entry of ``a`` and ``b`` is at most 1e300 in magnitude (so finite, and so is any sum of a
    few of them: NaN and +-inf fail)."""
    for k in range(a.shape[0]):
        if not abs(a[k]) <= 1e300:
            return False
    for k in range(b.shape[0]):
        if not abs(b[k]) <= 1e300:
            return False
    return True


_warm = False


def warm_up() -> None:
    """Compile (first run on a machine, then loaded from numba's on-disk cache) every kernel for the array types
    the control step passes them, so that no control step pays for it. Idempotent; called by
    :class:`~sipnav.servo.ServoController`."""
    global _warm
    if _warm:
        return
    J, T = 0.1 * np.ones((6, 7)) + np.eye(6, 7), np.eye(4)
    J_ro, T_ro = J.copy(), T.copy()  # the kinematics' cached pose and Jacobian are read-only
    J_ro.setflags(write=False)
    T_ro.setflags(write=False)
    v7, out7, out6, out3 = np.full(7, 0.1), np.empty(7), np.empty(6), np.empty(3)
    for Jx, Tx in ((J_ro, T_ro), (J, T)):  # the control step's; joint_velocity()'s on caller arrays
        joint_velocity_kernel(Jx, Tx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, v7, 0.0025, 0.0025, out7)
    probe_twist_kernel(J_ro, T_ro, v7, out6)
    params = np.array([0.9, 0.05, 0.6, 0.02, 0.02, 0.04, 0.35])
    envelope_kernel(v7, J_ro, T_ro, v7, v7, -v7, v7, T, params, True, out7)
    limiter_kernel(v7, np.zeros(7), np.zeros(7), v7, v7, v7, 1e-3, 4e-3, 1e-6, out7)
    log3(np.eye(3), out3)
    bounded2(v7, v7)
    _warm = True
