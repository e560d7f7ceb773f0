"""Real frames segmented whole (covering grid, ONNX at any size, mirrored test-time augmentation),
pseudo-labels on unlabelled clips and self-training on them, and the transverse views of the randomised data."""

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch

from sipnav.cli import main
from sipnav.eval.fan_marks import synthetic_scan
from sipnav.lusnet.data import network_grid
from sipnav.lusnet.infer import Segmenter, export_onnx
from sipnav.lusnet.model import LUSNet, LUSNetConfig
from sipnav.lusnet.weights import save_lusnet
from sipnav.perception.fan import Fan, covering_grid, mm_per_px

#: A 160 mm deep, 80 deg wide fan: deeper and (at depth) wider than the network's 100 mm / 70 deg grid.
DEEP = Fan(apex_x=240.0, apex_y=-120.0, theta_left=math.radians(-40), theta_right=math.radians(40),
           r_inner=125.0, r_outer=525.0, shape=(420, 480))
DEPTH_MM = 160.0


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(4)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2))).eval()
    path = save_lusnet(model, tmp_path_factory.mktemp("w") / "m.safetensors")
    export_onnx(model, path.with_suffix(".onnx"))
    return path


def test_covering_grid_keeps_the_pixel_size_and_holds_the_whole_fan():
    base = network_grid()
    g = covering_grid(DEEP, base, depth_mm=DEPTH_MM, multiple=16)
    assert math.isclose(g.dx_mm, base.dx_mm) and math.isclose(g.dz_mm, base.dz_mm)
    assert g.width % 16 == 0 and g.height % 16 == 0 and g.width >= base.width and g.height >= base.height
    assert math.isclose(g.x_min_mm, -g.x_max_mm) and g.z_min_mm == base.z_min_mm  # centred on the beam axis
    assert g.z_max_mm >= DEPTH_MM - 1e-6
    half_width = DEEP.r_outer * mm_per_px(DEEP, DEPTH_MM) * math.sin(math.radians(40))
    assert g.x_max_mm >= half_width
    # a fan inside the network's grid leaves it as it is
    small = Fan(190.0, -150.0, math.radians(-30), math.radians(30), 155.0, 515.0, (380, 380))
    assert covering_grid(small, base, depth_mm=80.0) == base
    with pytest.raises(ValueError, match="multiple"):
        covering_grid(DEEP, base, multiple=0)


def test_a_deep_wide_scan_is_segmented_to_its_bottom_and_edges_only_with_the_covering_grid(weights):
    frame = synthetic_scan(DEEP, ui=False)
    r, a = DEEP.polar(*np.meshgrid(np.arange(480), np.arange(420)))
    s = mm_per_px(DEEP, DEPTH_MM)
    z_mm = r * s * np.cos(a) - DEEP.r_inner * s  # the probe frame's depth below the face's centre
    deep = DEEP.mask() & (z_mm > 103.0) & (r < DEEP.r_outer - 3)  # below the 100 mm grid, above the fan's bottom
    assert deep.sum() > 5000
    for backend in ("torch", "onnx"):
        seg = Segmenter(weights, backend=backend, threads=1)
        whole = seg.predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM)
        cropped = seg.predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM, cover=False)
        assert (whole.prob[:, deep] > 0).all()  # every deep pixel got the network's answer
        assert (cropped.prob[:, deep] == 0).all()  # the 100 mm grid never saw them
        assert whole.pl.shape == frame.shape
    t = Segmenter(weights, backend="torch", threads=1).predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM).prob
    o = Segmenter(weights, backend="onnx", threads=1).predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM).prob
    assert np.abs(t - o).max() < 1e-4  # the exported graph runs at the covering grid's size


def test_mirrored_test_time_augmentation_averages_the_frame_and_its_mirror(weights):
    seg = Segmenter(weights, backend="torch", threads=1)
    frame = synthetic_scan(DEEP, seed=3, ui=False)
    mirror_fan = Fan(DEEP.shape[1] - 1 - DEEP.apex_x, DEEP.apex_y, -DEEP.theta_right, -DEEP.theta_left,
                     DEEP.r_inner, DEEP.r_outer, DEEP.shape)
    both = seg.predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM, flip=True).prob
    plain = seg.predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM).prob
    mirrored = seg.predict_physical(np.ascontiguousarray(frame[:, ::-1]), fan=mirror_fan, depth_mm=DEPTH_MM).prob[..., ::-1]
    inner = DEEP.mask() & cv2.erode(DEEP.mask().astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    spread = np.abs(plain - mirrored)[:, inner].mean()
    assert spread > 0  # the frame is not symmetric: its mirror gives another answer
    assert np.abs(both - 0.5 * (plain + mirrored))[:, inner].mean() < 0.1 * spread


def _clip(path, n=8):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (DEEP.shape[1], DEEP.shape[0]))
    for k in range(n):
        vw.write(cv2.cvtColor(synthetic_scan(DEEP, seed=k), cv2.COLOR_GRAY2BGR))
    vw.release()


