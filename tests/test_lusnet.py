"""LUS-Net: shapes, loss values, training, determinism, weights, ONNX, data sets, segment."""

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from sipnav.lusnet import (
    DatasetError,
    LUSNet,
    LUSNetConfig,
    Segmenter,
    WeightsError,
    dice,
    export_onnx,
    interpolate_lusnet,
    load_lusnet,
    lusnet_loss,
    read_manifest,
    save_lusnet,
)
from sipnav.lusnet.data import SegmentationDataset
from sipnav.lusnet.generate import generate_dataset
from sipnav.lusnet.train import TrainConfig, train

TINY = LUSNetConfig(features=(4, 8), dilations=(1, 2), input_size=(64, 64))


@pytest.mark.parametrize("shape", [(1, 1, 97, 131), (2, 1, 64, 64), (1, 1, 33, 250)])
def test_output_shapes_for_odd_sizes(shape):
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2))).eval()
    with torch.no_grad():
        y = model(torch.rand(shape))
    assert y.shape == (shape[0], 2, shape[2], shape[3])


def test_bad_inputs_to_the_network():
    with pytest.raises(ValueError, match="B, 1, H, W"):
        LUSNet(TINY)(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="dilations"):
        LUSNetConfig(features=(4, 8), dilations=(1,))


def test_dice_by_hand():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    assert dice(a, b) == 1.0  # nothing to find, nothing found
    b[0, :2] = True
    assert dice(a, b) == 0.0 and dice(b, a) == 0.0
    a[0, 0] = True
    assert dice(a, b) == pytest.approx(2 * 1 / 3)
    batch = dice(np.stack([[a, a], [b, np.zeros_like(b)]]), np.stack([[b, b], [b, np.zeros_like(b)]]))
    assert batch.shape == (2, 2)
    np.testing.assert_allclose(batch, [[2 / 3, 2 / 3], [1.0, 1.0]])
    with pytest.raises(ValueError, match="one shape"):
        dice(a, np.zeros((4, 5), bool))


def test_loss_values_by_hand():
    logits = torch.zeros(1, 2, 2, 2)  # p = 0.5 everywhere
    target = torch.tensor([[[[1.0, 0], [0, 0]], [[1, 1], [0, 0]]]])
    # BCE = ln 2; Dice_PL = (2*0.5 + 1)/(4*0.25 + 1 + 1) = 2/3; Dice_RS = (2*1 + 1)/(1 + 2 + 1) = 3/4
    bce, dice_loss = np.log(2), 1 - (2 / 3 + 3 / 4) / 2
    assert float(lusnet_loss(logits, target, alpha=1.0)) == pytest.approx(bce, rel=1e-6)
    assert float(lusnet_loss(logits, target, alpha=0.0)) == pytest.approx(dice_loss, rel=1e-6)
    assert float(lusnet_loss(logits, target, alpha=0.3)) == pytest.approx(0.3 * bce + 0.7 * dice_loss, rel=1e-6)
    perfect = torch.where(target > 0, 20.0, -20.0)
    assert float(lusnet_loss(perfect, target)) < 1e-3
    with pytest.raises(ValueError, match="alpha"):
        lusnet_loss(logits, target, alpha=1.5)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from sipnav.sim import get_subject

    out = tmp_path_factory.mktemp("ds")
    generate_dataset([get_subject("train1"), get_subject("train3")], out, per_subject=4, seed=3, progress=False)
    return out


def test_generated_dataset_is_readable_and_labelled(tiny_dataset):
    samples = read_manifest(tiny_dataset)
    assert len(samples) == 8 and {s.subject for s in samples} == {"train1", "train3"}
    ds = SegmentationDataset(samples, size=(64, 64))
    x, y = ds[0]
    assert x.shape == (1, 64, 64) and y.shape == (2, 64, 64)
    assert set(np.unique(y.numpy())) <= {0.0, 1.0}
    with open(tiny_dataset / "manifest.csv") as fh:
        row = next(csv.DictReader(fh))
    assert abs(float(row["u_mm"])) <= 20 + 36 and abs(float(row["tilt_x_deg"])) <= 10


def test_tiny_training_lowers_the_loss_and_is_deterministic(tiny_dataset, tmp_path):
    cfg = TrainConfig(epochs=4, batch_size=4, lr=3e-3, seed=5, threads=1)
    a = train(tiny_dataset, tmp_path / "a", config=cfg, model_config=TINY, progress=False)
    losses = [h["loss"] for h in a["history"]]
    assert losses[-1] < losses[0]
    train(tiny_dataset, tmp_path / "b", config=cfg, model_config=TINY, progress=False)
    ma, _ = load_lusnet(tmp_path / "a" / "model.safetensors")
    mb, _ = load_lusnet(tmp_path / "b" / "model.safetensors")
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values()):
        assert torch.equal(va, vb), k


