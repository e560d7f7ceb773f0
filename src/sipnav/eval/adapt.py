"""Adapt LUS-Net to a user's scanner from a few labelled people, and say what it bought.

:func:`adapt` is what ``sipnav adapt`` runs. From a labelled set in sipnav's layout (``sipnav dataset import``
writes one from the usual image / mask folders) it

1. holds out people of the set (at least one; the rest train),
2. fine-tunes the accurate network (:func:`default_init`) on the training people's frames with simulated frames
   mixed in, so that the network keeps the simulated anatomy the loop navigates on
   (:func:`~sipnav.lusnet.sources.adapt_weights`; a simulated set is generated once where none is given),
3. scores the network before and after on the held-out people: Dice PL, Dice RS on frames with ribs, the PL
   line distance, the share of rib-free frames painted with shadow (:mod:`~sipnav.lusnet.sources`) and the
   servo metric (:mod:`~sipnav.eval.servo_metric`); Dice on the simulated humans before and after; and one
   short simulated navigation with the adapted network in the loop,
4. writes ``OUT/model.safetensors`` and its ONNX export ``OUT/model.onnx`` (``--weights`` takes either), and
   ``OUT/report.json`` / ``OUT/report.md``.

The adapted weights are trained on the training people only, so the before/after scores are on people the
adaptation never saw.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

from ..lusnet.data import DatasetError, read_manifest

__all__ = ["AdaptConfig", "adapt", "default_init"]

log = logging.getLogger(__name__)

#: The simulated subjects an adaptation's mixed-in frames come from (the training phantoms, never the humans
#: the loop is scored on).
SIM_SUBJECTS = ("train1", "train2", "train3", "train4", "phantom")
#: The simulated humans Dice is reported on before and after.
SIM_HUMANS = ("human1", "human2", "human3", "human4", "human5")


def default_init() -> Path:
    """The network ``adapt`` starts from: the accurate network where the package holds it, else the CPU
    default."""
    accurate = Path(str(resources.files("sipnav") / "data" / "lusnet_accurate.safetensors"))
    if accurate.is_file():
        return accurate
    from ..lusnet.infer import default_weights_path

    return default_weights_path()


@dataclass(frozen=True)
class AdaptConfig:
    """How an adaptation trains and checks itself.

    Attributes
    ----------
    epochs, lr: fine-tuning epochs and learning rate (Adam).
    mix_repeat: times each real training frame is drawn per epoch.
    sim_frames: simulated frames mixed in (generated with ``dataset generate --randomise --shadows varied`` when
        no simulated set is given).
    sim_eval_per_subject: frames per simulated human for the simulated Dice (0: skip it).
    nav_check: run one simulated navigation (human1, 0.4 d_rib) with the adapted network.
    threads, seed: torch threads and the seed of the fine-tuning and of the generated sets.
    """

    epochs: int = 6
    lr: float = 1e-4
    mix_repeat: int = 4
    sim_frames: int = 200
    sim_eval_per_subject: int = 8
    nav_check: bool = True
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("epochs", "mix_repeat", "sim_frames", "threads"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"AdaptConfig: {key}={v!r} must be an integer >= 1")
        if isinstance(self.sim_eval_per_subject, bool) or not isinstance(self.sim_eval_per_subject, int) \
                or self.sim_eval_per_subject < 0:
            raise ValueError(f"AdaptConfig: sim_eval_per_subject={self.sim_eval_per_subject!r} must be an integer >= 0")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"AdaptConfig: lr={self.lr!r} must be > 0")


def _generate(out: Path, subjects: tuple[str, ...], per_subject: int, seed: int, varied: bool, progress: bool) -> Path:
    from ..sim import get_subject
    from ..lusnet.generate import PoseSampling, ScannerSampling, generate_dataset

    if not (out / "manifest.csv").is_file():
        generate_dataset([get_subject(n) for n in subjects], out, per_subject, seed=seed, progress=progress,
                         sampling=PoseSampling.randomised() if varied else None,
                         scanner=ScannerSampling.varied() if varied else None)
    return out


def _real_scores(weights: Path, data: Path, people: list[str], threads: int, scale: dict, template) -> dict:
    """Dice, PL line, painted rib-free frames (:func:`~sipnav.lusnet.sources.summarise_rows`) and the servo metric
    of ``weights`` on ``people``'s frames, from one network pass over them."""
    from ..lusnet.evaluate_real import evaluate_real
    from ..lusnet.infer import Segmenter
    from ..lusnet.sources import summarise_rows

    seg = Segmenter(weights, backend="torch", threads=threads)
    result = evaluate_real(seg, data, split=None, prior_split=None, subjects=people, servo_template=template, **scale)
    return summarise_rows(result["rows"]) | {"servo": result["servo"]}


