"""A-SEE lasers, contact force and breathing."""

import math

import numpy as np

from sipnav.frames import make_T, rot_x, rot_y
from sipnav.sim import OUT_OF_RANGE, UltrasoundWorld


def test_lasers_equal_in_pairs_when_normal(world):
    d = world.true_laser_distances(world.sip_pose())
    assert np.all(np.isfinite(d))
    assert abs(d[0] - d[2]) < 1e-6 and abs(d[1] - d[3]) < 1e-6


def test_lasers_differ_with_the_right_sign_when_tilted(world):
    T = world.sip_pose()
    about_x = world.true_laser_distances(T @ make_T(rot_x(math.radians(5))))
    about_y = world.true_laser_distances(T @ make_T(rot_y(math.radians(5))))
    # +x rotation brings S3 (+y) towards the body; +y rotation brings S4 (-x) towards it.
    assert about_x[2] - about_x[0] < -1e-3
    assert abs(about_x[3] - about_x[1]) < 2e-4
    assert about_y[3] - about_y[1] < -1e-3
    # size: ring radius 40 mm, 5 deg -> about 2 * 40 * tan(5 deg) = 7 mm
    assert 0.005 < abs(about_y[3] - about_y[1]) < 0.009


def test_laser_noise_and_out_of_range(world):
    T = world.sip_pose()
    reads = np.array([world.laser_distances(T) for _ in range(200)])
    true = world.true_laser_distances(T)
    assert 0.0003 < reads[:, 0].std() < 0.002
    np.testing.assert_allclose(reads.mean(axis=0), true, atol=5e-4)
    far = T.copy()
    far[:3, 3] += np.array([0.0, 0.0, 2.0])  # 2 m above the chest: beyond range
    assert np.all(world.laser_distances(far) == OUT_OF_RANGE)
    off_body = T.copy()
    off_body[:3, 3] += np.array([0.0, 0.5, 0.0])  # beside the body
    assert np.all(np.isinf(world.laser_distances(off_body)))


def test_force_zero_when_lifted_and_monotonic_in_indentation(world):
    forces = [world.true_force(world.surface_pose(0.0, 0.0, delta)) for delta in np.linspace(-3, 12, 31)]
    forces = np.array(forces)
    assert np.all(forces[:6] == 0.0)  # indentation <= 0 -> no force
    assert np.all(np.diff(forces[6:]) > 0)
    assert 2.0 < world.true_force(world.sip_pose()) < 5.0


def test_measured_force_is_noisy_but_unbiased_on_average(human1):
    w = UltrasoundWorld(human1, seed=3)
    T = w.sip_pose()
    ts = np.arange(0, 20, 0.01)
    err = np.array([w.contact_force(T, t) - w.true_force(T, t) for t in ts])
    assert 0.02 < err.std() < 0.3
    assert abs(err.mean()) < 0.1
    # Breathing under a still probe changes the true force by a lot.
    true = np.array([w.true_force(T, t) for t in ts[::50]])
    assert true.max() - true.min() > 1.0


def test_indentation_shifts_anatomy_towards_the_probe(world):
    light = world.render(world.surface_pose(0.0, 0.0, 1.0))
    firm = world.render(world.surface_pose(0.0, 0.0, 6.0))
    row = lambda f: np.nonzero(f.pl_mask)[0].mean()
    assert row(firm) < row(light) - 2  # pleura nearer the top under more compression


def test_breathing_moves_the_anatomy_by_the_given_amplitude(human1):
    w = UltrasoundWorld(human1, seed=0)
    A = human1.breathing_amplitude_mm
    t_peak = 0.5 / human1.breathing_rate_hz
    T0 = w.sip_pose(t=0.0)
    # The skin under the lasers rises by A.
    d0, d1 = w.true_laser_distances(T0, 0.0), w.true_laser_distances(T0, t_peak)
    np.testing.assert_allclose(d0 - d1, A / 1000, atol=1e-6)
    # A probe that rises with the chest sees the pleura at the same place: the anatomy moved by A.
    T_follow = T0.copy()
    T_follow[:3, 3] += w.T_base_chest[:3, 2] * A / 1000
    f0, f1 = w.render(T0, 0.0), w.render(T_follow, t_peak)
    rows = lambda f: np.nonzero(f.pl_mask)[0].mean()
    assert abs(rows(f0) - rows(f1)) < 0.5
    # A probe held still sees the pleura come up (less than A: the chest wall compresses).
    f_still = w.render(T0, t_peak)
    shift_mm = (rows(f0) - rows(f_still)) * w.geometry.dz_mm
    assert 0.1 * A < shift_mm < A
    # Lung sliding follows the subject's slide amplitude.
    _, slide = w.chest.breathing(0.25 / human1.breathing_rate_hz)
    assert abs(slide - human1.pleura_slide_mm) < 1e-9


def test_noise_seed_changes_noise_not_tissue(human1):
    a = UltrasoundWorld(human1, seed=0, noise_seed=1)
    b = UltrasoundWorld(human1, seed=0, noise_seed=2)
    T = a.sip_pose()
    assert a.indentation_for_force(3.5) == b.indentation_for_force(3.5, t=1.7)  # breathing does not change it
    fa, fb = a.render(T, 0.0), b.render(T, 0.0)
    np.testing.assert_array_equal(fa.pl_instances, fb.pl_instances)
    assert np.corrcoef(fa.image.ravel().astype(float), fb.image.ravel().astype(float))[0, 1] > 0.95
    assert not np.array_equal(fa.image, fb.image)
    assert a.laser_distances(T)[0] != b.laser_distances(T)[0] or a.laser_distances(T)[1] != b.laser_distances(T)[1]
