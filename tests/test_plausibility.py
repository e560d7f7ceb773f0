"""The rib-shadow rule: a shadow begins at a rib, at the pleura or above it, and is not a speck."""

from pathlib import Path

import numpy as np
import pytest
import torch

from sipnav.lusnet.data import network_grid
from sipnav.lusnet.infer import DEFAULT_SHADOW_RULE, Segmenter
from sipnav.lusnet.model import LUSNet, LUSNetConfig
from sipnav.lusnet.weights import save_lusnet
from sipnav.perception.plausibility import ShadowRule, filter_rib_shadows

G = network_grid()


def _rows(z0_mm, z1_mm):
    return slice(int(round((z0_mm - G.z_min_mm) / G.dz_mm)), int(round((z1_mm - G.z_min_mm) / G.dz_mm)))


def _cols(x0_mm, x1_mm):
    return slice(int(round((x0_mm - G.x_min_mm) / G.dx_mm)), int(round((x1_mm - G.x_min_mm) / G.dx_mm)))


def _scene():
    """A pleural line at 20 mm between two rib shadows that begin at 14 mm (ribs), a dark column that begins
    at 60 mm (far field) and a 3 x 3 mm speck at 15 mm."""
    pl = np.zeros((G.height, G.width), bool)
    rs = np.zeros_like(pl)
    pl[_rows(19, 21), _cols(-12, 12)] = True
    rib_left, rib_right = (_rows(14, 95), _cols(-30, -14)), (_rows(14, 95), _cols(14, 30))
    far, speck = (_rows(60, 95), _cols(-8, 8)), (_rows(15, 18), _cols(-3, 0))
    for r, c in (rib_left, rib_right, far, speck):
        rs[r, c] = True
    return pl, rs, rib_left, rib_right, far, speck


def test_shadows_that_begin_below_the_pleura_and_specks_are_dropped_rib_shadows_kept():
    pl, rs, rib_left, rib_right, far, speck = _scene()
    before = rs.copy()
    out = filter_rib_shadows(pl, rs, G)
    assert out.dtype == bool and np.array_equal(rs, before)  # a new mask, the input untouched
    assert out[rib_left].all() and out[rib_right].all()
    assert not out[far].any() and not out[speck].any()
    # each rule can fail on its own: off, the component it judges stays
    assert filter_rib_shadows(pl, rs, G, ShadowRule(max_start_below_pl_mm=1e6))[far].all()
    assert filter_rib_shadows(pl, rs, G, ShadowRule(min_area_mm2=0.0))[speck].all()
    # the depth test has its margin: a shadow beginning 4 mm below the line stays, 6 mm below goes (judged
    # alone: right beneath the line, the line-over-it test would drop both)
    depth_only = ShadowRule(max_under_pl=1.0)
    for start, kept in ((24.0, True), (26.0, False)):
        rs2 = np.zeros_like(rs)
        rs2[_rows(start, 95), _cols(-8, 8)] = True
        assert filter_rib_shadows(pl, rs2, G, depth_only)[_rows(start, 95), _cols(-8, 8)].all() == kept


