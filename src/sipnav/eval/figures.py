"""Figures of the simulator and of LUS-Net on real frames (matplotlib / OpenCV), and a rendered sweep.

Real frames come from the CC BY 4.0 clips in ``shared/data/lus-real-cc-by`` and
carry :data:`REAL_CREDIT` wherever they are shown.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..defaults import DESIRED_FORCE_N
from ..viz import overlay_masks

__all__ = ["REAL_CREDIT", "clip_path", "image_statistics", "interpolation_figure", "read_clip_frame",
           "real_segmentation_figure", "render_sweep", "sim_vs_real_figure"]

#: Credit line for frames of the real CC BY 4.0 clips (see shared/data/lus-real-cc-by/README.md).
REAL_CREDIT = (
    "Real frames: healthy volunteers recorded by Charlotte Buhre (Neuruppin), via Born et al., "
    "POCUS dataset, CC BY 4.0; middle frame of each clip, resized to 256x256, no other change."
)

#: The four real SIP clips shown beside simulated frames (stems from :data:`REAL_SIP_STEMS`).
REAL_SIP_FIGURE_STEMS = ("Reg_Image_182106_crop", "Reg_pat1Image_133043", "Reg_pat3Image_134711", "Reg_pat4Image_140238")


def clip_path(clips: Path, stem: str) -> Path:
    """The clip file with this stem in ``clips`` (any video suffix)."""
    found = sorted(p for p in Path(clips).glob(f"{stem}.*") if p.is_file())
    if not found:
        raise FileNotFoundError(f"clip {stem!r} is missing from {str(clips)!r}")
    return found[0]


def read_clip_frame(path: Path, fraction: float = 0.5) -> np.ndarray:
    """Grey frame ``(H, W)`` uint8 at ``fraction`` of a video clip."""
    import cv2

    if not Path(path).is_file():
        raise FileNotFoundError(f"clip {str(path)!r} does not exist")
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.set(cv2.CAP_PROP_POS_FRAMES, max(int(n * fraction), 0))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise ValueError(f"clip {str(path)!r}: could not decode a frame at {fraction:.0%}")
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def image_statistics(image: np.ndarray) -> dict[str, float]:
    """Brightness, contrast and speckle size of the non-black (fan) part of an image.

    Speckle size is the half-width at half maximum of the normalised
    autocorrelation along rows (lateral) and columns (axial), in pixels of a
    256-pixel-wide image.
    """
    img = image.astype(np.float64)
    fan = img > 8
    vals = img[fan]
    h, w = img.shape
    cy, cx = h // 2, w // 2
    patch = img[cy - h // 6 : cy + h // 6, cx - w // 6 : cx + w // 6]
    patch = patch - patch.mean()
    spec = np.abs(np.fft.fft2(patch)) ** 2
    ac = np.real(np.fft.ifft2(spec))
    ac /= ac[0, 0]

    def hwhm(line: np.ndarray) -> float:
        below = np.nonzero(line < 0.5)[0]
        return float(below[0]) if below.size else float(len(line))

    scale = 256.0 / w
    return {
        "mean": float(vals.mean()),
        "std": float(vals.std()),
        "speckle_lateral_px": hwhm(ac[0, : patch.shape[1] // 2]) * scale,
        "speckle_axial_px": hwhm(ac[: patch.shape[0] // 2, 0]) * scale,
    }


def sim_vs_real_figure(data_dir: Path, out: Path, seed: int = 0, subjects: tuple[str, ...] = ("human1", "human2", "human3", "human5")) -> Path:
    """Side-by-side figure of simulated SIP frames and real SIP frames, with statistics."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..sim import UltrasoundWorld, get_subject

    clips = data_dir / "clips"
    if not clips.is_dir():
        raise FileNotFoundError(f"--data={str(data_dir)!r} has no clips/ folder (expected the lus-real-cc-by data set)")
    sims, reals = [], []
    for name in subjects:
        world = UltrasoundWorld(get_subject(name), seed=seed)
        sims.append((name, world.render(world.sip_pose(), 0.0).image))
    for stem in REAL_SIP_FIGURE_STEMS:
        frame = read_clip_frame(clip_path(clips, stem))
        reals.append((stem.replace("_crop", ""), cv2.resize(frame, (256, 256), interpolation=cv2.INTER_AREA)))
    n = max(len(sims), len(reals))
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 7.6))
    for row, items, label in ((0, sims, "simulated"), (1, reals, "real")):
        for col in range(n):
            ax = axes[row, col]
            ax.axis("off")
            if col < len(items):
                title, img = items[col]
                st = image_statistics(img)
                ax.imshow(img, cmap="gray", vmin=0, vmax=255)
                ax.set_title(
                    f"{label}: {title}\nmean {st['mean']:.0f}  std {st['std']:.0f}  "
                    f"speckle {st['speckle_lateral_px']:.1f}x{st['speckle_axial_px']:.1f} px",
                    fontsize=8,
                )
    fig.text(0.5, 0.01, REAL_CREDIT, ha="center", fontsize=7, wrap=True)
    fig.suptitle("sipnav simulator at the SIP (top) beside real longitudinal intercostal views (bottom)")
    fig.tight_layout(rect=(0, 0.03, 1, 0.96))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


