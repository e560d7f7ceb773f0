"""Realism you can measure: statistics of simulated vs real frames, and a classifier that tries to tell them apart.

Every frame is compared on the network's grid (the simulator probe's fan, 256 x 256, mm per
pixel known): real frames are resampled there through their clip's fan
(:func:`sipnav.lusnet.labels.clip_fan`), as LUS-Net sees them. Statistics:

* grey levels inside the fan (mean, spread, percentiles);
* speckle grain: half-width at half maximum of the autocorrelation across and along the beam [mm],
  in a patch below the chest wall;
* with labels (simulated masks; the annotated real set): pleural-line thickness [mm] (FWHM of the
  brightness peak across the labelled line) and contrast (line / the 3-8 mm of wall above it), and
  shadow-edge width [mm] (10-90 % rise of brightness across a rib shadow's edge).

The classifier is a small CNN trained on real clips of some people and simulated frames of some
subjects, tested on held-out clips and subjects: 50 % held-out accuracy means indistinguishable. It sees
a window inside every fan (:data:`CONTENT`), so the fan's outline does not give the source away.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from ..lusnet.data import load_sample, network_grid, read_manifest
from ..lusnet.labels import clip_fan, real_grid_frames, subject_of_clip
from ..perception.fan import resample_to_grid
from ..sim.probe import ConvexProbe

__all__ = ["GRID", "real_frames", "frame_statistics", "labelled_statistics", "train_classifier", "summarise"]

GRID = network_grid()
#: The window (rows, columns as fractions of the grid) the classifier sees: inside the fans of the real clips
#: and of the simulator, below the near field, so that the fan's outline and a crop's edge say nothing.
CONTENT = (0.12, 0.75, 0.36, 0.64)


def real_frames(clips_dir: str | Path, every: int = 10, progress: bool = True) -> list[tuple[str, np.ndarray]]:
    """``(clip name, frame on the grid)``: :func:`sipnav.lusnet.labels.real_grid_frames` on the network's grid."""
    return real_grid_frames(clips_dir, GRID, every, progress=progress)


def _fan_mask() -> np.ndarray:
    from ..sim.probe import ScanConverter

    return ScanConverter(ConvexProbe(), GRID).fan_mask


def _hwhm_mm(patch: np.ndarray, axis: int, step_mm: float) -> float:
    """Half-width at half maximum [mm] of the normalised autocorrelation of a patch along an axis."""
    x = patch.astype(np.float64) - patch.mean()
    f = np.fft.rfft(x, n=2 * x.shape[axis], axis=axis)
    ac = np.fft.irfft(f * np.conj(f), axis=axis).mean(axis=1 - axis)
    ac = ac[: x.shape[axis]] / max(ac[0], 1e-12)
    below = np.nonzero(ac < 0.5)[0]
    if not below.size or below[0] == 0:  # no fall to half, or a flat patch (no speckle at all)
        return float("nan")
    k = below[0]
    frac = (ac[k - 1] - 0.5) / (ac[k - 1] - ac[k])  # linear between the samples around the half maximum
    return float((k - 1 + frac) * step_mm)


def frame_statistics(image: np.ndarray, fan: np.ndarray | None = None) -> dict[str, float]:
    """Grey levels inside the fan and speckle grain across / along the beam [mm] of one grid frame."""
    fan = _fan_mask() if fan is None else fan
    inside = fan & (image > 0)
    vals = image[inside].astype(np.float64)
    if vals.size < 100:
        return {}
    h, w = image.shape
    patch = image[int(0.45 * h):int(0.7 * h), int(0.4 * w):int(0.6 * w)]
    return {
        "mean": float(vals.mean()), "std": float(vals.std()),
        "p10": float(np.percentile(vals, 10)), "p50": float(np.percentile(vals, 50)), "p90": float(np.percentile(vals, 90)),
        "grain_lateral_mm": _hwhm_mm(patch, 1, GRID.dx_mm), "grain_axial_mm": _hwhm_mm(patch, 0, GRID.dz_mm),
    }