def test_distillation_pulls_a_narrower_student_towards_its_teacher(tiny_dataset, tmp_path):
    """distill=1: the student learns the teacher's probabilities, whatever the labels say; distill=0: the
    teacher has no say (the same weights as training without one)."""
    torch.manual_seed(7)
    model = LUSNet(TINY).eval()
    with torch.no_grad():  # a teacher that disagrees with every label: pleural line everywhere, no rib shadow
        for head, bias in ((model.pl.head, 5.0), (model.rs.head, -5.0)):
            head.weight.zero_()
            head.bias.fill_(bias)
    teacher = save_lusnet(model, tmp_path / "teacher.safetensors")
    student_cfg = LUSNetConfig(features=(2, 4), dilations=(1, 2), input_size=(64, 64))
    cfg = TrainConfig(epochs=20, batch_size=4, lr=1e-2, seed=2, threads=1, augment=False)
    ds = SegmentationDataset(read_manifest(tiny_dataset), size=(64, 64))
    x = torch.stack([ds[i][0] for i in range(len(ds))])

    def gap(weights):
        a, _ = load_lusnet(weights)
        with torch.inference_mode():
            return float((torch.sigmoid(a.eval()(x)) - torch.sigmoid(load_lusnet(teacher)[0].eval()(x))).abs().mean())

    train(tiny_dataset, tmp_path / "plain", config=cfg, model_config=student_cfg, progress=False)
    taught = train(tiny_dataset, tmp_path / "taught", config=cfg, model_config=student_cfg, teacher=teacher,
                   distill=1.0, progress=False)
    assert taught["teacher"] == {"weights": str(teacher), "distill": 1.0, "on": "all"}
    assert gap(tmp_path / "taught" / "model.safetensors") < 0.7 * gap(tmp_path / "plain" / "model.safetensors")
    train(tiny_dataset, tmp_path / "zero", config=cfg, model_config=student_cfg, teacher=teacher, distill=0.0,
          progress=False)
    za, _ = load_lusnet(tmp_path / "zero" / "model.safetensors")
    pa, _ = load_lusnet(tmp_path / "plain" / "model.safetensors")
    assert all(torch.equal(a, b) for a, b in zip(za.state_dict().values(), pa.state_dict().values()))
    with pytest.raises(ValueError, match="distill"):
        train(tiny_dataset, tmp_path / "bad", config=cfg, model_config=student_cfg, teacher=teacher, distill=1.5,
              progress=False)


def test_distilling_on_the_simulated_frames_alone_leaves_the_scanner_frames_to_their_labels(tiny_dataset, tmp_path):
    """distill_on="sim": a frame that is not simulated is trained on its labels alone, whatever the teacher says;
    the simulated frames as with distill_on="all"; a batch's loss weighs the two kinds by their numbers."""
    from sipnav.lusnet.loss import lusnet_loss
    from sipnav.lusnet.train import _batch_loss

    torch.manual_seed(3)
    x = torch.rand(4, 1, 64, 64)
    y = (torch.rand(4, 2, 64, 64) > 0.7).float()
    logits = torch.randn(4, 2, 64, 64)
    tutors = []
    for bias in (5.0, -5.0):  # two teachers that disagree everywhere
        t = LUSNet(TINY).eval()
        with torch.no_grad():
            for head in (t.pl.head, t.rs.head):
                head.weight.zero_()
                head.bias.fill_(bias)
        tutors.append(t)
    none, every = torch.zeros(4, dtype=torch.bool), torch.ones(4, dtype=torch.bool)
    labels_only = lusnet_loss(logits, y)
    for t in tutors:
        assert torch.equal(_batch_loss(logits, x, y, t, 1.0, 0.5, none), labels_only)
        assert torch.allclose(_batch_loss(logits, x, y, t, 0.5, 0.5, every), _batch_loss(logits, x, y, t, 0.5, 0.5))
    assert not torch.allclose(_batch_loss(logits, x, y, tutors[0], 0.5, 0.5), labels_only)
    half = torch.tensor([True, False, True, False])
    mixed = _batch_loss(logits, x, y, tutors[0], 0.5, 0.5, half)
    expect = 0.5 * _batch_loss(logits[half], x[half], y[half], tutors[0], 0.5, 0.5) + 0.5 * lusnet_loss(logits[~half], y[~half])
    assert torch.allclose(mixed, expect)
    # the gradient on the frames that are not simulated does not depend on the teacher
    grads = []
    for t in tutors:
        z = logits.clone().requires_grad_(True)
        _batch_loss(z, x, y, t, 0.5, 0.5, half).backward()
        grads.append(z.grad)
    assert torch.equal(grads[0][~half], grads[1][~half]) and not torch.equal(grads[0][half], grads[1][half])
    with pytest.raises(ValueError, match="distill_on"):
        train(tiny_dataset, tmp_path / "bad", config=TrainConfig(epochs=1, threads=1), model_config=TINY,
              distill_on="real", progress=False)