def test_pseudo_labels_keep_the_surest_frames_and_train_a_student(tmp_path, weights):
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.lusnet.pseudo import pseudo_label
    from sipnav.sim import get_subject

    clips = tmp_path / "clips"
    clips.mkdir()
    _clip(clips / "Reg_pat1Image_000001.avi", 8)  # two people (sipnav.lusnet.labels.subject_of_clip)
    _clip(clips / "Reg_pat2Image_000002.avi", 8)
    seg = Segmenter(weights, backend="torch", threads=1)
    info = pseudo_label(seg, clips, tmp_path / "ps", every=2, keep=0.5, progress=False)
    assert info["frames_seen"] == 8 and info["frames_kept"] == 4
    rows = list(csv.DictReader((tmp_path / "ps" / "manifest.csv").open()))
    assert len(rows) == 4 and {r["split"] for r in rows} == {"pseudo"}
    kept = sorted(float(r["undecided"]) for r in rows)
    assert len(list((tmp_path / "ps" / "images").iterdir())) == 4  # the unsure frames' files are gone
    assert len(list((tmp_path / "ps" / "masks").iterdir())) == 8
    for r in rows:
        img = cv2.imread(str(tmp_path / "ps" / r["image"]), cv2.IMREAD_GRAYSCALE)
        pl = cv2.imread(str(tmp_path / "ps" / r["pl"]), cv2.IMREAD_GRAYSCALE)
        assert img.shape == pl.shape == DEEP.shape and set(np.unique(pl)) <= {0, 255}
    # the surest half: no discarded frame was surer than the least sure kept one
    every = pseudo_label(seg, clips, tmp_path / "all", every=2, keep=1.0, progress=False)
    assert every["frames_kept"] == 8
    allu = sorted(float(r["undecided"]) for r in csv.DictReader((tmp_path / "all" / "manifest.csv").open()))
    assert kept == allu[:4]
    # people left out are never read; an existing set is never overwritten
    only = pseudo_label(seg, clips, tmp_path / "one", every=2, keep=1.0, exclude_people=("neuruppin_pat2",),
                        progress=False)
    assert only["people"] == ["neuruppin_pat1"]
    with pytest.raises(FileNotFoundError, match="no video clips left"):
        pseudo_label(seg, clips, tmp_path / "none", exclude_people=("neuruppin_pat1", "neuruppin_pat2"), progress=False)
    with pytest.raises(FileExistsError, match="already holds"):
        pseudo_label(seg, clips, tmp_path / "one", progress=False)
    again = pseudo_label(seg, clips, tmp_path / "one", every=4, keep=1.0, progress=False, replace=True)
    assert again["frames_kept"] == 4 and len(list((tmp_path / "one" / "images").iterdir())) == 4  # nothing left over
    with pytest.raises(ValueError, match="keep"):
        pseudo_label(seg, clips, tmp_path / "bad", keep=0.0, progress=False)
    # the student trains on simulated and pseudo-labelled frames
    generate_dataset([get_subject("train1")], tmp_path / "sim", per_subject=2, seed=1, progress=False)
    out = tmp_path / "student"
    assert main(["train", "--data", str(tmp_path / "sim"), "--out", str(out), "--epochs", "1", "--threads", "1",
                 "--init", str(weights), "--pseudo", str(tmp_path / "ps"), "--pseudo-repeat", "2"]) == 0
    summary = json.loads((out / "history.json").read_text())
    assert summary["pseudo"] == {"data": str(tmp_path / "ps"), "repeat": 2}
    assert main(["train", "--data", str(tmp_path / "sim"), "--out", str(out), "--pseudo", str(tmp_path / "nope")]) == 2
    assert main(["lab", "pseudo-label", "--clips", str(clips), "--out", str(tmp_path / "ps"), "--weights", str(weights)]) == 2