#: The 20 clips whose frames show the SIP (bat sign), per the data set's README.
REAL_SIP_STEMS = (
    "Reg_Image_182106_crop", "Reg_Image_182340_crop",
    "Reg_pat1Image_132943", "Reg_pat1Image_133043", "Reg_pat1Image_133138", "Reg_pat1Image_133232",
    "Reg_pat1Image_133327", "Reg_pat1Image_133410", "Reg_pat2Image_134138", "Reg_pat2Image_134348",
    "Reg_pat3Image_134711", "Reg_pat3Image_134811", "Reg_pat3Image_134904", "Reg_pat3Image_135026",
    "Reg_pat3Image_135128", "Reg_pat3Image_135215", "Reg_pat4Image_135904", "Reg_pat4Image_140238",
    "Reg_pat4Image_140606", "Reg_pat4Image_140705",
)


def _read_json_object(path: Path, what: str) -> dict:
    """The JSON object in ``path``; a ValueError naming ``what`` (the option it came from) and the file otherwise."""
    import json

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{what} {str(path)!r} is not a readable JSON file: {exc}") from exc
    if not isinstance(d, dict):
        raise ValueError(f"{what} {str(path)!r}: expected a JSON object, got {type(d).__name__}")
    return d


def interpolation_figure(points: list[tuple[str, Path]], scores: list[tuple[str, Path]], out: Path,
                         full: Path | None = None, margin: float = 0.01,
                         tags: list[str] | None = None) -> tuple[Path, dict]:
    """The trade-off of networks on one path (e.g. ``sipnav interpolate-weights`` at several alphas): each one's
    Dice on the simulated humans (x) against its real-frame PL Dice, RS Dice and PL line (three panels).

    ``points`` (``--point``): ``(label, simulated score JSON of sipnav evaluate)`` in the path's order; ``label``
    names the model in every ``scores`` file (``--scores``: ``(set name, *_scores.json of sipnav evaluate-real
    --compare)``). ``full`` (``--full``): the full model's simulated score, drawn with the line ``margin`` below it
    that the speed issue allows. ``tags`` (``--tags``): a short name per point written beside it (default: the
    labels). Returns ``(out, the plotted data)``.
    """
    def sim_pl(path: Path, what: str) -> float:
        d = _read_json_object(path, what)
        if not {"dice_pl", "dice_rs"} <= d.keys():
            raise ValueError(f"{what} {str(path)!r}: expected 'dice_pl' and 'dice_rs' (sipnav evaluate --out), "
                             f"got keys {sorted(d)}")
        return float(d["dice_pl"])

    if len(points) < 2:
        raise ValueError(f"--point: expected at least two networks on the path, got {len(points)}")
    if not scores:
        raise ValueError("--scores: expected at least one real set's scores, got none")
    tags = [label for label, _ in points] if tags is None else list(tags)
    if len(tags) != len(points):
        raise ValueError(f"--tags {tags}: expected one per --point ({len(points)}), got {len(tags)}")
    sim = [sim_pl(path, f"--point {label!r}") for label, path in points]
    limit = None if full is None else sim_pl(full, "--full") - margin
    real = {}
    for name, path in scores:
        models = _read_json_object(path, f"--scores {name!r}").get("models")
        if not isinstance(models, list):
            raise ValueError(f"--scores {name!r} {str(path)!r}: expected a 'models' list (sipnav evaluate-real "
                             f"--compare --out), got {type(models).__name__}")
        models = {m["model"]: m["net"] for m in models}
        missing = [label for label, _ in points if label not in models]
        if missing:
            raise ValueError(f"--scores {name!r} {str(path)!r} has no model {missing[0]!r}; it has {sorted(models)}")
        real[name] = {key: [models[label][key] for label, _ in points] for key in ("dice_pl", "dice_rs", "pl_line_mm")}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.2))
    for ax, key, title in zip(axes, ("dice_pl", "dice_rs", "pl_line_mm"),
                              ("real PL Dice", "real RS Dice", "real PL line [mm] (lower is better)")):
        for name, series in real.items():
            ax.plot(sim, series[key], "o-", label=name)
        first = next(iter(real.values()))[key]
        for i, tag in enumerate(tags):
            ax.annotate(tag, (sim[i], first[i]), fontsize=8, xytext=(0, 6), textcoords="offset points", ha="center")
        if limit is not None:
            ax.axvline(limit, color="grey", ls="--", lw=1)
            ax.text(limit, ax.get_ylim()[0], f" full model - {margin:g} ", color="grey", fontsize=7, va="bottom",
                    ha="right", rotation=90)
        ax.set_xlabel("simulated humans, PL Dice")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Networks along one path in weight space: simulated against real-frame scores")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out, {"sim_pl": sim, "limit": limit, "tags": tags, "real": real}