def test_training_resumes_from_checkpoint(tiny_dataset, tmp_path):
    cfg2 = TrainConfig(epochs=2, batch_size=4, seed=1, threads=1)
    train(tiny_dataset, tmp_path / "r", config=TrainConfig(epochs=1, batch_size=4, seed=1, threads=1), model_config=TINY, progress=False)
    resumed = train(tiny_dataset, tmp_path / "r", config=cfg2, model_config=TINY, resume=True, progress=False)
    full = train(tiny_dataset, tmp_path / "f", config=cfg2, model_config=TINY, progress=False)
    assert [h["epoch"] for h in resumed["history"]] == [1, 2]
    assert resumed["history"][-1]["loss"] == pytest.approx(full["history"][-1]["loss"], rel=1e-6)
    # a run goes on only with the recipe it was started with (more epochs or other threads are fine)
    for other in (TrainConfig(epochs=3, batch_size=4, seed=1, threads=1, lr=1e-3), TrainConfig(epochs=3, batch_size=4, seed=2, threads=1)):
        with pytest.raises(ValueError, match=r"another recipe: (lr|seed)="):
            train(tiny_dataset, tmp_path / "r", config=other, model_config=TINY, resume=True, progress=False)
    with pytest.raises(ValueError, match="another recipe: init="):
        train(tiny_dataset, tmp_path / "r", config=cfg2, init=tmp_path / "f" / "model.safetensors", resume=True,
              progress=False)
    more = train(tiny_dataset, tmp_path / "r", config=TrainConfig(epochs=3, batch_size=4, seed=1, threads=2),
                 model_config=TINY, resume=True, progress=False)
    assert [h["epoch"] for h in more["history"]] == [1, 2, 3]


def test_weights_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    model = LUSNet(TINY).eval()
    path = save_lusnet(model, tmp_path / "w.safetensors")
    loaded, meta = load_lusnet(path)
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x), loaded(x))
    assert json.loads(meta["config"])["features"] == [4, 8]
    with pytest.raises(WeightsError, match="does not exist"):
        load_lusnet(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file at all")
    with pytest.raises(WeightsError, match="not a readable"):
        load_lusnet(tmp_path / "junk.safetensors")
    # weights of another architecture under this one's metadata
    from safetensors.torch import save_file

    other = LUSNet(LUSNetConfig(features=(4, 6), dilations=(1, 2), input_size=(64, 64)))
    save_file({k: v.contiguous() for k, v in other.state_dict().items()}, str(tmp_path / "mix.safetensors"),
              metadata={"config": json.dumps(TINY.to_dict()), "format": "sipnav-lusnet-1"})
    with pytest.raises(WeightsError, match="does not match"):
        load_lusnet(tmp_path / "mix.safetensors")


def test_weight_interpolation_is_the_line_between_two_nets_and_refuses_bad_input(tmp_path):
    def net(seed: int, updates: int) -> LUSNet:
        torch.manual_seed(seed)
        m = LUSNet(TINY).train()
        with torch.no_grad():  # moves the BatchNorm running statistics (and counters) away from their start
            for _ in range(updates):
                m(torch.rand(2, 1, 64, 64))
        return m.eval()

    a, b = net(0, 1), net(1, 3)
    pa, pb = save_lusnet(a, tmp_path / "a.safetensors"), save_lusnet(b, tmp_path / "b.safetensors")
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        for alpha, ref in ((0.0, a), (1.0, b)):
            m, _ = interpolate_lusnet(pa, pb, alpha)
            assert torch.allclose(m(x), ref(x), atol=1e-6)
    mid, meta = interpolate_lusnet(pa, pb, 0.25)
    sa, sb, sm = a.state_dict(), b.state_dict(), mid.state_dict()
    for k, v in sm.items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.75 * sa[k] + 0.25 * sb[k], atol=1e-6), k
        else:
            assert torch.equal(v, sa[k]), k  # counters are the base's
    assert any(not torch.equal(sa[k], sb[k]) for k in sa if "running_mean" in k)
    assert any(not torch.equal(sa[k], sb[k]) for k in sa if "num_batches_tracked" in k)
    # the sources travel with the file
    _, loaded = load_lusnet(save_lusnet(mid, tmp_path / "mid.safetensors", extra=meta))
    import hashlib

    info = json.loads(loaded["interpolation"])
    assert info["alpha"] == 0.25
    assert info["base_sha256"] == hashlib.sha256(pa.read_bytes()).hexdigest()
    assert info["tuned_sha256"] == hashlib.sha256(pb.read_bytes()).hexdigest()
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="alpha"):
            interpolate_lusnet(pa, pb, bad)
    other = save_lusnet(LUSNet(LUSNetConfig(features=(4, 6), dilations=(1, 2), input_size=(64, 64))),
                        tmp_path / "other.safetensors")
    with pytest.raises(WeightsError, match="other.safetensors.*expected the architecture"):
        interpolate_lusnet(pa, other, 0.5)
    with torch.no_grad():
        next(b.parameters()).view(-1)[0] = float("nan")
    nan = save_lusnet(b, tmp_path / "nan.safetensors")
    for args in ((pa, nan), (nan, pa)):  # either source, at any alpha: the file is named
        with pytest.raises(WeightsError, match="nan.safetensors.* NaN or inf"):
            interpolate_lusnet(*args, 0.0)