def test_randomised_views_include_transverse_intercostal_views_without_shadows():
    from sipnav.lusnet.generate import PoseSampling
    from sipnav.sim import get_subject

    subject = get_subject("train1")
    rng = np.random.default_rng(0)
    paper = [PoseSampling().draw(subject, rng) for _ in range(50)]
    assert all(yaw == 0.0 for _, _, yaw in paper)  # the paper's longitudinal views unless asked
    views = [PoseSampling(yaw_deg=5.0, p_transverse=1.0, transverse_offset=0.1).draw(subject, rng) for _ in range(50)]
    for u, _, yaw in views:
        assert 85.0 <= abs(math.degrees(yaw)) <= 95.0
        k = round(u / subject.rib_spacing_mm)
        assert abs(u - k * subject.rib_spacing_mm) <= 0.1 * subject.rib_spacing_mm + 1e-9  # an intercostal centre
    r = PoseSampling.randomised()
    share = np.mean([abs(r.draw(subject, rng)[2]) > math.radians(45) for _ in range(2000)])
    assert 0.12 < share < 0.18
    with pytest.raises(ValueError, match="p_transverse"):
        PoseSampling(p_transverse=1.5)
    with pytest.raises(ValueError, match="yaw_deg"):
        PoseSampling(yaw_deg=-1.0)


def test_a_transverse_view_shows_the_pleura_across_the_sector_and_no_rib_shadow(tmp_path):
    from sipnav.lusnet.generate import PoseSampling, generate_dataset
    from sipnav.lusnet.data import read_manifest, load_sample
    from sipnav.sim import get_subject

    generate_dataset([get_subject("train1")], tmp_path / "t", per_subject=3, seed=2, progress=False,
                     sampling=PoseSampling(tilt_deg=0.0, yaw_deg=0.0, p_transverse=1.0, transverse_offset=0.05))
    for s in read_manifest(tmp_path / "t"):
        img, masks = load_sample(s)
        assert abs(float(s.meta["yaw_deg"])) == 90.0
        cols = np.flatnonzero(masks[0].any(axis=0))
        assert masks[1].sum() == 0  # no rib in the plane, no shadow
        assert len(cols) > 0.35 * img.shape[1] and cols[-1] - cols[0] + 1 == len(cols)  # one unbroken pleural line


