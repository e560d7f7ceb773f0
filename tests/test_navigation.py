"""The closed-loop navigator, the experiment command and their reports (small versions)."""

import csv
import json
import os

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.experiment import (
    ExperimentConfig,
    run_trial,
    run_trials,
    summarise_subject,
)
from sipnav.nav import make_resources
from sipnav.sim import get_subject


@pytest.fixture(scope="module")
def lusnet_resources():
    return make_resources()


def test_template_comes_from_the_phantom_at_another_rib_space(lusnet_resources):
    perception, template = lusnet_resources.perception, lusnet_resources.template
    assert perception.name == "lusnet" and not perception.oracle
    assert len(template.template["pl"]) >= 1 and len(template.template["rs"]) >= 1
    # the central PL instance of the template sits near the image centre line
    assert np.min(np.abs(template.template["pl"][:, 0])) < 5.0


def test_lusnet_navigation_reduces_the_offset(lusnet_resources):
    cfg = ExperimentConfig(duration_s=2.5, offset_mm=10.0)
    r = run_trial(get_subject("human1"), 0, 0, lusnet_resources, cfg)
    s = r.summary
    start = r.pose_breathing[0]["trans_mm"]
    assert start == pytest.approx(10.0, abs=0.6)
    assert s["final_trans_mm_breathing"] < 3.0 and s["outcome"] == "reference SIP"
    assert s["ncc_end"] > s["ncc_start"] and s["mi_end"] > s["mi_start"]
    assert s["rms_force_error_n"] < 0.6
    assert len(r.frame_t) == len(r.ncc) == len(r.frames) and r.nssd.min() == 0.0


def test_oracle_mode_is_named_as_such():
    cfg = ExperimentConfig(duration_s=0.5, perception="oracle")
    r = run_trial(get_subject("human3"), 0, 1, cfg.resources(), cfg)
    assert r.perception == "oracle" and r.summary["perception"] == "oracle"
    row = summarise_subject([r])
    assert row["perception"] == "oracle" and row["trials"] == 1


def test_experiment_command_writes_table2(tmp_path):
    subjects = tmp_path / "subjects.toml"
    subjects.write_text(
        "[tiny]\nbmi = 24.0\nchest_wall_thickness_mm = 15.0\nrib_spacing_mm = 30.0\nrib_width_mm = 15.0\n"
    )
    out = tmp_path / "exp"
    rc = main(["experiment", "--subjects-file", str(subjects), "--trials", "2", "--duration-s", "0.6", "--out", str(out), "--perception", "oracle",
               "--record"])
    assert rc == 0
    from sipnav.record import read_recording

    recorded = read_recording(out / "recordings" / "tiny_trial1.mcap")
    assert recorded.complete and recorded.metadata["trial"] == "1" and recorded.duration_s > 0.5
    rows = list(csv.DictReader(open(out / "table2.csv")))
    assert len(rows) == 1 and rows[0]["subject"] == "tiny" and "+-" in rows[0]["trans [mm]"]
    assert rows[0]["within 2 mm / 2 deg"].endswith("/2") and rows[0]["at the next SIP"].endswith("/2")
    trials = json.loads((out / "trials.json").read_text())
    assert len(trials) == 2 and trials[0]["seed"] == 0
    assert (out / "tiny" / "curves.png").is_file() and (out / "tiny" / "image_strip.png").is_file()
    assert json.loads((out / "run.json").read_text())["simulated_s"] == pytest.approx(1.2)
    assert main(["experiment", "--subjects-file", str(tmp_path / "nope.toml"), "--out", str(out)]) == 2
    assert main(["experiment", "--trials", "0", "--out", str(out)]) == 2
    assert main(["experiment", "--workers", "0", "--out", str(out)]) == 2
    assert json.loads((out / "run.json").read_text())["workers"] == min(os.cpu_count() or 1, 2)