def test_interpolate_weights_command_writes_a_loadable_net_and_never_over_its_sources(tmp_path, capsys):
    from sipnav.cli import main

    torch.manual_seed(0)
    pa = save_lusnet(LUSNet(TINY), tmp_path / "a.safetensors")
    pb = save_lusnet(LUSNet(TINY), tmp_path / "b.safetensors")
    before = pa.read_bytes(), pb.read_bytes()
    for out, which in ((pa, "--base"), (pb, "--tuned")):
        assert main(["lab", "interpolate-weights", "--base", str(pa), "--tuned", str(pb), "--alpha", "0.5", "--out", str(out)]) == 2
        assert f"is the {which} file" in capsys.readouterr().err
    for alpha in ("1.5", "nan", "-0.2"):
        assert main(["lab", "interpolate-weights", "--base", str(pa), "--tuned", str(pb), "--alpha", alpha,
                     "--out", str(tmp_path / "x.safetensors")]) == 2
        assert f"--alpha={float(alpha)!r}: expected a number in [0, 1]" in capsys.readouterr().err
    assert (pa.read_bytes(), pb.read_bytes()) == before and not (tmp_path / "x.safetensors").exists()
    out = tmp_path / "mid.safetensors"
    assert main(["lab", "interpolate-weights", "--base", str(pa), "--tuned", str(pb), "--alpha", "0.5", "--out", str(out)]) == 0
    assert json.loads(load_lusnet(out)[1]["interpolation"])["alpha"] == 0.5
    assert "0.5 x" in capsys.readouterr().out


