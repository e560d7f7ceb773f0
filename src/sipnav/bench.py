"""Speed and memory benchmarks behind ``sipnav bench ...``. Each returns a dict of measured figures."""

from __future__ import annotations

import os
import time
import tracemalloc

import numpy as np

from .defaults import DESIRED_FORCE_N

__all__ = ["bench_control", "bench_seg", "bench_sim", "single_core"]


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
    delta = world.indentation_for_force(DESIRED_FORCE_N)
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


def bench_control(n_steps: int = 20000, seed: int = 0) -> dict[str, float]:
    """Time of one 1 kHz servo step: kinematics, the three laws, fusion, DLS pseudo-inverse;
    and of the same step under the safety supervisor (its checks and envelope added).

    Inputs are fresh, finite and change every step (lasers, force, features at
    a d_rib/2 offset), so no law short-cuts; the median over ``n_steps`` is reported.
    """
    from .nav import ControlSpec, build_controller
    from .robot import PandaKinematics, SimulatedRobot
    from .servo import IBVSGains, Stamped, SupervisorLimits
    from .sim import UltrasoundWorld, get_subject

    if n_steps < 100:
        raise ValueError(f"n_steps={n_steps!r} must be >= 100")
    single_core()
    world = UltrasoundWorld(get_subject("human1"), seed=seed)
    kin = PandaKinematics()
    robot = SimulatedRobot(kin, kin.inverse_kinematics(world.surface_pose(16.0, 0.0, 3.0)))
    control = ControlSpec(ibvs=IBVSGains(stop_threshold_m=0.0))  # IBVS never terminates: every step does the work
    ctl = build_controller(kin, control)
    supervised = build_controller(kin, control, SupervisorLimits())

    out: dict[str, float] = {"steps": n_steps}
    for key, c in (("step_us", ctl), ("supervised_step_us", supervised)):
        c.reset()
        step = c.step
        rng = np.random.default_rng(seed)
        state = robot.read_state()
        p_star = np.array([0.0, 0.0, 0.03])
        times = np.empty(n_steps)
        for k in range(n_steps):
            t = k * 1e-3
            state = type(state)(t=t, q=state.q, dq=state.dq)
            lasers = Stamped(t, 0.03 + 0.001 * rng.standard_normal(4))
            force = Stamped(t, DESIRED_FORCE_N + 0.1 * rng.standard_normal())
            feats = Stamped(t, {"pl": (p_star + [0.016, 0, 0.001 * rng.standard_normal()], p_star),
                                "rs": (p_star + [0.015, 0, 0.02], p_star + [0, 0, 0.02])})
            t0 = time.perf_counter()
            step(t, state, lasers, force, feats)
            times[k] = time.perf_counter() - t0
        out[f"{key}_p95"] = round(float(np.percentile(times, 95)) * 1e6, 1)
        out[key] = round(float(np.median(times)) * 1e6, 1)
    return out


def bench_seg(n_frames: int = 100, weights: str | None = None) -> dict[str, float]:
    """LUS-Net milliseconds per 256x256 frame on 2 threads, PyTorch and ONNX Runtime.

    Frames are simulated B-mode images; timing covers the network call on a
    prepared (1, 1, 256, 256) batch. ``ms_per_frame`` is the faster backend,
    the one the navigator uses.
    """
    from .lusnet.infer import Segmenter
    from .sim import UltrasoundWorld, get_subject

    if n_frames < 10:
        raise ValueError(f"n_frames={n_frames!r} must be >= 10")
    world = UltrasoundWorld(get_subject("human1"))
    T = world.sip_pose()
    batch = world.render(T).image.astype(np.float32)[None, None] / 255.0
    out: dict[str, float] = {}
    for backend in ("torch", "onnx"):
        seg = Segmenter(weights, backend=backend, threads=2)
        for _ in range(5):
            seg.logits(batch)
        times = []
        for _ in range(n_frames):
            t0 = time.perf_counter()
            seg.logits(batch)
            times.append(time.perf_counter() - t0)
        out[f"{backend}_ms"] = round(float(np.median(times)) * 1e3, 2)
    out["backend"] = min(("torch", "onnx"), key=lambda b: out[f"{b}_ms"])
    out["ms_per_frame"] = out[f"{out['backend']}_ms"]
    return out
