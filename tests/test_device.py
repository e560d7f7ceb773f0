"""Perception chosen by hardware: the accurate network where a CUDA GPU is, the CPU default elsewhere, one log line
that says which, and never a silent fallback."""

import logging

import numpy as np
import pytest

from sipnav.lusnet import infer
from sipnav.lusnet.infer import Segmenter, cuda_available, perception_segmenter
from sipnav.nav.build import make_perception
from sipnav.nav.spec import PerceptionSpec


def test_on_a_machine_without_a_gpu_auto_runs_the_cpu_default_and_says_so(caplog):
    if cuda_available("torch"):
        pytest.skip("this machine has a CUDA GPU")
    with caplog.at_level(logging.INFO, logger="sipnav.lusnet.infer"):
        seg = perception_segmenter("auto", threads=1)
    assert seg.backend == "onnx" and seg.device == "cpu" and seg.weights == infer.default_weights_path()
    assert "on the CPU" in caplog.text and "no CUDA GPU found" in caplog.text
    assert make_perception("lusnet", threads=1, device="cpu").segmenter.device == "cpu"


def test_asking_for_cuda_where_there_is_none_is_an_error_not_a_fallback(monkeypatch):
    monkeypatch.setattr(infer, "cuda_available", lambda backend="torch": False)
    for backend in ("torch", "onnx"):
        with pytest.raises(RuntimeError, match="does not fall back"):
            Segmenter(backend=backend, device="cuda")
    with pytest.raises(RuntimeError, match="no CUDA device"):
        perception_segmenter("cuda")
    with pytest.raises(ValueError, match="device"):
        Segmenter(device="tpu")
    with pytest.raises(ValueError, match="device"):
        perception_segmenter("gpu")
    with pytest.raises(ValueError, match="device"):
        PerceptionSpec(device="gpu")


def test_auto_takes_the_accurate_network_on_cuda_where_a_gpu_is(monkeypatch, tmp_path):
    """With a GPU reported, auto asks for the accurate weights on CUDA (the Segmenter is replaced by a recorder:
    this machine has no GPU to run it on)."""
    asked = {}

    class Recorder:
        def __init__(self, weights=None, backend="onnx", threads=2, device="cpu", **kw):
            asked.update(weights=weights, backend=backend, device=device)
            self.weights = weights if weights is not None else infer.default_weights_path()
            self.model = type("M", (), {"config": type("C", (), {"features": (16, 32)})()})()

    accurate = tmp_path / "lusnet_accurate.safetensors"
    monkeypatch.setattr(infer, "cuda_available", lambda backend="torch": True)
    monkeypatch.setattr(infer, "Segmenter", Recorder)
    monkeypatch.setattr(infer, "accurate_weights_path", lambda: accurate)
    perception_segmenter("auto")  # a GPU, but no accurate network in the package: the CPU default, said so
    assert asked["device"] == "cpu"
    accurate.write_bytes(b"weights")
    perception_segmenter("auto")
    assert asked == {"weights": accurate, "backend": "torch", "device": "cuda"}
    perception_segmenter("cpu")
    assert asked["device"] == "cpu" and asked["backend"] == "onnx"


def test_the_cpu_segmenter_still_segments():
    seg = Segmenter(threads=1, device="cpu")
    assert seg.predict(np.full((64, 64), 50, np.uint8)).rs.shape == (64, 64)
