"""Command-line interface: ``sipnav <command> ...``.

A thin layer over the library: it parses arguments, reads files, shows progress
and writes results. Bad input exits with status 2 and a one-line reason.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("sipnav")


class CliError(Exception):
    """A user error reported as one line, exit status 2."""


def _add_subject_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--subject", default="human1", help="subject name (default: human1)")
    p.add_argument("--subjects", type=Path, default=None, help="TOML file of subjects (default: packaged)")
    p.add_argument("--seed", type=int, default=0, help="speckle and noise seed (default: 0)")


def _load_subject(args: argparse.Namespace):
    from .sim import SubjectError, get_subject

    try:
        return get_subject(args.subject, args.subjects)
    except SubjectError as exc:
        raise CliError(str(exc)) from exc


# --- sim ---------------------------------------------------------------------------------
def cmd_sim_render(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    from tqdm import tqdm

    from .sim import UltrasoundWorld
    from .viz import overlay_masks

    if args.frames < 1:
        raise CliError(f"--frames={args.frames} must be >= 1")
    subject = _load_subject(args)
    world = UltrasoundWorld(subject, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    delta = world.indentation_for_force(args.force)
    offsets = np.linspace(-args.sweep_mm / 2, args.sweep_mm / 2, args.frames)
    tiles = []
    for i, u in enumerate(tqdm(offsets, desc=f"render {subject.name}", unit="frame")):
        t = i / args.fps
        T = world.surface_pose(float(u), 0.0, delta, t)
        frame = world.render(T, t)
        cv2.imwrite(str(out / f"frame_{i:03d}.png"), frame.image)
        cv2.imwrite(str(out / f"frame_{i:03d}_pl.png"), frame.pl_mask.astype(np.uint8) * 255)
        cv2.imwrite(str(out / f"frame_{i:03d}_rs.png"), frame.rs_mask.astype(np.uint8) * 255)
        tiles.append(overlay_masks(frame.image, frame.pl_mask, frame.rs_mask))
    pick = np.linspace(0, len(tiles) - 1, min(6, len(tiles))).astype(int)
    raw = [cv2.cvtColor(cv2.imread(str(out / f"frame_{i:03d}.png"), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR) for i in pick]
    strip = np.vstack([np.hstack(raw), np.hstack([tiles[i] for i in pick])])
    cv2.imwrite(str(out / "strip.png"), strip)
    summary = {"subject": subject.name, "frames": len(tiles), "sweep_mm": args.sweep_mm, "out": str(out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {len(tiles)} frames of {subject.name} ({args.sweep_mm} mm sweep) to {out}; overview: {out / 'strip.png'}")
    return 0


def cmd_sim_compare_real(args: argparse.Namespace) -> int:
    from .viz import sim_vs_real_figure

    path = sim_vs_real_figure(Path(args.data), Path(args.out), seed=args.seed)
    print(f"wrote {path}")
    return 0


# --- LUS-Net ----------------------------------------------------------------------------
def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CliError(f"expected a comma-separated list of subject names, got {text!r}")
    return names


def cmd_dataset_generate(args: argparse.Namespace) -> int:
    from .lusnet.generate import generate_dataset
    from .sim import SubjectError, load_subjects

    try:
        available = load_subjects(args.subjects_file)
    except SubjectError as exc:
        raise CliError(str(exc)) from exc
    names = _names(args.subjects)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise CliError(f"--subjects: unknown subject(s) {unknown}; available: {sorted(available)}")
    manifest = generate_dataset([available[n] for n in names], Path(args.out), args.per_subject, seed=args.seed)
    print(f"wrote {args.per_subject * len(names)} samples; manifest {manifest}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .lusnet.train import TrainConfig, train

    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed, augment=not args.no_augment)
    summary = train(
        Path(args.data),
        Path(args.out),
        train_subjects=_names(args.subjects) if args.subjects else None,
        val_subjects=_names(args.val_subjects) if args.val_subjects else None,
        config=cfg,
        resume=args.resume,
    )
    last = summary["history"][-1]
    print(f"trained {len(summary['history'])} epochs in {summary['train_minutes']:.1f} min; last epoch {last}")
    print(f"weights: {Path(args.out) / 'model.safetensors'}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .lusnet.train import evaluate
    from .lusnet.weights import load_lusnet

    model, _ = load_lusnet(args.weights)
    result = evaluate(model, Path(args.data), _names(args.subjects) if args.subjects else None)
    print(f"Dice PL {result['dice_pl']:.3f}  RS {result['dice_rs']:.3f}  on {result['images']} images")
    print(json.dumps(result))
    return 0


def cmd_loso(args: argparse.Namespace) -> int:
    from .lusnet.train import TrainConfig, evaluate, train
    from .lusnet.weights import load_lusnet

    subjects = _names(args.subjects)
    if len(subjects) < 2:
        raise CliError(f"--subjects needs at least two subjects for leave-one-out, got {subjects}")
    out = Path(args.out)
    rows = []
    for k, held in enumerate(subjects, start=1):
        rest = [s for s in subjects if s != held]
        fold = out / f"fold{k}_{held}"
        train(Path(args.data), fold, rest, None, TrainConfig(epochs=args.epochs, seed=args.seed), resume=True)
        model, _ = load_lusnet(fold / "model.safetensors")
        res = evaluate(model, Path(args.data), [held])
        rows.append({"loo_dataset_id": k, "held_out": held, "pl_dice": round(res["dice_pl"], 3), "rs_dice": round(res["dice_rs"], 3)})
        print(f"fold {k}: held out {held}: PL {res['dice_pl']:.3f}  RS {res['dice_rs']:.3f}")
    pl = [r["pl_dice"] for r in rows]
    rs = [r["rs_dice"] for r in rows]
    import csv

    with (out / "table1.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = ["| LOO Dataset ID | held out | PL Dice Score | RS Dice Score |", "|---|---|---|---|"]
    lines += [f"| {r['loo_dataset_id']} | {r['held_out']} | {r['pl_dice']:.2f} | {r['rs_dice']:.2f} |" for r in rows]
    lines.append(f"| mean +- std | | {np.mean(pl):.2f} +- {np.std(pl):.2f} | {np.mean(rs):.2f} +- {np.std(rs):.2f} |")
    table = "\n".join(lines)
    (out / "table1.md").write_text(table + "\n")
    print(table)
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    from .lusnet.infer import Segmenter
    from .lusnet.segment_files import segment_paths

    seg = Segmenter(args.weights, backend=args.backend, onnx_path=args.onnx)
    n = segment_paths([Path(p) for p in args.paths], Path(args.out), seg, every=args.every)
    print(f"segmented {n} frames into {args.out}")
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    from .lusnet.infer import export_onnx
    from .lusnet.weights import load_lusnet

    model, _ = load_lusnet(args.weights)
    out = Path(args.out) if args.out else Path(args.weights).with_suffix(".onnx")
    export_onnx(model, out, tuple(model.config.input_size))
    print(f"wrote {out}")
    return 0


def cmd_figure_real(args: argparse.Namespace) -> int:
    from .viz import real_segmentation_figure

    path, stats = real_segmentation_figure(Path(args.data), Path(args.out), weights=args.weights)
    print(json.dumps(stats))
    print(f"wrote {path}")
    return 0


# --- navigation ---------------------------------------------------------------------------
def _experiment_config(args: argparse.Namespace):
    from .eval.experiment import ExperimentConfig

    return ExperimentConfig(
        duration_s=args.duration,
        offset_mm=args.offset_mm,
        offset_frac=getattr(args, "offset_frac", 0.5),
        perception=args.perception,
        offset_sign=1.0 if args.offset_sign >= 0 else -1.0,
        tie_mm=args.tie_mm,
    )


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    from .eval.experiment import make_perception, make_template, run_trial
    from .eval.report import write_trial_report

    t0 = time.perf_counter()
    subject = _load_subject(args)
    cfg = _experiment_config(args)
    perception = make_perception(cfg.perception)
    template, template_image = make_template(perception, cfg.template_space, tie_mm=cfg.tie_mm)
    out = Path(args.out)
    record_path = None if args.no_record else out / "session.mcap"
    trial = run_trial(subject, 0, args.seed, template, perception, cfg, template_image=template_image, record_path=record_path)

    label = "ORACLE ablation (ground-truth masks)" if perception.oracle else "LUS-Net in the loop"
    m = write_trial_report(trial, out, f"SIP navigation on {subject.name} ({label}), {cfg.offset_mm} mm offset")
    wall = time.perf_counter() - t0
    print(f"subject {subject.name}, perception: {label}, offset {cfg.offset_mm} mm, {cfg.duration_s} s navigation")
    print(f"outcome: {m['outcome']}")
    print(
        f"final pose error: {m['final_trans_mm_breathing']:.2f} mm, {m['final_rot_deg_breathing']:.2f} deg "
        f"(vs the static reference pose: {m['final_trans_mm_static']:.2f} mm, {m['final_rot_deg_static']:.2f} deg)"
    )
    print(
        f"similarity start -> end: NCC {m['ncc_start']:.3f} -> {m['ncc_end']:.3f}, NSSD {m['nssd_start']:.3f} -> "
        f"{m['nssd_end']:.3f}, MI {m['mi_start']:.3f} -> {m['mi_end']:.3f}; RMS force error {m['rms_force_error_n']:.2f} N"
    )
    print(f"supervisor: {trial.summary['ended']}")
    rec_note = ", session.mcap" if record_path else ""
    print(f"report: {out}/ (curves.png, image_strip.png, metrics.json{rec_note}); wall time {wall:.1f} s")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from .eval.experiment import (
        make_perception,
        make_template,
        run_trials,
        summarise_subject,
    )
    from .eval.report import (
        trials_to_rows,
        write_image_strip,
        write_subject_figures,
        write_table2,
    )
    from .sim import SubjectError, load_subjects

    if args.trials < 1:
        raise CliError(f"--trials={args.trials} must be >= 1")
    if args.workers < 1:
        raise CliError(f"--workers={args.workers} must be >= 1")
    try:
        subjects = load_subjects(args.subjects)
    except SubjectError as exc:
        raise CliError(str(exc)) from exc
    names = _names(args.only) if args.only else [n for n in subjects if not n.startswith("train")]
    unknown = [n for n in names if n not in subjects]
    if unknown:
        raise CliError(f"--only: unknown subject(s) {unknown}; available: {sorted(subjects)}")
    cfg = _experiment_config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    perception = make_perception(cfg.perception)
    template, template_image = make_template(perception, cfg.template_space, tie_mm=cfg.tie_mm)
    jobs = [(subjects[n], k) for n in names for k in range(args.trials)]
    workers = min(args.workers, len(jobs))
    by_subject: dict[str, dict[int, object]] = {n: {} for n in names}
    all_rows, table_rows = [], []
    bar = tqdm(total=len(jobs), desc=f"trials ({workers} worker{'s' if workers > 1 else ''})", unit="trial")
    record_dir = out / "recordings" if args.record else None
    for r in run_trials(jobs, args.seed, template, template_image, cfg, workers, perception if workers == 1 else None,
                        record_dir=record_dir):
        by_subject[r.subject][r.trial] = r
        bar.set_postfix(subject=r.subject, trans_mm=f"{r.summary['final_trans_mm_breathing']:.2f}")
        bar.update()
        bar.refresh()
    for name in names:
        trials = [by_subject[name][k] for k in range(args.trials)]
        sub_out = out / name
        label = "ORACLE ablation" if perception.oracle else "LUS-Net"
        write_subject_figures(trials, sub_out, f"{name}: {args.trials} trials ({label})")
        write_image_strip(trials[0], sub_out)
        rows = trials_to_rows(trials)
        (sub_out / "trials.json").write_text(json.dumps(rows, indent=2))
        all_rows += rows
        table_rows.append(summarise_subject(trials))
    bar.close()
    wall = time.perf_counter() - t0
    import csv

    with (out / "trials.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(all_rows[0]))
        w.writeheader()
        w.writerows(all_rows)
    (out / "trials.json").write_text(json.dumps(all_rows, indent=2))
    text = write_table2(table_rows, {n: subjects[n].bmi for n in names}, out)
    sim_s = len(names) * args.trials * cfg.duration_s
    meta = {"wall_s": wall, "simulated_s": sim_s, "workers": workers, "real_time_factor": sim_s / wall, "perception": perception.name, "config": vars(cfg) if hasattr(cfg, "__dict__") else str(cfg)}
    (out / "run.json").write_text(json.dumps(meta, indent=2, default=str))
    print(f"Table II ({'ORACLE ablation' if perception.oracle else 'LUS-Net in the loop'}; pose errors vs the breathing-compensated SIP unless noted)")
    print(text)
    print(
        f"wall time {wall:.1f} s for {sim_s:.0f} s of navigation ({sim_s / wall:.2f}x real time, {workers} workers); "
        f"results in {out}"
    )
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .lusnet.infer import Segmenter
    from .record import RecordingError
    from .record.replay import replay

    out = args.out or args.file.with_suffix("").parent / (args.file.stem + "_replay")
    try:
        report, _ = replay(args.file, Segmenter(weights=args.weights), out)
    except RecordingError as exc:
        raise CliError(str(exc)) from exc
    if not report["complete"]:
        print(f"WARNING: {report['error']}; reporting the readable part", file=sys.stderr)
    print(f"{report['file']}: {report['duration_s']:.2f} s, {sum(report['messages'].values())} messages, {report['frames']} frames")
    for topic, n in sorted(report["messages"].items()):
        print(f"  {topic:<24} {n}")
    print(f"perception re-run: anatomy in {report['frames_with_anatomy_rerun']}/{report['frames']} frames, Dice vs recorded "
          f"masks PL {report['rerun_vs_recorded_dice_pl']:.3f} RS {report['rerun_vs_recorded_dice_rs']:.3f}")
    print(f"force: RMS error {report['rms_force_error_n']:.3f} N, max {report['max_force_n']:.2f} N")
    for t, msg in report["transitions"]:
        print(f"  t={t:7.3f} s  {msg}")
    print(f"final state: {report['final_state']}")
    print(f"report: {out}/ (replay.json, replay.png)")
    return 0 if report["complete"] else 1


# --- safety ------------------------------------------------------------------------------
def cmd_faults(args: argparse.Namespace) -> int:
    import csv
    import time

    from tqdm import tqdm

    from .safety.campaign import EpisodeConfig, run_campaign, summarise_campaign

    if args.episodes < 1:
        raise CliError(f"--episodes={args.episodes} must be >= 1")
    if args.workers < 1:
        raise CliError(f"--workers={args.workers} must be >= 1")
    if not (args.duration > 0):
        raise CliError(f"--duration={args.duration} must be > 0 s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    workers = min(args.workers, args.episodes)
    cfg = EpisodeConfig(duration_s=args.duration)
    with tqdm(total=args.episodes, desc=f"episodes ({workers} workers)", unit="ep") as bar:
        for row in run_campaign(args.episodes, args.seed, args.perception, workers, cfg,
                                record_dir=out / "recordings" if args.record else None):
            rows.append(row)
            bar.set_postfix(aborts=sum(r["aborted"] for r in rows), breaches=sum(r["breaches"] for r in rows))
            bar.update()
    rows.sort(key=lambda r: r["episode"])
    wall = time.perf_counter() - t0
    summary = summarise_campaign(rows)
    summary.update(seed=args.seed, perception=args.perception, duration_s=args.duration, wall_s=wall, workers=workers)
    (out / "episodes.json").write_text(json.dumps(rows, indent=1, default=str))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    keys = ["episode", "subject", "offset_mm", "fault_kinds", "state", "ended", "holds", "recoveries", "aborted",
            "breaches", "invalid_commands", "max_true_force_n", "final_trans_mm", "final_rot_deg", "success"]
    with (out / "episodes.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tot = summary["total"]
    lines = [f"fault campaign: {tot['episodes']} episodes, seed {args.seed}, {args.duration} s each, perception {args.perception}"]
    width = max(len(k) for k in tot)
    lines += [f"  {k.replace('_', ' '):<{width}}  {v}" for k, v in tot.items()]
    lines.append("")
    head = f"  {'fault kind':<14} {'episodes':>8} {'holds':>6} {'aborts':>6} {'recoveries':>10} {'successes':>9} {'breaches':>8} {'invalid':>7}"
    lines.append(head)
    for kind, c in summary["per_kind"].items():
        lines.append(
            f"  {kind:<14} {c['episodes']:>8} {c['holds']:>6} {c['aborts']:>6} {c['recoveries']:>10} {c['successes']:>9} "
            f"{c['breaches']:>8} {c['invalid']:>7}"
        )
    text = "\n".join(lines)
    (out / "summary.txt").write_text(text + "\n")
    print(text)
    print(f"wall time {wall:.1f} s ({workers} workers); results in {out}")
    return 0 if tot["limit_breaches"] == 0 and tot["commands_from_invalid_data"] == 0 else 1


# --- bench -------------------------------------------------------------------------------
def _print_bench(result: dict) -> int:
    """Figures one per line, then the whole result as JSON on the last line."""
    for k, v in result.items():
        print(f"{k}: {v}")
    print(json.dumps(result))
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from .bench import bench_sim

    return _print_bench(bench_sim(subject_name=args.subject, n_frames=args.frames, seed=args.seed))


def cmd_bench_control(args: argparse.Namespace) -> int:
    from .bench import bench_control

    return _print_bench(bench_control(n_steps=args.steps))


def cmd_bench_seg(args: argparse.Namespace) -> int:
    from .bench import bench_seg

    return _print_bench(bench_seg(n_frames=args.frames, weights=args.weights))


# --- parser ------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sipnav", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="the embedded simulator").add_subparsers(dest="sim_command", required=True)
    p = sim.add_parser("render", help="render a sweep of B-mode frames along the chest")
    _add_subject_args(p)
    p.add_argument("--out", default="results/sweep", help="output folder")
    p.add_argument("--sweep-mm", type=float, default=40.0, help="sweep length along the cranio-caudal axis")
    p.add_argument("--frames", type=int, default=30, help="number of frames")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (sets breathing phase)")
    p.add_argument("--force", type=float, default=3.5, help="contact force [N]")
    p.set_defaults(func=cmd_sim_render)
    p = sim.add_parser("compare-real", help="figure: simulated frames beside real SIP frames (credited)")
    p.add_argument("--data", default="../shared/data/lus-real-cc-by", help="folder of the real CC BY clips")
    p.add_argument("--out", default="docs/figures/sim_vs_real.png", help="output PNG")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_sim_compare_real)

    ds = sub.add_parser("dataset", help="LUS-Net data sets").add_subparsers(dest="dataset_command", required=True)
    p = ds.add_parser("generate", help="write a segmentation data set from the simulator")
    p.add_argument("--subjects", default="train1,train2,train3,train4,phantom", help="comma-separated subject names")
    p.add_argument("--subjects-file", type=Path, default=None, help="TOML file of subjects (default: packaged)")
    p.add_argument("--per-subject", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/dataset")
    p.set_defaults(func=cmd_dataset_generate)

    p = sub.add_parser("train", help="train LUS-Net (Adam, lr 2e-4, batch 4; resumable)")
    p.add_argument("--data", default="results/dataset")
    p.add_argument("--out", default="runs/lusnet")
    p.add_argument("--subjects", default=None, help="training subjects (default: all in the data set)")
    p.add_argument("--val-subjects", default=None, help="subjects to report Dice on after each epoch")
    p.add_argument("--epochs", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="Dice per class of a model on a data set")
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--subjects", default=None)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("loso", help="leave-one-subject-out training and Table I")
    p.add_argument("--data", default="results/dataset")
    p.add_argument("--subjects", default="train1,train2,train3,train4")
    p.add_argument("--epochs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/loso")
    p.set_defaults(func=cmd_loso)

    p = sub.add_parser("segment", help="run LUS-Net on images, folders of images or videos")
    p.add_argument("paths", nargs="+", help="image files, folders or videos")
    p.add_argument("--out", required=True)
    p.add_argument("--weights", default=None, help="safetensors weights (default: shipped model)")
    p.add_argument("--backend", choices=("onnx", "torch"), default="onnx")
    p.add_argument("--onnx", default=None, help="ONNX file (default: next to the weights)")
    p.add_argument("--every", type=int, default=1, help="use every N-th video frame")
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("export-onnx", help="export LUS-Net weights to ONNX")
    p.add_argument("--weights", required=True)
    p.add_argument("--out", default=None)
    p.set_defaults(func=cmd_export_onnx)

    fig = sub.add_parser("figure", help="figures").add_subparsers(dest="figure_command", required=True)
    p = fig.add_parser("real-seg", help="LUS-Net on SIP frames of the real CC BY clips (credited)")
    p.add_argument("--data", default="../shared/data/lus-real-cc-by")
    p.add_argument("--out", default="docs/figures/lusnet_real.png")
    p.add_argument("--weights", default=None)
    p.set_defaults(func=cmd_figure_real)

    def nav_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--duration", type=float, default=5.0, help="navigation time [s]")
        p.add_argument("--perception", choices=("lusnet", "oracle"), default="lusnet",
                       help="lusnet (default) or oracle: ground-truth masks, an ablation")
        p.add_argument("--offset-sign", type=float, default=1.0, help="direction of the offset along probe x")
        p.add_argument("--tie-mm", type=float, default=3.0,
                       help="Eq. 5 near-ties within this cost [mm] go to the most rigid pairing (0: Eq. 5 as printed)")

    p = sub.add_parser("demo", help="one simulated SIP navigation with a report (the main job)")
    _add_subject_args(p)
    p.set_defaults(subject="human4")
    p.add_argument("--offset-mm", type=float, default=17.5)
    p.add_argument("--out", default="results/demo")
    p.add_argument("--no-record", action="store_true", help="do not record the session to OUT/session.mcap")
    nav_args(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("replay", help="read a recorded session back, re-run LUS-Net on its images, report")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, default=None, help="folder for replay.json and replay.png (default: beside the file)")
    p.add_argument("--weights", default=None, help="LUS-Net weights (default: the shipped model)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("experiment", help="the paper's protocol: 5 trials per subject, Table II")
    p.add_argument("--subjects", type=Path, default=None, help="TOML file of subjects (default: packaged)")
    p.add_argument("--only", default=None, help="comma-separated subset (default: all but train*)")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--offset-mm", type=float, default=None, help="deviation (default: --offset-frac x d_rib per subject)")
    p.add_argument("--offset-frac", type=float, default=0.5, help="deviation as a fraction of the rib spacing (paper: 0.5)")
    p.add_argument("--out", default="results/experiment")
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="trials run in this many processes (default: one per core)"
    )
    p.add_argument("--record", action="store_true", help="record every trial to OUT/recordings/<subject>_trial<k>.mcap")
    nav_args(p)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("faults", help="fault campaign: supervised navigations with random faults, audited")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=5.0, help="navigation time per episode [s]")
    p.add_argument("--perception", choices=("lusnet", "oracle"), default="lusnet",
                   help="lusnet (default) or oracle: ground-truth masks, an ablation")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="episodes run in this many processes")
    p.add_argument("--out", default="results/faults")
    p.add_argument("--record", action="store_true", help="record every episode to OUT/recordings/episode<k>.mcap")
    p.set_defaults(func=cmd_faults)

    bench = sub.add_parser("bench", help="speed and memory benchmarks").add_subparsers(dest="bench_command", required=True)
    p = bench.add_parser("sim", help="simulator frames/s (256x256 with masks, one core) and memory")
    p.add_argument("--subject", default="human1")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_bench_sim)
    p = bench.add_parser("control", help="one 1 kHz servo step (kinematics, laws, fusion, pseudo-inverse)")
    p.add_argument("--steps", type=int, default=20000)
    p.set_defaults(func=cmd_bench_control)
    p = bench.add_parser("seg", help="LUS-Net ms per 256x256 frame, PyTorch and ONNX Runtime, 2 threads")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--weights", default=None)
    p.set_defaults(func=cmd_bench_seg)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except (CliError, ValueError, FileNotFoundError, KeyError) as exc:
        print(f"sipnav: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