def test_interpolation_figure_draws_the_path_and_names_what_it_cannot_find(tmp_path, capsys):
    from sipnav.cli import main
    from sipnav.eval.figures import interpolation_figure

    points = []
    for i, pl in enumerate((0.894, 0.892, 0.890)):
        (tmp_path / f"sim{i}.json").write_text(json.dumps({"dice_pl": pl, "dice_rs": 0.94, "images": 3}))
        points.append((f"m{i}", tmp_path / f"sim{i}.json"))
    models = [{"model": f"m{i}", "net": {"dice_pl": 0.80 + 0.01 * i, "dice_rs": 0.90 - 0.01 * i,
                                        "pl_line_mm": 0.6 + 0.1 * i, "pl_missed": 0}} for i in (2, 0, 1)]
    (tmp_path / "val_scores.json").write_text(json.dumps({"models": models}))  # in another order than the path
    val = [("val", tmp_path / "val_scores.json")]
    out, drawn = interpolation_figure(points, val, tmp_path / "f.png", full=tmp_path / "sim0.json",
                                      tags=["0", "0.5", "1"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # each point's simulated score is paired with its own real scores, the line 0.01 below the full model
    assert drawn["sim_pl"] == [0.894, 0.892, 0.890] and abs(drawn["limit"] - 0.884) < 1e-12
    for key, want in (("dice_pl", [0.80, 0.81, 0.82]), ("dice_rs", [0.90, 0.89, 0.88]), ("pl_line_mm", [0.6, 0.7, 0.8])):
        assert drawn["real"]["val"][key] == pytest.approx(want), key
    with pytest.raises(ValueError, match="has no model 'm9'"):
        interpolation_figure([*points, ("m9", points[0][1])], val, out)
    with pytest.raises(ValueError, match="--tags .*expected one per --point"):
        interpolation_figure(points, val, out, tags=["a"])
    with pytest.raises(ValueError, match="--point: expected at least two"):
        interpolation_figure(points[:1], val, out)
    with pytest.raises(ValueError, match="--scores: expected at least one"):
        interpolation_figure(points, [], out)
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "keys.json").write_text(json.dumps({"dice": 1}))
    for bad, match in (("bad.json", "not a readable JSON"), ("list.json", "expected a JSON object"),
                       ("keys.json", "expected 'dice_pl' and 'dice_rs'")):
        with pytest.raises(ValueError, match=f"--point 'm1' .*{bad}.*{match}"):
            interpolation_figure([points[0], ("m1", tmp_path / bad)], val, out)
        with pytest.raises(ValueError, match="--full"):
            interpolation_figure(points, val, out, full=tmp_path / bad)
    assert main(["lab", "figure", "interpolation", "--point", f"m0={points[0][1]}", "--point", "m1=/nope.json",
                 "--scores", f"val={tmp_path / 'val_scores.json'}", "--out", str(tmp_path / "g.png")]) == 2
    assert "--point 'm1=/nope.json'" in capsys.readouterr().err and not (tmp_path / "g.png").exists()


def test_scale_figure_weights_each_set_by_its_frames_and_reads_the_radius_from_the_file(tmp_path, capsys):
    from sipnav.cli import main
    from sipnav.eval.figures import scale_figure

    def write(name, radius, frames, dice):  # dice: model -> (PL, RS)
        models = [{"model": m, "net": {"dice_pl": pl, "dice_rs": rs, "pl_line_mm": 1.0, "pl_missed": 0}}
                  for m, (pl, rs) in dice.items()]
        path = tmp_path / f"{name}_{radius}.json"
        path.write_text(json.dumps({"radius_mm": radius, "depth_mm": None, "frames": frames, "models": models}))
        return path

    files = []
    for radius, (a, b) in {None: ((0.8, 0.9), (0.8, 0.9)), 40: ((0.6, 0.7), (0.7, 0.8)),
                           60: ((0.7, 0.8), (0.75, 0.85))}.items():
        files.append(("big", write("big", radius, 30, {"old": a, "new": b})))
        files.append(("small", write("small", radius, 10, {"old": (a[0] - 0.1, a[1]), "new": b})))
    out, drawn = scale_figure(files, tmp_path / "s.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and drawn["radii"] == [40.0, 50.0, 60.0]
    # old, away from 50 mm: big (30 frames) 0.65 and 0.75, small (10) 0.6 and 0.7 -> (30 * 1.4 + 10 * 1.3) / 80
    assert drawn["summary"]["old"]["off_default"] == pytest.approx((30 * (0.65 + 0.75) + 10 * (0.6 + 0.7)) / 80)
    assert drawn["summary"]["new"]["default"] == pytest.approx(0.85)
    assert "| new | 0.77500 | 0.85000 |" in (tmp_path / "s.md").read_text()
    _, again = scale_figure(files, tmp_path / "s.png", table=tmp_path / "t" / "tol.md")
    assert again["table_path"].read_text() == (tmp_path / "s.md").read_text()
    with pytest.raises(ValueError, match="given twice"):
        scale_figure(files + [files[0]], tmp_path / "s.png")
    with pytest.raises(ValueError, match="same radii"):
        scale_figure(files[:-1], tmp_path / "s.png")
    odd = write("odd", 40, 5, {"other": (0.1, 0.1)})
    with pytest.raises(ValueError, match="holds models"):
        scale_figure(files + [("odd", odd)], tmp_path / "s.png")
    deep = tmp_path / "deep.json"
    deep.write_text(json.dumps({"radius_mm": None, "depth_mm": 120, "frames": 3, "models": []}))
    with pytest.raises(ValueError, match="from a depth"):
        scale_figure([("d", deep)], tmp_path / "s.png")
    old = tmp_path / "old.json"  # written before the scores named their scale: which radius is unknown
    old.write_text(json.dumps({"frames": 3, "models": []}))
    with pytest.raises(ValueError, match="'depth_mm' and 'radius_mm'"):
        scale_figure([("o", old)], tmp_path / "s.png")
    twice = write("twice", 40, 5, {"old": (0.1, 0.1)})
    data = json.loads(twice.read_text())
    twice.write_text(json.dumps(data | {"models": data["models"] * 2}))
    with pytest.raises(ValueError, match="names a model twice"):
        scale_figure([("t", twice)], tmp_path / "s.png")
    fewer = write("big", 45, 29, {"old": (0.6, 0.7), "new": (0.7, 0.8)})
    with pytest.raises(ValueError, match="29 frames, the set's other files 30"):
        scale_figure(files + [("big", fewer)], tmp_path / "s.png")
    # the reference radius is only left out of the tolerance: files without a radius were still read at 50 mm
    _, at40 = scale_figure(files, tmp_path / "s.png", default_mm=40.0, table=tmp_path / "r40.md")
    assert at40["radii"] == [40.0, 50.0, 60.0]
    assert at40["summary"]["new"]["default"] == pytest.approx(0.75)  # (0.7 + 0.8) / 2 at 40 mm
    assert main(["lab", "figure", "scale", "--scores", f"big={files[0][1]}", "--scores", "big=/nope.json",
                 "--out", str(tmp_path / "t.png")]) == 2
    assert "--scores 'big=/nope.json'" in capsys.readouterr().err and not (tmp_path / "t.png").exists()


def test_onnx_runtime_gives_the_same_masks(tmp_path, world):
    torch.manual_seed(1)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2), input_size=(256, 256))).eval()
    w = save_lusnet(model, tmp_path / "m.safetensors")
    export_onnx(model, tmp_path / "m.onnx")
    image = world.render(world.sip_pose()).image
    a = Segmenter(w, backend="torch").predict(image, crop_fan=False)
    b = Segmenter(w, backend="onnx").predict(image, crop_fan=False)
    np.testing.assert_allclose(a.prob, b.prob, atol=1e-4)
    assert (a.pl != b.pl).mean() < 1e-4 and (a.rs != b.rs).mean() < 1e-4
    with pytest.raises(FileNotFoundError, match="ONNX file"):
        Segmenter(w, backend="onnx", onnx_path=tmp_path / "nope.onnx")