def test_a_dark_region_right_beneath_the_pleural_line_is_no_rib_shadow():
    """A rib hides the pleura: where the line runs on right above a dark region (a view between the ribs, dark
    between A-lines), that region is dropped; a rib's shadow that the line only reaches at its edges stays, and
    so does one with a line far above it (a fascia)."""
    pl = np.zeros((G.height, G.width), bool)
    pl[_rows(19, 21), _cols(-60, 60)] = True  # the line across the whole view
    rs = np.zeros_like(pl)
    under = (_rows(23, 60), _cols(-10, 10))  # begins 3 mm below it: passes the depth test
    rs[under] = True
    assert not filter_rib_shadows(pl, rs, G)[under].any()
    assert filter_rib_shadows(pl, rs, G, ShadowRule(max_under_pl=1.0))[under].all()  # the rule off: it stays
    # the line 12 mm above it (beyond under_pl_mm = 10): not over it
    pl2 = np.zeros_like(pl)
    pl2[_rows(10, 12), _cols(-60, 60)] = True
    rs2 = np.zeros_like(pl)
    rs2[_rows(23, 60), _cols(-10, 10)] = True
    assert filter_rib_shadows(pl2, rs2, G, ShadowRule(max_start_below_pl_mm=20.0))[_rows(23, 60), _cols(-10, 10)].all()
    # a shadow 16 mm wide beginning 3 mm below the line: with the line over 11 of its 16 mm (12 of its 16 bins:
    # 0.75) it stays, over 14 mm (14 bins: 0.875) it goes (the 80 % threshold lies between), unless the
    # threshold is raised above that
    shadow = (_rows(23, 95), _cols(-8, 8))
    rs3 = np.zeros_like(pl)
    rs3[shadow] = True
    for x1, kept in ((3.0, True), (6.0, False)):
        pl3 = np.zeros_like(pl)
        pl3[_rows(19, 21), _cols(-8, x1)] = True
        assert filter_rib_shadows(pl3, rs3, G)[shadow].all() == kept, x1
    assert filter_rib_shadows(pl3, rs3, G, ShadowRule(max_under_pl=0.99))[shadow].all()


def test_in_a_convex_fan_the_line_over_a_shadow_is_read_along_the_beam():
    """On the network's convex grid: a dark region beneath the curved pleural line goes in a view without ribs;
    beside a rib's shadow (along a ray, the line stopping at it) it stays, since there the line over it may be
    another rib's surface; with the line run on over the rib too, the rule trusts the line and both go."""
    from sipnav.lusnet.infer import NETWORK_APEX_MM

    x, z = G.pixel_to_mm(*np.meshgrid(np.arange(G.width), np.arange(G.height)))
    theta, rho = np.degrees(np.arctan2(x, z - NETWORK_APEX_MM)), np.hypot(x, z - NETWORK_APEX_MM)
    line = (np.abs(rho - 62.0) < 1.2)
    pl = line & (theta > -18) & (theta < 30)  # the pleura, stopping at the rib on the left
    under = (theta > -8) & (theta < 8) & (rho > 65) & (rho < 110)
    rib = (theta > -27) & (theta < -19) & (rho > 64) & (rho < 140)  # begins just below the line's depth
    assert not filter_rib_shadows(pl, under, G, apex_mm=NETWORK_APEX_MM).any()
    out = filter_rib_shadows(pl, under | rib, G, apex_mm=NETWORK_APEX_MM)
    assert out[rib].all() and out[under].all()
    out = filter_rib_shadows(line & (theta > -35) & (theta < 30), under | rib, G, apex_mm=NETWORK_APEX_MM)
    assert not out[rib].any() and not out[under].any()


def test_a_region_under_the_line_stays_where_a_rib_is_in_view():
    """The line-over-it test judges views without ribs: where another shadow passes every test, a dark column
    under the line is kept (the line over it may be a rib's bright surface taken for the pleura)."""
    pl = np.zeros((G.height, G.width), bool)
    pl[_rows(19, 21), _cols(-12, 60)] = True  # the line, from the left rib on to the right edge
    rs = np.zeros_like(pl)
    under, rib = (_rows(23, 60), _cols(10, 30)), (_rows(14, 95), _cols(-30, -14))
    rs[under] = True
    assert not filter_rib_shadows(pl, rs, G)[under].any()
    rs[rib] = True
    out = filter_rib_shadows(pl, rs, G)
    assert out[under].all() and out[rib].all()


def test_a_piece_beneath_a_region_under_the_line_is_not_claimed_by_it():
    """The piece-broken-off-the-bottom rule keeps only pieces of shadows that pass: a deep patch beneath a dark
    region under the line goes with it."""
    pl = np.zeros((G.height, G.width), bool)
    pl[_rows(19, 21), _cols(-60, 60)] = True
    rs = np.zeros_like(pl)
    rs[_rows(23, 60), _cols(-10, 10)] = True
    piece = (_rows(62, 80), _cols(-8, 8))
    rs[piece] = True
    assert not filter_rib_shadows(pl, rs, G).any()
    assert filter_rib_shadows(pl, rs, G, ShadowRule(max_under_pl=1.0))[piece].all()


