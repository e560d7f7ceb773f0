"""The servo-level metric on real frames: the IBVS x feature error from masks, judged against the labels'."""

import math

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.lusnet.data import load_sample, network_grid, read_manifest
from sipnav.lusnet.infer import Segmentation
from sipnav.eval.servo_metric import oracle_template, servo_features, servo_metric, summarise_servo
from sipnav.perception.afm import AnatomicalFeatureMap


def _disc(geometry, centres_mm, radius_mm):
    x, z = geometry.pixel_to_mm(*np.meshgrid(np.arange(geometry.width), np.arange(geometry.height)))
    m = np.zeros((geometry.height, geometry.width), bool)
    for cx, cz in centres_mm:
        m |= (x - cx) ** 2 + (z - cz) ** 2 <= radius_mm ** 2
    return m


def test_features_of_masks_at_the_template_give_no_error_and_a_shift_gives_its_size():
    g = network_grid()
    template = AnatomicalFeatureMap({"pl": np.array([[0.0, 30.0]]), "rs": np.array([[-14.0, 50.0], [14.0, 50.0]])})
    at = servo_features(_disc(g, [(0.0, 30.0)], 3), _disc(g, [(-14.0, 50.0), (14.0, 50.0)], 4), g, template)
    assert abs(at["x_error_mm"]) < 0.5 and at["n_rs"] == 2 and at["n_pl"] == 1
    moved = servo_features(_disc(g, [(5.0, 30.0)], 3), _disc(g, [(-9.0, 50.0), (19.0, 50.0)], 4), g, template)
    assert moved["x_error_mm"] == pytest.approx(5.0, abs=0.5)
    # a missed shadow: the one left pairs with its nearest template shadow (the rigid shift is still read)
    missed = servo_features(_disc(g, [(5.0, 30.0)], 3), _disc(g, [(19.0, 50.0)], 4), g, template)
    assert missed["n_rs"] == 1 and missed["x_error_mm"] == pytest.approx(5.0, abs=0.5)
    none = servo_features(np.zeros((g.height, g.width), bool), np.zeros((g.height, g.width), bool), g, template)
    assert math.isnan(none["x_error_mm"]) and none["n_rs"] == 0


def test_the_loop_s_template_is_the_phantom_s_ground_truth():
    t = oracle_template()
    assert len(t.template["pl"]) >= 1 and len(t.template["rs"]) == 2
    assert np.all(np.isfinite(t.template["rs"]))


class _Masks:
    """A stand-in for the network that returns each frame's own labels, altered by ``edit``: the metric is judged
    on masks whose truth is known."""

    def __init__(self, data, edit=None):
        self.labels = {}
        for s in read_manifest(data):
            img, masks = load_sample(s)
            self.labels[img.tobytes()] = masks.astype(bool)
        self.edit = edit

    def network_geometry(self):
        return network_grid()

    def predict_physical(self, image, fan=None, depth_mm=None, face_radius_mm=None):
        pl, rs = self.labels[image.tobytes()]
        if self.edit is not None:
            pl, rs = self.edit(pl, rs)
        return Segmentation(pl=pl, rs=rs, prob=np.stack([pl, rs]).astype(np.float32))


def test_perfect_masks_agree_everywhere_and_a_missed_shadow_is_counted(tmp_path):
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=4)
    perfect = servo_metric(_Masks(tmp_path / "real"), tmp_path / "real")["summary"]
    assert perfect["frames"] == 4 and perfect["frames_with_label_feature"] == 4
    assert perfect["direction_agrees"] == 1.0 and perfect["dx_median_mm"] == pytest.approx(0.0, abs=1e-9)
    assert perfect["rs_count_right"] == 1.0 and perfect["holds"] == 0
    blind = servo_metric(_Masks(tmp_path / "real", lambda pl, rs: (np.zeros_like(pl), np.zeros_like(rs))),
                         tmp_path / "real")["summary"]
    assert blind["holds"] == 4 and blind["direction_agrees"] == 0.0 and math.isnan(blind["dx_median_mm"])
    no_shadow = servo_metric(_Masks(tmp_path / "real", lambda pl, rs: (pl, np.zeros_like(rs))), tmp_path / "real")
    assert no_shadow["summary"]["rs_count_right"] == 0.0
    assert no_shadow["summary"]["dx_median_mm"] > 1.0  # the shadow's feature is gone: the error moves


def test_summary_by_hand():
    rows = [{"label": {"x_error_mm": 2.0, "n_rs": 2}, "net": {"x_error_mm": 3.0, "n_rs": 2}},
            {"label": {"x_error_mm": -2.0, "n_rs": 2}, "net": {"x_error_mm": 1.0, "n_rs": 1}},
            {"label": {"x_error_mm": 1.0, "n_rs": 1}, "net": {"x_error_mm": math.nan, "n_rs": 0}},
            {"label": {"x_error_mm": math.nan, "n_rs": 0}, "net": {"x_error_mm": 4.0, "n_rs": 0}}]
    s = summarise_servo(rows)
    assert s["frames_with_label_feature"] == 3 and s["holds"] == 1
    assert s["direction_agrees"] == pytest.approx(1 / 3)
    assert s["dx_median_mm"] == pytest.approx(2.0) and s["rs_count_right"] == pytest.approx(0.5)


def test_evaluate_real_servo_prints_the_metric(tmp_path, capsys):
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=2)
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--split", "all", "--prior-split", "",
                 "--servo", "--threads", "1"]) == 0
    assert "servo  direction agrees on" in capsys.readouterr().out
