"""Bring your own labels: sipnav dataset import, then fine-tuning from shipped weights on scanner frames."""

import cv2
import numpy as np
import pytest

from sipnav.cli import main
from sipnav.lusnet.data import DatasetError, SegmentationDataset, read_manifest
from sipnav.lusnet.importer import import_dataset


def layout(root, n=3, size=(800, 1000), suffix="-pleural_line"):
    """image folder + one mask folder per class; the RS mask of the last image is missing (an empty class)."""
    rng = np.random.default_rng(0)
    for d in ("images", "pl", "rs"):
        (root / d).mkdir(parents=True)
    for k in range(n):
        stem = f"patient{k % 2}_frame{k:03d}"
        img = rng.integers(0, 255, size, dtype=np.uint8)
        cv2.imwrite(str(root / "images" / f"{stem}.jpg"), img)
        pl = np.zeros(size, np.uint8)
        pl[100:110, 200:600] = 255
        cv2.imwrite(str(root / "pl" / f"{stem}{suffix}.png"), pl)
        if k < n - 1:
            rs = np.zeros(size, np.uint8)
            rs[150:, 50:150] = 1  # 0/1 masks are binary too
            cv2.imwrite(str(root / "rs" / f"{stem}.png"), rs)
    return root


def test_import_matches_by_stem_and_suffix_missing_mask_is_empty(tmp_path):
    src = layout(tmp_path / "src")
    rows = import_dataset(src / "images", tmp_path / "out", src / "pl", src / "rs", pl_suffix="-pleural_line",
                          subject_pattern=r"^(patient\d+)_")
    assert {r["id"]: r["subject"] for r in rows} == {"patient0_frame000": "patient0", "patient0_frame002": "patient0",
                                                     "patient1_frame001": "patient1"}
    samples = read_manifest(tmp_path / "out")
    ds = SegmentationDataset(samples, size=(256, 256))
    x, y = ds[[s.id for s in samples].index("patient0_frame002")]
    assert x.shape == (1, 256, 256) and y[0].sum() > 0 and y[1].sum() == 0  # the missing RS mask: empty
    assert all(img.shape == (256, 256) for img, _ in ds._cache)  # resized once, at load: every epoch is small


@pytest.mark.parametrize("case,match", [
    ("empty", "holds no images"), ("suffix", "layout does not match"), ("size", "is 100 x 80"),
    ("corrupt", "not a readable image"), ("grey", "not binary"), ("pattern", "does not match its stem"),
])
def test_import_errors_name_the_file_and_the_problem(tmp_path, case, match):
    src = layout(tmp_path / "src", n=2)
    kw = dict(pl_suffix="-pleural_line")
    if case == "empty":
        for p in (src / "images").iterdir():
            p.unlink()
    elif case == "suffix":
        kw = dict(pl_suffix="_pl")
    elif case == "size":
        cv2.imwrite(str(src / "rs" / "patient0_frame000.png"), np.zeros((80, 100), np.uint8))
    elif case == "corrupt":
        (src / "images" / "patient0_frame000.jpg").write_bytes(b"not a jpeg")
    elif case == "grey":
        cv2.imwrite(str(src / "rs" / "patient0_frame000.png"), np.arange(800 * 1000).reshape(800, 1000).astype(np.uint8))
    else:
        kw |= dict(subject_pattern=r"^subj(\d+)")
    with pytest.raises(DatasetError, match=match):
        import_dataset(src / "images", tmp_path / "out", src / "pl", src / "rs", **kw)
    assert main(["dataset", "import", "--images", str(src / "images"), "--pl-masks", str(src / "pl"),
                 "--rs-masks", str(src / "rs"), "--out", str(tmp_path / "o2"),
                 f"--pl-suffix={kw['pl_suffix']}",
                 *([f"--subject-pattern={kw['subject_pattern']}"] if "subject_pattern" in kw else [])]) == 2


def test_fine_tuning_from_the_shipped_weights_on_scanner_frames(tmp_path):
    """--init starts from the weights (not from scratch) and --physical resamples each fan to the network's grid."""
    from sipnav.lusnet.infer import default_weights_path
    from sipnav.lusnet.weights import load_lusnet
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=2)
    out = tmp_path / "ft"
    assert main(["train", "--data", str(tmp_path / "real"), "--out", str(out), "--epochs", "1", "--init",
                 str(default_weights_path()), "--physical", "--lr", "1e-6"]) == 0
    base, _ = load_lusnet(default_weights_path())
    tuned, _ = load_lusnet(out / "model.safetensors")
    diffs = [float((a - b).abs().max()) for a, b in zip(base.parameters(), tuned.parameters())]
    assert 0 < max(diffs) < 1e-4  # one Adam step of 1e-6 from the shipped weights, not re-initialised
    assert main(["train", "--data", str(tmp_path / "real"), "--out", str(out), "--init", str(tmp_path / "nope")]) == 2


