"""Fused per-sample kernels of the B-mode simulator (numba).

:meth:`~sipnav.sim.bmode.BModeSimulator.polar` used to build the tissue's echo on the scan-line grid with
some sixty whole-frame NumPy passes; here one pass per scan line computes everything that depends on a
single sample and its line (tissue coordinates, ribs, layers, pleura, lung artefacts, scatterers, ground
truth), and the convolutions with the point-spread function stay with OpenCV. Narrow Gaussian terms
(fasciae, pleura, A-lines) are evaluated only where they exceed ``exp(-CUT)`` of their peak.

The formulas are those documented in :mod:`sipnav.sim.bmode` and :mod:`sipnav.sim.chest`. The chest's
geometry exists twice, as arrays (:meth:`~sipnav.sim.chest.Chest.normal_coordinates`,
:meth:`~sipnav.sim.chest.Chest.undeform_depth`, used by the sensors and the world) and as the scalar
:func:`normal_coordinates` and :func:`undeform_depth` here; ``tests/test_sim_kernels.py`` holds them equal.
The first call compiles (numba caches the machine code next to this file).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

__all__ = ["Anatomy", "CUT", "face_force", "face_indentation", "hertz_force", "lateral_blur", "normal_coordinates",
           "ray_skin_distance", "scan_labels", "skin_height", "tissue_echo", "undeform_depth"]

#: Gaussian terms are skipped where their exponent is below ``-CUT`` (relative level ``exp(-CUT)`` ~ 1e-16).
CUT = 36.0

_MASK20 = (1 << 20) - 1


class Anatomy(NamedTuple):
    """Scalars of one subject, chest and scanner preset that the tissue kernel reads (mm unless stated)."""

    a_u: float  # skin curvature terms of h(u, v) (Chest)
    a_v: float
    k_uv: float
    wall_mm: float  # chest-wall thickness T
    rib_compliance: float
    rib_spacing: float
    rib_half_w: float
    rib_half_t: float
    rib_depth: float
    rib_shadow: float
    rib_echo: float
    pleura_depth: float
    pleura_echo: float
    pleura_irregularity: float
    soft_echo: float
    lung_echo: float
    a_line: float
    fat_fraction: float
    comets_per_cm: float
    clutter: float  # settings.clutter * soft_echo
    pl_mask_half: float
    label_offset: float


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def skin_height(u, v, a_u, a_v, k_uv):
    """Undeformed skin height ``h(u, v)`` [mm] (scalar; :meth:`~sipnav.sim.chest.Chest.skin_height_mm`)."""
    return -a_u * u * u - a_v * v * v + k_uv * u * v


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def normal_coordinates(u, v, z, rise, a_u, a_v, k_uv, iterations):
    """Foot ``(u0, v0)`` on the risen skin and depth ``d`` along its normal of a chest point (scalar)."""
    u0, v0, d = u, v, 0.0
    for _ in range(iterations):
        hu = -2 * a_u * u0 + k_uv * v0
        hv = -2 * a_v * v0 + k_uv * u0
        inv_n = 1.0 / math.sqrt(1.0 + hu * hu + hv * hv)
        d = (skin_height(u0, v0, a_u, a_v, k_uv) + rise - z) * inv_n
        u0 = u - d * hu * inv_n
        v0 = v - d * hv * inv_n
    return u0, v0, d


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def undeform_depth(d_obs, delta, wall, c):
    """Undeformed depth of tissue seen at ``d_obs`` under an indentation ``delta`` (scalar)."""
    if d_obs < delta:
        return d_obs - delta
    shallow = (d_obs - delta) / (1.0 - delta * (1.0 - c) / wall)
    return shallow if shallow <= wall else d_obs - c * delta


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _point_indentation(face, n, R, p, rise, a_u, a_v, k_uv):
    """Indentation [mm] below the risen skin of the probe-frame point ``face[n]`` at the pose ``R, p``."""
    x, y, z = face[n, 0], face[n, 1], face[n, 2]
    cx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + p[0]
    cy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + p[1]
    cz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + p[2]
    return skin_height(cx, cy, a_u, a_v, k_uv) + rise - cz


@numba.njit(cache=True, nogil=True, error_model="numpy")
def face_indentation(face, R, p, rise, a_u, a_v, k_uv):
    """Indentation [mm] below the risen skin of probe-frame points ``face (N, 3)`` at the pose ``R, p`` (< 0: gap)."""
    out = np.empty(face.shape[0])
    for n in range(face.shape[0]):
        out[n] = _point_indentation(face, n, R, p, rise, a_u, a_v, k_uv)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def face_force(face, R, p, rise, a_u, a_v, k_uv, stiffness):
    """:func:`hertz_force` of :func:`face_indentation` in one pass, without the array (the force sensor's
    1 kHz path; the same operations in the same order, so the same bits)."""
    acc = 0.0
    for n in range(face.shape[0]):
        d = _point_indentation(face, n, R, p, rise, a_u, a_v, k_uv)
        if d > 0:
            acc += d * math.sqrt(d)
    return stiffness * acc / max(face.shape[0], 1)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def ray_skin_distance(origins, directions, rise, a_u, a_v, k_uv):
    """Distance along rays ``(N, 3)`` (unit directions) to the risen skin, ``inf`` where a ray misses: the
    smallest positive root of ``h(u0 + s du, v0 + s dv) + rise - (z0 + s dz) = a s^2 + b s + c``
    (:meth:`~sipnav.sim.chest.Chest.ray_skin_distance_mm`; the same operations in the same order as its NumPy
    form, so the same bits)."""
    out = np.empty(origins.shape[0])
    for n in range(origins.shape[0]):
        u0, v0, z0 = origins[n, 0], origins[n, 1], origins[n, 2]
        du, dv, dz = directions[n, 0], directions[n, 1], directions[n, 2]
        a = -a_u * du * du - a_v * dv * dv + k_uv * du * dv
        b = -2 * a_u * u0 * du - 2 * a_v * v0 * dv + k_uv * (u0 * dv + v0 * du) - dz
        c = skin_height(u0, v0, a_u, a_v, k_uv) + rise - z0
        if abs(a) < 1e-12:  # linear
            r1, r2 = -c / b, np.inf
        else:
            disc = b * b - 4 * a * c
            if disc < 0:
                r1, r2 = np.inf, np.inf
            else:
                sq = math.sqrt(disc)
                r1, r2 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
        r1 = r1 if np.isfinite(r1) and r1 > 0 else np.inf
        r2 = r2 if np.isfinite(r2) and r2 > 0 else np.inf
        out[n] = min(r1, r2)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def hertz_force(indentation, stiffness):
    """Hertz-like axial force [N]: ``stiffness * mean(max(indentation, 0) ** 1.5)`` over the face's points."""
    acc = 0.0
    for x in indentation:
        if x > 0:
            acc += x * math.sqrt(x)
    return stiffness * acc / max(indentation.size, 1)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _speckle(values, inv_spacing, lv, ld, mu, mv, md, u, v, d):
    iu = np.int64(np.rint(u * inv_spacing[0])) & mu
    iv = np.int64(np.rint(v * inv_spacing[1])) & mv
    idd = np.int64(np.rint(d * inv_spacing[2])) & md
    return values[(iu << (lv + ld)) | (iv << ld) | idd]


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _mix(h):
    h ^= h >> 15
    h *= 0x2C1B3C6D
    h ^= h >> 12
    return h


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "arcp"})
def tissue_echo(pts, R, p, rise, slide, delta, seen, ranges, near, diffuse_gain, an, b_lines,
                spk_values, spk_inv_spacing, spk_log2, table,
                echo, haze, trans, pl_label, rs_label):
    """Fill, per scan line ``i`` and sample ``j``: ``echo`` (complex: white scatterers times the diffuse echo,
    plus the coherent specular echo), ``haze`` (the clutter), ``trans`` (two-way transmission past the ribs,
    before the beam's blur) and the ground-truth labels (0 = none).

    ``pts (L, S, 3)`` probe-frame sample points, ``R, p`` the probe pose in the chest, ``delta (L,)`` face
    indentation, ``seen (L,)`` coupled lines, ``ranges, near, diffuse_gain (S,)``.
    """
    L, S = pts.shape[0], pts.shape[1]
    lu, lv, ld = spk_log2[0], spk_log2[1], spk_log2[2]
    mu, mv, md = (1 << lu) - 1, (1 << lv) - 1, (1 << ld) - 1
    u = np.empty(S)
    v = np.empty(S)
    d = np.empty(S)
    rib_k = np.empty(S)
    du = np.empty(S)
    z_echo = np.empty(S, np.complex64)
    z_haze = np.empty(S, np.complex64)
    s_lung = np.empty(S)
    s_wall = np.empty(S)
    d_pl, wall = an.pleura_depth, an.wall_mm
    fat_end = 1.5 + an.fat_fraction * (wall - 1.5)
    fascia_depth = (fat_end, fat_end + 0.45 * (wall - fat_end), wall - 1.2)
    fascia_gain = (1.6, 0.9, 1.3)
    transmission = (1.0 - an.rib_shadow) ** 2
    rib_diffuse = (1.0 - an.rib_shadow) * 0.3 * an.soft_echo
    for i in range(L):
        # pass 1: tissue coordinates (a loop without branches: it vectorises) ...
        for j in range(S):
            x, y, z = pts[i, j, 0], pts[i, j, 1], pts[i, j, 2]
            cx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + p[0]
            cy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + p[1]
            cz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + p[2]
            uu, vv, dd = normal_coordinates(cx, cy, cz, rise, an.a_u, an.a_v, an.k_uv, 2)
            u[j], v[j], d[j] = uu, vv, undeform_depth(dd, delta[i], wall, an.rib_compliance)
            k = np.rint(uu / an.rib_spacing - 0.5)
            rib_k[j] = k
            du[j] = (uu - (k + 0.5) * an.rib_spacing) / an.rib_half_w
        # complex scatterers fixed in the tissue (0.3 x 0.5 x 0.2 mm cells), and the clutter's of the same cell:
        # gathered in a loop of their own (many loads in flight)
        for j in range(S):
            cell = _mix((np.int64(math.floor(u[j] * (1 / 0.3))) * 0x9E3779B1)
                        ^ (np.int64(math.floor(v[j] * (1 / 0.5))) * 0x85EBCA77)
                        ^ (np.int64(math.floor(d[j] * (1 / 0.2))) * 0xC2B2AE3D))
            z_echo[j] = table[cell & _MASK20]
            z_haze[j] = table[(cell + 524287) & _MASK20]
        # the speckle of the wall's streaks and of the lung, for every sample (used where they apply), in a loop of
        # their own too: in the main loop below, behind its branches, each load waited for the last
        for j in range(S):
            s_lung[j] = _speckle(spk_values, spk_inv_spacing, lv, ld, mu, mv, md, u[j] - slide, v[j] + 16.0, d[j])
            s_wall[j] = _speckle(spk_values, spk_inv_spacing, lv, ld, mu, mv, md, u[j] * 0.12, v[j] + 9.0, d[j] * 0.9)
        # ... then the first sample inside a rib, in the wall's middle and at the pleura
        first_rib, k_wall, first_pl = -1, -1, -1
        for j in range(S):
            qr = (d[j] - an.rib_depth) / an.rib_half_t
            if du[j] * du[j] + qr * qr < 1.0:
                first_rib = j
                break
        for j in range(S):
            if d[j] >= 0.5 * d_pl:
                k_wall = j
                break
        for j in range(max(k_wall, 0), S):
            if d[j] >= d_pl:
                first_pl = j
                break
        reaches = first_pl >= 0
        kw = max(k_wall, 0)
        kp = max(first_pl, 0)
        u_w, v_w = u[kw], v[kw]
        wobble = _speckle(spk_values, spk_inv_spacing, lv, ld, mu, mv, md, u_w * 0.05, v_w + 3.0, 7.0) - 1.0
        patchy = min(max(_speckle(spk_values, spk_inv_spacing, lv, ld, mu, mv, md, u_w * 0.25, v_w + 5.0, 11.0),
                         0.0), 2.5)
        u_p, v_p = u[kp] - slide, v[kp]
        d_line = d_pl + an.pleura_irregularity * (
            _speckle(spk_values, spk_inv_spacing, lv, ld, mu, mv, md, u_p * 0.6, v_p + 21.0, 3.0) - 1.0)
        r_pl = ranges[kp] if reaches else np.inf
        b = 0.0
        comet = 0.0
        if reaches:
            for b_u in b_lines:
                b = max(b, math.exp(-0.5 * ((u_p - b_u) / 1.6) ** 2))
            if an.comets_per_cm > 0:
                cell = np.int64(math.floor(u_p / 2.0))
                h = _mix((cell * 0x9E3779B1) ^ 0x7F4A7C15)
                if ((h & 0xFFFF) / 65536.0) < an.comets_per_cm * 0.2:
                    comet = math.exp(-0.5 * ((u_p - (cell + 0.5) * 2.0) / 0.45) ** 2)
        fr = max(first_rib, 0)
        chord = math.sqrt(min(max(1.0 - du[fr] * du[fr], 0.0), 1.0))
        rib_of_line = rib_k[fr]
        t_rib = transmission ** chord
        for j in range(S):
            uu, vv, dd, dr = u[j], v[j], d[j], du[j]
            qr = (dd - an.rib_depth) / an.rib_half_t
            in_rib = dr * dr + qr * qr < 1.0
            hit = first_rib >= 0 and j >= first_rib
            s_in = dd - (an.rib_depth - an.rib_half_t * math.sqrt(min(max(1.0 - dr * dr, 0.0), 1.0)))
            # echogenicity: diffuse (mean echo of the scatterers) and specular (coherent) parts
            diffuse = 0.0
            specular = 0.0
            if 0.0 <= dd < d_pl:  # the chest wall: skin, fat, muscle, fasciae
                if dd < 1.5:
                    diffuse = 1.5
                else:
                    streak = s_wall[j]
                    diffuse = 0.35 * (0.6 + 0.8 * streak) if dd < fat_end else 0.85 * (0.45 + 0.55 * streak * streak)
                diffuse *= an.soft_echo
                for n in range(3):
                    e = (dd - fascia_depth[n] - (1.2 + 0.4 * n) * wobble) / 0.45
                    if e * e < CUT:
                        specular += fascia_gain[n] * patchy * math.exp(-e * e)
            if in_rib:  # only the rib's superficial surface echoes
                specular = 2.5 * an.rib_echo * math.exp(-max(s_in, 0.0) / 0.5) if s_in > -0.4 else 0.0
                diffuse = rib_diffuse
            else:
                if dd > d_line + 0.6:  # the lung: haze, A-lines, B-lines, comet tails
                    depth_below = dd - d_pl
                    spk_lung = s_lung[j]
                    diffuse = an.lung_echo * math.exp(-depth_below / 45.0) * (1 - 0.7 * b) * (0.6 + 0.4 * spk_lung)
                    alines = 0.0
                    r = ranges[j]
                    for m in range(2, 6):
                        e = (r - m * r_pl) / (0.8 + 0.5 * m)
                        if e * e < CUT:
                            alines += 0.6 ** (m - 2) * math.exp(-e * e)
                    specular = an.a_line * an.pleura_echo * alines * (1 - b)
                    if b > 0:
                        specular += 0.7 * an.pleura_echo * b * math.exp(-depth_below / 160.0)
                    if comet > 0:
                        specular += 0.8 * an.pleura_echo * comet * math.exp(-depth_below / 6.0)
                e = (dd - d_line) / 0.55
                if e * e < CUT:
                    specular += an.pleura_echo * math.exp(-e * e)
            if dd >= 0:
                specular += near[j]
            # propagation past the ribs (partial near a rib's rounded edges, where the path is shorter)
            trans[i, j] = t_rib if hit and not (in_rib and s_in < 0.8) else 1.0
            # beam formation: the scatterers times the diffuse echo, plus the coherent specular echo
            g = diffuse_gain[j]
            echo[i, j] = z_echo[j] * np.float32(diffuse * g) + np.float32(specular)
            haze[i, j] = z_haze[j] * np.float32(an.clutter * g) if dd > 0 else 0.0
            # ground truth
            pl_label[i, j] = 0
            rs_label[i, j] = 0
            if seen[i]:
                if abs(dd - d_pl) < an.pl_mask_half and not hit:
                    pl_label[i, j] = np.int32(np.rint(uu / an.rib_spacing) + an.label_offset)
                if hit and s_in > -0.5:
                    rs_label[i, j] = np.int32(rib_of_line + an.label_offset)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def scan_labels(polar, index, n_labels):
    """Scan-convert an integer label image by nearest neighbour (``index``: the flat polar sample of each
    pixel, -1 outside the fan) and relabel it 1..n by increasing mean column (0 stays 0); ``uint8``."""
    H, W = index.shape
    out = np.zeros((H, W), np.uint8)
    count = np.zeros(n_labels, np.int64)
    col_sum = np.zeros(n_labels, np.float64)
    flat = polar.ravel()
    raw = np.zeros((H, W), np.int32)
    for r in range(H):
        for c in range(W):
            k = index[r, c]
            if k >= 0:
                lab = flat[k]
                if lab < 0 or lab >= n_labels:
                    raise ValueError("scan_labels: labels must lie in [0, n_labels)")
                if lab > 0:
                    raw[r, c] = lab
                    count[lab] += 1
                    col_sum[lab] += c
    labels = np.nonzero(count)[0]
    mean_col = col_sum[labels] / count[labels]
    order = np.argsort(mean_col, kind="mergesort")
    lut = np.zeros(n_labels, np.uint8)
    for n in range(len(order)):
        lut[labels[order[n]]] = n + 1
    for r in range(H):
        for c in range(W):
            if raw[r, c] > 0:
                out[r, c] = lut[raw[r, c]]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def lateral_blur(src, weights, taps, half):
    """Depth-dependent Gaussian blur across the lines (axis 0) of ``src (L, N)`` float32: the sum over levels
    ``l`` of ``weights[l] (N,)`` times the blur with the kernel ``taps[l, :2 half[l] + 1]`` (edges reflected
    like OpenCV's ``BORDER_REFLECT``); levels whose weights are all 0 are skipped."""
    L, N = src.shape
    out = np.zeros((L, N), np.float32)
    for lev in range(weights.shape[0]):
        w = weights[lev]
        if not np.any(w):
            continue
        h = half[lev]
        for i in range(L):
            o = out[i]
            for k in range(-h, h + 1):
                ii = i + k
                while ii < 0 or ii >= L:  # reflect (several times for kernels wider than the frame)
                    ii = -ii - 1 if ii < 0 else 2 * L - ii - 1
                g = np.float32(taps[lev, k + h])
                row = src[ii]
                for j in range(N):
                    o[j] += w[j] * g * row[j]
    return out