def _nav_check(weights: Path, threads: int, seed: int) -> dict:
    from .experiment import ExperimentConfig, run_trial
    from ..nav.perception import LUSNetPerception
    from ..sim import get_subject
    from ..lusnet.infer import Segmenter

    cfg = ExperimentConfig(offset_frac=0.4)
    try:
        res = cfg.resources(threads=threads, perception=LUSNetPerception(Segmenter(weights, backend="torch",
                                                                                  threads=threads)))
    except RuntimeError as exc:  # the network finds no anatomy in the phantom's SIP: no template, no navigation
        return {"outcome": f"not run: {exc}", "success": False, "success_breathing": False}
    s = run_trial(get_subject("human1"), 0, seed, res, cfg, keep_frames=False).summary
    return {k: s[k] for k in ("final_trans_mm_static", "final_rot_deg_static", "final_trans_mm_breathing",
                              "final_rot_deg_breathing", "success", "success_breathing", "outcome")}


def adapt(data: str | Path, out: str | Path, hold_out: list[str] | None = None, init: str | Path | None = None,
          sim_dir: str | Path | None = None, config: AdaptConfig | None = None, depth_mm: float | None = None,
          face_radius_mm: float | None = None, progress: bool = True, people: list[str] | None = None) -> dict:
    """Fine-tune, score before and after, export (module docstring). Returns the report.

    ``people``: use only these people of the set (default: all of them).
    ``hold_out``: the people scored and never trained on (default: the last person in sorted order).
    ``depth_mm`` / ``face_radius_mm``: the frames' imaging depth or probe radius where the manifest rows do not
    carry them. Raises :class:`~sipnav.lusnet.data.DatasetError` for a set of fewer than two people, an unknown
    held-out person, or a hold-out of every person."""
    from ..lusnet.infer import export_onnx
    from ..lusnet.sources import adapt_weights
    from ..lusnet.train import evaluate
    from ..lusnet.weights import load_lusnet

    cfg = config or AdaptConfig()
    data, out = Path(data), Path(out)
    in_set = sorted({s.subject for s in read_manifest(data)})
    if people is not None:
        unknown = [p for p in people if p not in in_set]
        if unknown:
            raise DatasetError(f"adapt: people={unknown}: not in the set (its people: {in_set})")
    people = sorted(people) if people is not None else in_set
    if len(people) < 2:
        raise DatasetError(f"adapt: {str(data)!r} holds {len(people)} person ({people}); it needs at least two, so "
                           "that one can be held out to score the adaptation (name people with --subject-pattern)")
    held = list(hold_out) if hold_out else [people[-1]]
    unknown = [p for p in held if p not in people]
    if unknown:
        raise DatasetError(f"adapt: hold_out={unknown}: not in the set (its people: {people})")
    train_people = [p for p in people if p not in held]
    if not train_people:
        raise DatasetError(f"adapt: hold_out={held} holds out every person of the set; at least one must train")
    init = Path(init) if init is not None else default_init()
    if not init.is_file():
        raise DatasetError(f"adapt: init weights {str(init)!r} do not exist")
    scale = {k: v for k, v in (("depth_mm", depth_mm), ("face_radius_mm", face_radius_mm)) if v is not None}
    out.mkdir(parents=True, exist_ok=True)
    sim = Path(sim_dir) if sim_dir is not None else _generate(
        out / "sim", SIM_SUBJECTS, math.ceil(cfg.sim_frames / len(SIM_SUBJECTS)), cfg.seed, True, progress)

    from .servo_metric import oracle_template

    template = oracle_template()
    log.info("adapt: scoring %s on the held-out people %s", init.name, held)
    before = _real_scores(init, data, held, cfg.threads, scale, template)
    trained = adapt_weights(init, data, train_people, sim, out / "train", cfg.epochs, cfg.lr, cfg.mix_repeat,
                            cfg.sim_frames, cfg.threads, cfg.seed, progress)
    weights = out / "model.safetensors"
    shutil.copyfile(trained, weights)
    model, _ = load_lusnet(weights)
    export_onnx(model, weights.with_suffix(".onnx"), tuple(model.config.input_size))
    after = _real_scores(weights, data, held, cfg.threads, scale, template)

    report = {"data": str(data), "init": str(init), "weights": str(weights), "onnx": str(weights.with_suffix(".onnx")),
              "train_people": train_people, "held_out_people": held, "scale": scale, "config": asdict(cfg),
              "curve": json.loads((out / "train" / "history.json").read_text())["history"],
              "real_before": before, "real_after": after}
    if cfg.sim_eval_per_subject:
        sim_eval = _generate(out / "sim_eval", SIM_HUMANS, cfg.sim_eval_per_subject, cfg.seed + 1, False, progress)
        report["sim_before"] = evaluate(load_lusnet(init)[0], sim_eval)
        report["sim_after"] = evaluate(model, sim_eval)
    if cfg.nav_check:
        report["navigation"] = _nav_check(weights, cfg.threads, cfg.seed)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(report_text(report))
    return report


