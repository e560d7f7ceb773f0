"""Every file-taking option survives bad files: a missing path, an empty file, a directory, a binary file where text is
expected, text where an image is expected, a truncated video. Each gives one line that names the option or the path
and the problem, and exit status 2: never a traceback."""

import os

import cv2
import numpy as np
import pytest

from sipnav.cli import main

#: (argv with "{}" where the bad path goes, the suffix the option expects, the kinds of bad file to try)
FILE = ("missing", "empty", "dir", "binary", "text")
DIR = ("missing", "empty", "binary")
VIDEO = ("missing", "empty", "dir", "text", "truncated")
CASES = [
    (["sim", "render", "--subjects-file", "{}", "--frames", "1"], ".toml", FILE),
    (["dataset", "generate", "--subjects-file", "{}", "--per-subject", "1"], ".toml", FILE),
    (["demo", "--subjects-file", "{}"], ".toml", FILE),
    (["experiment", "--subjects-file", "{}"], ".toml", FILE),
    (["baselines", "--subjects-file", "{}"], ".toml", FILE),
    (["episode", "--subjects-file", "{}"], ".toml", FILE),
    (["bench", "trial", "--subjects-file", "{}"], ".toml", FILE),
    (["run", "--rig", "{}"], ".toml", FILE),
    (["segment", "{}", "--out", "OUT/s"], ".png", FILE),
    (["segment", "{}", "--out", "OUT/s"], ".mp4", VIDEO),
    (["segment", "--weights", "{}", "IMG", "--out", "OUT/s"], ".safetensors", FILE),
    (["segment", "--backend", "onnx", "--onnx", "{}", "IMG", "--out", "OUT/s"], ".onnx", FILE),
    (["replay", "{}"], ".mcap", FILE),
    (["replay", "REC", "--weights", "{}"], ".safetensors", FILE),
    (["export-onnx", "--weights", "{}", "--out", "OUT/x.onnx"], ".safetensors", FILE),
    (["evaluate", "--weights", "{}", "--data", "OUT"], ".safetensors", FILE),
    (["evaluate", "--weights", "W", "--data", "{}"], "", DIR),
    (["evaluate-real", "--data", "{}"], "", DIR),
    (["evaluate-real", "--data", "REAL", "--weights", "{}", "--split", "all", "--prior-split", ""], ".safetensors", FILE),
    (["evaluate-real", "--data", "REAL", "--compare", "m={}", "--split", "all", "--prior-split", ""], ".safetensors", FILE),
    (["train", "--data", "{}", "--epochs", "1"], "", DIR),
    (["train", "--data", "SIM", "--init", "{}", "--epochs", "1", "--out", "OUT/t"], ".safetensors", FILE),
    (["train", "--data", "SIM", "--teacher", "{}", "--epochs", "1", "--out", "OUT/t"], ".safetensors", FILE),
    (["train", "--data", "SIM", "--mix", "{}", "--epochs", "1", "--out", "OUT/t"], "", DIR),
    (["train", "--data", "SIM", "--pseudo", "{}", "--epochs", "1", "--out", "OUT/t"], "", DIR),
    (["train", "--data", "SIM", "--style-clips", "{}", "--epochs", "1", "--out", "OUT/t"], "", DIR),
    (["dataset", "import", "--images", "{}", "--pl-masks", "MASKS", "--out", "OUT/i"], "", DIR),
    (["dataset", "import", "--images", "IMAGES", "--pl-masks", "{}", "--out", "OUT/i"], "", DIR),
    (["adapt", "--data", "{}", "--out", "OUT/a"], "", DIR),
    (["adapt", "--images", "{}", "--pl-masks", "MASKS", "--out", "OUT/a"], "", DIR),
    (["adapt", "--data", "REAL", "--init", "{}", "--out", "OUT/a"], ".safetensors", FILE),
    (["adapt", "--data", "REAL", "--sim-data", "{}", "--out", "OUT/a"], "", DIR),
    (["label", "frames", "{}", "--out", "OUT/f"], ".mp4", VIDEO),
    (["label", "check", "{}", "--out", "OUT/c"], ".json", FILE),
    (["label", "agreement", "{}", "ANN"], "", DIR),
    (["label", "build", "--annotations", "{}", "--splits", "a=b", "--out", "OUT/b"], "", DIR),
    (["bench", "seg", "--weights", "{}", "--frames", "10"], ".safetensors", FILE),
    (["lab", "capacity", "--data", "{}", "--folds", "a;b"], "", DIR),
    (["lab", "source-study", "--data", "{}"], "", DIR),
    (["lab", "pseudo-label", "--clips", "{}", "--out", "OUT/p"], "", DIR),
    (["lab", "pseudo-label", "--clips", "CLIPS", "--weights", "{}", "--out", "OUT/p"], ".safetensors", FILE),
    (["lab", "interpolate-weights", "--base", "{}", "--tuned", "W", "--alpha", "0.5", "--out", "OUT/w.safetensors"],
     ".safetensors", FILE),
    (["lab", "fan-marks", "--clips", "{}", "--seeds", "1", "--out", "OUT/fm"], "", DIR),
    (["lab", "realism", "--sim", "s={}", "--clips", "CLIPS", "--out", "OUT/r"], "", DIR),
    (["lab", "loso", "--data", "{}", "--subjects", "a,b"], "", DIR),
    (["lab", "figure", "real-seg", "--data", "{}", "--out", "OUT/f.png"], "", DIR),
    (["lab", "figure", "real-seg", "--data", "CLIPSROOT", "--weights", "{}", "--out", "OUT/f.png"], ".safetensors", FILE),
    (["lab", "figure", "scale", "--scores", "a={}", "--out", "OUT/s.png"], ".json", FILE),
    (["lab", "figure", "interpolation", "--point", "a={}", "--scores", "v=S", "--out", "OUT/i.png"], ".json", FILE),
    (["lab", "results", "--root", "{}", "--jobs", "label_agreement"], "", ("missing", "empty", "binary")),
]


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """Valid inputs for the other arguments of each case."""
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.lusnet.model import LUSNet, LUSNetConfig
    from sipnav.lusnet.weights import save_lusnet
    from sipnav.sim import get_subject
    from test_fan import write_real_set

    root = tmp_path_factory.mktemp("good")
    w = save_lusnet(LUSNet(LUSNetConfig(features=(4, 8), dilations=(1, 2))), root / "w.safetensors")
    generate_dataset([get_subject("train1")], root / "sim", per_subject=2, seed=1, progress=False)
    write_real_set(root / "real", n=2)
    (root / "images").mkdir()
    (root / "masks").mkdir()
    img = np.full((64, 64), 80, np.uint8)
    cv2.imwrite(str(root / "images" / "a.png"), img)
    cv2.imwrite(str(root / "masks" / "a.png"), img * 0)
    cv2.imwrite(str(root / "img.png"), img)
    (root / "clips").mkdir()
    (root / "ann").mkdir()
    (root / "s.json").write_text("{}")
    (root / "ann" / "f.json").write_text('{"clip": "x.mpeg", "frame": 0, "pl": [], "rs": []}')
    (root / "clips" / "c.mp4").write_bytes(b"")
    rec = root / "rec.mcap"
    rec.write_bytes(b"\x89MCAP0\r\n")  # a header and nothing else: replay must refuse it in one line too
    return {"W": str(w), "SIM": str(root / "sim"), "REAL": str(root / "real"), "IMAGES": str(root / "images"),
            "MASKS": str(root / "masks"), "IMG": str(root / "img.png"), "CLIPS": str(root / "clips"),
            "CLIPSROOT": str(root), "ANN": str(root / "ann"), "REC": str(rec), "S": str(root / "s.json")}