def test_import_refuses_two_files_with_one_stem_or_one_id(tmp_path):
    src = layout(tmp_path / "src", n=2)
    cv2.imwrite(str(src / "images" / "patient0_frame000.png"), np.zeros((800, 1000), np.uint8))  # beside the .jpg
    with pytest.raises(DatasetError, match="one stem"):
        import_dataset(src / "images", tmp_path / "out", src / "pl", src / "rs", pl_suffix="-pleural_line")
    (src / "images" / "patient0_frame000.png").unlink()
    cv2.imwrite(str(src / "images" / "patient0 frame000.png"), np.zeros((800, 1000), np.uint8))  # same id once sanitised
    with pytest.raises(DatasetError, match="one id"):
        import_dataset(src / "images", tmp_path / "out", src / "pl", src / "rs", pl_suffix="-pleural_line")


def test_training_mixes_labelled_scanner_frames_into_the_simulated_set(tmp_path):
    """--mix adds real frames (resampled through their fans) to the simulated set, each drawn --mix-repeat
    times per epoch, with their own augmentation each time."""
    import json

    import torch

    from sipnav.lusnet.generate import generate_dataset
    from sipnav.lusnet.train import _Concat
    from sipnav.sim import get_subject
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=2)
    generate_dataset([get_subject("train1")], tmp_path / "sim", per_subject=3, seed=1, progress=False)
    sim = SegmentationDataset(read_manifest(tmp_path / "sim"), size=(64, 64))
    real = SegmentationDataset(read_manifest(tmp_path / "real"), size=(64, 64), physical=True,
                               augment=lambda im, m, rng: (np.clip(im.astype(int) + rng.integers(-9, 9), 0, 255).astype(np.uint8), m))
    both = _Concat(sim, [(real, 3)])
    assert len(both) == 3 + 3 * 2
    assert torch.equal(both[0][0], sim[0][0])
    first, again = both[3][0], both[5][0]  # the same real frame, two draws in one epoch
    assert not torch.equal(first, again)
    out = tmp_path / "mixed"
    assert main(["train", "--data", str(tmp_path / "sim"), "--out", str(out), "--epochs", "1", "--threads", "1",
                 "--mix", str(tmp_path / "real"), "--mix-repeat", "2"]) == 0
    summary = json.loads((out / "history.json").read_text())
    assert summary["mix"]["repeat"] == 2
    assert main(["train", "--data", str(tmp_path / "sim"), "--out", str(out), "--mix", str(tmp_path / "nope")]) == 2


def test_distilling_on_the_simulated_frames_flags_exactly_the_simulated_frames_of_each_batch(tmp_path, monkeypatch):
    """--distill-on sim: in every batch, the frames of --data (and only they) are flagged for the teacher; the
    --mix and --pseudo frames, drawn after them in the epoch's index space, are not."""
    import torch

    import sipnav.lusnet.train as train_mod
    from sipnav.lusnet.generate import generate_dataset
    from sipnav.lusnet.model import LUSNet, LUSNetConfig
    from sipnav.lusnet.train import TrainConfig, train
    from sipnav.lusnet.weights import save_lusnet
    from sipnav.sim import get_subject
    from test_fan import write_real_set

    write_real_set(tmp_path / "real", n=2)
    generate_dataset([get_subject("train1")], tmp_path / "sim", per_subject=3, seed=1, progress=False)
    cfg = LUSNetConfig(features=(2, 4), dilations=(1, 2), input_size=(64, 64))
    teacher = save_lusnet(LUSNet(cfg), tmp_path / "t.safetensors")
    flags = []
    real = train_mod._batch_loss

    def recording(logits, x, y, tutor, distill, alpha, sim=None):
        flags.append(sim.clone())
        return real(logits, x, y, tutor, distill, alpha, sim)

    monkeypatch.setattr(train_mod, "_batch_loss", recording)
    seen = []
    sim_frames = {float(train_mod.SegmentationDataset(train_mod.read_manifest(tmp_path / "sim"), size=(64, 64))[i][0].sum())
                  for i in range(3)}
    real_get = train_mod._Concat.__getitem__

    def tag(self, i):
        out = real_get(self, i)
        seen.append((i, float(out[0].sum()) in sim_frames))
        return out

    monkeypatch.setattr(train_mod._Concat, "__getitem__", tag)
    train(tmp_path / "sim", tmp_path / "run", config=TrainConfig(epochs=1, batch_size=2, seed=0, threads=1, augment=False),
          model_config=cfg, teacher=teacher, distill=0.5, distill_on="sim", mix_dir=tmp_path / "real", mix_repeat=2,
          progress=False)
    got = torch.cat(flags).tolist()
    assert len(got) == 3 + 2 * 2 and sum(got) == 3
    assert got == [is_sim for _, is_sim in seen]  # the flag of each frame says whether it is a simulated one
