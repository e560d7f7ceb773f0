"""The evaluation metrics against values computed by hand and an independent implementation."""

import math

import numpy as np
import pytest
from sklearn.metrics import mutual_info_score

from sipnav.eval import mutual_information, ncc, nssd, nssd_series, pixel_distance, pose_error_mm_deg, rms_force_error
from sipnav.frames import make_T, rot_z


def test_ncc_known_values():
    a = np.array([1.0, 2, 3, 4])
    assert ncc(a, 2 * a + 7) == pytest.approx(1.0)
    assert ncc(a, -a) == pytest.approx(-1.0)
    assert ncc(a, np.array([1.0, 3, 2, 4])) == pytest.approx(0.8)  # 4 / sqrt(5 * 5)
    assert ncc(a, np.full(4, 3.0)) == 0.0
    mask = np.array([True, True, False, False])
    assert ncc(a, np.array([1.0, 2, 9, -9]), mask) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same shape"):
        ncc(a, np.ones(3))


def test_nssd_known_values():
    a, b = np.array([0.0, 0.0]), np.array([3.0, 4.0])
    assert nssd(a, b, max_ssd=50.0) == pytest.approx(0.5)
    assert nssd(a, a, max_ssd=1.0) == 1.0
    series = nssd_series([b, a, b / 2], a)
    np.testing.assert_allclose(series, [0.0, 1.0, 0.75])  # max SSD = the sequence's worst (25)
    with pytest.raises(ValueError, match="max_ssd"):
        nssd(a, b, 0.0)


def test_mutual_information_matches_sklearn():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (64, 64))
    b = np.clip(a + rng.normal(0, 40, a.shape), 0, 255)
    for bins in (8, 32):
        la = np.floor(a * bins / 256).astype(int).ravel()
        lb = np.floor(b * bins / 256).astype(int).ravel()
        assert mutual_information(a, b, bins) == pytest.approx(mutual_info_score(la, lb), rel=1e-9)
    independent = rng.integers(0, 256, (256, 256))
    assert mutual_information(a.repeat(4, 0).repeat(4, 1), independent, 8) < 0.01
    with pytest.raises(ValueError, match="bins"):
        mutual_information(a, b, 1)


def test_pose_error_pixel_distance_and_force():
    T_ref = make_T(rot_z(0.2), np.array([0.5, 0.1, 0.3]))
    T = make_T(rot_z(0.2 + math.radians(3)), T_ref[:3, 3] + np.array([0.001, 0.002, 0.002]))
    e = pose_error_mm_deg(T_ref, T)
    assert e["trans_mm"] == pytest.approx(3.0) and e["ty_mm"] == pytest.approx(2.0)
    assert e["rz_deg"] == pytest.approx(3.0) and e["rot_deg"] == pytest.approx(3.0)
    assert pixel_distance((0, 0), (3, 4)) == 5.0
    assert rms_force_error(np.array([3.5, 4.5, 2.5]), 3.5) == pytest.approx(math.sqrt(2 / 3))
    with pytest.raises(ValueError, match="at least one"):
        rms_force_error(np.array([]), 3.5)
