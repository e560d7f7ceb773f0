"""Image-based visual servoing on anatomical point features (paper Eq. 6-8)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from .types import LawOutput, Stamped, check_stamp

__all__ = ["IBVS", "IBVSGains", "interaction_matrix_point", "interaction_matrix_paper", "DOF_INDEX"]

#: Twist component indices by name.
DOF_INDEX = MappingProxyType({"vx": 0, "vy": 1, "vz": 2, "wx": 3, "wy": 4, "wz": 5})


def interaction_matrix_point(p: np.ndarray) -> np.ndarray:
    """Textbook interaction matrix ``(3, 6)`` of a 3-D point ``p`` [m] seen from the probe.

    A point fixed in the tissue, expressed in the probe frame, moves as
    ``dp/dt = -v - w x p = [-I, [p]x] @ [v; w]`` under the probe twist ``[v; w]``
    (probe frame, about the probe origin).
    """
    x, y, z = (float(c) for c in p)
    return np.array(
        [[-1.0, 0.0, 0.0, 0.0, -z, y], [0.0, -1.0, 0.0, z, 0.0, -x], [0.0, 0.0, -1.0, -y, x, 0.0]]
    )


def interaction_matrix_paper(e: np.ndarray) -> np.ndarray:
    """The paper's Eq. (6) matrix ``L_m (3, 6)``: the textbook form with the error ``e`` in place of ``p``."""
    return interaction_matrix_point(e)


@dataclass(frozen=True)
class IBVSGains:
    """Parameters of Eq. (7)-(8).

    Attributes
    ----------
    lam: control gain lambda [1/s].
    weights: per-class weights gamma (PL > RS: the pleural line is the primary clue).
    dofs: controlled twist components (the paper's in-plane ones).
    interaction: ``"point"`` (textbook, point coordinates) or ``"paper"`` (Eq. 6 with ``e``).
    stop_threshold_m: the in-plane adjustment terminates when the weighted error
        ``||sum_i gamma_i e_i||`` falls below this.
    rearm_factor: once terminated, resume when the weighted error exceeds
        ``rearm_factor * stop_threshold_m``; ``None`` latches (the paper's behaviour).
    max_age_s: features older than this are stale (an image period is 33 ms).
    settle_tilt_deg: IBVS waits while the lasers say the probe is more than this off the surface normal
        (in or out of plane), and resumes below 0.6 times it: a tilted beam looks elsewhere at pleural
        depth, so the in-plane features would pick the target space before A-SEE has turned the probe
        back (found with a 10 deg in-plane start tilt). None: never waits (the paper).
    """

    lam: float = 1.6
    weights: Mapping[str, float] = field(default_factory=lambda: {"pl": 0.7, "rs": 0.3})
    dofs: tuple[str, ...] = ("vx", "vz", "wy")
    interaction: str = "point"
    stop_threshold_m: float = 0.0003
    rearm_factor: float | None = 4.0
    max_age_s: float = 0.1
    settle_tilt_deg: float | None = 4.0

    def __post_init__(self) -> None:
        if self.settle_tilt_deg is not None and not (math.isfinite(self.settle_tilt_deg) and self.settle_tilt_deg > 0):
            raise ValueError(f"IBVSGains: settle_tilt_deg={self.settle_tilt_deg!r} must be > 0 or None")
        if not (math.isfinite(self.lam) and self.lam > 0):
            raise ValueError(f"IBVSGains: lam={self.lam!r} must be > 0")
        if self.interaction not in ("point", "paper"):
            raise ValueError(f"IBVSGains: interaction={self.interaction!r}, expected 'point' or 'paper'")
        bad = [d for d in self.dofs if d not in DOF_INDEX]
        if bad or not self.dofs:
            raise ValueError(f"IBVSGains: dofs={self.dofs!r}, expected names from {list(DOF_INDEX)}")
        for k, v in self.weights.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"IBVSGains: weights[{k!r}]={v!r} must be >= 0")
        if not self.stop_threshold_m >= 0:
            raise ValueError(f"IBVSGains: stop_threshold_m={self.stop_threshold_m!r} must be >= 0")
        if self.rearm_factor is not None and not self.rearm_factor > 1:
            raise ValueError(f"IBVSGains: rearm_factor={self.rearm_factor!r} must be > 1 or None")


