"""Replay a recording: read it back, re-run perception on its images, report (an evaluation of a recorded session)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..defaults import DESIRED_FORCE_N
from ..record import Recording, read_recording
from .metrics import dice, rms_force_error

__all__ = ["replay"]


def replay(path: str | Path, segmenter=None, out: str | Path | None = None,
           desired_force_n: float = DESIRED_FORCE_N) -> tuple[dict, Recording]:
    """Report of a recording; perception (LUS-Net by default) re-run on every recorded frame.

    Returns ``(report, recording)``. ``report["complete"]`` is False for a
    truncated or corrupt file, whose readable part is reported; ``out``
    (optional) receives ``replay.json`` and ``replay.png``.
    """
    from ..lusnet.infer import Segmenter

    rec = read_recording(path)
    seg = segmenter or Segmenter()
    images = rec.images("/us/image")
    pl_rec = dict(rec.images("/us/mask_pl"))
    rs_rec = dict(rec.images("/us/mask_rs"))
    dice_pl, dice_rs, anatomy = [], [], 0
    for t, im in images:
        s = seg.predict(im, crop_fan=False)
        anatomy += bool(s.pl.any() or s.rs.any())
        if t in pl_rec:
            dice_pl.append(dice(s.pl, pl_rec[t] > 0))
            dice_rs.append(dice(s.rs, rs_rec[t] > 0))
    force = [(t, m["measured_n"]) for t, m in rec.messages.get("/sensors/force", [])]
    f = np.array([v for _, v in force if v is not None], dtype=float)
    logs = [(t, m.message) for t, m in rec.messages.get("/supervisor/log", [])]
    states = rec.messages.get("/supervisor/state", [])
    tf = rec.messages.get("/tf", [])
    final_pose = None
    if tf:
        m = tf[-1][1]
        final_pose = {"t": tf[-1][0], "translation_m": [m.translation.x, m.translation.y, m.translation.z],
                      "rotation_xyzw": [m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w]}
    report = {
        "file": str(rec.path),
        "complete": rec.complete,
        "error": rec.error,
        "metadata": rec.metadata,
        "duration_s": rec.duration_s,
        "messages": {k: len(v) for k, v in rec.messages.items()},
        "frames": len(images),
        "frames_with_anatomy_rerun": anatomy,
        "rerun_vs_recorded_dice_pl": float(np.mean(dice_pl)) if dice_pl else math.nan,
        "rerun_vs_recorded_dice_rs": float(np.mean(dice_rs)) if dice_rs else math.nan,
        "rms_force_error_n": rms_force_error(f, desired_force_n) if f.size else math.nan,
        "max_force_n": float(f.max()) if f.size else math.nan,
        "transitions": logs,
        "final_state": states[-1][1] if states else None,
        "final_pose": final_pose,
    }
    if out is not None:
        import json

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "replay.json").write_text(json.dumps(report, indent=2, default=str))
        _plot(rec, force, states, out / "replay.png", desired_force_n)
    return report, rec


def _plot(rec: Recording, force, states, path: Path, desired: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    if force:
        t, v = zip(*[(t, np.nan if x is None else x) for t, x in force])
        a.plot(t, v, lw=0.8, label="measured force")
    a.axhline(desired, color="k", ls="--", lw=0.8, label=f"desired {desired} N")
    a.set_ylabel("force [N]")
    a.legend(loc="upper right", fontsize=8)
    names = ["approach", "servo", "done", "hold", "abort"]
    if states:
        ts = [t for t, _ in states]
        ys = [names.index(m["state"]) if m["state"] in names else -1 for _, m in states]
        end = max((t for v in rec.messages.values() for t, _ in v), default=ts[-1])
        b.step([*ts, end], [*ys, ys[-1]], where="post")
    b.set_yticks(range(len(names)), names, fontsize=7)
    b.set_xlabel("time [s]")
    title = rec.path.name + ("" if rec.complete else "  (TRUNCATED: readable part only)")
    a.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