def test_the_area_is_in_mm2_of_the_grid_s_pixels():
    """The grid's pixels are not square (0.65 x 0.42 mm): a 5 x 9 mm patch (45 mm^2) is too small, 6 x 10 mm
    (60 mm^2) is not."""
    assert G.dx_mm / G.dz_mm > 1.3
    pl = np.zeros((G.height, G.width), bool)
    for (w, h), kept in (((5.0, 9.0), False), ((6.0, 10.0), True)):
        rs = np.zeros_like(pl)
        rs[_rows(15, 15 + h), _cols(-3, -3 + w)] = True
        area = rs.sum() * G.dx_mm * G.dz_mm
        assert abs(area - w * h) < 0.2 * w * h
        assert filter_rib_shadows(pl, rs, G).any() == kept, (w, h, area)


def test_the_pleural_line_s_depth_is_read_beside_the_shadow():
    """A pleural line at 40 mm beside a shadow that begins at 43 mm keeps it, though most of the line lies at
    10 mm elsewhere; the same piece 20 mm to the side (beyond the 15 mm window) does not."""
    rs = np.zeros((G.height, G.width), bool)
    shadow = (_rows(43, 95), _cols(-40, -30))
    rs[shadow] = True
    for x0, kept in ((-28.0, True), (-10.0, False)):
        pl = np.zeros_like(rs)
        pl[_rows(39, 41), _cols(x0, x0 + 8)] = True  # the line beside the shadow, at 40 mm
        pl[_rows(9, 11), _cols(20, 80)] = True  # most of the line, at 10 mm, far away
        assert filter_rib_shadows(pl, rs, G)[shadow].all() == kept, x0


def test_without_a_pleural_line_only_the_area_rule_applies():
    pl, rs, rib_left, _, far, speck = _scene()
    out = filter_rib_shadows(np.zeros_like(pl), rs, G)
    assert out[rib_left].all() and out[far].all() and not out[speck].any()


def test_a_shallow_false_piece_of_line_beside_a_true_shadow_does_not_condemn_it():
    pl, rs, rib_left, *_ = _scene()
    pl[:] = False
    pl[_rows(29, 32), _cols(-12, 50)] = True  # the pleura at 30 mm, long
    pl[_rows(4, 7), _cols(-45, -14)] = True  # a fascia at 5 mm above the left rib: most of the line beside it
    rs[:] = False
    rs[_rows(26, 95), _cols(-30, -14)] = True  # the left rib at 26 mm, above the pleura
    assert filter_rib_shadows(pl, rs, G)[_rows(26, 95), _cols(-30, -14)].all()


def test_bad_arguments_are_named():
    pl, rs, *_ = _scene()
    with pytest.raises(ValueError, match=r"pl \(10, 10\).*grid"):
        filter_rib_shadows(np.zeros((10, 10), bool), rs, G)
    for kw in ({"max_start_below_pl_mm": -1.0}, {"min_area_mm2": float("nan")}, {"window_mm": True},
               {"max_under_pl": 1.5}, {"under_pl_mm": -2.0}, {"under_pl_mm": 0.0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            ShadowRule(**kw)


@pytest.fixture(scope="module")
def segmenter_pair(tmp_path_factory):
    torch.manual_seed(0)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2))).eval()
    path = save_lusnet(model, tmp_path_factory.mktemp("w") / "m.safetensors")
    return Segmenter(path, backend="torch", threads=1), Segmenter(path, backend="torch", threads=1, shadow_rule=None)


