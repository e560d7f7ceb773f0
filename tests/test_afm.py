"""Instances and the anatomical feature map (Eq. 5)."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from sipnav.perception import AnatomicalFeatureMap, class_feature, instances_from_mask, match_instances


def _cost(q, t, pairs):
    return sum(np.linalg.norm(q[i] - t[j]) for i, j in pairs)


@pytest.mark.parametrize("n, N", [(1, 1), (2, 3), (3, 3), (3, 2), (4, 2), (1, 3)])
def test_matching_is_optimal_against_an_independent_solver(n, N):
    rng = np.random.default_rng(n * 10 + N)
    for _ in range(20):
        q, t = rng.uniform(0, 100, (n, 2)), rng.uniform(0, 100, (N, 2))
        pairs = match_instances(q, t)
        assert len(pairs) == min(n, N)
        assert len({i for i, _ in pairs}) == len(pairs) == len({j for _, j in pairs})
        cost = np.linalg.norm(q[:, None] - t[None], axis=2)
        r, c = linear_sum_assignment(cost)
        assert _cost(q, t, pairs) == pytest.approx(cost[r, c].sum())


def test_all_permutations_are_considered():
    t = np.array([[0.0, 0], [10, 0], [20, 0]])
    for perm in itertools.permutations(range(3)):
        q = t[list(perm)] + 0.5
        assert match_instances(q, t) == [(i, perm[i]) for i in range(3)]


def test_fewer_and_more_detections_and_empty_class():
    t = np.array([[0.0, 0.0], [30.0, 0.0]])
    assert match_instances(np.array([[28.0, 1.0]]), t) == [(0, 1)]  # n < N
    q = np.array([[-40.0, 0.0], [1.0, 0.0], [29.0, 0.0]])
    assert match_instances(q, t) == [(1, 0), (2, 1)]  # n > N: best subset, the outlier dropped
    assert match_instances(np.zeros((0, 2)), t) == []
    assert class_feature(np.zeros((0, 2)), t) is None
    afm = AnatomicalFeatureMap({"pl": t, "rs": t})
    feats = afm.features({"pl": q})
    assert set(feats) == {"pl"}  # the missing class contributes nothing


def test_geometric_centre_of_matched_centroids():
    t = np.array([[-16.0, 20.0], [16.0, 20.0]])
    q = np.array([[0.0, 22.0], [32.0, 22.0]])  # shifted by half a rib space
    p, p_star = class_feature(q, t)
    np.testing.assert_allclose(p, [16.0, 22.0])
    np.testing.assert_allclose(p_star, [0.0, 20.0])
    feats = AnatomicalFeatureMap({"rs": t}).features({"rs": q})
    np.testing.assert_allclose(feats["rs"][0], [0.016, 0.0, 0.022])


def test_instances_from_mask():
    m = np.zeros((50, 80), bool)
    m[10:20, 50:60] = True  # right, area 100
    m[30:40, 5:15] = True  # left, area 100
    m[0:2, 0:2] = True  # speck below min area
    ins = instances_from_mask(m, min_area_px=10)
    assert len(ins) == 2
    assert ins[0].centroid_px == pytest.approx((9.5, 34.5)) and ins[1].centroid_px == pytest.approx((54.5, 14.5))
    with pytest.raises(ValueError, match="mask"):
        instances_from_mask(np.zeros(5))


def test_near_ties_go_to_the_most_rigid_pairing():
    # The phantom at d_rib/2: two PL instances straddle the template's centre one.
    template = np.array([[-31.3, 16.2], [-0.2, 15.4], [31.9, 17.1]])
    query = np.array([[-19.0, 16.0], [16.3, 16.0]])
    literal = match_instances(query, template)  # Eq. 5's optimum: the two outer instances
    assert literal == [(0, 0), (1, 2)]
    q, t = class_feature(query, template)
    assert abs(q[0] - t[0]) < 2.0  # a false equilibrium: the centres agree, the anatomy does not
    rigid = match_instances(query, template, tie_mm=3.0)
    assert rigid in ([(0, 0), (1, 1)], [(0, 1), (1, 2)])  # neighbours matched to neighbours
    q, t = class_feature(query, template, tie_mm=3.0)
    assert abs(q[0] - t[0]) > 10.0  # the probe is driven to a real SIP
    # far from a tie nothing changes
    far = np.array([[-30.0, 16.0], [1.0, 16.0]])
    assert match_instances(far, template, tie_mm=3.0) == match_instances(far, template) == [(0, 0), (1, 1)]
    with pytest.raises(ValueError, match="tie_mm=-1"):
        match_instances(query, template, tie_mm=-1)


def test_a_target_prior_breaks_a_near_tie_toward_the_planned_space_only():
    """At d_rib/2 two pairings cost the same: the plan decides. Away from the tie the image decides, whatever
    the plan says (a wrong plan never overrides clear evidence)."""
    from sipnav.perception.afm import match_instances

    template = np.array([[-30.0, 16.0], [0.0, 16.0], [30.0, 16.0]])
    tie = template[:2] + [15.0, 0.0]  # two instances exactly between two pairings: shift +15 or -15
    left = match_instances(tie, template, prior_shift_mm=np.array([14.0, 0.0]), prior_window_mm=3.0)
    right = match_instances(tie, template, prior_shift_mm=np.array([-14.0, 0.0]), prior_window_mm=3.0)
    assert left == [(0, 0), (1, 1)] and right == [(0, 1), (1, 2)]
    clear = template[:2] + [6.0, 0.0]  # 6 mm off one space, 24 mm off the other: clear evidence
    for prior in ([-24.0, 0.0], [6.0, 0.0]):
        assert match_instances(clear, template, prior_shift_mm=np.array(prior), prior_window_mm=3.0) == [(0, 0), (1, 1)]
    assert match_instances(tie, template, prior_shift_mm=np.array([-14.0, 0.0]), prior_window_mm=0.0) == \
        match_instances(tie, template)  # no window: Eq. 5 as printed