def _v(d: dict, key: str, digits: int = 3) -> str:
    v = d[key]["mean"] if isinstance(d.get(key), dict) else d.get(key)
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def report_text(r: dict) -> str:
    """The report as the lines ``sipnav adapt`` prints."""
    b, a = r["real_before"], r["real_after"]
    lines = [f"held-out people {', '.join(r['held_out_people'])} ({a['frames']} frames, {a['frames_rib_free']} "
             f"without ribs); trained on {', '.join(r['train_people'])}", "",
             "| on the held-out people | before | after |", "|---|---|---|"]
    for label, key, digits in (("Dice PL", "dice_pl", 3), ("Dice RS (frames with ribs)", "dice_rs_ribs", 3),
                               ("PL line [mm]", "pl_line_mm", 2), ("rib-free frames painted", "painted_rib_free", 2)):
        lines.append(f"| {label} | {_v(b, key, digits)} | {_v(a, key, digits)} |")
    for label, key, digits in (("servo: direction agrees", "direction_agrees", 2), ("servo: x error difference, median [mm]", "dx_median_mm", 1),
                               ("servo: x error difference, p90 [mm]", "dx_p90_mm", 1), ("servo: rib-shadow count right", "rs_count_right", 2)):
        lines.append(f"| {label} | {_v(b['servo'], key, digits)} | {_v(a['servo'], key, digits)} |")
    if "sim_before" in r:
        for c in ("pl", "rs"):
            lines.append(f"| simulated humans: Dice {c.upper()} | {r['sim_before'][f'dice_{c}']:.3f} | "
                         f"{r['sim_after'][f'dice_{c}']:.3f} |")
    if "navigation" in r:
        n = r["navigation"]
        lines.append("")
        where = (f", {n['final_trans_mm_static']:.2f} mm / {n['final_rot_deg_static']:.2f} deg from the reference pose"
                 if "final_trans_mm_static" in n else "")
        lines.append(f"simulated navigation (human1, 0.4 d_rib) with the adapted network: {n['outcome']}{where}")
    lines.append("")
    lines.append(f"weights: {r['weights']} (ONNX: {r['onnx']}); use them with --weights")
    return "\n".join(lines) + "\n"