def test_the_segmenter_drops_implausible_shadows_with_their_probabilities(segmenter_pair, monkeypatch):
    with_rule, without = segmenter_pair
    assert with_rule.shadow_rule == DEFAULT_SHADOW_RULE and without.shadow_rule is None
    pl, rs, rib_left, _, far, speck = _scene()
    prob = np.stack([np.where(pl, 0.9, 0.1), np.where(rs, 0.8, 0.1)]).astype(np.float32)
    for seg in segmenter_pair:  # the network's output replaced by the scene (logits of its probabilities)
        monkeypatch.setattr(seg, "_probabilities", lambda x, p=prob: p.copy())
    frame = np.full((G.height, G.width), 90, np.uint8)  # a frame on the network's own grid: its mm are known
    a, b = with_rule.predict(frame, crop_fan=False), without.predict(frame, crop_fan=False)
    assert np.array_equal(b.rs, rs) and np.array_equal(a.pl, b.pl)
    assert a.rs[rib_left].all() and not a.rs[far].any() and not a.rs[speck].any()
    assert np.array_equal(a.rs, a.prob[1] > with_rule.threshold)  # masks and probabilities agree
    assert (a.prob[1][far] == 0).all() and np.array_equal(a.prob[1][rib_left], b.prob[1][rib_left])
    # a squashed bounding box has no millimetres: the rule does not guess them
    c = with_rule.predict(frame, crop_fan=True)
    assert np.array_equal(c.rs, b.rs)
    with pytest.raises(ValueError, match="shadow_rule"):
        Segmenter(with_rule.weights, backend="torch", shadow_rule="on")


REAL_CLIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lus-real-cc-by" / "clips"


@pytest.mark.skipif(not REAL_CLIPS.is_dir(), reason="the real CC BY clips are not on this machine")
def test_on_real_validation_frames_the_rule_only_removes_false_shadows(tmp_path):
    """The shipped network on the labelled real validation frames (never the test frames): the rule, and its
    line-over-it test alone, lift the rib-shadow Dice of the views without ribs and cost no frame with ribs
    anything."""
    from sipnav.eval.results import REAL_SPLITS
    from sipnav.lusnet.evaluate_real import evaluate_real
    from sipnav.lusnet.labels import build_real_set

    splits = dict(item.split("=") for item in REAL_SPLITS.split(","))
    data = tmp_path / "real"
    build_real_set(Path(__file__).resolve().parents[1] / "data" / "lus_real_labels" / "annotations", REAL_CLIPS, data,
                   splits)
    on, no_line_test, off = (
        evaluate_real(Segmenter(threads=1, shadow_rule=rule), data, "validation", None, clips_dir=REAL_CLIPS)
        for rule in (DEFAULT_SHADOW_RULE, ShadowRule(max_under_pl=1.0), None))
    assert on["net"]["dice_pl"] == off["net"]["dice_pl"]
    assert on["net"]["dice_rs"] > off["net"]["dice_rs"] + 0.05, (on["net"], off["net"])
    # the line-over-it test on its own clears views without ribs: five with the four-stage network it was chosen
    # on, two with the shipped network (whose other false shadows the rest of the rule already takes)
    cleared = [a["id"] for a, c in zip(on["rows"], no_line_test["rows"])
               if not a["label_rs"] and a["net"]["dice_rs"] == 1.0 > c["net"]["dice_rs"]]
    assert len(cleared) >= 2, (cleared, on["net"], no_line_test["net"])
    for a, b, c in zip(on["rows"], off["rows"], no_line_test["rows"]):
        if b["label_rs"]:
            assert a["net"]["dice_rs"] >= max(b["net"]["dice_rs"], c["net"]["dice_rs"]) - 0.005, a["id"]


