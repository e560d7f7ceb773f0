"""sipnav adapt: import (JPEG masks at a threshold), fine-tune with simulated frames mixed in, before/after scores
on held-out people, weights and ONNX written; and its bad input."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from sipnav.cli import main
from sipnav.eval.adapt import AdaptConfig, adapt
from sipnav.lusnet.data import DatasetError, SegmentationDataset, read_manifest, row_scale
from sipnav.lusnet.importer import import_dataset
from sipnav.lusnet.infer import Segmenter
from sipnav.lusnet.model import LUSNet, LUSNetConfig
from sipnav.lusnet.weights import save_lusnet


@pytest.fixture(scope="module")
def tiny_init(tmp_path_factory):
    torch.manual_seed(2)
    return save_lusnet(LUSNet(LUSNetConfig(features=(4, 8), dilations=(1, 2))).eval(),
                       tmp_path_factory.mktemp("init") / "init.safetensors")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.sim import get_subject

    out = tmp_path_factory.mktemp("sim") / "sim"
    generate_dataset([get_subject("train1")], out, per_subject=4, seed=1, progress=False)
    return out


def _user_folders(root, people=("p1", "p2", "p3"), frames=2, jpeg=True):
    """A user's export: images/<person>_<k>.png, masks as JPEG (grey levels at the edges) in two folders."""
    from test_sources import write_sources_set

    write_sources_set(root / "set", people=(("site", len(people)),), frames=frames)
    for d in ("images", "pl", "rs"):
        (root / d).mkdir()
    for s in read_manifest(root / "set"):
        stem = s.id.replace("site_", "")
        cv2.imwrite(str(root / "images" / f"{stem}.png"), cv2.imread(str(s.image), cv2.IMREAD_GRAYSCALE))
        for c, path in (("pl", s.pl), ("rs", s.rs)):
            m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            cv2.imwrite(str(root / c / f"{stem}.{'jpg' if jpeg else 'png'}"), m)
    return root


def test_jpeg_masks_need_a_threshold_and_are_binarised_at_it(tmp_path):
    root = _user_folders(tmp_path)
    with pytest.raises(DatasetError, match="mask-threshold"):
        import_dataset(root / "images", tmp_path / "a", root / "pl", root / "rs", subject_pattern=r"^(p\d+)_")
    rows = import_dataset(root / "images", tmp_path / "b", root / "pl", root / "rs", subject_pattern=r"^(p\d+)_",
                          mask_threshold=127, scale={"depth_mm": 110.0})
    assert sum(r["mask_grey_px"] for r in rows) > 0  # JPEG rings round the masks, decided by the threshold
    assert {r["subject"] for r in rows} == {"p0", "p1", "p2"}
    for s in read_manifest(tmp_path / "b"):
        m = cv2.imread(str(s.pl), cv2.IMREAD_GRAYSCALE)
        assert set(np.unique(m).tolist()) <= {0, 255}
        assert row_scale(s) == {"depth_mm": 110.0}
    for bad in (-1, 255, True, 1.5):
        with pytest.raises(DatasetError, match="mask_threshold"):
            import_dataset(root / "images", tmp_path / "c", root / "pl", mask_threshold=bad)


def test_a_row_s_depth_sets_the_scale_its_frame_is_trained_at(tmp_path):
    root = _user_folders(tmp_path, people=("p1",), frames=1, jpeg=False)
    import_dataset(root / "images", tmp_path / "a", root / "pl", root / "rs")
    import_dataset(root / "images", tmp_path / "b", root / "pl", root / "rs", scale={"depth_mm": 200.0})
    (xa, ya), (xb, yb) = (SegmentationDataset(read_manifest(tmp_path / d), physical=True)[0] for d in ("a", "b"))
    # the same pixels read as a 200 mm deep fan (not the default 116 mm): each pixel is more mm, the band grows
    assert yb[0].sum() > 1.3 * ya[0].sum()
    s = read_manifest(tmp_path / "a")[0]
    assert row_scale(s) == {}  # no scale columns: the fan's default scale
    for meta, words in (({"depth_mm": "-3"}, "positive"), ({"depth_mm": "deep"}, "not a number"),
                        ({"depth_mm": "100", "face_radius_mm": "40"}, "both")):
        with pytest.raises(DatasetError, match=words):
            row_scale(replace(s, meta=meta))