def _bad(kind: str, where, suffix: str):
    path = where / f"bad_{kind}{suffix}"
    if kind == "missing":
        return path
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "dir":
        path.mkdir()
    elif kind == "binary":
        path.write_bytes(bytes(range(256)) * 8)
    elif kind == "text":
        path.write_text("this is text, not what the option expects\n")
    elif kind == "truncated":
        video = where / "whole.mp4"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 64), False)
        for k in range(10):
            writer.write(np.full((64, 64), 20 * k, np.uint8))
        writer.release()
        path.write_bytes(video.read_bytes()[: os.path.getsize(video) // 3])
    return path


@pytest.mark.parametrize("argv,suffix,kinds", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_bad_file_is_one_line_and_status_2(argv, suffix, kinds, good, tmp_path, capsys):
    for kind in kinds:
        bad = _bad(kind, tmp_path, suffix)
        args = [a.replace("{}", str(bad)) for a in argv]
        args = [good.get(a, a.replace("OUT", str(tmp_path / "out"))) for a in args]
        args = [a.split("=")[0] + "=" + good[a.split("=")[1]] if "=" in a and a.split("=")[1] in good else a for a in args]
        if "--out" not in args and argv[0] not in ("segment", "replay", "label", "lab", "bench", "run", "episode"):
            args += ["--out", str(tmp_path / "out")]
        rc = main(args)
        err = capsys.readouterr().err.strip().splitlines()
        errors = [line for line in err if line.startswith("sipnav: error:")]
        assert rc == 2 and len(errors) == 1, (kind, args, rc, err)
        option = next((a for a in argv if a.startswith("--") and argv[argv.index(a) + 1].find("{}") >= 0), None)
        assert str(bad) in errors[0] or (option and option in errors[0]) or bad.name in errors[0], (kind, errors[0])