def test_a_piece_broken_off_the_bottom_of_a_rib_shadow_stays():
    pl, rs, rib_left, *_ = _scene()
    rs[_rows(80, 95), _cols(-30, -14)] = False  # the left rib's shadow broken at 80 mm ...
    piece = (_rows(82, 95), _cols(-28, -16))  # ... its bottom a piece of its own
    rs[piece] = True
    lone = (_rows(82, 95), _cols(33, 45))  # a dark patch as deep, beneath no rib (its own component)
    rs[lone] = True
    out = filter_rib_shadows(pl, rs, G)
    assert out[piece].all() and not out[lone].any()
    # a narrow rib shadow ending above a wide dark region that goes on below it: the region continues it
    rs = np.zeros_like(pl)
    rs[_rows(14, 40), _cols(-30, -22)] = True
    wide = (_rows(42, 95), _cols(-45, -5))
    rs[wide] = True
    assert filter_rib_shadows(pl, rs, G)[wide].all()
    # a rib shadow slanting outwards (a convex fan) does not claim a patch beside its lower part
    rs = np.zeros_like(pl)
    for z in np.arange(14, 95, G.dz_mm / 2):
        shift = -30 * (z - 14) / 81
        rs[_rows(z, z + G.dz_mm), _cols(-30 + shift, -14 + shift)] = True
    beside = (_rows(75, 95), _cols(-30, -10))
    rs[beside] = True
    out = filter_rib_shadows(pl, rs, G)
    assert out[_rows(14, 20), _cols(-30, -14)].any() and not out[beside].any()
    # nor does a shadow whose bottom spans a patch that begins far above that bottom (inside a U)
    rs = np.zeros_like(pl)
    rs[_rows(14, 95), _cols(-40, -34)] = rs[_rows(14, 95), _cols(-16, -10)] = rs[_rows(85, 95), _cols(-40, -10)] = True
    inside = (_rows(50, 75), _cols(-28, -22))
    rs[inside] = True
    assert not filter_rib_shadows(pl, rs, G)[inside].any()


def test_many_components_are_judged_alike_on_either_lookup_path():
    """Up to 255 components the kept labels are looked up in an 8-bit table, beyond it by indexing: a rib shadow
    among 20 or 600 specks comes out the same."""
    pl, _, *_ = _scene()
    for specks in (20, 600):
        rs = np.zeros_like(pl)
        rib = (_rows(14, 95), _cols(-30, -14))
        rs[rib] = True
        rng = np.random.default_rng(specks)
        r = rng.integers(0, G.height // 2, specks) * 2
        c = rng.integers(G.width // 2 + 10, G.width // 2 + 60, specks) * 2 - G.width // 2
        rs[r, c] = True  # single pixels two apart: each its own component
        out = filter_rib_shadows(pl, rs, G)
        assert out[rib].all() and out.sum() == rs[rib].sum(), specks


def test_in_a_convex_fan_depth_and_beneath_follow_the_beam():
    """A rib shadow near the sector's edge runs along a ray from the fan's apex, slanting outwards: a piece
    broken off its bottom lies further out than the shadow's lowest columns, but on the same beam angles."""
    from sipnav.lusnet.infer import NETWORK_APEX_MM
    from sipnav.sim.probe import ConvexProbe

    assert NETWORK_APEX_MM == -ConvexProbe().radius_mm
    x, z = G.pixel_to_mm(*np.meshgrid(np.arange(G.width), np.arange(G.height)))
    theta, rho = np.degrees(np.arctan2(x, z - NETWORK_APEX_MM)), np.hypot(x, z - NETWORK_APEX_MM)
    pl = (np.abs(theta) < 20) & (np.abs(rho - 62.0) < 1.2)  # the pleura parallel to the face, 17 mm deep
    ray = (theta > -33) & (theta < -27)
    upper, lower = ray & (rho > 60) & (rho < 80), ray & (rho > 95) & (rho < 140)
    rs = upper | lower
    out = filter_rib_shadows(pl, rs, G, apex_mm=NETWORK_APEX_MM)
    assert out[upper].all() and out[lower].all()
    # read as a linear grid, the piece lies beside the shadow's lowest columns: dropped
    assert not filter_rib_shadows(pl, rs, G)[lower].any()
    # a dark patch as deep on other beams is still dropped
    other = (theta > -12) & (theta < -4) & (rho > 100) & (rho < 140)
    assert not filter_rib_shadows(pl, rs | other, G, apex_mm=NETWORK_APEX_MM)[other].any()
    with pytest.raises(ValueError, match="apex_mm"):
        filter_rib_shadows(pl, rs, G, apex_mm=0.0)