def test_parallel_trials_match_serial_ones():
    cfg = ExperimentConfig(duration_s=0.4, perception="oracle")
    res = cfg.resources()
    jobs = [(get_subject("human1"), 0), (get_subject("human2"), 1)]
    serial = {(r.subject, r.trial): r for r in run_trials(jobs, 3, res, cfg, workers=1)}
    parallel = {(r.subject, r.trial): r for r in run_trials(jobs, 3, res, cfg, workers=2)}
    assert serial.keys() == parallel.keys() == {("human1", 0), ("human2", 1)}
    for key, r in serial.items():
        assert parallel[key].summary["final_trans_mm_breathing"] == r.summary["final_trans_mm_breathing"]
        np.testing.assert_array_equal(parallel[key].ncc, r.ncc)
    assert len(serial[("human1", 0)].frames) > 0 and serial[("human2", 1)].frames == []  # frames of trial 0 only
    with pytest.raises(ValueError, match="workers=0"):
        next(run_trials(jobs, 3, res, cfg, workers=0))


def test_parallel_trials_match_serial_ones_with_lusnet():
    """The network in the loop too: each worker's one-thread ONNX session gives the serial run's features."""
    cfg = ExperimentConfig(duration_s=0.5)
    res = cfg.resources(threads=1)
    jobs = [(get_subject("human3"), 0), (get_subject("human5"), 1)]
    serial = {(r.subject, r.trial): r for r in run_trials(jobs, 2, res, cfg, workers=1, keep_frames_of_first=False)}
    parallel = {(r.subject, r.trial): r for r in run_trials(jobs, 2, res, cfg, workers=2, keep_frames_of_first=False)}
    assert serial.keys() == parallel.keys()
    for key, r in serial.items():
        assert r.perception == parallel[key].perception == "lusnet"
        assert parallel[key].summary == r.summary
        np.testing.assert_array_equal(parallel[key].ncc, r.ncc)
        np.testing.assert_array_equal(parallel[key].force_n, r.force_n)


def test_headline_protocol_reaches_a_sip(lusnet_resources):
    """The paper's protocol, shortened: LUS-Net, d_rib/2 deviation, phantom template; it must end at a SIP."""
    r = run_trial(get_subject("human4"), 0, 0, lusnet_resources, ExperimentConfig(duration_s=2.5))
    s = r.summary
    assert s["outcome"] in ("reference SIP", "neighbouring SIP"), s["outcome"]
    if s["outcome"] == "reference SIP":
        assert s["final_trans_mm_breathing"] < 2.0 and s["final_rot_deg_breathing"] < 2.0
    else:
        assert s["final_trans_mm_neighbour"] < 2.0 and s["final_rot_deg_neighbour"] < 2.0
    assert s["rms_true_force_error_n"] < 0.5 and s["perception_errors"] == 0 and s["aborted"] is False


def test_reference_image_has_its_own_noise_and_the_same_tissue():
    cfg = ExperimentConfig(duration_s=0.05, perception="oracle", offset_mm=0.0)
    r = run_trial(get_subject("human1"), 0, 0, cfg.resources(), cfg)
    first, ref = r.frames[0].astype(float), r.reference_image.astype(float)
    assert not np.array_equal(first, ref)  # independent noise (the first frame is at the same pose and time)
    assert np.corrcoef(first.ravel(), ref.ravel())[0, 1] > 0.8  # the same tissue


def test_a_neighbouring_sip_is_checked_as_a_pose():
    from sipnav.eval.experiment import _trial_summary

    cfg = ExperimentConfig(duration_s=0.5, perception="oracle", offset_mm=0.0)
    r = run_trial(get_subject("human1"), 0, 0, cfg.resources(), cfg)
    r.pose_breathing[-1] = dict(r.pose_breathing[-1], trans_mm=32.0, rot_deg=0.3)  # one rib space away...
    at_sip = _trial_summary(r, cfg, [], [(0.4, 0.3), (64.0, 0.3)])
    assert at_sip["outcome"] == "neighbouring SIP"
    tilted = _trial_summary(r, cfg, [], [(0.4, 6.0), (64.0, 6.0)])  # ... but 6 deg off the skin normal: not a SIP
    assert tilted["outcome"] == "not at a SIP"
