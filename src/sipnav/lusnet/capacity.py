"""How much network real frames need: width, depth and internal resolution against Dice on real frames.

Each architecture (a named :class:`~sipnav.lusnet.model.LUSNetConfig`) is trained the shipped way, from
scratch, on a simulated set with labelled real frames mixed in (``--mix``), once per fold of a
leave-one-group-out split of the labelled real people: the held-out group's frames are never trained on
and are then segmented at their physical scale (the whole fan). Beside Dice and the PL line distance each
architecture's size and its milliseconds per 256 x 256 frame on one ONNX Runtime thread are measured, so
the table reads as accuracy against cost. Training runs are resumable (``out/<variant>/fold<k>``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .model import LUSNet, LUSNetConfig

__all__ = ["VARIANTS", "capacity_study", "onnx_ms_per_frame"]

#: The architectures compared, by name: the shipped one, half and twice as wide, one level deeper, and the
#: shipped one with its U-Nets at the full input resolution (stem stride 1).
VARIANTS: dict[str, LUSNetConfig] = {
    "shipped": LUSNetConfig(),
    "narrow": LUSNetConfig(features=(4, 8, 16, 24)),
    "wide": LUSNetConfig(features=(16, 32, 64, 96)),
    "deep": LUSNetConfig(features=(8, 16, 32, 48, 64), dilations=(1, 2, 2, 4, 4)),
    "full-res": LUSNetConfig(stem_stride=1),
}


def onnx_ms_per_frame(model: LUSNet, n: int = 30, threads: int = 1) -> float:
    """Median ms of one ``input_size`` frame through the model exported to ONNX, on ``threads`` threads (the
    navigator's :class:`~sipnav.lusnet.infer.Segmenter` session)."""
    import tempfile

    from .infer import Segmenter, export_onnx
    from .weights import save_lusnet

    with tempfile.TemporaryDirectory() as tmp:
        weights = save_lusnet(model.eval(), Path(tmp) / "m.safetensors")
        export_onnx(model, weights.with_suffix(".onnx"), tuple(model.config.input_size))
        seg = Segmenter(weights, backend="onnx", threads=threads)
    x = np.random.default_rng(0).random((1, 1, *model.config.input_size), dtype=np.float32)
    return seg.median_ms(x, n, warmup=3)


def capacity_study(sim_dir: str | Path, real_dir: str | Path, folds: list[list[str]], out: str | Path,
                   variants: list[str] | None = None, config=None, mix_repeat: int = 8, progress: bool = True) -> dict:
    """Train every variant once per fold (the fold's people held out of the mixed real frames), score it on
    the fold's frames; returns and writes ``out/capacity.json`` and ``out/capacity.md``.

    ``folds``: groups of people of ``real_dir``; every fold trains on the real frames of the other folds."""
    from .evaluate_real import evaluate_real
    from .infer import Segmenter
    from .train import TrainConfig, train

    names = list(variants or VARIANTS)
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise ValueError(f"variants={unknown}: unknown; expected some of {list(VARIANTS)}")
    if len(folds) < 2 or any(not f for f in folds):
        raise ValueError(f"folds={folds!r}: expected at least two non-empty groups of people")
    people = [p for f in folds for p in f]
    if len(set(people)) != len(people):
        raise ValueError(f"folds={folds!r}: a person is in two folds")
    cfg = config or TrainConfig(epochs=8, threads=1)
    out = Path(out)
    rows = []
    for name in names:
        arch = VARIANTS[name]
        per_fold = []
        for k, held in enumerate(folds, start=1):
            rest = [p for p in people if p not in held]
            run = out / name / f"fold{k}"
            if not (run / "model.safetensors").is_file():
                train(Path(sim_dir), run, config=cfg, model_config=arch, resume=True, progress=progress,
                      mix_dir=Path(real_dir), mix_subjects=rest, mix_repeat=mix_repeat)
            seg = Segmenter(run / "model.safetensors", backend="torch", threads=cfg.threads)
            r = evaluate_real(seg, real_dir, split=None, prior_split=None, subjects=held)
            per_fold.append({"held_out": held, "frames": r["frames"]} | r["net"])
        model = LUSNet(arch)
        row = {"variant": name, "features": list(arch.features), "stem_stride": arch.stem_stride,
               "params": int(sum(p.numel() for p in model.parameters())),
               "onnx_ms_1_thread": round(onnx_ms_per_frame(model), 2), "folds": per_fold}
        n = sum(f["frames"] for f in per_fold)
        for key in ("dice_pl", "dice_rs"):
            row[key] = sum(f[key] * f["frames"] for f in per_fold) / n  # over all held-out frames
        lines = [f["pl_line_mm"] for f in per_fold if math.isfinite(f["pl_line_mm"])]
        row["pl_line_mm"] = float(np.mean(lines)) if lines else float("nan")
        rows.append(row)
    result = {"folds": folds, "train_config": {"epochs": cfg.epochs, "lr": cfg.lr, "seed": cfg.seed},
              "mix_repeat": mix_repeat, "sim_data": str(sim_dir), "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "capacity.json").write_text(json.dumps(result, indent=2))
    lines = ["| variant | features | stem stride | parameters | ms/frame (1 thread) | Dice PL | Dice RS | PL line [mm] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {tuple(r['features'])} | {r['stem_stride']} | {r['params'] / 1e6:.2f} M | "
                     f"{r['onnx_ms_1_thread']:.1f} | {r['dice_pl']:.3f} | {r['dice_rs']:.3f} | {r['pl_line_mm']:.2f} |")
    held = "; ".join(",".join(f) for f in folds)
    lines.append(f"\nLeave-one-group-out over the labelled real people ({held}): each fold trained from scratch "
                 f"for {cfg.epochs} epochs on the simulated set with the other folds' real frames mixed in x{mix_repeat}, "
                 f"scored on the held-out fold's frames at their physical scale; Dice over all held-out frames.")
    (out / "capacity.md").write_text("\n".join(lines) + "\n")
    return result