def scale_figure(scores: list[tuple[str, Path]], out: Path, default_mm: float = 50.0,
                 table: Path | None = None) -> tuple[Path, dict]:
    """How the networks' real-frame Dice depends on the face radius the frames' scale is taken from (a scanner
    whose radius is not known): PL and RS Dice (two panels) against the assumed radius, a line per model and real
    set; and ``table`` (default: ``out`` with ``.md``): per model the frame-weighted mean of (PL + RS) / 2 over every
    radius but ``default_mm`` (the scale tolerance) and at ``default_mm``.

    ``scores`` (``--scores SET=FILE``): ``(set name, *_scores.json of sipnav evaluate-real --compare [--radius-mm
    R] --out)``, a set once per radius, its frames the same in each; the radius is the file's ``radius_mm``
    (:data:`~sipnav.perception.fan.DEFAULT_FACE_RADIUS_MM` where it is None, as evaluate-real read them; a file
    scaled from ``depth_mm`` is refused). Every file must hold the same models, each once. ``default_mm``: the
    reference radius, left out of the tolerance. Returns ``(out, the data)``.
    """
    from ..perception.fan import DEFAULT_FACE_RADIUS_MM

    if not scores:
        raise ValueError("--scores: expected SET=SCORES_JSON files, got none")
    scores_by_set: dict[str, dict[float, dict]] = {}
    names = None
    for name, path in scores:
        d = _read_json_object(path, f"--scores {name}")
        models = d.get("models")
        if not isinstance(models, list) or not isinstance(d.get("frames"), int) or not {"depth_mm", "radius_mm"} <= d.keys():
            raise ValueError(f"--scores {name} {str(path)!r}: expected 'models', 'frames', 'depth_mm' and 'radius_mm' "
                             f"(sipnav evaluate-real --compare --out; files written before they named their scale: "
                             f"score again)")
        if d["depth_mm"] is not None:
            raise ValueError(f"--scores {name} {str(path)!r} was scaled from a depth ({d['depth_mm']} mm), not a radius")
        radius = float(DEFAULT_FACE_RADIUS_MM if d["radius_mm"] is None else d["radius_mm"])
        here = [m["model"] for m in models]
        if len(set(here)) != len(here):
            raise ValueError(f"--scores {name} {str(path)!r} names a model twice: {here}")
        if names is None:
            names = here
        elif here != names:
            raise ValueError(f"--scores {name} {str(path)!r} holds models {here}, the first file {names}")
        per = scores_by_set.setdefault(name, {})
        if radius in per:
            raise ValueError(f"--scores: set {name!r} at {radius:g} mm given twice")
        if per and next(iter(per.values()))["frames"] != d["frames"]:
            raise ValueError(f"--scores {name} {str(path)!r}: {d['frames']} frames, the set's other files "
                             f"{next(iter(per.values()))['frames']}")
        per[radius] = {"frames": d["frames"], "models": {m["model"]: m["net"] for m in models}}
    radii = sorted({r for per in scores_by_set.values() for r in per})
    if any(sorted(per) != radii for per in scores_by_set.values()):
        raise ValueError(f"--scores: every set needs the same radii {radii}, got "
                         f"{ {n: sorted(per) for n, per in scores_by_set.items()} }")

    def mean(model: str, which: list[float]) -> float:
        num = den = 0.0
        for per in scores_by_set.values():
            for r in which:
                net, n = per[r]["models"][model], per[r]["frames"]
                num += n * 0.5 * (net["dice_pl"] + net["dice_rs"])
                den += n
        return num / den

    off = [r for r in radii if r != default_mm]
    summary = {m: {"off_default": mean(m, off) if off else None,
                   "default": mean(m, [default_mm]) if default_mm in radii else None} for m in names}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2 + 0.14 * len(names) * len(scores_by_set)))
    styles = ["-", "--", ":", "-."]
    for ax, key, title in zip(axes, ("dice_pl", "dice_rs"), ("real PL Dice", "real RS Dice")):
        for i, model in enumerate(names):
            for j, (name, per) in enumerate(scores_by_set.items()):
                ax.plot(radii, [per[r]["models"][model][key] for r in radii], styles[j % 4], marker="o", ms=3,
                        color=f"C{i}", label=f"{model} ({name})")
        ax.axvline(default_mm, color="grey", lw=1)
        ax.set_xlabel(f"face radius the scale is taken from [mm] (reference: {default_mm:g})")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.suptitle("Real frames read at a scale that is off: Dice against the assumed probe radius")
    fig.tight_layout(rect=(0, 0.02 + 0.026 * ((len(labels) + 1) // 2), 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    sets = ", ".join(f"{n} ({next(iter(per.values()))['frames']} frames)" for n, per in scores_by_set.items())
    lines = [f"| model | mean (PL + RS) / 2 at {', '.join(f'{r:g}' for r in off)} mm | at {default_mm:g} mm |",
             "|---|---|---|"]
    lines += [f"| {m} | " + " | ".join("-" if x is None else f"{x:.5f}" for x in (v["off_default"], v["default"])) + " |"
              for m, v in summary.items()]
    lines += ["", f"frame-weighted over {sets}"]
    table_path = Path(table) if table is not None else out.with_suffix(".md")
    table_path.parent.mkdir(parents=True, exist_ok=True)
    table_path.write_text("\n".join(lines) + "\n")
    return out, {"radii": radii, "summary": summary, "scores": scores_by_set, "table_path": table_path}


def real_segmentation_figure(data_dir: Path, out: Path, weights: str | None = None) -> tuple[Path, dict]:
    """LUS-Net overlays on the middle frame of each real SIP clip (segmented at its physical scale, the whole fan;
    a frame whose fan is not found: its bounding box squashed), with detection counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..lusnet.infer import Segmenter
    from ..perception.fan import FanError
    from ..perception.instances import instances_from_mask

    clips = Path(data_dir) / "clips"
    if not clips.is_dir():
        raise FileNotFoundError(f"--data={str(data_dir)!r} has no clips/ folder (expected the lus-real-cc-by data set)")
    seg = Segmenter(weights, backend="torch")
    results = []
    for stem in REAL_SIP_STEMS:
        frame = read_clip_frame(clip_path(clips, stem))
        try:
            s = seg.predict_physical(frame)
        except FanError:
            s = seg.predict(frame)
        min_area = max(int(frame.size * 30 / 65536), 1)
        n_pl, n_rs = len(instances_from_mask(s.pl, min_area)), len(instances_from_mask(s.rs, min_area))
        results.append((stem, frame, s, n_pl, n_rs))
    cols = 5
    rows = int(np.ceil(len(results) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.2 * rows))
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (stem, frame, s, n_pl, n_rs) in zip(axes.ravel(), results):
        ax.imshow(overlay_masks(frame, s.pl, s.rs)[..., ::-1])
        ax.set_title(f"{stem.replace('Reg_', '').replace('_crop', '')}\nPL {n_pl}  RS {n_rs}", fontsize=8)
    name = "the shipped model" if weights is None else Path(weights).name
    fig.suptitle(f"LUS-Net ({name}) on real SIP frames at their physical scale: PL yellow, RS blue")
    fig.text(0.5, 0.005, REAL_CREDIT.replace("resized to 256x256, no other change", "masks overlaid"), ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.02, 1, 0.97))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    stats = {
        "frames": len(results),
        "with_pl": sum(r[3] > 0 for r in results),
        "with_rs": sum(r[4] > 0 for r in results),
        "with_two_or_more_rs": sum(r[4] >= 2 for r in results),
    }
    return out, stats


def render_sweep(
    world, out: Path, sweep_mm: float = 40.0, frames: int = 30, fps: float = 30.0, force_n: float | None = None,
    progress: bool = True,
) -> dict:
    """Render ``frames`` B-mode frames on a ``sweep_mm`` sweep along the chest, with masks and an overview.

    Writes ``frame_<k>.png``, ``frame_<k>_pl.png``, ``frame_<k>_rs.png``, ``strip.png`` (six frames, raw
    above and with the ground-truth masks below) and ``summary.json`` into ``out``; returns the summary.
    ``world``: a :class:`sipnav.sim.UltrasoundWorld`; ``fps`` sets the breathing phase of each frame.
    """
    import json

    import cv2
    from tqdm import tqdm

    if not isinstance(frames, int) or frames < 1:
        raise ValueError(f"render_sweep: frames={frames!r} must be an integer >= 1")
    if not fps > 0:
        raise ValueError(f"render_sweep: fps={fps!r} must be > 0")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    delta = world.indentation_for_force(DESIRED_FORCE_N if force_n is None else force_n)
    raw, tiles = [], []
    offsets = np.linspace(-sweep_mm / 2, sweep_mm / 2, frames)
    for i, u in enumerate(tqdm(offsets, desc=f"render {world.subject.name}", unit="frame", disable=not progress)):
        t = i / fps
        frame = world.render(world.surface_pose(float(u), 0.0, delta, t), t)
        cv2.imwrite(str(out / f"frame_{i:03d}.png"), frame.image)
        cv2.imwrite(str(out / f"frame_{i:03d}_pl.png"), frame.pl_mask.astype(np.uint8) * 255)
        cv2.imwrite(str(out / f"frame_{i:03d}_rs.png"), frame.rs_mask.astype(np.uint8) * 255)
        raw.append(cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR))
        tiles.append(overlay_masks(frame.image, frame.pl_mask, frame.rs_mask))
    pick = np.linspace(0, len(tiles) - 1, min(6, len(tiles))).astype(int)
    cv2.imwrite(str(out / "strip.png"), np.vstack([np.hstack([raw[i] for i in pick]), np.hstack([tiles[i] for i in pick])]))
    summary = {"subject": world.subject.name, "frames": len(tiles), "sweep_mm": sweep_mm, "out": str(out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
