"""The command line: small runs of each command and one-line errors on bad input."""

import json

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


def test_bench_control_prints_json_last(capsys):
    assert main(["bench", "control", "--steps", "300"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert result["step_us"] > 0 and result["supervised_step_us"] > 0 and result["steps"] == 300