class IBVS:
    """Point-feature IBVS over the anatomy classes of the feature map.

    For each class ``i`` with current point ``p_i`` and desired (template)
    point ``p_i*`` in the probe frame, the textbook form uses ``e = p - p*`` and
    ``L = L_point(p)``; then ``[v_i; w_i] = -lam * L^+ e`` gives
    ``de/dt = -lam * e`` on the controlled rows. The paper's form (Eq. 7) points
    the error the other way, ``e' = p* - p``, and evaluates ``L_m`` at ``e'``:
    ``[v_i; w_i] = +lam * L_m(e')^+ e'``, which decays as well for small errors.
    Only the image-plane rows (x, z) and the chosen DOFs are used. The class
    twists are summed with the weights gamma (Eq. 8).
    """

    ROWS = (0, 2)  # image plane: probe x and z

    def __init__(self, gains: IBVSGains | None = None) -> None:
        self.gains = gains or IBVSGains()
        self._cols = np.array([DOF_INDEX[d] for d in self.gains.dofs])
        self._default_form = tuple(self.ROWS) == (0, 2) and self._cols.tolist() == [0, 2, 4]  # see _twist_default
        self._rows = np.array(self.ROWS)
        self._rows_ix = self._rows[:, None]
        self.terminated = False
        self._memo: tuple[object, LawOutput] | None = None

    def reset(self) -> None:
        self.terminated = False
        self._memo = None

    def class_twist(self, p: np.ndarray, p_star: np.ndarray) -> np.ndarray:
        """Eq. (7) for one class: ``(6,)`` probe-frame twist."""
        g = self.gains
        if g.interaction == "point":
            e, at, sign = p - p_star, p, -1.0
        else:
            e, at, sign = p_star - p, p_star - p, 1.0
        L = interaction_matrix_point(at)[self._rows_ix, self._cols]  # (2, k)
        # Moore-Penrose inverse of a full-row-rank L: L^T (L L^T)^-1, the 2 x 2 inverse in closed form.
        (a, b), (c, d) = L @ L.T
        ex, ez = e[self._rows]
        det = a * d - b * c
        y = np.array([d * ex - b * ez, a * ez - c * ex]) / det
        sol = sign * g.lam * (L.T @ y)
        twist = np.zeros(6)
        twist[self._cols] = sol
        return twist

    def weighted_error(self, features: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """``sum_i gamma_i (p_i - p_i*)`` ``(3,)`` [m] over the classes present."""
        out = np.zeros(3)
        for name, (p, p_star) in features.items():
            out += self.gains.weights.get(name, 0.0) * (np.asarray(p) - np.asarray(p_star))
        return out

    def update(self, features: Stamped | None, now: float) -> LawOutput:
        """Twist from stamped features ``{class: (p (3,), p* (3,))}`` [m, probe frame]."""
        g = self.gains
        if features is None:
            return LawOutput.invalid("features: missing")
        value = features.value
        if type(value) is not dict and not isinstance(value, Mapping):
            return LawOutput.invalid("features: expected a mapping {class: (p, p_star)}", fault=True)
        bad = check_stamp("features", features.t, now, g.max_age_s)
        if bad is not None:
            return bad
        if self._memo is not None and self._memo[0] is features:
            return self._memo[1]  # the same features as the last step (images come at 30 Hz): the same answer
        out = self._law(features)
        out.twist.setflags(write=False)  # shared by the steps until the next image
        self._memo = (features, out)
        return out

    def _law(self, features: Stamped) -> LawOutput:
        """Eq. (6)-(8) on fresh features (the same features always give the same output: ``terminated`` is
        decided by them)."""
        g = self.gains
        weights = g.weights
        feats = []  # (gamma, the six coordinates of p and p*) of the classes that count
        for name, pair in features.value.items():
            try:
                p, p_star = pair
            except (TypeError, ValueError):
                p, p_star = (np.asarray(x, dtype=float) for x in pair)  # raises as it always did
            p, p_star = np.asarray(p, dtype=float), np.asarray(p_star, dtype=float)
            if p.shape != (3,) or p_star.shape != (3,):
                return LawOutput.invalid(f"features: class {name!r} has a non-finite or malformed point", fault=True)
            px, py, pz = p.tolist()
            sx, sy, sz = p_star.tolist()
            # entries whose magnitudes add up to at most 6e300 (so no NaN, no inf) have a finite sum, in any order;
            # otherwise the sum decides, as it always did
            if (not abs(px) + abs(py) + abs(pz) + abs(sx) + abs(sy) + abs(sz) <= 6e300
                    and not math.isfinite(float(p.sum() + p_star.sum()))):
                return LawOutput.invalid(f"features: class {name!r} has a non-finite or malformed point", fault=True)
            w = weights.get(name, 0.0)
            if w > 0:
                feats.append((w, px, py, pz, sx, sy, sz))
        if not feats:
            return LawOutput.invalid("features: no anatomy detected")
        # ||sum_i gamma_i (p_i - p_i*)|| on the image-plane rows, as weighted_error does it
        if self._default_form:  # element by element on plain floats
            ax = az = 0.0
            for w, px, _, pz, sx, _, sz in feats:
                ax += w * (px - sx)
                az += w * (pz - sz)
            err = math.sqrt(ax * ax + az * az)
        else:
            err = float(np.linalg.norm(sum(w * (np.array(pts[:3]) - np.array(pts[3:])) for w, *pts in feats)[self._rows]))
        if self.terminated:
            if g.rearm_factor is not None and err > g.rearm_factor * g.stop_threshold_m:
                self.terminated = False
            else:
                return LawOutput(np.zeros(6), True, "converged")
        elif err < g.stop_threshold_m:
            self.terminated = True
            return LawOutput(np.zeros(6), True, "converged")
        if self._default_form:
            return LawOutput._of(self._twist_default(feats))
        twist = np.zeros(6)  # other rows or DOFs: Eq. (7) per class in NumPy (class_twist)
        for w, *pts in feats:
            twist += w * self.class_twist(np.array(pts[:3]), np.array(pts[3:]))
        return LawOutput._of(twist)

    def _twist_default(self, feats: list[tuple[float, ...]]) -> np.ndarray:
        """Eq. (7)-(8) for the image-plane rows (x, z) and the DOFs (vx, vz, wy), in closed form: with the
        interaction point ``(x, y, z)``, ``L = [[-1, 0, -z], [0, -1, x]]``, ``L L^T = [[1 + z^2, -zx], [-zx, 1 + x^2]]``
        (never singular: its determinant is ``1 + x^2 + z^2``)."""
        lam, point = self.gains.lam, self.gains.interaction == "point"
        k = -lam if point else lam
        t0 = t2 = t4 = 0.0
        for w, px, py, pz, sx, sy, sz in feats:
            if point:
                ex, ez, x, z = px - sx, pz - sz, px, pz
            else:
                ex, ez = sx - px, sz - pz
                x, z = ex, ez
            a, b, d = 1.0 + z * z, -(z * x), 1.0 + x * x
            det = a * d - b * b
            y0, y1 = (d * ex - b * ez) / det, (a * ez - b * ex) / det
            t0 += w * (k * -y0)
            t2 += w * (k * -y1)
            t4 += w * (k * (-z * y0 + x * y1))
        return np.array([t0, 0.0, t2, 0.0, t4, 0.0])
