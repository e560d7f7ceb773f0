"""Evaluation by unseen source: bootstrap intervals over people, rib-free frames apart, the leave-one-source-out
study (no person of the final split in any fit or score), and the faint-shadow / rib-free randomisation."""

import csv
import json
import math

import cv2
import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.fan_marks import synthetic_scan
from sipnav.lusnet.labels import Annotation, rasterise
from sipnav.lusnet.sources import (PAINTED_SHARE, SourceStudyConfig, bootstrap_ci, people_by_source, source_of,
                                   source_study, summarise_rows)
from sipnav.perception.fan import Fan


def write_sources_set(root, people=(("siteA", 3), ("siteB", 1)), frames=2, rib_free=()):
    """Synthetic labelled fans: ``frames`` per person, a PL band and (but in ``rib_free`` people) a shadow; a
    ``source`` column names each person's site."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rows, k = [], 0
    for site, n in people:
        for p in range(n):
            person = f"{site}_p{p}"
            for f in range(frames):
                fan = Fan(190.0 + 3 * (k % 4), -150.0, math.radians(-30), math.radians(30), 155.0, 515.0, (380, 380))
                frame = synthetic_scan(fan, seed=k, ui=False)
                shadow = [] if person in rib_free else [np.array([[60.0, 40.0], [120.0, 40.0], [120.0, 600.0],
                                                                  [-50.0, 600.0]])]
                ann = Annotation("x.mpeg", k, pl=[np.array([[150.0, 60.0 + 2 * f], [260.0, 60.0 + 2 * f]])], rs=shadow)
                pl, rs, s = rasterise(ann, frame)
                frame[pl.astype(bool)] = 250
                frame[rs.astype(bool)] //= 6
                sid = f"{person}_f{f}"
                cv2.imwrite(str(root / "images" / f"{sid}.png"), frame)
                cv2.imwrite(str(root / "masks" / f"{sid}_pl.png"), pl * 255)
                cv2.imwrite(str(root / "masks" / f"{sid}_rs.png"), rs * 255)
                rows.append({"id": sid, "subject": person, "image": f"images/{sid}.png", "pl": f"masks/{sid}_pl.png",
                             "rs": f"masks/{sid}_rs.png", "mm_per_px": round(s, 4), "source": site})
                k += 1
    with (root / "manifest.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_sources_of_the_project_s_people_and_of_a_source_column():
    assert source_of("neuruppin_pat3") == "neuruppin"
    assert source_of("volpicelli_v2") == "volpicelli"
    assert source_of("Cov_recommendations_lightbeam_mov6") == "recommendations"
    assert source_of("someone") == "someone"
    assert source_of("neuruppin_pat3", {"source": "scannerX"}) == "scannerX"


def test_bootstrap_interval_over_people():
    m, lo, hi = bootstrap_ci({"a": 0.5, "b": 0.7, "c": 0.9}, seed=1)
    assert m == pytest.approx(0.7) and 0.5 <= lo < m < hi <= 0.9
    assert bootstrap_ci({"a": 0.5, "b": 0.7, "c": 0.9}, seed=1) == (m, lo, hi)  # seeded
    assert bootstrap_ci({"a": 0.6, "b": 0.6}) == (pytest.approx(0.6), pytest.approx(0.6), pytest.approx(0.6))
    one = bootstrap_ci({"a": 0.4})
    assert one[0] == 0.4 and math.isnan(one[1]) and math.isnan(one[2])  # one person: no interval
    assert math.isnan(bootstrap_ci({"a": math.nan})[0])
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_ci({"a": 1.0}, n_boot=0)


def _row(subject, label_rs, dice_rs, rs_share, dice_pl=0.8):
    return {"subject": subject, "label_pl": True, "label_rs": label_rs,
            "net": {"dice_pl": dice_pl, "dice_rs": dice_rs, "pl_line_mm": 1.0, "rs_share": rs_share}}


def test_a_shadow_painted_into_a_rib_free_frame_is_a_failure_not_a_dice_of_one():
    rows = [_row("a", True, 0.6, 0.15), _row("a", False, 0.0, 0.05), _row("a", False, 1.0, 0.0),
            _row("b", True, 0.8, 0.2), _row("b", False, 1.0, PAINTED_SHARE / 2)]
    s = summarise_rows(rows, seed=0)
    assert s["people"]["a"]["dice_rs_ribs"] == pytest.approx(0.6)  # rib-free frames are not averaged in
    assert s["people"]["a"]["painted_rib_free"] == pytest.approx(0.5)
    assert s["people"]["b"]["painted_rib_free"] == 0.0  # a speck under the threshold is not a shadow
    assert s["dice_rs_ribs"]["mean"] == pytest.approx(0.7) and s["painted_rib_free"]["mean"] == pytest.approx(0.25)
    assert s["frames"] == 5 and s["frames_rib_free"] == 3


@pytest.fixture(scope="module")
def study_data(tmp_path_factory):
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.sim import get_subject

    root = tmp_path_factory.mktemp("src")
    write_sources_set(root / "real", people=(("siteA", 4), ("siteB", 2)), rib_free=("siteA_p3",))
    generate_dataset([get_subject("train1")], root / "sim", per_subject=4, seed=1, progress=False)
    return root


TINY = SourceStudyConfig(widths=(4, 8), base_epochs=1, adapt_epochs=1, mix_repeat=1, adapt_sim_frames=2,
                         max_rotations=2, threads=1)


def test_leave_one_source_out_keeps_the_source_and_the_final_people_out_of_training(study_data, monkeypatch):
    from sipnav.lusnet import train as train_mod

    fits = []

    original = train_mod.train

    def spy(data_dir, out_dir, *args, **kwargs):
        fits.append({"out": str(out_dir), "init": kwargs.get("init"), "mix_subjects": list(kwargs.get("mix_subjects") or [])})
        return original(data_dir, out_dir, *args, **kwargs)

    monkeypatch.setattr(train_mod, "train", spy)  # sources imports train where it fits: the spy sees every fit
    out = study_data / "study"
    res = source_study(study_data / "sim", study_data / "real", out, sources=["siteA"], config=TINY,
                       final_people=("siteA_p0",), progress=False)
    base = [f for f in fits if f["out"].endswith("base")]
    assert len(base) == 1 and base[0]["mix_subjects"] == ["siteB_p0", "siteB_p1"]  # no person of the held-out source
    for f in fits:
        assert "siteA_p0" not in f["mix_subjects"]  # the final person is in no fit
    adapted = [f for f in fits if not f["out"].endswith("base")]
    assert all(f["init"] is not None and set(f["mix_subjects"]) <= {"siteA_p1", "siteA_p2", "siteA_p3"} for f in adapted)
    a = res["sources"]["siteA"]
    assert set(a["out_of_box"]["people"]) == {"siteA_p1", "siteA_p2", "siteA_p3"}
    assert a["out_of_box"]["frames_rib_free"] == 2  # siteA_p3's frames, apart
    for k in (1, 2):
        d = a[f"adapted_k{k}"]
        assert len(d["rotations"]) == 2
        for person_rotation in d["people"]:
            person, adapted_on = person_rotation.split("|")
            assert person not in adapted_on.split("+") and person != "siteA_p0"  # tested on the others only
    assert len(a["curve"]) == 1 and "loss" in a["curve"][0]
    table = (out / "sources.md").read_text()
    assert "| siteA | out of box | 3 |" in table and "are in no fit and no score" in table
    saved = json.loads((out / "sources.json").read_text())
    assert saved["final_people"] == ["siteA_p0"]
    # resumable: a finished fit is not trained again, and the final split is scored once, on its own people
    n = len(fits)
    fin = source_study(study_data / "sim", study_data / "real", out, sources=["siteA"], config=TINY,
                       final_people=("siteA_p0",), final=True, progress=False)
    assert not any(f["out"].endswith("base") for f in fits[n:])
    f = fin["sources"]["siteA"]
    assert set(f["out_of_box"]["people"]) == {"siteA_p0"}
    assert f["adapted_k2"]["rotations"] == [["siteA_p1", "siteA_p2"]]
    assert all(p.startswith("siteA_p0|") for p in f["adapted_k2"]["people"])


def test_source_study_refuses_bad_input(study_data, tmp_path):
    with pytest.raises(ValueError, match="unknown"):
        source_study(study_data / "sim", study_data / "real", tmp_path / "x", sources=["siteZ"], config=TINY)
    with pytest.raises(ValueError, match="final_people"):
        source_study(study_data / "sim", study_data / "real", tmp_path / "x", config=TINY, final_people=("nobody",))
    write_sources_set(tmp_path / "one", people=(("siteA", 2),), frames=1)
    with pytest.raises(ValueError, match="one source"):
        source_study(study_data / "sim", tmp_path / "one", tmp_path / "x", config=TINY)
    with pytest.raises(ValueError, match="base_epochs"):
        SourceStudyConfig(base_epochs=0)
    assert people_by_source(study_data / "real", exclude=("siteB_p1",)) == {
        "siteA": ["siteA_p0", "siteA_p1", "siteA_p2", "siteA_p3"], "siteB": ["siteB_p0"]}
    assert main(["lab", "source-study", "--data", str(tmp_path / "nope"), "--real", str(study_data / "real")]) == 2
    assert main(["lab", "source-study", "--data", str(study_data / "sim"), "--real", str(study_data / "real"),
                 "--base-epochs", "0"]) == 2


def test_varied_randomisation_draws_faint_shadows_thick_walls_and_rib_free_views(tmp_path):
    from dataclasses import replace

    from sipnav.lusnet.data import load_sample, read_manifest
    from sipnav.lusnet.generate import ScannerSampling, generate_dataset
    from sipnav.sim import UltrasoundWorld, get_subject

    subject = get_subject("train1")
    v = ScannerSampling.varied()
    rng = np.random.default_rng(3)
    draws = [v.draw(subject, rng)[0] for _ in range(200)]
    changed = [d for d in draws if d is not subject]
    assert min(d.rib_shadow for d in changed) < 0.7 and max(d.rib_shadow for d in changed) <= 0.97
    assert max(d.chest_wall_thickness_mm for d in changed) > subject.chest_wall_thickness_mm + 10
    # the default randomisation keeps the subjects' shadows: the sets made with it are made again the same
    assert all(d.rib_shadow == subject.rib_shadow for d in (ScannerSampling().draw(subject, rng)[0] for _ in range(50)))
    # a faint shadow lets sound through: the shadow holds more echo than a strong one
    levels = []
    for strength in (0.97, 0.5):
        world = UltrasoundWorld(replace(subject, rib_shadow=strength), seed=0)
        u = 0.5 * subject.rib_spacing_mm  # a rib under the face's centre
        frame = world.render(world.surface_pose(u, 0.0, world.indentation_for_force(3.5, u)))
        levels.append(frame.image[frame.rs_mask].mean())
    assert levels[1] > levels[0] + 5, levels
    # rib-free chunks: every view of the set without a rib shadow
    generate_dataset([subject], tmp_path / "free", per_subject=4, seed=2, progress=False,
                     scanner=replace(ScannerSampling(), p_rib_free=1.0, p_default=0.0, chunk=2))
    assert all(load_sample(s)[1][1].sum() == 0 for s in read_manifest(tmp_path / "free"))
    with pytest.raises(ValueError, match="rib_shadow"):
        ScannerSampling(rib_shadow=(0.5, 1.2))
    with pytest.raises(ValueError, match="p_rib_free"):
        ScannerSampling(p_rib_free=2.0)


def test_a_hand_fitted_fan_in_an_annotation_is_the_one_its_masks_are_drawn_in(tmp_path):
    from sipnav.lusnet.labels import FAN_KEYS, LabelError, annotation_fan, load_annotation

    ann = {"clip": "x.mpeg", "frame": 0, "pl": [[[150.0, 60.0], [260.0, 60.0]]], "rs": [],
           "fan": {"apex_x": 190.0, "apex_y": -150.0, "theta_left": -0.52, "theta_right": 0.52, "r_inner": 155.0,
                   "r_outer": 515.0}}
    p = tmp_path / "a.json"
    p.write_text(json.dumps(ann))
    a = load_annotation(p)
    fan = annotation_fan(a, tmp_path / "no_clips", (380, 380))  # no clip needed: the file gives the fan
    assert fan.apex_x == 190.0 and fan.r_inner == 155.0 and fan.shape == (380, 380)
    for bad in ({"apex_x": 1.0}, {k: "wide" for k in FAN_KEYS}, [1, 2]):
        p.write_text(json.dumps(ann | {"fan": bad}))
        with pytest.raises(LabelError, match="fan="):
            load_annotation(p)


def test_agreement_of_two_annotators_is_one_for_the_same_labels_and_falls_with_a_shifted_line(tmp_path, monkeypatch):
    from sipnav.lusnet import labels

    frame = synthetic_scan(Fan(190.0, -150.0, math.radians(-30), math.radians(30), 155.0, 515.0, (380, 380)),
                           seed=0, ui=False)
    monkeypatch.setattr(labels, "decode_frame", lambda clip, index: frame)
    geometry = {"apex_x": 190.0, "apex_y": -150.0, "theta_left": math.radians(-30), "theta_right": math.radians(30),
                "r_inner": 155.0, "r_outer": 515.0}
    base = {"clip": "x.mpeg", "frame": 0, "rs": [[[60, 40], [120, 40], [120, 600], [-50, 600]]], "fan": geometry}
    for name, y in (("a", 100.0), ("same", 100.0), ("moved", 112.0)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f.json").write_text(json.dumps(base | {"pl": [[[150.0, y], [260.0, y]]], "annotator": name}))
    same = labels.label_agreement(tmp_path / "a", tmp_path / "same", tmp_path)
    assert same["dice_pl"] == 1.0 and same["dice_rs"] == 1.0 and same["frames_with_ribs"] == 1
    moved = labels.label_agreement(tmp_path / "a", tmp_path / "moved", tmp_path)
    assert moved["dice_pl"] < 0.2 and moved["dice_rs"] == 1.0
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "g.json").write_text(json.dumps(base | {"frame": 5, "pl": []}))
    with pytest.raises(labels.LabelError, match="has no annotation"):
        labels.label_agreement(tmp_path / "a", tmp_path / "other", tmp_path)
    assert main(["label", "agreement", str(tmp_path / "a"), str(tmp_path / "empty")]) == 2
