"""Fan detection and physical resampling (sipnav.perception.fan), and labels drawn on real frames."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from sipnav.lusnet.labels import PL_BAND_MM, LabelError, load_annotation, rasterise, Annotation
from sipnav.eval.fan_marks import GEOMETRIES, MARKS, clip_fans, draw_marks, fan_mark_study, synthetic_scan, true_fan, write_fan_marks
from sipnav.perception.fan import Fan, FanError, detect_fan, mm_per_px, resample_to_grid
from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim.world import WorldConfig
from sipnav.sim.probe import ConvexProbe, ImageGeometry


TRUE = Fan(apex_x=190.0, apex_y=-150.0, theta_left=math.radians(-30), theta_right=math.radians(30),
           r_inner=155.0, r_outer=515.0, shape=(380, 380))


def test_detect_fan_recovers_a_known_fan_with_ui_and_margins():
    fan = detect_fan(synthetic_scan(TRUE))
    assert abs(fan.apex_x - TRUE.apex_x) < 3 and abs(fan.apex_y - TRUE.apex_y) < 6
    assert abs(fan.theta_left - TRUE.theta_left) < math.radians(1.0)
    assert abs(fan.theta_right - TRUE.theta_right) < math.radians(1.0)
    # the scale comes from the radii: within 1.5 %
    assert abs(fan.r_inner / TRUE.r_inner - 1) < 0.015 and abs(fan.r_outer / TRUE.r_outer - 1) < 0.015
    iou = (fan.mask() & TRUE.mask()).sum() / (fan.mask() | TRUE.mask()).sum()
    assert iou > 0.97


def test_detect_fan_on_the_simulator_gives_its_probe():
    probe = ConvexProbe()
    x0, x1, z0, z1 = probe.fan_bounds_mm()
    w = 320  # square pixels, so that angles in pixels are angles in mm
    world = UltrasoundWorld(get_subject("human1"), seed=0,
                            config=WorldConfig(image_width=w, image_height=round(w * (z1 - z0) / (x1 - x0))))
    frame = world.render(world.sip_pose()).image
    fan = detect_fan(frame)
    assert abs(fan.sector_deg - probe.sector_deg) < 2.0
    s = mm_per_px(fan, face_radius_mm=probe.radius_mm)
    # the face radius gives the depth: the face's arc is found to ~3 px (of 87 here), so within 7 %
    assert abs(fan.depth_px * s - probe.depth_mm) / probe.depth_mm < 0.07


def test_detect_fan_in_a_zoomed_export_whose_edges_leave_the_image_near_the_top():
    """Exports zoomed onto the pleura (the CC BY volpicelli clips v2-v4): the near field is cut flat at
    the top row and the fan's edges run into the image's sides at a fifth of its height."""
    zoomed = Fan(apex_x=200.0, apex_y=-230.0, theta_left=math.radians(-32), theta_right=math.radians(32),
                 r_inner=230.0, r_outer=650.0, shape=(400, 400))
    img = synthetic_scan(zoomed, ui=False)
    inside = [y for y in range(400) if img[y, 0] == 0 and img[y, -1] == 0]
    assert 60 < len(inside) <= 100  # the middle of the height (rows 100-300) has no edge to fit
    fan = detect_fan(img)
    assert abs(fan.apex_x - zoomed.apex_x) < 3 and abs(fan.apex_y - zoomed.apex_y) < 8
    # fitted over 90 rows instead of 200: the angles to 1.5 deg, the scale (from the face) to 3 %
    assert abs(fan.theta_left - zoomed.theta_left) < math.radians(1.5)
    assert abs(fan.theta_right - zoomed.theta_right) < math.radians(1.5)
    assert abs(fan.r_inner / zoomed.r_inner - 1) < 0.03
    # zoomed further, the edges are inside the image on too few rows to fit: still a clear error
    deeper = Fan(apex_x=200.0, apex_y=-120.0, theta_left=math.radians(-55), theta_right=math.radians(55),
                 r_inner=120.0, r_outer=560.0, shape=(400, 400))
    with pytest.raises(FanError, match="cut by the image border"):
        detect_fan(synthetic_scan(deeper, ui=False))


def test_a_fan_cut_flat_at_the_top_has_its_face_there_though_some_columns_start_dark():
    """A near field dark in a few columns (a third of the middle here) starts the bright region lower there;
    the face is still the image's top row, where most of the fan begins (the volpicelli exports: their scale
    was 5-9 % small when the face came from those columns)."""
    zoomed = Fan(apex_x=200.0, apex_y=-230.0, theta_left=math.radians(-32), theta_right=math.radians(32),
                 r_inner=230.0, r_outer=650.0, shape=(400, 400))
    img = synthetic_scan(zoomed, ui=False)
    img[:12, 170:205] = 0  # dark near field over a third of the middle columns
    fan = detect_fan(img)
    assert abs(fan.r_inner / -fan.apex_y - 1) < 1e-6  # the face is the top row ...
    assert abs(fan.r_inner / zoomed.r_inner - 1) < 0.03  # ... so the scale is right


def _oracle(shift=(0.0, 0.0), inner_scale=1.0, left_deg=0.0):
    """A detector that knows each synthetic geometry (by image size) and errs by exactly ``shift`` of the apex,
    ``inner_scale`` of the face radius and ``left_deg`` of the left edge: the study must report those errors."""
    fans = {shape: true_fan(shape, half, r_in, depth) for _, shape, half, r_in, depth in GEOMETRIES}
    assert len(fans) == len(GEOMETRIES)  # the image size names the geometry

    def detect(img):
        t = fans[img.shape]
        return Fan(t.apex_x + shift[0], t.apex_y + shift[1], t.theta_left + math.radians(left_deg), t.theta_right,
                   t.r_inner * inner_scale, t.r_outer, t.shape)
    return detect


def test_the_fan_mark_study_reports_a_seeded_error_exactly():
    keys = ("apex_px", "edge_deg", "scale_face_pct", "scale_depth_pct")
    exact = fan_mark_study(seeds=1, detector=_oracle())["summary"]
    assert all(s[k]["max"] == 0.0 for s in exact.values() for k in keys)
    moved = fan_mark_study(seeds=1, kinds=("none", "ticks 2 px outside"), detector=_oracle(shift=(3.0, -4.0)))
    assert all(abs(s["apex_px"]["median"] - 5.0) < 1e-9 and s["scale_face_pct"]["max"] == 0.0
               for s in moved["summary"].values())
    turned = fan_mark_study(seeds=1, kinds=("none",), detector=_oracle(left_deg=0.7))["summary"]["none"]
    assert abs(turned["edge_deg"]["max"] - 0.7) < 1e-9 and turned["apex_px"]["max"] == 0.0
    big = fan_mark_study(seeds=1, kinds=("none",), detector=_oracle(inner_scale=1.1))
    assert abs(big["summary"]["none"]["scale_face_pct"]["median"] - 100 * (1 - 1 / 1.1)) < 1e-6  # 9.09 %
    for row in big["rows"]:  # signed, per frame: the depth in px grew shorter, so its scale is too large
        _, shape, half, r_in, depth = next(g for g in GEOMETRIES if g[0] == row["geometry"])
        assert abs(row["scale_depth_pct"] - 100 * (depth / (r_in + depth - 1.1 * r_in) - 1)) < 1e-9
        assert abs(row["scale_face_pct"] - 100 * (1 / 1.1 - 1)) < 1e-9


def test_each_kind_of_mark_lies_outside_the_fan_and_differs_from_the_others():
    for _, shape, half, r_in, depth in GEOMETRIES:
        fan = true_fan(shape, half, r_in, depth)
        assert fan.mask()[5:8].any() and not fan.mask()[:4].any()  # the face's corners on row 5
        base = synthetic_scan(fan, ui=False)
        drawn = {kind: draw_marks(base, fan, kind) for kind in MARKS}
        assert np.array_equal(drawn["none"], base)
        inside = cv2.erode(fan.mask().astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        for kind, img in drawn.items():
            changed = img != base
            assert not (changed & inside).any(), kind  # beside the fan (ticks on the edge touch it), not on its speckle
            assert kind == "none" or changed.sum() >= 10, kind
        others = [img for kind, img in drawn.items() if kind != "none"]
        assert all(not np.array_equal(a, b) for i, a in enumerate(others) for b in others[i + 1:])
    with pytest.raises(ValueError, match="kind"):
        draw_marks(base, fan, "rulers")


def test_marks_beside_the_fan_move_its_face_scale_but_not_its_depth_scale(tmp_path):
    """What the README advises: with ticks or digits beside the fan, give the imaging depth (--depth-mm). The
    face radius's scale is off by several per cent there; the depth's stays within 2.5 % for every mark kind."""
    res = fan_mark_study(seeds=1)
    s = res["summary"]
    assert s["none"]["failed"] == 0 and s["none"]["edge_deg"]["max"] < 1.0 and s["none"]["scale_face_pct"]["max"] < 5
    assert all(v["scale_depth_pct"]["max"] < 2.5 for v in s.values() if v["scale_depth_pct"]["max"] is not None)
    assert s["ticks 2 px outside"]["scale_face_pct"]["median"] > 2 * s["none"]["scale_face_pct"]["median"]
    md, js = write_fan_marks(res, tmp_path)
    assert len(md.read_text().splitlines()) == 2 + len(MARKS) + 2
    assert len(json.loads(js.read_text())["rows"]) == len(GEOMETRIES) * len(MARKS)
    for bad in (("rulers",), (), ("none", "none")):
        with pytest.raises(ValueError, match="kinds"):
            fan_mark_study(seeds=1, kinds=bad)
    with pytest.raises(ValueError, match="seeds"):
        fan_mark_study(seeds=0)
    never = fan_mark_study(seeds=1, kinds=("none",), detector=lambda img: detect_fan(np.zeros_like(img)))
    assert never["summary"]["none"]["failed"] == len(GEOMETRIES) and never["summary"]["none"]["apex_px"]["max"] is None
    md, js = write_fan_marks(never, tmp_path / "never")
    assert "| none | - | - | - | - |" in md.read_text() and "NaN" not in js.read_text()


def _clip(path, fan, frames=6):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (fan.shape[1], fan.shape[0]))
    for k in range(frames):
        vw.write(cv2.cvtColor(synthetic_scan(fan, seed=k, ui=False), cv2.COLOR_GRAY2BGR))
    vw.release()


def test_clip_fans_gives_each_clips_fan_and_their_spread(tmp_path):
    """Two recordings of one fan and one of a shallower scan: per clip its median radii; across clips the range."""
    _clip(tmp_path / "a_1.avi", TRUE)
    _clip(tmp_path / "a_2.avi", TRUE)
    shallower = Fan(TRUE.apex_x, TRUE.apex_y, TRUE.theta_left, TRUE.theta_right, TRUE.r_inner, TRUE.r_outer - 60,
                    TRUE.shape)
    _clip(tmp_path / "b_1.avi", shallower)
    (tmp_path / "notes.txt").write_text("not a clip")
    same = clip_fans(tmp_path, "a_*", frames=3)
    assert sorted(same["clips"]) == ["a_1.avi", "a_2.avi"] and same["without_fan"] == 0
    assert all(c["frames"] == 3 for c in same["clips"].values())
    assert same["range"]["depth_px"]["spread_pct"] < 1.0
    assert abs(same["clips"]["a_1.avi"]["r_inner_px"] / TRUE.r_inner - 1) < 0.03
    both = clip_fans(tmp_path, "*", frames=3)
    lo, hi = both["range"]["depth_px"]["min"], both["range"]["depth_px"]["max"]
    assert abs((hi - lo) - 60) < 8  # the shallower scan's 60 px less depth is found
    with pytest.raises(ValueError, match="no video matches 'c_\\*'"):
        clip_fans(tmp_path, "c_*")
    with pytest.raises(ValueError, match="frames"):
        clip_fans(tmp_path, frames=0)
    res = fan_mark_study(seeds=1, kinds=("none",)) | {"real": same}
    md, _ = write_fan_marks(res, tmp_path / "out")
    assert "| a_2.avi | 3 |" in md.read_text() and "Real clips `a_*`" in md.read_text()


def test_fan_marks_command_writes_its_table_and_names_a_bad_option(tmp_path, capsys):
    from sipnav.cli import main

    assert main(["lab", "fan-marks", "--seeds", "1", "--kinds", "none, ticks on the edge,none", "--out", str(tmp_path)]) == 0
    assert "| ticks on the edge |" in capsys.readouterr().out
    assert len(json.loads((tmp_path / "fan_marks.json").read_text())["rows"]) == 2 * len(GEOMETRIES)
    for args, said in ((["--kinds", "rulers"], "--kinds"), (["--kinds", " , "], "--kinds"),
                       (["--seeds", "0"], "--seeds=0"), (["--out", str(tmp_path / "fan_marks.md")], "is a file"),
                       (["--clips", str(tmp_path / "none")], "--clips"), (["--clips", str(tmp_path)], "no video matches")):
        out = args[1] if args[0] == "--out" else str(tmp_path / "x")
        assert main(["lab", "fan-marks", *args] + ([] if args[0] == "--out" else ["--out", out])) == 2
        assert said in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("case,match", [
    ("black", "no fan"), ("linear", "parallel"), ("cropped", "symmetric|cut by the image border"),
    ("tiny", "at least 16"), ("nan", "NaN"),
])
def test_no_fan_is_a_clear_error(case, match):
    if case == "black":
        img = np.zeros((200, 200), np.uint8)
    elif case == "linear":  # a linear probe's rectangle
        img = np.zeros((200, 200), np.uint8)
        img[20:190, 40:160] = np.random.default_rng(0).integers(30, 200, (170, 120))
    elif case == "cropped":  # the fan's left edge cut away by a crop
        img = synthetic_scan(TRUE, ui=False)[:, 120:]
        img = np.ascontiguousarray(np.pad(img, ((0, 0), (3, 0))))
    elif case == "tiny":
        img = np.zeros((8, 8), np.uint8)
    else:
        img = np.full((100, 100), np.nan)
    with pytest.raises(FanError, match=match):
        detect_fan(img)


def test_resampling_puts_anatomy_at_its_depth_in_mm_and_maps_masks_back():
    frame = synthetic_scan(TRUE, ui=False)
    r, a = TRUE.polar(*np.meshgrid(np.arange(380), np.arange(380)))
    depth_mm = 120.0
    s = depth_mm / TRUE.depth_px
    line = (np.abs(r - (TRUE.r_inner + 40.0 / s)) < 1.5) & TRUE.mask()  # an arc 40 mm below the face
    frame[line] = 255
    geom = ImageGeometry.for_probe(ConvexProbe(), 256, 256)
    grid, mapping = resample_to_grid(frame, TRUE, geom, depth_mm=depth_mm)
    assert grid.shape == (256, 256) and abs(mapping.mm_per_px - s) < 1e-9
    col = 128
    row = int(np.argmax(grid[:, col].astype(int)))  # the arc, after anti-aliasing
    _, z = geom.pixel_to_mm(col, row)
    assert grid[row, col] > 150 and abs(float(z) - 40.0) < 1.0  # probe frame: 40 mm below the face, centre line
    back = mapping.to_source(grid > 0)
    src = TRUE.mask() & (r <= TRUE.r_inner + depth_mm * 1.0 / s)
    covered = geom.z_max_mm  # the grid covers 100 mm of the 120 mm fan: compare where both exist
    near = src & (r <= TRUE.r_inner + covered / s - 2) & (np.abs(a) < math.radians(30) - 0.02)
    assert (back & near).sum() / near.sum() > 0.97
    with pytest.raises(FanError, match="depth_mm"):
        resample_to_grid(frame, TRUE, geom, depth_mm=-3.0)
    with pytest.raises(FanError, match="shape"):
        mapping.to_source(np.zeros((10, 10), bool))


def test_annotation_errors_name_the_file_and_key(tmp_path):
    bad = {"clip": "x.mpeg", "frame": 3, "pl": [[[1, 2]]], "rs": []}
    p = tmp_path / "a.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(LabelError, match=r"pl\[0\].*at least 2"):
        load_annotation(p)
    p.write_text(json.dumps({"frame": 3}))
    with pytest.raises(LabelError, match="clip=None"):
        load_annotation(p)
    p.write_text("{not json")
    with pytest.raises(LabelError, match="not readable JSON"):
        load_annotation(p)


_REAL_CLIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lus-real-cc-by" / "clips"


@pytest.mark.skipif(not _REAL_CLIPS.is_dir(), reason="the real CC BY clips are not on this machine")
def test_a_labelled_set_is_built_from_several_annotation_folders(tmp_path):
    """label build --annotations A --annotations B: the frames of both folders in one set."""
    import shutil

    from sipnav.cli import main

    src = sorted((Path(__file__).resolve().parents[1] / "data" / "lus_real_labels" / "annotations").glob("Reg_pat4*.json"))
    for name, files in (("a", src[:1]), ("b", src[1:3])):
        (tmp_path / name).mkdir()
        for f in files:
            shutil.copy(f, tmp_path / name)
    splits = "neuruppin_pat4=validation"
    assert main(["label", "build", "--annotations", str(tmp_path / "a"), "--annotations", str(tmp_path / "b"),
                 "--clips", str(_REAL_CLIPS), "--splits", splits, "--out", str(tmp_path / "out")]) == 0
    manifest = (tmp_path / "out" / "manifest.csv").read_text().splitlines()
    assert sorted(line.split(",")[0] for line in manifest[1:]) == sorted(f.stem for f in src[:3])


def test_building_from_several_folders_refuses_a_frame_drawn_twice_before_writing(tmp_path):
    """The same frame (clip and index) in two files, of two folders or under another name, would be written
    twice and counted twice: an error that names both files, before anything is written; so is a folder given
    twice or none."""
    from sipnav.lusnet.labels import build_real_set

    ann = {"clip": "Reg_pat4Image_140238.mpeg", "frame": 86, "pl": [], "rs": [], "annotator": "t", "notes": ""}
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    (tmp_path / "a" / "one.json").write_text(json.dumps(ann))
    (tmp_path / "b" / "renamed.json").write_text(json.dumps(ann))
    splits = {"neuruppin_pat4": "validation"}
    with pytest.raises(LabelError, match=r"Reg_pat4Image_140238_f0086.*one\.json.*renamed\.json"):
        build_real_set([tmp_path / "a", tmp_path / "b"], tmp_path / "no_clips", tmp_path / "out", splits)
    assert not (tmp_path / "out").exists()
    with pytest.raises(LabelError, match="given twice"):
        build_real_set([tmp_path / "a", tmp_path / "a"], tmp_path / "no_clips", tmp_path / "out", splits)
    with pytest.raises(LabelError, match="no folder"):
        build_real_set([], tmp_path / "no_clips", tmp_path / "out", splits)
    with pytest.raises(LabelError, match="has no split"):
        build_real_set([tmp_path / "a"], tmp_path / "no_clips", tmp_path / "out", {})
    assert not (tmp_path / "out").exists()


def test_rasterise_draws_a_band_of_the_protocol_thickness_inside_the_fan():
    frame = synthetic_scan(TRUE, ui=False)
    ann = Annotation("x.mpeg", 0, pl=[np.array([[140.0, 200.0], [240.0, 200.0]])],
                     rs=[np.array([[60.0, 150.0], [120.0, 150.0], [120.0, 600.0], [-50.0, 600.0]])])
    pl, rs, s = rasterise(ann, frame)
    thick = pl[:, 190].sum()
    assert abs(thick - PL_BAND_MM / s) <= 1.5
    fan = detect_fan(frame).mask()
    assert rs.any() and not (rs.astype(bool) & ~fan).any()  # clipped to the fan


def write_real_set(root, n=4, no_shadow=()):
    """A tiny labelled 'real' set on synthetic fans: a bright PL band and a shadow (none in the frames
    ``no_shadow``), splits by subject."""
    import csv

    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rows = []
    for k in range(n):
        fan = Fan(190.0 + 3 * k, -150.0, math.radians(-30), math.radians(30), 155.0, 515.0, (380, 380))
        frame = synthetic_scan(fan, seed=k, ui=False)
        ann = Annotation("x.mpeg", k, pl=[np.array([[150.0, 60.0 + 2 * k], [260.0, 60.0 + 2 * k]])],
                         rs=[] if k in no_shadow else [np.array([[60.0, 40.0], [120.0, 40.0], [120.0, 600.0], [-50.0, 600.0]])])
        pl, rs, s = rasterise(ann, frame)
        frame[pl.astype(bool)] = 250
        frame[rs.astype(bool)] //= 6
        cv2.imwrite(str(root / "images" / f"f{k}.png"), frame)
        cv2.imwrite(str(root / "masks" / f"f{k}_pl.png"), pl * 255)
        cv2.imwrite(str(root / "masks" / f"f{k}_rs.png"), rs * 255)
        rows.append({"id": f"x_f{k:04d}", "subject": f"s{k % 2}", "image": f"images/f{k}.png", "pl": f"masks/f{k}_pl.png",
                     "rs": f"masks/f{k}_rs.png", "mm_per_px": round(s, 4), "split": ("validation", "test")[k % 2]})
    with (root / "manifest.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_evaluate_real_scores_the_network_and_a_location_prior(tmp_path):
    from sipnav.lusnet.data import DatasetError
    from sipnav.lusnet.evaluate_real import evaluate_real
    from sipnav.lusnet.infer import Segmenter

    write_real_set(tmp_path / "real")
    seg = Segmenter(threads=1)
    res = evaluate_real(seg, tmp_path / "real", "test", "validation")
    assert res["frames"] == 2 and res["subjects"] == ["s1"]
    for key in ("net", "prior"):
        assert 0.0 <= res[key]["dice_pl"] <= 1.0 and 0.0 <= res[key]["dice_rs"] <= 1.0
    # the prior is made of frames whose labels sit where the test frames' do: it must score well
    assert res["prior"]["dice_rs"] > 0.8 and res["prior"]["pl_line_mm"] < 2.0
    with pytest.raises(DatasetError, match="no samples in split 'nope'"):
        evaluate_real(seg, tmp_path / "real", "nope")
    assert "net_by_view" not in res  # every test frame has a shadow: nothing to tell apart
    write_real_set(tmp_path / "mixed", no_shadow=(1,))
    res = evaluate_real(seg, tmp_path / "mixed", None, None)
    views = res["net_by_view"]
    assert views["with_ribs"]["frames"] == 3 and views["without_ribs"]["frames"] == 1
    rows = {r["label_rs"]: r["net"]["dice_rs"] for r in res["rows"] if not r["label_rs"]}
    assert views["without_ribs"]["dice_rs"] == pytest.approx(rows[False])
    assert 4 * res["net"]["dice_rs"] == pytest.approx(3 * views["with_ribs"]["dice_rs"] + views["without_ribs"]["dice_rs"])


def test_evaluate_real_falls_back_on_another_fan_where_a_frame_shows_none(tmp_path):
    """A frame whose own fan cannot be found (here: darkened but for its labelled band) is resampled through
    its manifest row's fan, else through the fan of its person's other frames, and the row says which; with
    neither, the error names the frame."""
    import csv

    from sipnav.lusnet.data import DatasetError
    from sipnav.lusnet.evaluate_real import evaluate_real
    from sipnav.lusnet.infer import Segmenter
    from sipnav.lusnet.metrics import dice

    root = tmp_path / "real"
    write_real_set(root)  # test split: x_f0001 and x_f0003, both of person s1, their fans 6 px apart
    drawn = [Fan(190.0 + 3 * k, -150.0, math.radians(-30), math.radians(30), 155.0, 515.0, (380, 380)) for k in range(4)]

    def darken(k):
        path = root / "images" / f"f{k}.png"
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(path), np.where(img == 250, 250, 0).astype(np.uint8))  # no fan edges left to find
        return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)

    def rewrite(rows):
        with (root / "manifest.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)

    dark = darken(1)
    with pytest.raises(FanError):
        detect_fan(dark)
    label = cv2.imread(str(root / "masks" / "f1_pl.png"), cv2.IMREAD_GRAYSCALE) > 0
    seg = Segmenter(threads=1)
    res = evaluate_real(seg, root, "test", None)  # no fan columns: the fan of the person's other frame
    assert [r["fan_from"] for r in res["rows"]] == ["subject", "frame"]
    peer = detect_fan(cv2.imread(str(root / "images" / "f3.png"), cv2.IMREAD_GRAYSCALE))
    assert res["rows"][0]["net"]["dice_pl"] == pytest.approx(float(dice(seg.predict_physical(dark, fan=peer).pl, label)))
    with (root / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for k, row in enumerate(rows):  # the fans write_real_set drew
        row.update(drawn[k].to_row())
    rewrite(rows)
    res = evaluate_real(seg, root, "test", None)  # the manifest's fan comes first
    assert [r["fan_from"] for r in res["rows"]] == ["manifest", "frame"]
    direct = seg.predict_physical(dark, fan=Fan.from_row(rows[1], dark.shape))
    assert res["rows"][0]["net"]["dice_pl"] == pytest.approx(float(dice(direct.pl, label)))
    rows[1]["fan_r_inner"] = "wide"
    rewrite(rows)
    with pytest.raises(DatasetError, match=r"x_f0001: .*manifest row's fan"):
        evaluate_real(seg, root, "test", None)
    assert evaluate_real(seg, root, "test", None, geometry="bbox")["frames"] == 2  # bbox with a scale: no fan needed
    for row in rows:  # a clip column: the fan of the other frames of the clip
        row["clip"] = "c.mpeg"
        for c in Fan.COLUMNS:
            row[c] = ""
    rewrite(rows)
    res = evaluate_real(seg, root, "test", None)
    assert [r["fan_from"] for r in res["rows"]] == ["clip", "frame"]
    for row in rows:  # no fan columns, no clip, and the person's other frame dark too: nothing to fall back on
        for c in Fan.COLUMNS + ("clip",):
            del row[c]
    rewrite(rows)
    darken(3)
    with pytest.raises(DatasetError, match=r"x_f0001: .*no fan columns .* no other frame of its person"):
        evaluate_real(seg, root, "test", None)


def test_evaluate_real_scores_an_imported_set_without_split_or_scale_columns(tmp_path, capsys):
    """Your own labelled scans, imported (no split, no mm per pixel): every frame is scored, the scale of
    the line distance read off each frame's fan as the network's resampling reads it."""
    from sipnav.cli import main
    from sipnav.lusnet.evaluate_real import evaluate_real
    from sipnav.lusnet.infer import Segmenter

    write_real_set(tmp_path / "real")
    assert main(["dataset", "import", "--images", str(tmp_path / "real" / "images"), "--pl-masks",
                 str(tmp_path / "real" / "masks"), "--rs-masks", str(tmp_path / "real" / "masks"), "--pl-suffix=_pl",
                 "--rs-suffix=_rs", "--out", str(tmp_path / "imp")]) == 0
    seg = Segmenter(threads=1)
    res = evaluate_real(seg, tmp_path / "imp", None, None)
    ref = evaluate_real(seg, tmp_path / "real", None, None)  # the same frames with the manifest's scale
    assert res["frames"] == 4 and {r["mm_per_px_from"] for r in res["rows"]} == {"fan"}
    assert {r["mm_per_px_from"] for r in ref["rows"]} == {"manifest"}
    for a, b in zip(res["rows"], ref["rows"]):  # the fan's scale is the one the labels were drawn at
        assert a["mm_per_px"] == pytest.approx(b["mm_per_px"], rel=0.02)
    assert res["net"]["pl_line_mm"] == pytest.approx(ref["net"]["pl_line_mm"], rel=0.02)
    deeper = evaluate_real(seg, tmp_path / "imp", None, None, depth_mm=200.0)
    img = cv2.imread(str(tmp_path / "imp" / "images" / f"{deeper['rows'][0]['id']}.png"), cv2.IMREAD_GRAYSCALE)
    assert deeper["rows"][0]["mm_per_px"] == pytest.approx(200.0 / detect_fan(img).depth_px)
    capsys.readouterr()
    assert main(["evaluate-real", "--data", str(tmp_path / "imp"), "--split", "all", "--prior-split", "",
                 "--threads", "1"]) == 0
    assert '"frames": 4' in capsys.readouterr().out
    assert main(["evaluate-real", "--data", str(tmp_path / "imp"), "--threads", "1"]) == 2
    assert "--split all" in capsys.readouterr().err
    assert main(["evaluate-real", "--data", str(tmp_path / "imp"), "--split", "all", "--prior-split", "",
                 "--depth-mm", "-3"]) == 2
    assert "depth_mm=-3" in capsys.readouterr().err


def test_line_distance_is_the_offset_of_two_lines_in_mm():
    from sipnav.lusnet.metrics import line_distance_mm

    a = np.zeros((100, 120), bool)
    a[40:47, 10:110] = True
    b = np.roll(a, 10, axis=0)
    assert abs(line_distance_mm(a, b, 0.3) - 3.0) < 0.1
    assert line_distance_mm(a, a, 0.3) == 0.0
    assert math.isnan(line_distance_mm(a, np.zeros_like(a)))
    with pytest.raises(ValueError, match="mm_per_px"):
        line_distance_mm(a, b, -1.0)


def test_evaluate_real_compare_writes_one_table(tmp_path):
    from sipnav.cli import main
    from sipnav.lusnet.infer import default_weights_path

    write_real_set(tmp_path / "real")
    w = str(default_weights_path())
    out = tmp_path / "t.md"
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--threads", "1", "--compare", f"a={w}",
                 "--compare", f"b={w}", "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0].startswith("| model |") and lines[2].startswith("| a |") and lines[3].startswith("| b |")
    assert lines[2].split("|")[2:] == lines[3].split("|")[2:]  # the same weights, the same scores
    assert "location prior" in lines[4]
    scores = json.loads((tmp_path / "t_scores.json").read_text())  # the same table at full precision
    assert [m["model"] for m in scores["models"]][:2] == ["a", "b"] and scores["frames"] == int(lines[-1].split()[0])
    assert f"{scores['models'][0]['net']['dice_pl']:.3f}" == lines[2].split("|")[2].strip()
    one = tmp_path / "one.json"  # the same weights scored alone: the very same numbers, not rounded ones
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--threads", "1", "--weights", w, "--out", str(one)]) == 0
    assert scores["models"][0]["net"] == json.loads(one.read_text())["net"]
    assert scores["split"] == "test" and scores["shadow_rule"] == "on" and scores["subjects"] is None
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--compare", "a=/nope.safetensors"]) == 2


def test_float_and_16_bit_frames_and_numpy_scalars_are_accepted():
    frame = synthetic_scan(TRUE)
    ref = detect_fan(frame)
    for img in (frame.astype(np.float32) / 255.0, frame.astype(np.uint16) * 257,
                np.repeat((frame.astype(np.float64) / 255.0)[..., None], 3, axis=2)):
        fan = detect_fan(img)
        assert abs(fan.r_outer - ref.r_outer) < 3 and abs(fan.apex_x - ref.apex_x) < 3
    assert mm_per_px(ref, depth_mm=np.float32(120.0)) == pytest.approx(120.0 / ref.depth_px)
    with pytest.raises(FanError, match="depth_mm"):
        mm_per_px(ref, depth_mm=np.float64(-1.0))
