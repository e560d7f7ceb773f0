"""Speed and memory benchmarks behind ``sipnav bench ...``. Each returns a dict of measured figures."""

from __future__ import annotations

import os
import time
import tracemalloc

import numpy as np

__all__ = ["bench_sim", "single_core"]


def single_core() -> None:
    """Restrict OpenCV (and, where possible, BLAS) to one thread for one-core figures."""
    import cv2

    cv2.setNumThreads(1)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        from threadpoolctl import threadpool_limits  # optional

        threadpool_limits(1)
    except ImportError:
        pass


def bench_sim(subject_name: str = "human1", n_frames: int = 300, seed: int = 0) -> dict[str, float]:
    """Frames/s of 256x256 B-mode + PL/RS instance masks on one core, and memory per subject.

    Poses sweep +-10 mm along the chest with breathing, as in a navigation.
    Memory is the peak of Python-tracked allocations (numpy arrays included)
    while loading a subject and rendering one frame.
    """
    from .sim import UltrasoundWorld, get_subject, speckle_field

    if n_frames < 10:
        raise ValueError(f"n_frames={n_frames!r} must be >= 10")
    single_core()
    subject = get_subject(subject_name)
    speckle_field.cache_clear()
    tracemalloc.start()
    t0 = time.perf_counter()
    world = UltrasoundWorld(subject, seed=seed)
    T0 = world.sip_pose()
    world.render(T0, 0.0)
    load_s = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    delta = world.indentation_for_force(3.5)
    poses = [world.surface_pose(float(u), 0.0, delta, 0.0) for u in np.linspace(-10, 10, n_frames)]
    for T in poses[:5]:
        world.render(T, 0.0)
    t0 = time.perf_counter()
    for i, T in enumerate(poses):
        world.render(T, i / 30.0)
    dt = time.perf_counter() - t0
    return {
        "subject": subject_name,
        "frames": n_frames,
        "image": "256x256 + PL/RS masks",
        "subject_load_s": round(load_s, 3),
        "memory_mb_per_subject": round(peak / 2**20, 1),
        "frames_per_s": round(n_frames / dt, 1),
    }
