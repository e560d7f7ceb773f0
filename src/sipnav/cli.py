"""Command-line interface: ``sipnav <command> ...``.

A thin layer over the library: it parses arguments, reads files, shows progress
and writes results. Bad input exits with status 2 and a one-line reason.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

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


# --- bench -------------------------------------------------------------------------------
def cmd_bench_sim(args: argparse.Namespace) -> int:
    from .bench import bench_sim

    result = bench_sim(subject_name=args.subject, n_frames=args.frames, seed=args.seed)
    for k, v in result.items():
        if k != "frames_per_s":
            print(f"{k}: {v}")
    print(json.dumps(result))
    return 0


def cmd_bench_control(args: argparse.Namespace) -> int:
    from .bench import bench_control

    result = bench_control(n_steps=args.steps)
    for k, v in result.items():
        if k != "step_us":
            print(f"{k}: {v}")
    print(json.dumps(result))
    return 0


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

    bench = sub.add_parser("bench", help="speed and memory benchmarks").add_subparsers(dest="bench_command", required=True)
    p = bench.add_parser("sim", help="simulator frames/s (256x256 with masks, one core) and memory")
    p.add_argument("--subject", default="human1")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_bench_sim)
    p = bench.add_parser("control", help="one 1 kHz servo step (kinematics, laws, fusion, pseudo-inverse)")
    p.add_argument("--steps", type=int, default=20000)
    p.set_defaults(func=cmd_bench_control)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except (CliError, ValueError, FileNotFoundError) as exc:
        print(f"sipnav: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