def test_onnx_branches_side_by_side_give_the_one_graph_logits(tmp_path):
    """Two threads run the PL and RS U-Nets side by side (one thread each): the logits must be the whole graph's,
    per branch in its own channel, and a graph that is not two branches must be refused by name."""
    import onnx

    torch.manual_seed(3)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2), input_size=(64, 64))).eval()
    w = save_lusnet(model, tmp_path / "m.safetensors")
    export_onnx(model, tmp_path / "m.onnx")
    assert not model.training  # the export leaves the caller's model in eval mode
    one, side = Segmenter(w, threads=1), Segmenter(w, threads=2)
    serial = Segmenter(w, threads=2, branches="serial")
    assert (one.branches, side.branches, serial.branches) == ("serial", "parallel", "serial")
    x = np.random.default_rng(0).random((2, 1, 48, 80), dtype=np.float32)
    ref = one.logits(x)
    np.testing.assert_array_equal(side.logits(x), ref)
    np.testing.assert_allclose(serial.logits(x), ref, atol=1e-5)
    with torch.inference_mode():  # each channel is its own branch (a swap would pass the equality only if equal)
        pl = torch.nn.functional.interpolate(model.pl.working(torch.from_numpy(x)), scale_factor=2, mode="bilinear")
    np.testing.assert_allclose(side.logits(x)[:, :1], pl.numpy(), atol=1e-4)
    assert np.abs(ref[:, 0] - ref[:, 1]).max() > 1e-3
    # a graph whose output is not a Concat of two branches: 'parallel' is refused, 'auto' runs it whole
    g = onnx.load(str(tmp_path / "m.onnx"))
    concat = next(n for n in g.graph.node if g.graph.output[0].name in n.output)
    g.graph.node.append(onnx.helper.make_node("Identity", [concat.output[0]], ["logits_id"]))
    g.graph.output[0].name = "logits_id"
    onnx.save(g, str(tmp_path / "plain.onnx"))
    with pytest.raises(ValueError, match="branches='parallel'.*Concat"):
        Segmenter(w, threads=2, branches="parallel", onnx_path=tmp_path / "plain.onnx")
    plain = Segmenter(w, threads=2, onnx_path=tmp_path / "plain.onnx")
    assert plain.branches == "serial"
    np.testing.assert_allclose(plain.logits(x), ref, atol=1e-5)
    for bad in ({"branches": "both"}, {"threads": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Segmenter(w, **bad)


def test_onnx_layouts_agree_and_auto_picks_by_the_first_width(tmp_path):
    """ONNX Runtime's blocked (NCHWc) and plain layouts compute the same network (to rounding); "auto" takes the
    plain one for a network whose first level is narrower than 8 channels, the blocked one otherwise."""
    x = np.random.default_rng(2).random((1, 1, 64, 64), dtype=np.float32)
    for first, expected in ((4, "plain"), (8, "nchwc")):
        torch.manual_seed(first)
        model = LUSNet(LUSNetConfig(features=(first, 16), dilations=(1, 2), input_size=(64, 64))).eval()
        w = save_lusnet(model, tmp_path / f"m{first}.safetensors")
        export_onnx(model, tmp_path / f"m{first}.onnx")
        auto = Segmenter(w, threads=1)
        assert auto.layout == expected and Segmenter(w, backend="torch").layout is None
        ref = Segmenter(w, backend="torch", threads=1).logits(x)
        for layout in ("plain", "nchwc"):
            seg = Segmenter(w, threads=1, layout=layout)
            assert seg.layout == layout
            np.testing.assert_allclose(seg.logits(x), ref, atol=1e-4)
        np.testing.assert_array_equal(Segmenter(w, threads=2, layout=auto.layout).logits(x), auto.logits(x))
    # the layouts are what ONNX Runtime runs (it takes an unknown optimiser name to disable without a word)
    import onnx
    import onnxruntime as ort

    for layout in ("plain", "nchwc"):
        so = ort.SessionOptions()
        so.optimized_model_filepath = str(tmp_path / f"optimised_{layout}.onnx")
        ort.InferenceSession(str(tmp_path / "m8.onnx"), so, **Segmenter(w, threads=1, layout=layout)._session_kwargs())
        domains = {n.domain for n in onnx.load(so.optimized_model_filepath).graph.node}
        assert ("com.microsoft.nchwc" in domains) == (layout == "nchwc"), (layout, domains)
    with pytest.raises(ValueError, match="layout='blocked'"):
        Segmenter(w, layout="blocked")


def test_working_resolution_logits_upsample_to_the_full_ones():
    """The ONNX graph stops at the U-Nets' resolution; OpenCV's resize must give PyTorch's bilinear
    interpolation (half-pixel centres, clamped edges) and the crop of a padded input."""
    from sipnav.lusnet.infer import upsample_logits

    torch.manual_seed(2)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2), input_size=(64, 64))).eval()
    x = torch.rand(2, 1, 50, 70)  # not multiples of 8: padded inside the network, cropped after
    with torch.inference_mode():
        full, small = model(x).numpy(), model.working(x).numpy()
    assert small.shape == (2, 2, 28, 36)
    np.testing.assert_allclose(upsample_logits(small, 2, 50, 70), full, rtol=0, atol=1e-5)
    assert np.abs(upsample_logits(small[..., ::-1].copy(), 2, 50, 70) - full).max() > 1e-2  # the check can fail


