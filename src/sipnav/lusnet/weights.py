"""Safe weight files: safetensors with the architecture in the metadata (no pickle)."""

from __future__ import annotations

import json
from pathlib import Path

from .model import LUSNet, LUSNetConfig

__all__ = ["save_lusnet", "load_lusnet", "WeightsError"]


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
