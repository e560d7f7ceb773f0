"""Every fault kind of the injector, and small audited campaigns."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.faults import EpisodeConfig, run_episode, summarise_campaign
from sipnav.nav import PerceptionSpec, make_resources
from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim.faults import (
    FAULT_KINDS,
    Fault,
    FaultSchedule,
    FaultyWorld,
    random_schedule,
)


def faulty(*faults, subject="human1"):
    world = UltrasoundWorld(get_subject(subject), seed=0)
    return world, FaultyWorld(world, FaultSchedule(tuple(faults)), seed=0)


@pytest.fixture(scope="module")
def oracle_resources():
    return make_resources(PerceptionSpec("oracle"))


def test_frame_drop_gives_no_frame_inside_the_window_only():
    world, fw = faulty(Fault("frame_drop", 1.0, 0.2))
    T = world.sip_pose()
    assert fw.render(T, 0.9) is not None
    assert fw.render(T, 1.05) is None and fw.render(T, 1.19) is None
    assert fw.render(T, 1.25) is not None


def test_frame_delay_delivers_old_frames_stamped_when_captured():
    world, fw = faulty(Fault("frame_delay", 0.5, 1.0, 0.1))
    T = world.sip_pose()
    for k in range(40):
        frame = fw.render(T, k * 0.033)
        t = k * 0.033
        if 0.5 + 0.1 < t < 1.5:
            assert frame is not None and t - 0.1 - 0.034 < frame.t <= t - 0.1 + 1e-9
        elif t < 0.5:
            assert frame.t == pytest.approx(t)


def test_gel_loss_blanks_the_image_and_its_truth():
    world, fw = faulty(Fault("gel_loss", 0.0, 1.0))
    T = world.sip_pose()
    frame = fw.render(T, 0.5)
    nominal = world.render(T, 0.5)
    assert frame.image.mean() < 12 < nominal.image.mean()
    assert not frame.pl_mask.any() and not frame.rs_mask.any() and frame.coupling == 0.0


@pytest.mark.parametrize("magnitude, expect", [(0.2, math.nan), (0.8, math.inf)])
def test_laser_dropout_reads_nan_or_out_of_range(magnitude, expect):
    world, fw = faulty(Fault("laser_dropout", 1.0, 0.5, magnitude, index=2))
    T = world.sip_pose()
    d = fw.laser_distances(T, 1.2)
    assert (np.isnan(d[2]) if math.isnan(expect) else np.isinf(d[2])) and np.all(np.isfinite(d[[0, 1, 3]]))
    assert 1.2 in fw.corrupted_lasers and np.all(np.isfinite(fw.laser_distances(T, 1.6)))


def test_laser_spike_offsets_one_sensor():
    world, fw = faulty(Fault("laser_spike", 1.0, 0.05, 0.04, index=1))
    T = world.sip_pose()
    true = world.true_laser_distances(T, 1.01)
    d = fw.laser_distances(T, 1.01)
    assert d[1] - true[1] == pytest.approx(0.04, abs=0.004)
    assert np.allclose(d[[0, 2, 3]], true[[0, 2, 3]], atol=0.004)


def test_force_spike_bias_and_dropout():
    world, fw = faulty(Fault("force_spike", 1.0, 0.005, 12.0), Fault("force_bias", 2.0, 1.0, -1.5), Fault("force_dropout", 3.5, 0.01))
    T = world.sip_pose()
    def true(t):
        return world.true_force(T, t)

    assert fw.contact_force(T, 1.002) - true(1.002) == pytest.approx(12.0, abs=0.4) and 1.002 in fw.corrupted_force
    assert fw.contact_force(T, 2.5) - true(2.5) == pytest.approx(-1.5, abs=0.4) and 2.5 not in fw.corrupted_force
    assert math.isnan(fw.contact_force(T, 3.505))
    assert fw.contact_force(T, 4.0) == pytest.approx(true(4.0), abs=0.4)


def test_patient_shift_moves_the_body_and_its_sip():
    world, fw = faulty(Fault("patient_shift", 1.0, 0.15, 0.008, direction=(0.0, 1.0)))
    before, after = world.sip_pose(3.5, t=0.5), world.sip_pose(3.5, t=2.0)
    shift = (after[:3, 3] - before[:3, 3]) * 1000
    assert shift[1] == pytest.approx(8.0, abs=0.3)
    # the world is consistent: at the shifted SIP the probe feels the SIP force
    assert world.true_force(after, 2.0) == pytest.approx(3.5, abs=0.05)
    assert world.true_force(before, 2.0) != pytest.approx(3.5, abs=0.05)


def test_breath_hold_and_deep_breath_change_the_breathing():
    world, _ = faulty(Fault("breath_hold", 1.0, 2.0))
    rises = [world.chest.breathing(t)[0] for t in np.arange(1.0, 3.0, 0.1)]
    assert max(rises) - min(rises) < 1e-9
    nominal = UltrasoundWorld(get_subject("human1"), seed=0)
    world2, _ = faulty(Fault("deep_breath", 0.0, 8.0, 2.5))
    ts = np.arange(2.0, 6.0, 0.05)
    peak = max(world2.chest.breathing(t)[0] for t in ts)
    assert peak == pytest.approx(2.5 * max(nominal.chest.breathing(t)[0] for t in ts), rel=0.05)


def test_new_sensor_faults_drift_stuck_and_small_spikes():
    world, fw = faulty(Fault("force_drift", 1.0, 1.0, 2.0), Fault("force_stuck", 3.0, 0.5), Fault("laser_stuck", 1.0, 1.0, index=3),
                       Fault("force_spike", 4.0, 0.01, -2.5))
    T = world.sip_pose()
    assert fw.contact_force(T, 1.5) - world.true_force(T, 1.5) == pytest.approx(1.0, abs=0.3)  # half way up the ramp
    stuck = [fw.contact_force(T, 3.0 + k * 1e-3) for k in range(5)]
    assert len(set(stuck)) == 1 and fw.corrupted_force[3.001] == "force_stuck"
    assert fw.contact_force(T, 3.6) != fw.contact_force(T, 3.601)  # unstuck after the window
    lasers = [fw.laser_distances(T, 1.0 + k * 0.02)[3] for k in range(5)]
    assert len(set(lasers)) == 1 and fw.corrupted_lasers[1.02] == "laser_stuck"
    assert fw.contact_force(T, 4.005) - world.true_force(T, 4.005) == pytest.approx(-2.5, abs=0.4)


def test_new_stream_faults_freeze_garbage_and_clock_jumps():
    world, fw = faulty(Fault("frame_freeze", 1.0, 0.5), Fault("garbage_frame", 2.0, 0.2), Fault("time_jump", 3.0, 0.2, 0.5))
    T = world.sip_pose()
    live = fw.render(T, 0.9)
    frozen = fw.render(T, 1.1)
    assert np.array_equal(frozen.image, live.image) and frozen.t == pytest.approx(1.1) and fw.corrupted_frames[1.1]
    garbage = fw.render(T, 2.1)
    from sipnav.perception.quality import lit_outside_fan

    fan = world.bmode.converter.fan_mask
    assert lit_outside_fan(garbage.image, fan) > 0.5 and lit_outside_fan(live.image, fan) == 0.0
    assert fw.render(T, 3.1).t == pytest.approx(3.6) and fw.render(T, 3.3).t == pytest.approx(3.3)


def test_body_push_moves_the_body_into_the_probe():
    world, _ = faulty(Fault("body_push", 1.0, 0.2, 0.005))
    T = world.sip_pose(3.5, t=0.95)
    assert world.true_force(T, 0.95) == pytest.approx(3.5, abs=0.05)
    assert world.true_force(T, 1.25) > 12.0  # 5 mm further into stiff tissue, if the probe does not yield


def test_bad_faults_are_clear_errors():
    with pytest.raises(ValueError, match="kind='earthquake'"):
        Fault("earthquake", 0.0, 1.0)
    with pytest.raises(ValueError, match="duration_s"):
        Fault("frame_drop", 0.0, 0.0)
    with pytest.raises(ValueError, match="index=4"):
        Fault("laser_spike", 0.0, 1.0, 0.1, index=4)


def test_random_schedules_cover_every_kind():
    rng = np.random.default_rng(0)
    kinds = {f.kind for _ in range(200) for f in random_schedule(rng, 5.0, 2).faults}
    assert kinds == set(FAULT_KINDS)


@pytest.mark.parametrize(
    "fault, expect_state, expect_hold",
    [
        (Fault("gel_loss", 0.5, 0.6), ("servo", "done"), "anatomy lost"),
        (Fault("frame_drop", 0.5, 0.5), ("servo", "done"), "image watchdog"),
        (Fault("force_dropout", 0.5, 0.01), ("abort",), None),
        (Fault("patient_shift", 0.3, 0.15, 0.006, direction=(1.0, 0.0)), ("servo", "done"), None),
        (Fault("body_push", 0.5, 0.15, 0.008), ("servo", "done"), "soft limit"),
        (Fault("force_stuck", 0.5, 0.5), ("abort",), None),
        (Fault("laser_stuck", 0.3, 1.5, index=1), ("servo", "done"), None),
        (Fault("frame_freeze", 0.5, 0.6), ("servo", "done"), "image watchdog"),
        (Fault("garbage_frame", 0.5, 0.6), ("servo", "done"), "image watchdog"),
        (Fault("time_jump", 0.5, 0.6, 0.5), ("servo", "done"), "image watchdog"),
        (Fault("force_spike", 0.5, 0.02, -2.5), ("servo", "done"), None),
        (Fault("force_drift", 0.3, 1.5, 1.5), ("servo", "done"), None),
    ],
)
def test_audited_episodes_react_and_never_breach(oracle_resources, fault, expect_state, expect_hold):
    r = run_episode(0, 0, oracle_resources, EpisodeConfig(duration_s=2.5), schedule=FaultSchedule((fault,)),
                    subject_name="human3")
    assert r["state"] in expect_state, r["transitions"]
    if expect_hold:
        assert any(tr[2] == "hold" and expect_hold in tr[3] for tr in r["transitions"]) and r["recoveries"] >= 1
    assert r["breaches"] == 0 and r["invalid_commands"] == 0, r["audit_first"]


def test_fault_campaign_command(tmp_path, capsys):
    out = tmp_path / "faults"
    rc = main(["faults", "--episodes", "3", "--seed", "5", "--duration-s", "1.2", "--perception", "oracle", "--out", str(out),
               "--record"])
    assert rc == 0
    assert sorted(p.name for p in (out / "recordings").iterdir()) == ["episode0000.mcap", "episode0001.mcap", "episode0002.mcap"]
    text = capsys.readouterr().out
    assert "limit breaches              0" in text and "commands from invalid data  0" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["total"]["episodes"] == 3 and summary["seed"] == 5
    rows = json.loads((out / "episodes.json").read_text())
    assert [r["episode"] for r in rows] == [0, 1, 2]
    assert summarise_campaign(rows)["total"] == summary["total"]
    assert main(["faults", "--episodes", "0", "--out", str(out)]) == 2


def test_blank_frames_are_not_segmented_into_a_giant_shadow():
    from sipnav.nav.perception import LUSNetPerception
    from sipnav.perception.quality import is_coupled, near_field_level

    world, fw = faulty(Fault("gel_loss", 0.0, 1.0), subject="human3")
    T = world.sip_pose()
    blank, good = fw.render(T, 0.5), world.render(T, 0.5)
    assert not is_coupled(blank.image) and is_coupled(good.image)
    perception = LUSNetPerception()
    r = perception(blank)
    assert "blank image" in r.note and not r.pl_mask.any() and not r.rs_mask.any()
    assert len(perception(good).centroids["pl"]) >= 1
    with pytest.raises(ValueError, match="shape"):
        near_field_level(np.zeros(5, np.uint8))


def test_near_field_level_is_numpys_percentile():
    """The gate's histogram form of the 95th percentile must be np.percentile's, to the bit, on frames of many
    sizes and contents (ties, constant frames, one row); every top third of 1-60 pixels, where the interpolation's
    two branches decide; other dtypes go to np.percentile itself; no column is refused."""
    from sipnav.perception.quality import near_field_level

    rng = np.random.default_rng(7)
    for H in (3, 4, 5, 6):
        for W in range(1, 31):
            for levels in (2, 256):
                image = rng.integers(0, levels, (H, W)).astype(np.uint8)
                assert near_field_level(image) == float(np.percentile(image[: H // 3], 95)), (H, W)
    with pytest.raises(ValueError, match="W >= 1"):
        near_field_level(np.zeros((9, 0), np.uint8))
    for _ in range(400):
        H, W = (int(v) for v in rng.integers(3, 200, 2))
        image = rng.integers(0, int(rng.integers(1, 257)), (H, W)).astype(np.uint8)
        if rng.random() < 0.2:
            image[:] = rng.integers(0, 256)
        assert near_field_level(image) == float(np.percentile(image[: H // 3], 95)), (H, W)
    f = rng.random((30, 20))
    assert near_field_level(f) == float(np.percentile(f[:10], 95))


REAL_CLIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lus-real-cc-by" / "clips"


@pytest.mark.skipif(not REAL_CLIPS.is_dir(), reason="the real CC BY clips are not on this machine")
def test_real_frames_pass_the_coupling_gate():
    from sipnav.perception.quality import is_coupled
    from sipnav.eval.figures import read_clip_frame

    clips = sorted(p for p in REAL_CLIPS.iterdir() if p.is_file())
    assert clips and all(is_coupled(read_clip_frame(p, 0.5)) for p in clips)


def test_patient_moving_away_breaks_contact_and_the_supervisor_reapproaches(oracle_resources):
    shift = Fault("patient_shift", 0.5, 0.15, 0.010, direction=(0.0, 0.0, -1.0))
    world, _ = faulty(shift, subject="human1")
    assert (world.sip_pose(3.5, 1.0)[:3, 3] - world.sip_pose(3.5, 0.0)[:3, 3])[2] == pytest.approx(-0.010, abs=0.0015)
    r = run_episode(0, 0, oracle_resources, EpisodeConfig(duration_s=4.0), schedule=FaultSchedule((shift,)),
                    subject_name="human1")
    targets = [tr[2] for tr in r["transitions"]]
    assert r["contact_losses"] >= 1 and "approach" in targets[1:], r["transitions"]
    assert r["state"] in ("servo", "done") and r["recoveries"] >= 1 and r["breaches"] == 0 and r["invalid_commands"] == 0


def test_episode_command_runs_the_named_faults(tmp_path, capsys):
    rec = tmp_path / "ep.mcap"
    assert main(["episode", "--subject", "human3", "--perception", "oracle", "--duration-s", "1.0",
                 "--fault", "frame_drop:0.3:0.4", "--record", str(rec)]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[0])
    assert row["fault_kinds"] == "frame_drop" and row["breaches"] == 0 and rec.is_file()
    assert main(["episode", "--fault", "frame_drop:soon:1"]) == 2
    assert "KIND:T_START:DURATION" in capsys.readouterr().err