def _write_sample(root, sid, img, pl, rs):
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "images" / f"{sid}.png"), img)
    cv2.imwrite(str(root / "masks" / f"{sid}_pl.png"), pl)
    cv2.imwrite(str(root / "masks" / f"{sid}_rs.png"), rs)
    return {"id": sid, "subject": "s", "image": f"images/{sid}.png", "pl": f"masks/{sid}_pl.png", "rs": f"masks/{sid}_rs.png"}


def _manifest(root, rows):
    with open(root / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_dataset_loader_bad_inputs(tmp_path):
    img = np.zeros((32, 32), np.uint8)
    ok = np.zeros((32, 32), np.uint8)
    with pytest.raises(DatasetError, match="missing manifest"):
        read_manifest(tmp_path)
    row = _write_sample(tmp_path, "a", img, ok, ok)
    _manifest(tmp_path, [row])
    assert len(read_manifest(tmp_path)) == 1
    with pytest.raises(DatasetError, match="no rows for subject"):
        read_manifest(tmp_path, ["other"])
    _manifest(tmp_path, [{k: v for k, v in row.items() if k != "rs"}])
    with pytest.raises(DatasetError, match="missing column"):
        read_manifest(tmp_path)
    _manifest(tmp_path, [row | {"image": "images/nope.png"}])
    with pytest.raises(DatasetError, match="does not exist"):
        read_manifest(tmp_path)
    bad_size = _write_sample(tmp_path, "b", img, np.zeros((16, 32), np.uint8), ok)
    _manifest(tmp_path, [bad_size])
    with pytest.raises(DatasetError, match="mask is"):
        SegmentationDataset(read_manifest(tmp_path))
    grey = _write_sample(tmp_path, "c", img, ok, np.full((32, 32), 128, np.uint8))
    _manifest(tmp_path, [grey])
    with pytest.raises(DatasetError, match="not binary"):
        SegmentationDataset(read_manifest(tmp_path))


def test_segment_command_on_images_and_video(tmp_path, world):
    from sipnav.cli import main

    torch.manual_seed(2)
    model = LUSNet(LUSNetConfig(features=(4, 8, 16), dilations=(1, 2, 2))).eval()
    w = save_lusnet(model, tmp_path / "m.safetensors")
    frame = world.render(world.sip_pose()).image
    big = cv2.copyMakeBorder(cv2.resize(frame, (411, 300)), 40, 20, 60, 30, cv2.BORDER_CONSTANT, value=0)
    cv2.imwrite(str(tmp_path / "scan.png"), big)
    vw = cv2.VideoWriter(str(tmp_path / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (big.shape[1], big.shape[0]))
    for _ in range(3):
        vw.write(cv2.cvtColor(big, cv2.COLOR_GRAY2BGR))
    vw.release()
    out = tmp_path / "out"
    rc = main(["segment", str(tmp_path / "scan.png"), str(tmp_path / "clip.avi"), "--out", str(out), "--weights", str(w), "--backend", "torch"])
    assert rc == 0
    pl = cv2.imread(str(out / "scan_pl.png"), cv2.IMREAD_GRAYSCALE)
    assert pl.shape == big.shape and set(np.unique(pl)) <= {0, 255}
    assert (out / "scan_overlay.png").is_file() and json.loads((out / "scan_centroids.json").read_text())["size"] == list(big.shape)
    assert (out / "clip_f0002_rs.png").is_file()
    assert main(["segment", str(tmp_path / "nope.png"), "--out", str(out), "--weights", str(w), "--backend", "torch"]) == 2
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((200, 200), np.uint8))  # no fan: a clear error, exit 2
    assert main(["segment", str(tmp_path / "black.png"), "--out", str(out), "--weights", str(w), "--backend", "torch"]) == 2
    assert main(["segment", str(tmp_path / "black.png"), "--out", str(out), "--weights", str(w), "--backend", "torch",
                 "--geometry", "bbox"]) == 0  # the old squash works on anything
    # a recording with a frame too dark to show its fan: the video's fan (over its frames) segments it
    dark = np.zeros_like(big)
    dark[150:200, 200:300] = big[150:200, 200:300]
    cv2.imwrite(str(tmp_path / "dark.png"), dark)
    assert main(["segment", str(tmp_path / "dark.png"), "--out", str(out), "--weights", str(w), "--backend", "torch"]) == 2
    vw = cv2.VideoWriter(str(tmp_path / "dim.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (big.shape[1], big.shape[0]))
    for f in (big, dark, big):
        vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    vw.release()
    assert main(["segment", str(tmp_path / "dim.avi"), "--out", str(out), "--weights", str(w), "--backend", "torch"]) == 0
    assert all(json.loads((out / f"dim_f000{k}_centroids.json").read_text())["fan_from"] == "video" for k in range(3))
    assert json.loads((out / "scan_centroids.json").read_text())["fan_from"] == "frame"


def test_shipped_model_is_small_safe_and_onnx_matches_pytorch(world):
    from sipnav.lusnet import default_onnx_path, default_weights_path

    w, o = default_weights_path(), default_onnx_path()
    assert w.stat().st_size < 10 * 2**20 and o.stat().st_size < 10 * 2**20
    model, meta = load_lusnet(w)
    # the README's recipe: 0.25 x the four-stage student of the full model (its last stage seed 3) + 0.75 x its sixth
    # stage (seed 4), exactly what `sipnav interpolate-weights` makes of the two kept files (results job lusnet_wise)
    from sipnav.eval.results import STAGE4, STAGE4_SHA256, STAGE6, STAGE6_SHA256

    import hashlib

    root = Path(__file__).resolve().parents[1]
    stage4, stage6 = (root / p for p in (STAGE4, STAGE6))
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in (stage4, stage6)] == [STAGE4_SHA256, STAGE6_SHA256]
    assert json.loads(load_lusnet(stage4)[1]["train"])["train_config"]["seed"] == 3
    assert json.loads(load_lusnet(stage6)[1]["train"])["train_config"]["seed"] == 4
    assert json.loads(meta["base_train"])["train_config"]["seed"] == 3  # the sources' records travel with it
    assert json.loads(meta["tuned_train"])["train_config"]["seed"] == 4
    info = json.loads(meta["interpolation"])
    assert info["alpha"] == 0.75 and info["base_sha256"] == STAGE4_SHA256 and info["tuned_sha256"] == STAGE6_SHA256
    remade, _ = interpolate_lusnet(stage4, stage6, 0.75)
    shipped_state, remade_state = model.state_dict(), remade.state_dict()
    assert all(torch.equal(shipped_state[k], remade_state[k]) for k in shipped_state)
    assert model.config.features == (4, 8, 16, 24)
    full, _ = load_lusnet(root / "data" / "weights" / "lusnet_full.safetensors")
    assert full.config.features == (8, 16, 32, 48)
    frame = world.render(world.sip_pose())
    a = Segmenter(backend="torch").predict(frame.image, crop_fan=False)
    b = Segmenter(backend="onnx").predict(frame.image, crop_fan=False)
    np.testing.assert_allclose(a.prob, b.prob, atol=1e-4)
    assert (a.pl != b.pl).mean() < 1e-3 and (a.rs != b.rs).mean() < 1e-3
    # and it finds the anatomy of an unseen subject at the SIP
    d = dice(np.stack([b.pl, b.rs])[None], np.stack([frame.pl_mask, frame.rs_mask])[None])[0]
    assert d[0] > 0.7 and d[1] > 0.8, d


def test_evaluate_command_prints_and_writes_the_dice(tiny_dataset, tmp_path, capsys):
    from sipnav.cli import main
    from sipnav.lusnet.train import evaluate
    from sipnav.lusnet.weights import load_lusnet as load

    from pathlib import Path

    weights = Path(__file__).resolve().parents[1] / "src" / "sipnav" / "data" / "lusnet.safetensors"
    out = tmp_path / "sub" / "eval.json"
    assert main(["evaluate", "--weights", str(weights), "--data", str(tiny_dataset), "--subjects", "train3",
                 "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    written = json.loads(out.read_text())
    assert written == {"weights": str(weights), **printed} and printed["images"] == 4
    assert printed == evaluate(load(weights)[0], tiny_dataset, ["train3"])


def test_the_accurate_network_is_packaged_and_finds_the_simulated_anatomy(world):
    """The network a GPU runs and `sipnav adapt` starts from: the paper's widths, finite weights, its recipe
    recorded, and it segments an unseen subject's SIP frame."""
    from sipnav.lusnet.infer import accurate_weights_path

    path = accurate_weights_path()
    assert path.is_file() and path.stat().st_size < 20 * 2**20
    model, meta = load_lusnet(path)
    assert model.config.features == (16, 32, 64, 128, 256)
    assert all(torch.isfinite(p).all() for p in model.state_dict().values())
    assert json.loads(meta["train"])["train_config"]["epochs"] >= 1
    # its training record (job lusnet_accurate): the final test people are in none of its real frames
    from sipnav.eval.results import FINAL_PEOPLE

    history = json.loads((Path(__file__).resolve().parents[1] / "docs/results/lusnet_accurate_history.json").read_text())
    assert history["mix"]["subjects"] and not set(FINAL_PEOPLE.split(",")) & set(history["mix"]["subjects"])
    frame = world.render(world.sip_pose())
    seg = Segmenter(path, backend="torch", threads=2).predict(frame.image, crop_fan=False)
    d = dice(np.stack([seg.pl, seg.rs])[None], np.stack([frame.pl_mask, frame.rs_mask])[None])[0]
    assert d[0] > 0.6 and d[1] > 0.7, d
