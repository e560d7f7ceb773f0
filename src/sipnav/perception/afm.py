"""Anatomical feature map: brute-force template matching of instances (paper Eq. 5)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["match_instances", "class_feature", "AnatomicalFeatureMap", "to_probe_point"]


def match_instances(query: np.ndarray, template: np.ndarray, tie_mm: float = 0.0, prior_shift_mm: np.ndarray | None = None,
                    prior_window_mm: float = 0.0) -> list[tuple[int, int]]:
    """Optimal one-to-one pairing of query and template centroids (Eq. 5).

    ``query (n, 2)`` and ``template (N, 2)`` are centroids in one image space.
    For ``n <= N`` all ``P(N, n)`` ordered choices of template instances are
    tried; for ``n > N`` (more detections than template instances) all
    ``P(n, N)`` choices of query instances, so the best subset is used instead
    of failing. Returns ``[(i_query, j_template), ...]`` minimising the sum of
    Euclidean distances, sorted by ``i_query``. An empty side gives an empty list.

    Ties: with ``tie_mm = 0`` the first optimum in enumeration order (Eq. 5 as
    printed). With ``tie_mm > 0``, among the pairings whose cost is within
    ``tie_mm`` of the optimum the most *rigid* one wins: the one whose pairs are
    displaced most alike (smallest spread of ``query - template`` about its
    mean), since under a probe translation all anatomy moves together. This
    breaks the false equilibrium of two query instances straddling the
    template's centre and matched to its two outer instances.

    Target prior: with ``prior_shift_mm`` ``(2,)`` (where a plan expects the anatomy to sit relative to the
    template, ``query - template`` [mm]) and ``prior_window_mm > 0``, among the pairings whose cost is within
    ``prior_window_mm`` per matched pair of the optimum the one whose mean displacement is closest to the
    prior wins. Only near-ties are decided so: a pairing the image clearly prefers is never overridden.
    """
    query = np.asarray(query, dtype=float).reshape(-1, 2)
    template = np.asarray(template, dtype=float).reshape(-1, 2)
    if not (math.isfinite(tie_mm) and tie_mm >= 0):
        raise ValueError(f"match_instances: tie_mm={tie_mm!r} must be >= 0")
    n, N = len(query), len(template)
    if n == 0 or N == 0:
        return []
    dist = np.linalg.norm(query[:, None, :] - template[None, :, :], axis=2)  # (n, N)
    if n <= N:
        candidates = [list(enumerate(perm)) for perm in itertools.permutations(range(N), n)]
    else:
        candidates = [[(i, j) for j, i in enumerate(perm)] for perm in itertools.permutations(range(n), N)]
    costs = np.array([sum(dist[i, j] for i, j in c) for c in candidates])
    best = int(np.argmin(costs))
    if prior_shift_mm is not None and prior_window_mm > 0:
        prior = np.asarray(prior_shift_mm, dtype=float).reshape(2)
        near = np.nonzero(costs <= costs[best] + prior_window_mm * min(n, N))[0]
        if len(near) > 1 and np.all(np.isfinite(prior)):
            def miss(c):
                d = np.array([query[i] - template[j] for i, j in c]).mean(axis=0)
                return float(np.linalg.norm(d - prior))

            return sorted(candidates[int(min(near, key=lambda k: (miss(candidates[k]), costs[k])))])
    if tie_mm > 0:
        near = np.nonzero(costs <= costs[best] + tie_mm)[0]
        if len(near) > 1:
            def spread(c):
                d = np.array([query[i] - template[j] for i, j in c])
                return float(np.linalg.norm(d - d.mean(axis=0), axis=1).sum())

            best = int(min(near, key=lambda k: (spread(candidates[k]), costs[k])))
    return sorted(candidates[best])


def class_feature(query: np.ndarray, template: np.ndarray, tie_mm: float = 0.0, prior_shift_mm: np.ndarray | None = None,
                  prior_window_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
    """Location descriptor of one class: ``(query point (2,), template point (2,))``.

    The matched centroids are linked and their geometric centre used on both
    sides (a single match gives the centroids themselves). ``None`` when the
    class is missing on either side (it then contributes nothing).
    """
    pairs = match_instances(query, template, tie_mm, prior_shift_mm, prior_window_mm)
    if not pairs:
        return None
    qi = [i for i, _ in pairs]
    tj = [j for _, j in pairs]
    return np.asarray(query, float).reshape(-1, 2)[qi].mean(axis=0), np.asarray(template, float).reshape(-1, 2)[tj].mean(axis=0)


def to_probe_point(xz_mm: np.ndarray) -> np.ndarray:
    """Probe-frame 3-D point ``(3,)`` [m] of an image-plane ``(x, z)`` [mm] location (y = 0)."""
    return np.array([xz_mm[0] / 1000.0, 0.0, xz_mm[1] / 1000.0])


@dataclass(frozen=True)
class AnatomicalFeatureMap:
    """Template centroids per class, in probe-frame millimetres ``{class: (N, 2)}``.

    ``tie_mm``: near-ties of Eq. 5 within this cost [mm] go to the most rigid
    pairing (see :func:`match_instances`); 0 keeps Eq. 5's first optimum.
    """

    template: Mapping[str, np.ndarray]
    tie_mm: float = 0.0

    def features(self, query: Mapping[str, np.ndarray], prior_shift_mm: np.ndarray | None = None,
                 prior_window_mm: float = 0.0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per class ``(p (3,), p* (3,))`` [m] for IBVS; missing classes are left out.

        ``prior_shift_mm``, ``prior_window_mm``: a planned target's expected displacement of the anatomy
        ``(x, z)`` [mm] that decides near-ties of the matching (see :func:`match_instances`)."""
        out = {}
        for name, tmpl in self.template.items():
            feat = class_feature(query.get(name, np.zeros((0, 2))), tmpl, self.tie_mm, prior_shift_mm, prior_window_mm)
            if feat is not None:
                out[name] = (to_probe_point(feat[0]), to_probe_point(feat[1]))
        return out

