"""The command line: small runs of each command and one-line errors on bad input."""

import json

import pytest

from sipnav.cli import main


def test_sim_render_writes_frames_masks_and_strip(tmp_path, capsys):
    assert main(["sim", "render", "--subject", "human2", "--frames", "3", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "frame_002_pl.png").is_file() and (tmp_path / "strip.png").is_file()
    assert json.loads((tmp_path / "summary.json").read_text())["frames"] == 3


def test_bad_arguments_exit_2_with_a_reason(tmp_path, capsys):
    assert main(["sim", "render", "--subject", "nobody", "--out", str(tmp_path)]) == 2
    assert "subject='nobody' not found" in capsys.readouterr().err
    assert main(["sim", "render", "--frames", "0", "--out", str(tmp_path)]) == 2
    assert main(["dataset", "generate", "--subjects", "train1,nobody", "--out", str(tmp_path)]) == 2
    assert "unknown subject(s) ['nobody']" in capsys.readouterr().err
    assert main(["evaluate", "--weights", str(tmp_path / "none.safetensors"), "--data", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    for zoom, said in (("1.2,0.9", "zoom=(1.2, 0.9) must be (low, high) with 0 < low <= high"),
                       ("abc", "--zoom='abc': expected LOW,HIGH")):
        assert main(["train", "--zoom", zoom, "--out", str(tmp_path / "run")]) == 2
        assert said in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_bench_control_prints_json_last(capsys):
    assert main(["bench", "control", "--steps", "300"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert result["step_us"] > 0 and result["supervised_step_us"] > 0 and result["steps"] == 300


def test_train_refuses_bad_distillation_options(tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path), "--teacher", str(tmp_path / "none.safetensors")]) == 2
    assert "--teacher=" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--distill", "1.5"]) == 2
    assert "--distill=1.5" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--distill-on", "sim"]) == 2
    assert "--distill-on sim" in capsys.readouterr().err
    w = tmp_path / "w.safetensors"
    w.write_bytes(b"x")
    assert main(["train", "--data", str(tmp_path), "--widths", "4,8", "--init", str(w)]) == 2
    assert "--widths" in capsys.readouterr().err


def test_bench_seg_times_the_shipped_network_or_an_architecture(capsys):
    assert main(["bench", "seg", "--frames", "10"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["onnx_1_thread_ms"] > 0 and r["onnx_2_threads_ms"] > 0 and r["torch_2_threads_ms"] > 0
    assert r["ms_per_frame"] == r[f"{r['backend']}_2_threads_ms"]
    assert r["onnx_layout"] == "plain" and r["onnx_1_thread_nchwc_ms"] > 0  # the shipped net; the other layout too
    assert main(["bench", "seg", "--frames", "10", "--widths", "2,4"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["widths"] == [2, 4] and 0 < r["parameters_m"] < 0.01 and r["onnx_1_thread_ms"] > 0
    assert main(["bench", "seg", "--widths", "4"]) == 2
    assert "--widths='4'" in capsys.readouterr().err


def test_bench_trial_splits_a_navigation_s_wall_time_by_component(capsys):
    assert main(["bench", "trial", "--duration-s", "0.3"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["simulated_s"] == 0.3 and r["steps"] == 300 and r["frames"] == 10 and r["perception"] == "lusnet"
    parts = r["component_s"]
    assert {"image", "network", "perception_other", "control", "kinematics", "arm", "sensors", "loop_other"} <= set(parts)
    assert all(v > 0 for k, v in parts.items() if k != "loop_other")
    assert abs(sum(parts.values()) - r["wall_s"]) < 0.01  # exclusive times: the parts add up to the whole
    assert parts["loop_other"] > -0.005
    assert r["realtime_factor"] == pytest.approx(r["simulated_s"] / r["wall_s"], rel=0.02)
    assert main(["bench", "trial", "--duration-s", "-1"]) == 2


def test_demo_writes_its_report_and_recording(tmp_path, capsys):
    from sipnav.record import read_recording

    out = tmp_path / "demo"
    assert main(["demo", "--duration-s", "0.4", "--perception", "oracle", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ORACLE ablation" in text and "supervisor: " in text and "final pose error" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["final_trans_mm_breathing"] >= 0
    assert (out / "curves.png").is_file() and (out / "image_strip.png").is_file()
    rec = read_recording(out / "session.mcap")
    assert rec.complete and rec.metadata["subject"] == "human4" and len(rec.images()) == 13
    out2 = tmp_path / "demo2"
    assert main(["demo", "--duration-s", "0.4", "--perception", "oracle", "--out", str(out2), "--no-record"]) == 0
    assert not (out2 / "session.mcap").exists()


def test_bad_values_exit_2_and_bugs_are_not_called_bad_input(tmp_path, capsys, monkeypatch):
    assert main(["demo", "--offset-frac", "2", "--out", str(tmp_path)]) == 2
    assert "offset_frac=2.0" in capsys.readouterr().err
    assert main(["faults", "--duration-s", "-1", "--out", str(tmp_path)]) == 2
    for bad in ("fast", "-3", "2.5"):
        assert main(["demo", "--perception-latency-ms", bad, "--out", str(tmp_path)]) == 2
        assert f"--perception-latency={bad!r}" in capsys.readouterr().err
    import sipnav.eval.experiment as experiment

    def broken(*args, **kwargs):
        raise KeyError("a programming error")

    monkeypatch.setattr(experiment, "run_trial", broken)
    import pytest

    with pytest.raises(KeyError, match="a programming error"):  # not turned into exit 2: the traceback shows
        main(["demo", "--duration-s", "0.1", "--perception", "oracle", "--out", str(tmp_path)])
