"""Start poses as data and the capture-range grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.capture import CaptureGrid, start_for
from sipnav.frames import pose_distance
from sipnav.nav import StartPose
from sipnav.sim import get_subject


def test_a_start_is_the_sip_moved_then_turned_about_the_probe_face():
    T = StartPose(offset_x_mm=10.0, depth_mm=-5.0, tilt_inplane_deg=10.0).T_sip_start()
    assert np.allclose(T[:3, 3], [0.010, 0.0, -0.005])
    dp, dr = pose_distance(np.eye(4), T)
    assert math.degrees(dr) == pytest.approx(10.0)
    assert T[0, 2] == pytest.approx(math.sin(math.radians(10.0)))  # about y: the beam axis leans towards +x
    T = StartPose(tilt_outplane_deg=-7.0).T_sip_start()
    assert T[1, 2] == pytest.approx(-math.sin(math.radians(-7.0)))  # about x
    assert StartPose().describe() == "at the SIP"
    assert StartPose(3.0, tilt_outplane_deg=4.0).describe() == "x +3.0 mm, out-of-plane +4.0 deg"


@pytest.mark.parametrize("kw, key", [({"tilt_inplane_deg": 50.0}, "tilt_inplane_deg"),
                                     ({"depth_mm": float("nan")}, "depth_mm"), ({"yaw_deg": True}, "yaw_deg")])
def test_bad_starts_are_named(kw, key):
    with pytest.raises(ValueError, match=key):
        StartPose(**kw)


def test_the_star_design_varies_one_axis_at_a_time_around_the_nominal_start():
    grid = CaptureGrid({"x_frac": (0.2, 0.4), "inplane_deg": (-10.0, 10.0), "depth_mm": (-5.0,)}, nominal_x_frac=0.4)
    cells = grid.cells()
    assert cells[0] == {"x_frac": 0.4}
    assert {"x_frac": 0.2} in cells and {"x_frac": 0.4, "inplane_deg": -10.0} in cells
    assert len(cells) == 1 + 1 + 2 + 1  # the nominal x=0.4 once
    full = CaptureGrid({"x_frac": (0.2, 0.4), "inplane_deg": (-10.0, 10.0)}, design="full").cells()
    assert len(full) == 4
    s = start_for({"x_frac": 0.5, "inplane_deg": -10.0}, get_subject("human1"))
    assert s.offset_x_mm == pytest.approx(0.5 * get_subject("human1").rib_spacing_mm) and s.tilt_inplane_deg == -10.0
    with pytest.raises(ValueError, match="roll_deg"):
        CaptureGrid({"roll_deg": (1.0,)})
    with pytest.raises(ValueError, match="design"):
        CaptureGrid(design="random")


def test_capture_range_command_runs_the_grid_and_reports_every_cell(tmp_path, capsys):
    out = tmp_path / "cap"
    rc = main(["capture-range", "--subjects", "human1", "--x-frac", "0.3", "--inplane-deg", "-8", "--outplane-deg", "",
               "--depth-error-mm", "", "--perception", "oracle", "--duration-s", "2", "--workers", "1", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc in (0, 1)
    assert "x 0.40 d_rib, in-plane -8 deg" in text and "x 0.30 d_rib |" in text
    for f in ("capture_range.csv", "capture_range.json", "capture_range.md", "capture_range.png"):
        assert (out / f).is_file()
    import json

    rows = json.loads((out / "capture_range.json").read_text())["rows"]
    assert len(rows) == 3 and {r["inplane_deg"] for r in rows} == {0.0, -8.0}
    assert rc == (0 if all(r["outcome"] == "reference SIP" for r in rows) else 1)
    assert main(["capture-range", "--subjects", "human1", "--inplane-deg", "a,b", "--out", str(out)]) == 2


def test_demo_takes_a_start_perturbation(tmp_path, capsys):
    assert main(["demo", "--subject", "human1", "--perception", "oracle", "--duration-s", "1", "--no-record",
                 "--offset-frac", "0.2", "--start", "inplane=-5,depth=-2", "--out", str(tmp_path / "d")]) == 0
    assert main(["demo", "--start", "roll=3", "--out", str(tmp_path / "d")]) == 2


def test_ibvs_waits_for_a_see_after_a_large_in_plane_tilt():
    """A 10 deg in-plane start tilt on human3 at 0.4 d_rib: the tilted beam shows the neighbouring space's
    pleura, and the in-plane features used at once sent the probe there (27 mm off). IBVS now waits until the
    lasers say the probe is back near the normal; with the wait switched off the old failure is back (the test
    can fail)."""
    from dataclasses import replace

    from sipnav.eval.experiment import ExperimentConfig, run_trial
    from sipnav.nav.spec import ControlSpec

    subject = get_subject("human3")
    cfg = ExperimentConfig(offset_frac=0.4, start=StartPose(tilt_inplane_deg=-10.0), perception="oracle",
                           duration_s=4.0)
    res = cfg.resources(threads=1)
    ok = run_trial(subject, 0, 0, res, cfg, keep_frames=False).summary
    assert ok["outcome"] == "reference SIP", ok["final_trans_mm_breathing"]

    bad = run_trial(subject, 0, 0, res, replace(cfg, settle_tilt_deg=None), keep_frames=False).summary
    assert bad["outcome"] == "neighbouring SIP"
    assert isinstance(ControlSpec().ibvs.settle_tilt_deg, float)


@pytest.mark.parametrize("frac, expect", [(0.5, "neighbouring SIP"), (0.25, "reference SIP")])
def test_a_plan_decides_the_tie_and_never_overrides_clear_evidence(frac, expect):
    """A plan that names the neighbouring space (one rib spacing off, on the start's side): at d_rib/2, where the
    image cannot tell the two spaces apart, the probe goes where the plan says; at 0.25 d_rib the image is clear
    and the probe returns to the reference SIP whatever the plan says."""
    from dataclasses import replace

    from sipnav.eval.experiment import ExperimentConfig, run_trial
    from sipnav.nav import TargetPrior

    subject = get_subject("human4")
    cfg = ExperimentConfig(offset_frac=frac, perception="oracle", duration_s=4.0)
    res = cfg.resources(threads=1)

    import sipnav.eval.experiment as ex

    old = ex.ExperimentConfig.navigation_spec

    def planned(self, subject, trial, seed):
        return replace(old(self, subject, trial, seed), target_prior=TargetPrior(subject.rib_spacing_mm))

    ex.ExperimentConfig.navigation_spec = planned
    try:
        s = run_trial(subject, 0, 0, res, cfg, keep_frames=False).summary
    finally:
        ex.ExperimentConfig.navigation_spec = old
    assert s["outcome"] == expect, (s["final_trans_mm_breathing"], s["final_trans_mm_neighbour"])
