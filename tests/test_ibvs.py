"""Interaction matrices, the IBVS law on synthetic points, and the other laws' input checks."""

import numpy as np
import pinocchio as pin
import pytest

from sipnav.servo import (
    IBVS,
    ForceRegulation,
    IBVSGains,
    NormalPositioning,
    Stamped,
    interaction_matrix_paper,
    interaction_matrix_point,
)


def _move_point(p, twist, dt):
    """Point fixed in the world, seen from a probe that moved by exp(twist * dt) (probe frame)."""
    M = pin.exp6(pin.Motion(twist * dt))
    return M.actInv(p)


def test_interaction_matrix_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(10):
        p = rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.04]
        twist = rng.uniform(-1, 1, 6)
        dt = 1e-7
        fd = (_move_point(p, twist, dt) - _move_point(p, twist, -dt)) / (2 * dt)
        np.testing.assert_allclose(interaction_matrix_point(p) @ twist, fd, atol=1e-7)


def test_paper_matrix_is_the_point_form_at_e():
    e = np.array([0.01, -0.002, 0.003])
    L = interaction_matrix_paper(e)
    expected = np.array(
        [[-1, 0, 0, 0, -e[2], e[1]], [0, -1, 0, e[2], 0, -e[0]], [0, 0, -1, -e[1], e[0], 0]], dtype=float
    )
    np.testing.assert_allclose(L, expected)


def _servo_synthetic(gains, p0, p_star, duration=4.0, dt=1e-3):
    law = IBVS(gains)
    p = p0.copy()
    errs = []
    for k in range(int(duration / dt)):
        out = law.update(Stamped(k * dt, {"pl": (p, p_star)}), k * dt)
        assert out.valid
        p = _move_point(p, out.twist, dt)
        errs.append(np.linalg.norm((p - p_star)[[0, 2]]))
    return np.array(errs)


@pytest.mark.parametrize("form", ["point", "paper"])
def test_ibvs_error_decays_exponentially(form):
    lam = 2.0
    gains = IBVSGains(lam=lam, weights={"pl": 1.0}, interaction=form, stop_threshold_m=0.0)
    p_star = np.array([0.0, 0.0, 0.030])
    p0 = np.array([0.016, 0.0, 0.034])
    errs = _servo_synthetic(gains, p0, p_star)
    e0 = np.linalg.norm((p0 - p_star)[[0, 2]])
    assert errs[-1] < 0.01 * e0
    if form == "point":  # the textbook form gives exactly the designed rate
        t = 0.5
        assert errs[int(t / 1e-3) - 1] / e0 == pytest.approx(np.exp(-lam * t), rel=0.03)
    assert np.all(np.diff(errs) <= 1e-12)  # monotonic decay


def test_ibvs_weights_and_termination():
    gains = IBVSGains(lam=1.0, weights={"pl": 0.7, "rs": 0.3}, stop_threshold_m=0.001, rearm_factor=None)
    law = IBVS(gains)
    p_star = np.array([0.0, 0.0, 0.03])
    far = {"pl": (p_star + [0.01, 0, 0], p_star), "rs": (p_star + [0.01, 0, 0], p_star)}
    pl_only = law.update(Stamped(0.0, {"pl": far["pl"]}), 0.0).twist
    both = law.update(Stamped(0.0, far), 0.0).twist
    np.testing.assert_allclose(both, pl_only / 0.7, rtol=1e-9)  # gamma-weighted sum (Eq. 8)
    assert pl_only[0] > 0  # point to the right of its target: move right to bring it back
    near = {"pl": (p_star + [0.0005, 0, 0], p_star)}
    out = law.update(Stamped(0.0, near), 0.0)
    assert out.valid and out.reason == "converged" and not out.twist.any()
    again = law.update(Stamped(0.0, far), 0.0)  # latched
    assert again.reason == "converged"


def test_ibvs_answers_repeated_features_from_memory_and_fresh_ones_anew():
    """Images come at 30 Hz, the law runs at 1 kHz: the same features give the same twist without the
    algebra again, a stale copy is still refused, new features and a reset recompute."""
    law = IBVS(IBVSGains(stop_threshold_m=0.001, rearm_factor=None))
    p_star = np.array([0.0, 0.0, 0.03])
    f1 = Stamped(0.0, {"pl": (p_star + [0.01, 0, 0], p_star)})
    first = law.update(f1, 0.0)
    calls = []
    law._law = lambda f: calls.append(f) or IBVS._law(law, f)
    assert law.update(f1, 0.02) is first and not calls  # from memory
    with pytest.raises(ValueError):
        first.twist[0] = 1.0  # shared between steps, so read-only
    assert not law.update(f1, 1.0).valid  # the age is checked every step
    f2 = Stamped(0.03, {"pl": (p_star + [0.02, 0, 0], p_star)})
    second = law.update(f2, 0.03)
    assert calls == [f2] and second.twist[0] == pytest.approx(2 * first.twist[0])
    law.reset()
    law.update(f2, 0.03)
    assert calls == [f2, f2]  # a reset forgets


def test_ibvs_rejects_bad_features():
    law = IBVS()
    p = np.array([0.0, 0.0, 0.03])
    assert not law.update(None, 0.0).valid
    assert not law.update(Stamped(0.0, {}), 0.0).valid  # no anatomy
    stale = law.update(Stamped(0.0, {"pl": (p, p)}), 1.0)
    assert not stale.valid and "stale" in stale.reason and not stale.fault
    nan = law.update(Stamped(0.0, {"pl": (p * np.nan, p)}), 0.0)
    assert not nan.valid and nan.fault


def test_normal_and_force_laws_signs_and_checks():
    normal = NormalPositioning()
    out = normal.update(Stamped(0.0, np.array([0.030, 0.030, 0.034, 0.026])), 0.0)
    # e13 = +4 mm -> w_x > 0 ; e24 = -4 mm -> w_y < 0
    assert out.twist[3] > 0 and out.twist[4] < 0 and not out.twist[:3].any()
    assert normal.update(Stamped(0.0, np.array([0.03, np.inf, 0.03, 0.03])), 0.0).fault
    assert not normal.update(Stamped(0.0, np.full(4, 0.03)), 0.2).valid  # stale
    force = ForceRegulation()
    low = force.update(Stamped(0.0, 1.0), 0.0)
    assert low.twist[2] > 0 and not low.twist[[0, 1, 3, 4, 5]].any()  # too little force: push in (+z)
    force.reset()
    assert force.update(Stamped(0.0, 6.0), 0.0).twist[2] < 0
    assert force.update(Stamped(0.0, np.nan), 0.0).fault
    assert not force.update(None, 0.0).valid
