"""Anatomical feature map: brute-force template matching of instances (paper Eq. 5)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["match_instances", "class_feature", "AnatomicalFeatureMap", "to_probe_point"]


def match_instances(query: np.ndarray, template: np.ndarray) -> list[tuple[int, int]]:
    """Optimal one-to-one pairing of query and template centroids (Eq. 5).

    ``query (n, 2)`` and ``template (N, 2)`` are centroids in one image space.
    For ``n <= N`` all ``P(N, n)`` ordered choices of template instances are
    tried; for ``n > N`` (more detections than template instances) all
    ``P(n, N)`` choices of query instances, so the best subset is used instead
    of failing. Returns ``[(i_query, j_template), ...]`` minimising the sum of
    Euclidean distances (ties: first in enumeration order), sorted by
    ``i_query``. An empty side gives an empty list.
    """
    query = np.asarray(query, dtype=float).reshape(-1, 2)
    template = np.asarray(template, dtype=float).reshape(-1, 2)
    n, N = len(query), len(template)
    if n == 0 or N == 0:
        return []
    dist = np.linalg.norm(query[:, None, :] - template[None, :, :], axis=2)  # (n, N)
    best, best_cost = None, np.inf
    if n <= N:
        for perm in itertools.permutations(range(N), n):
            cost = dist[np.arange(n), perm].sum()
            if cost < best_cost:
                best, best_cost = [(i, j) for i, j in enumerate(perm)], cost
    else:
        for perm in itertools.permutations(range(n), N):
            cost = dist[list(perm), np.arange(N)].sum()
            if cost < best_cost:
                best, best_cost = [(i, j) for j, i in enumerate(perm)], cost
    return sorted(best)


def class_feature(query: np.ndarray, template: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Location descriptor of one class: ``(query point (2,), template point (2,))``.

    The matched centroids are linked and their geometric centre used on both
    sides (a single match gives the centroids themselves). ``None`` when the
    class is missing on either side (it then contributes nothing).
    """
    pairs = match_instances(query, template)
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
    """Template centroids per class, in probe-frame millimetres ``{class: (N, 2)}``."""

    template: Mapping[str, np.ndarray]

    def features(self, query: Mapping[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per class ``(p (3,), p* (3,))`` [m] for IBVS; missing classes are left out."""
        out = {}
        for name, tmpl in self.template.items():
            feat = class_feature(query.get(name, np.zeros((0, 2))), tmpl)
            if feat is not None:
                out[name] = (to_probe_point(feat[0]), to_probe_point(feat[1]))
        return out

