"""Independent navigations in parallel: one spawned process per core, one inference thread each.

Trials and fault episodes are independent and seeded by their own indices, so
they can run side by side without changing their results. Processes are
*spawned* (not forked): forking after torch or ONNX Runtime started their
thread pools can deadlock. A script that runs this needs the usual
``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

__all__ = ["run_parallel", "worker"]

_WORKER: dict = {}


def worker() -> dict:
    """What this worker process holds: ``perception``, ``kin`` and the shared values."""
    return _WORKER


def _init(perception_kind: str, shared: dict) -> None:
    import torch

    from .eval.experiment import make_perception
    from .robot import PandaKinematics

    torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER.update(shared, perception=make_perception(perception_kind, threads=1), kin=PandaKinematics())


def run_parallel(fn: Callable, jobs: list[tuple], workers: int, perception_kind: str, shared: dict) -> Iterator:
    """Yield ``fn(*job)`` for every job as it finishes, in ``workers`` processes.

    ``fn`` is a module-level function that reads :func:`worker` for the
    perception (of ``perception_kind``), the kinematics and ``shared``.
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"run_parallel: workers={workers!r} must be an integer >= 1")
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, ctx, _init, (perception_kind, shared)) as pool:
        for fut in as_completed([pool.submit(fn, *job) for job in jobs]):
            yield fut.result()
