"""Safe weight files: safetensors with the architecture in the metadata (no pickle)."""

from __future__ import annotations

import json
from pathlib import Path

from .model import LUSNet, LUSNetConfig

__all__ = ["save_lusnet", "load_lusnet", "interpolate_lusnet", "WeightsError"]


class WeightsError(ValueError):
    """A weights file is missing, unreadable or does not match the architecture."""


def save_lusnet(model: LUSNet, path: str | Path, extra: dict | None = None) -> Path:
    """Write ``model`` to a safetensors file with its config (and ``extra``) as metadata."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"config": json.dumps(model.config.to_dict()), "format": "sipnav-lusnet-1"}
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata=meta)
    return path


def load_lusnet(path: str | Path) -> tuple[LUSNet, dict]:
    """Load a LUS-Net from ``path``; returns ``(model in eval mode, metadata)``."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = dict(fh.metadata() or {})
            state = {k: fh.get_tensor(k) for k in fh.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise WeightsError(f"weights file {str(path)!r} is not a readable safetensors file: {exc}") from exc
    if meta.get("format") != "sipnav-lusnet-1" or "config" not in meta:
        raise WeightsError(f"weights file {str(path)!r} is not a sipnav LUS-Net file (metadata {sorted(meta)})")
    try:
        config = LUSNetConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError) as exc:
        raise WeightsError(f"weights file {str(path)!r}: bad architecture metadata: {exc}") from exc
    model = LUSNet(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"weights file {str(path)!r} does not match the LUS-Net architecture: {exc}") from exc
    return model.eval(), meta


def interpolate_lusnet(base: str | Path, tuned: str | Path, alpha: float) -> tuple[LUSNet, dict]:
    """Weight-space interpolation ``(1 - alpha) * base + alpha * tuned`` of two LUS-Nets (WiSE-FT).

    Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022: a network fine-tuned from
    ``base`` lies in the same basin, and points between the two often keep most of the fine-tuning's
    gain while giving back less of what the base was good at. Every floating-point tensor is interpolated
    (BatchNorm running statistics included); integer counters are the base's. Returns ``(model in eval mode,
    metadata to save with it)``: ``alpha``, both sources' paths and SHA-256, and their own training records.
    """
    import hashlib
    import math

    import torch

    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha) \
            or not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha={alpha!r}: expected a number in [0, 1] (0 = base, 1 = tuned)")
    (model_a, meta_a), (model_b, meta_b) = load_lusnet(base), load_lusnet(tuned)
    if model_a.config != model_b.config:
        raise WeightsError(f"tuned weights {str(tuned)!r} are architecture {model_b.config.to_dict()}; expected the "
                           f"architecture of the base weights {str(base)!r}, {model_a.config.to_dict()}")
    sa, sb = model_a.state_dict(), model_b.state_dict()
    for path, state in ((base, sa), (tuned, sb)):
        bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise WeightsError(f"weights {str(path)!r} hold NaN or inf in {len(bad)} tensors (first: {bad[0]!r}); "
                               f"expected finite weights")
    state = {k: torch.lerp(va, sb[k], float(alpha)) if va.is_floating_point() else va.clone() for k, va in sa.items()}
    out = LUSNet(model_a.config)
    out.load_state_dict(state, strict=True)

    def sha(path: str | Path) -> str:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()

    meta = {"interpolation": {"method": "WiSE-FT weight-space interpolation", "alpha": float(alpha),
                              "base": str(base), "base_sha256": sha(base),
                              "tuned": str(tuned), "tuned_sha256": sha(tuned)},
            **{f"{name}_train": m["train"] for name, m in (("base", meta_a), ("tuned", meta_b)) if "train" in m}}
    return out.eval(), meta