def test_adapt_scores_before_and_after_on_held_out_people_and_writes_usable_weights(tmp_path, tiny_init, sim):
    root = _user_folders(tmp_path)
    assert main(["dataset", "import", "--images", str(root / "images"), "--pl-masks", str(root / "pl"),
                 "--rs-masks", str(root / "rs"), "--subject-pattern", r"^(p\d+)_", "--mask-threshold", "127",
                 "--out", str(tmp_path / "data")]) == 0
    cfg = AdaptConfig(epochs=1, mix_repeat=1, sim_frames=4, sim_eval_per_subject=1, nav_check=True, threads=1)
    report = adapt(tmp_path / "data", tmp_path / "out", hold_out=["p2"], init=tiny_init, sim_dir=sim, config=cfg,
                   progress=False)
    assert report["train_people"] == ["p0", "p1"] and report["held_out_people"] == ["p2"]
    for key in ("real_before", "real_after"):
        assert set(report[key]["people"]) == {"p2"}  # scored on the held-out person only
        assert 0.0 <= report[key]["dice_pl"]["mean"] <= 1.0 and "direction_agrees" in report[key]["servo"]
    from sipnav.lusnet.weights import load_lusnet

    a, b = (load_lusnet(w)[0].state_dict() for w in (tiny_init, tmp_path / "out" / "model.safetensors"))
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the fine-tuning moved the weights
    assert set(report["sim_before"]) >= {"dice_pl", "dice_rs"} and report["navigation"]["outcome"]
    history = json.loads((tmp_path / "out" / "train" / "history.json").read_text())
    assert history["mix"]["subjects"] == ["p0", "p1"]  # never the held-out person
    seg = Segmenter(tmp_path / "out" / "model.safetensors", onnx_path=tmp_path / "out" / "model.onnx", threads=1)
    assert seg.predict(np.full((128, 128), 60, np.uint8)).pl.shape == (128, 128)
    assert "| Dice PL |" in (tmp_path / "out" / "report.md").read_text()


def test_adapt_refuses_bad_input(tmp_path, tiny_init, sim, capsys):
    root = _user_folders(tmp_path, people=("p1",), frames=2, jpeg=False)
    import_dataset(root / "images", tmp_path / "one", root / "pl", root / "rs")
    with pytest.raises(DatasetError, match="at least two"):
        adapt(tmp_path / "one", tmp_path / "x", init=tiny_init, sim_dir=sim)
    import_dataset(root / "images", tmp_path / "two", root / "pl", root / "rs", subject_pattern=r"_f(\d)$")
    with pytest.raises(DatasetError, match="not in the set"):
        adapt(tmp_path / "two", tmp_path / "x", hold_out=["nobody"], init=tiny_init, sim_dir=sim)
    with pytest.raises(DatasetError, match="every person"):
        adapt(tmp_path / "two", tmp_path / "x", hold_out=["0", "1"], init=tiny_init, sim_dir=sim)
    with pytest.raises(DatasetError, match="people=.*not in the set"):
        adapt(tmp_path / "two", tmp_path / "x", people=["0", "9"], init=tiny_init, sim_dir=sim)
    with pytest.raises(DatasetError, match="at least two"):
        adapt(tmp_path / "two", tmp_path / "x", people=["0"], init=tiny_init, sim_dir=sim)
    with pytest.raises(ValueError, match="epochs"):
        AdaptConfig(epochs=0)
    jpeg = _user_folders(tmp_path / "j", people=("p1", "p2"), frames=1)
    for argv, words in (
        (["--images", str(jpeg / "images"), "--pl-masks", str(jpeg / "pl"), "--subject-pattern", r"^(p\d+)_"],
         "mask-threshold"),
        (["--images", str(jpeg / "images"), "--pl-masks", str(jpeg / "pl"), "--mask-threshold", "127",
          "--subject-pattern", "zzz"], "does not match"),
        (["--data", str(tmp_path / "two"), "--images", str(jpeg / "images")], "give --data"),
        (["--data", str(tmp_path / "two"), "--depth-mm", "-4"], "--depth-mm"),
        (["--data", str(tmp_path / "two"), "--init", str(tmp_path / "none.safetensors")], "--init"),
    ):
        assert main(["adapt", *argv, "--out", str(tmp_path / "o")]) == 2, argv
        assert words in capsys.readouterr().err, argv
    # masks of another size than their image
    small = tmp_path / "small"
    (small / "pl").mkdir(parents=True)
    for f in (jpeg / "images").iterdir():
        cv2.imwrite(str(small / "pl" / f.name), np.zeros((20, 20), np.uint8))
    assert main(["adapt", "--images", str(jpeg / "images"), "--pl-masks", str(small / "pl"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "is 20 x 20" in capsys.readouterr().err
