"""Realism measures: statistics that recover known grain and structure sizes, and a classifier that can fail."""

import cv2
import numpy as np
import pytest

from sipnav.eval.realism import GRID, frame_statistics, labelled_statistics, train_classifier


def speckle(seed, sigma_x, sigma_z, shape=(256, 256)):
    rng = np.random.default_rng(seed)
    z = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    re = cv2.GaussianBlur(z.real, (0, 0), sigmaX=sigma_x, sigmaY=sigma_z)
    im = cv2.GaussianBlur(z.imag, (0, 0), sigmaX=sigma_x, sigmaY=sigma_z)
    env = np.abs(re + 1j * im)
    return np.clip(env / env.mean() * 90, 1, 255).astype(np.uint8)


def test_grain_grows_with_the_point_spread_function():
    fine, coarse = frame_statistics(speckle(0, 1.0, 1.0)), frame_statistics(speckle(0, 3.0, 1.0))
    assert coarse["grain_lateral_mm"] > 2 * fine["grain_lateral_mm"]  # wider beam, wider grain across it
    assert abs(coarse["grain_axial_mm"] / fine["grain_axial_mm"] - 1) < 0.3  # the pulse did not change
    assert 0 < fine["p10"] < fine["p50"] < fine["p90"]


def test_pl_thickness_and_shadow_edge_are_measured_in_mm():
    img = np.full((256, 256), 60, np.uint8)
    rows = int(round(2.0 / GRID.dz_mm))  # a 2 mm thick bright line
    img[100:100 + rows, 60:200] = 220
    img[130:, 20:60] = 5  # a shadow with a hard edge at column 60
    pl = np.zeros_like(img, bool)
    pl[100:100 + rows, 60:200] = True
    rs = np.zeros_like(img, bool)
    rs[130:, 20:60] = True
    st = labelled_statistics(img, pl, rs)
    assert abs(st["pl_thickness_mm"] - 2.0) < 0.8
    assert st["pl_contrast"] > 3.0
    assert st["shadow_edge_mm"] < 2.0  # hard edge
    soft = cv2.GaussianBlur(img, (0, 0), sigmaX=6, sigmaY=0.1)
    assert labelled_statistics(soft, pl, rs)["shadow_edge_mm"] > st["shadow_edge_mm"] + 2.0


def test_the_classifier_tells_different_sets_apart_and_not_identical_ones():
    real = [(f"Reg_pat{1 + k % 4}Image_{k}.mpeg", speckle(k, 1.0, 1.0)) for k in range(48)]
    far = [(f"s{k % 4}", speckle(100 + k, 4.0, 0.5)) for k in range(48)]
    same = [(f"s{k % 4}", speckle(200 + k, 1.0, 1.0)) for k in range(48)]
    held_real, held_sim = {"neuruppin_pat4"}, {"s3"}
    assert train_classifier(real, far, held_real, held_sim, epochs=8, size=64, min_steps=120)["accuracy"] > 0.9
    assert abs(train_classifier(real, same, held_real, held_sim, epochs=8, size=64, min_steps=120)["accuracy"] - 0.5) < 0.25
    with pytest.raises(ValueError, match="both the training and held-out"):
        train_classifier(real, far, set(), held_sim)


def test_fourier_style_takes_the_real_frames_low_frequencies_and_keeps_the_fan():
    from sipnav.lusnet.augment import FourierStyle

    sim = speckle(1, 1.0, 1.0)
    sim[:, :40] = 0  # outside the fan
    real = np.full((256, 256), 30, np.uint8) + speckle(2, 1.0, 1.0) // 4  # darker, flatter
    style = FourierStyle(real[None], p=1.0, beta_range=(0.02, 0.02))
    out = style(sim, np.random.default_rng(0))
    assert (out[:, :40] == 0).all()  # no signal outside the fan
    assert abs(out[:, 60:].mean() - real[:, 60:].mean()) < abs(sim[:, 60:].mean() - real[:, 60:].mean()) / 2
    assert np.corrcoef(out[:, 60:].ravel(), sim[:, 60:].ravel())[0, 1] > 0.5  # the structure (phase) is kept
    assert (FourierStyle(real[None], p=0.0)(sim, np.random.default_rng(0)) == sim).all()