def labelled_statistics(image: np.ndarray, pl: np.ndarray, rs: np.ndarray) -> dict[str, float]:
    """PL thickness [mm] and contrast, and shadow-edge width [mm], measured in the image where labels say."""
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 0.7)
    out = {}
    cols = np.nonzero(pl.any(axis=0))[0]
    thick, contrast = [], []
    half = int(round(4.0 / GRID.dz_mm))
    above = int(round(3.0 / GRID.dz_mm)), int(round(8.0 / GRID.dz_mm))
    for c in cols[:: max(1, len(cols) // 40)]:
        rows = np.nonzero(pl[:, c])[0]
        r0 = int(np.median(rows))
        lo, hi = max(r0 - half, 0), min(r0 + half + 1, img.shape[0])
        prof = img[lo:hi, c]
        if prof.size < 5:
            continue
        base = float(np.percentile(prof, 10))
        peak_i = int(np.argmax(prof))
        peak = prof[peak_i] - base
        if peak <= 1:
            continue
        above_prof = prof - base >= 0.5 * peak
        # the run of samples at or above half maximum around the peak
        a = peak_i
        while a > 0 and above_prof[a - 1]:
            a -= 1
        b = peak_i
        while b < len(prof) - 1 and above_prof[b + 1]:
            b += 1
        thick.append((b - a + 1) * GRID.dz_mm)
        wall = img[max(r0 - above[1], 0):max(r0 - above[0], 1), c]
        if wall.size:
            contrast.append(float(prof[peak_i] / max(float(wall.mean()), 1.0)))
    if thick:
        out["pl_thickness_mm"] = float(np.median(thick))
        out["pl_contrast"] = float(np.median(contrast)) if contrast else float("nan")
    widths = []
    n_lab, lab = cv2.connectedComponents(rs.astype(np.uint8))
    span = int(round(8.0 / GRID.dx_mm))
    for k in range(1, n_lab):
        m = lab == k
        rows = np.nonzero(m.any(axis=1))[0]
        if rows.size < 10:
            continue
        for r in rows[len(rows) // 3: 2 * len(rows) // 3: max(1, len(rows) // 9)]:
            xs = np.nonzero(m[r])[0]
            for edge, sign in ((xs[0], -1), (xs[-1], 1)):  # outside the shadow is at edge + sign * span
                a, b = sorted((edge - sign * span, edge + sign * span))
                if a < 0 or b >= img.shape[1]:
                    continue
                prof = img[r, a:b + 1] if sign > 0 else img[r, a:b + 1][::-1]  # from inside to outside
                lo_v, hi_v = np.percentile(prof, 5), np.percentile(prof, 95)
                if hi_v - lo_v < 8:
                    continue
                t10 = np.argmax(prof >= lo_v + 0.1 * (hi_v - lo_v))
                t90 = np.argmax(prof >= lo_v + 0.9 * (hi_v - lo_v))
                if t90 > t10:
                    widths.append((t90 - t10) * GRID.dx_mm)
    if widths:
        out["shadow_edge_mm"] = float(np.median(widths))
    return out


def summarise(rows: list[dict]) -> dict[str, tuple[float, float]]:
    """``{statistic: (median, interquartile range)}`` over frames."""
    keys = sorted({k for r in rows for k in r})
    out = {}
    for k in keys:
        v = np.array([r[k] for r in rows if k in r and math.isfinite(r[k])])
        if v.size:
            out[k] = (float(np.median(v)), float(np.percentile(v, 75) - np.percentile(v, 25)))
    return out


def dataset_frames(root: str | Path, limit: int | None = None,
                   clips_dir: str | Path = "../shared/data/lus-real-cc-by/clips") -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(subject, image, masks)`` of a data set on the grid (a simulated set, or a labelled real set
    resampled through each frame's clip fan)."""
    out = []
    samples = read_manifest(root)
    for s in samples[:limit]:
        img, masks = load_sample(s)
        if img.shape != (GRID.height, GRID.width):
            clip = s.meta.get("clip")
            if not clip:
                raise ValueError(f"{s.id}: image {img.shape} is not on the grid and names no clip to find its fan")
            fan = clip_fan(Path(clips_dir) / clip)
            img = resample_to_grid(img, fan, GRID)[0]
            masks = np.stack([resample_to_grid(m * 255, fan, GRID)[0] > 127 for m in masks])
        out.append((s.subject, img, masks.astype(bool)))
    return out


def train_classifier(real: list[tuple[str, np.ndarray]], sim: list[tuple[str, np.ndarray]], held_real: set[str],
                     held_sim: set[str], epochs: int = 6, seed: int = 0, size: int = 128, min_steps: int = 300) -> dict:
    """A small CNN that tells simulated (1) from real (0) frames; trained on the rest, tested on the held-out
    groups (``held_real``: clip names' people, via :func:`subject_of_clip`; ``held_sim``: subjects). Classes
    are balanced by weighting. Returns held-out accuracy, per-class accuracy and counts."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def prep(img):
        # the content only: a window inside every fan (the fan's outline would give the source away)
        h, w = img.shape
        win = img[int(CONTENT[0] * h):int(CONTENT[1] * h), int(CONTENT[2] * w):int(CONTENT[3] * w)]
        return cv2.resize(win, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0

    xs, ys, test = [], [], []
    for name, img in real:
        xs.append(prep(img)), ys.append(0), test.append(subject_of_clip(name) in held_real)
    for subj, img in sim:
        xs.append(prep(img)), ys.append(1), test.append(subj in held_sim)
    x = torch.from_numpy(np.stack(xs)[:, None])
    y = torch.tensor(ys, dtype=torch.float32)
    test = np.array(test)
    tr, te = np.nonzero(~test)[0], np.nonzero(test)[0]
    if not len(tr) or not len(te) or len(set(y[tr].tolist())) < 2 or len(set(y[te].tolist())) < 2:
        raise ValueError("train_classifier: need real and simulated frames in both the training and held-out groups")
    net = nn.Sequential(
        nn.Conv2d(1, 16, 5, stride=2, padding=2), nn.ReLU(), nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(), nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    pos = float(y[tr].mean())
    w = torch.where(y > 0.5, torch.tensor(0.5 / pos), torch.tensor(0.5 / (1 - pos)))
    n_batches = max(1, len(tr) // 16)
    for _ in range(max(epochs, int(math.ceil(min_steps / n_batches)))):  # small sets: enough steps to learn
        net.train()
        for b in np.array_split(rng.permutation(tr), n_batches):
            xb = x[b]
            if rng.uniform() < 0.5:
                xb = torch.flip(xb, dims=[3])
            loss = nn.functional.binary_cross_entropy_with_logits(net(xb).squeeze(1), y[b], weight=w[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    with torch.inference_mode():
        pred = (net(x[te]).squeeze(1) > 0).float().numpy()
    truth = y[te].numpy()
    acc_real = float((pred[truth == 0] == 0).mean())
    acc_sim = float((pred[truth == 1] == 1).mean())
    return {"accuracy": 0.5 * (acc_real + acc_sim), "accuracy_real": acc_real, "accuracy_sim": acc_sim,
            "train_frames": int(len(tr)), "test_frames": int(len(te)),
            "test_real": int((truth == 0).sum()), "test_sim": int((truth == 1).sum())}


def run_realism(sim_sets: dict[str, str | Path], clips_dir: str | Path, out: str | Path,
                real_labels: str | Path | None = None, every: int = 10, held_real: tuple[str, ...] = (
                    "neuruppin_pat3", "neuruppin_pat4", "volpicelli_v5", "Cov_recommendations_lightbeam_mov6"),
                seed: int = 0, progress: bool = True) -> dict:
    """Statistics of each simulated set and of the real clips, and the sim-vs-real classifier per set.

    Writes ``out/realism.json``, ``out/realism.md`` (the table) and ``out/realism.png``; returns the result.
    ``held_real``: the people whose clips the classifier is tested on (the rest train it); a simulated
    set's last 40 % of subjects (sorted) are its held-out subjects."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    real = real_frames(clips_dir, every, progress)
    fan = _fan_mask()
    result = {"real": {"frames": len(real), "clips": len({c for c, _ in real}),
                       "stats": summarise([frame_statistics(img, fan) for _, img in real])}, "sim": {}}
    if real_labels is not None:
        lab = dataset_frames(real_labels, clips_dir=Path(clips_dir))
        result["real"]["labelled"] = summarise([labelled_statistics(img, m[0], m[1]) for _, img, m in lab])
    hist = {"real": np.mean([np.bincount(img[fan & (img > 0)], minlength=256) / max((fan & (img > 0)).sum(), 1)
                             for _, img in real], axis=0)}
    for name, root in sim_sets.items():
        frames = dataset_frames(root)
        subjects = sorted({s for s, _, _ in frames})
        held_sim = set(subjects[len(subjects) - max(1, int(round(0.4 * len(subjects)))):])
        clf = train_classifier(real, [(s, img) for s, img, _ in frames], set(held_real), held_sim, seed=seed)
        result["sim"][name] = {
            "frames": len(frames), "subjects": subjects, "held_out_subjects": sorted(held_sim),
            "stats": summarise([frame_statistics(img, fan) for _, img, _ in frames]),
            "labelled": summarise([labelled_statistics(img, m[0], m[1]) for _, img, m in frames]),
            "classifier": clf,
        }
        hist[name] = np.mean([np.bincount(img[fan & (img > 0)], minlength=256) / max((fan & (img > 0)).sum(), 1)
                              for _, img, _ in frames], axis=0)
    import json

    (out / "realism.json").write_text(json.dumps(result, indent=1))
    (out / "realism.md").write_text(realism_table(result))
    _figure(result, hist, out / "realism.png")
    return result


def realism_table(result: dict) -> str:
    """Markdown: each statistic (median, IQR) for the real clips and each simulated set, and the classifier."""
    sets = [("real", result["real"])] + list(result["sim"].items())
    keys = ["mean", "std", "p10", "p50", "p90", "grain_lateral_mm", "grain_axial_mm"]
    lkeys = ["pl_thickness_mm", "pl_contrast", "shadow_edge_mm"]
    head = "| statistic | " + " | ".join(n for n, _ in sets) + " |\n|---|" + "---|" * len(sets) + "\n"
    rows = []
    for k in keys:
        rows.append(f"| {k} | " + " | ".join(_cell(s.get("stats", {}), k) for _, s in sets) + " |")
    for k in lkeys:
        rows.append(f"| {k} | " + " | ".join(_cell(s.get("labelled", {}), k) for _, s in sets) + " |")
    rows.append("| sim-vs-real classifier, held-out accuracy | - | " + " | ".join(
        f"{s['classifier']['accuracy']:.2f}" for _, s in list(result["sim"].items())) + " |")
    return head + "\n".join(rows) + "\n"


def _cell(stats: dict, k: str) -> str:
    if k not in stats:
        return "-"
    med, iqr = stats[k]
    return f"{med:.2f} ({iqr:.2f})"


def _figure(result: dict, hist: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, h in hist.items():
        axes[0].plot(np.arange(256), h, label=name, lw=2 if name == "real" else 1.2)
    axes[0].set(xlabel="grey level inside the fan", ylabel="fraction of pixels", title="grey levels")
    axes[0].legend(fontsize=8)
    sets = [("real", result["real"])] + list(result["sim"].items())
    for ax, keys, title in ((axes[1], ["grain_lateral_mm", "grain_axial_mm"], "speckle grain (HWHM) [mm]"),
                            (axes[2], ["pl_thickness_mm", "shadow_edge_mm"], "labelled structures [mm]")):
        width = 0.8 / len(sets)
        for i, (name, s) in enumerate(sets):
            vals = [(s.get("stats", {}) | s.get("labelled", {})).get(k, (np.nan, 0))[0] for k in keys]
            ax.bar(np.arange(len(keys)) + i * width, vals, width, label=name)
        ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, keys, fontsize=8)
        ax.set_title(title)
    axes[1].legend(fontsize=8)
    clf = ", ".join(f"{n}: {s['classifier']['accuracy']:.2f}" for n, s in result["sim"].items())
    fig.suptitle(f"simulated vs real frames on the network's grid; sim-vs-real classifier held-out accuracy {clf} "
                 "(0.5 = indistinguishable)", fontsize=9)
    fig.text(0.01, 0.01, "Real frames: POCUS dataset (Born et al.), CC BY 4.0; resampled to the network's grid.",
             fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