def test_a_manifest_fan_is_used_where_the_frame_alone_shows_none(tmp_path):
    """Pseudo-labelled and labelled real frames carry their clip's fan: a frame whose own fan cannot be
    found (a dark, cropped frame of a clip whose other frames show it) still trains."""
    from sipnav.lusnet.data import DatasetError, SegmentationDataset, read_manifest
    from sipnav.perception.fan import FanError

    row = DEEP.to_row()
    back = Fan.from_row({k: str(v) for k, v in row.items()}, DEEP.shape)
    assert np.allclose([getattr(back, c[4:]) for c in Fan.COLUMNS], [getattr(DEEP, c[4:]) for c in Fan.COLUMNS], atol=1e-6)
    assert Fan.from_row({"fan_apex_x": "1"}, DEEP.shape) is None
    with pytest.raises(FanError, match="not numbers"):
        Fan.from_row(row | {"fan_r_inner": "wide"}, DEEP.shape)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    frame = np.zeros(DEEP.shape, np.uint8)
    frame[200:260, 200:280] = 120  # a patch of tissue, no fan edges to find
    pl = np.zeros(DEEP.shape, np.uint8)
    pl[220:226, 210:270] = 255
    cv2.imwrite(str(tmp_path / "images" / "a.png"), frame)
    cv2.imwrite(str(tmp_path / "masks" / "a_pl.png"), pl)
    cv2.imwrite(str(tmp_path / "masks" / "a_rs.png"), np.zeros_like(pl))
    base = {"id": "a", "subject": "p", "image": "images/a.png", "pl": "masks/a_pl.png", "rs": "masks/a_rs.png"}
    for name, extra in (("without", {}), ("with", row)):
        with (tmp_path / "manifest.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(base | extra))
            w.writeheader()
            w.writerow(base | extra)
        if name == "without":
            with pytest.raises(DatasetError, match="a.png"):
                SegmentationDataset(read_manifest(tmp_path), size=(256, 256), physical=True)
        else:
            x, y = SegmentationDataset(read_manifest(tmp_path), size=(256, 256), physical=True)[0]
            assert y[0].sum() > 0 and y[1].sum() == 0  # the band, laid onto the grid through the given fan


def test_capacity_study_trains_each_variant_per_fold_and_reports_accuracy_against_cost(tmp_path, monkeypatch):
    from sipnav.lusnet import capacity
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.lusnet.train import TrainConfig
    from sipnav.sim import get_subject
    from test_fan import write_real_set

    tiny = {"narrow": LUSNetConfig(features=(4, 8), dilations=(1, 2), input_size=(64, 64)),
            "full-res": LUSNetConfig(features=(4, 8), dilations=(1, 2), stem_stride=1, input_size=(64, 64))}
    monkeypatch.setattr(capacity, "VARIANTS", tiny)
    write_real_set(tmp_path / "real", n=4)  # people s0 and s1
    generate_dataset([get_subject("train1")], tmp_path / "sim", per_subject=2, seed=1, progress=False)
    cfg = TrainConfig(epochs=1, threads=1)
    res = capacity.capacity_study(tmp_path / "sim", tmp_path / "real", [["s0"], ["s1"]], tmp_path / "cap",
                                  config=cfg, mix_repeat=2, progress=False)
    rows = {r["variant"]: r for r in res["rows"]}
    assert set(rows) == {"narrow", "full-res"}
    for r in rows.values():
        assert [f["held_out"] for f in r["folds"]] == [["s0"], ["s1"]] and all(f["frames"] == 2 for f in r["folds"])
        assert 0.0 <= r["dice_pl"] <= 1.0 and r["onnx_ms_1_thread"] > 0
    assert rows["narrow"]["params"] == rows["full-res"]["params"]  # same weights, another internal resolution
    table = (tmp_path / "cap" / "capacity.md").read_text()
    assert "| narrow |" in table and "| full-res |" in table
    model = tmp_path / "cap" / "narrow" / "fold1" / "model.safetensors"
    before = model.stat().st_mtime_ns
    capacity.capacity_study(tmp_path / "sim", tmp_path / "real", [["s0"], ["s1"]], tmp_path / "cap",
                            variants=["narrow"], config=cfg, mix_repeat=2, progress=False)
    assert model.stat().st_mtime_ns == before  # a finished fold is not trained again
    with pytest.raises(ValueError, match="unknown"):
        capacity.capacity_study(tmp_path / "sim", tmp_path / "real", [["s0"], ["s1"]], tmp_path / "x", variants=["huge"])
    with pytest.raises(ValueError, match="two folds"):
        capacity.capacity_study(tmp_path / "sim", tmp_path / "real", [["s0"], ["s0"]], tmp_path / "x")
    assert main(["lab", "capacity", "--data", str(tmp_path / "nope"), "--folds", "s0;s1"]) == 2


def test_evaluate_real_on_some_people_of_a_split(tmp_path, weights, capsys):
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=4)  # s0: validation, s1: test
    out = tmp_path / "t.md"
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--split", "test", "--prior-split", "",
                 "--subjects", "s1", "--compare", f"m={weights}", "--out", str(out)]) == 0
    assert "2 frames of" in out.read_text() and "people s1" in out.read_text()
    assert main(["evaluate-real", "--data", str(tmp_path / "real"), "--split", "test", "--prior-split", "",
                 "--subjects", "s0", "--compare", f"m={weights}"]) == 2
    assert "no frames of ['s0']" in capsys.readouterr().err


def test_randomised_sets_can_keep_the_paper_s_views(tmp_path):
    """--views paper rebuilds the randomised sets made before the turned views (the simulator-only model's data)."""
    for views in ("paper", "turned"):
        assert main(["dataset", "generate", "--randomise", "--views", views, "--subjects", "train1", "--per-subject", "4",
                     "--seed", "3", "--out", str(tmp_path / views)]) == 0
    paper = [float(r["yaw_deg"]) for r in csv.DictReader((tmp_path / "paper" / "manifest.csv").open())]
    turned = [float(r["yaw_deg"]) for r in csv.DictReader((tmp_path / "turned" / "manifest.csv").open())]
    assert paper == [0.0] * 4 and any(y != 0.0 for y in turned)


def test_an_onnx_export_of_fixed_size_still_segments_cropped_to_the_grid(tmp_path, weights):
    """ONNX files exported before the dynamic height and width run at 256 x 256 only: the fan is cropped to the
    training grid instead of failing."""
    from sipnav.lusnet.weights import load_lusnet

    model, _ = load_lusnet(weights)
    fixed = tmp_path / "fixed.onnx"
    torch.onnx.export(model.eval(), (torch.zeros(1, 1, 256, 256),), str(fixed), input_names=["image"],
                      output_names=["logits"], opset_version=17, dynamo=False)
    frame = synthetic_scan(DEEP, ui=False)
    old = Segmenter(weights, backend="onnx", onnx_path=fixed, threads=1)
    assert old.fixed_size == (256, 256) and Segmenter(weights, backend="onnx", threads=1).fixed_size is None
    got = old.predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM).prob
    want = Segmenter(weights, backend="torch", threads=1).predict_physical(frame, fan=DEEP, depth_mm=DEPTH_MM,
                                                                           cover=False).prob
    assert np.abs(got - want).max() < 1e-4
