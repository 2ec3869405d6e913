"""Executors: where a run's tasks compute. ``local`` runs them in this process (one worker) or in spawned
worker processes that die with their parent; ``ray`` on a local Ray or an existing cluster. Every executor
calls :func:`run_task`, so the results do not depend on which one ran them."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mpen.experiments.runner.progress import TaskProgress
from mpen.experiments.runner.rundir import RunDirError, Task, plain
from mpen.provenance import jax_devices

EXECUTORS = ("local", "ray")
TRAINING_SHARE = 0.4  # the share of a network condition's task its first training takes (for the time left)
Job = tuple[Any, Any, Task, str | None]  # (key, configuration, task, progress file or None)


def run_task(
    cfg, condition: str, seeds: tuple[int, ...], cache_dir: str | None, progress_file: str | None = None
) -> dict:
    """One task: all its trials through :func:`conditions.run_condition` in this process (MPEN training as
    one batch: threads would split the chunk and change rounding). ``progress_file``: where the task keeps
    its progress for the driver (:class:`mpen.experiments.runner.progress.TaskProgress`); None: nowhere."""
    from mpen.experiments.conditions import get, run_condition

    t0 = time.perf_counter()
    cache = None if cache_dir is None else Path(cache_dir)
    progress = None
    if progress_file is not None:
        own = cfg.for_condition(condition)
        share = TRAINING_SHARE if get(condition).trains_mpen else 0.0
        progress = TaskProgress(
            Path(progress_file),
            condition,
            seeds,
            own.protocol.budget,
            own.mpen.training.max_epochs,
            share,
            own.mpen.retrain_epochs,
        )
    results = run_condition(condition, list(seeds), cfg, progress=progress, cache_dir=cache, workers=1)
    seconds = time.perf_counter() - t0
    return {
        "trials": plain([r.to_dict() for r in results]),
        "seconds": seconds,
        "provenance": {"jax": jax_devices()},
    }


def _exit_with_parent(parent: int) -> None:
    """In a worker process: exit as soon as the parent is gone (a killed run leaves no orphans computing)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def run_local(jobs: list[Job], workers: int, cache: str | None) -> Iterator[tuple[Any, dict]]:
    if workers <= 1 or len(jobs) <= 1:
        for key, cfg, task, report in jobs:
            yield key, run_task(cfg, task.condition, task.seeds, cache, report)
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")  # JAX's threads do not survive fork
    pool = ProcessPoolExecutor(
        min(workers, len(jobs)), mp_context=ctx, initializer=_exit_with_parent, initargs=(os.getpid(),)
    )
    try:
        futures = {
            pool.submit(run_task, cfg, task.condition, task.seeds, cache, report): key
            for key, cfg, task, report in jobs
        }
        while futures:
            done, _ = wait(futures, return_when=FIRST_COMPLETED)
            for f in done:
                yield futures.pop(f), f.result()
    except BaseException:  # a failed task, Ctrl-C, or the caller gave up: stop the tasks in flight too
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def run_ray(
    jobs: list[Job], workers: int, cache: str | None, address: str | None
) -> Iterator[tuple[Any, dict]]:
    try:
        import ray
    except ImportError:
        raise RunDirError("--executor ray needs Ray: pip install 'mpen[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        # a cluster's workers cannot write where the driver reads: their progress shows when they finish
        refs = {
            remote.remote(cfg, task.condition, task.seeds, cache, None if address else report): key
            for key, cfg, task, report in jobs
        }
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                yield refs.pop(ref), ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def execute(
    jobs: list[Job], executor: str, workers: int, cache: str | None, ray_address: str | None = None
) -> Iterator[tuple[Any, dict]]:
    """Run every job on ``executor``; yields (key, result) as tasks finish."""
    if executor not in EXECUTORS:
        raise RunDirError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "local":
        return run_local(jobs, workers, cache)
    return run_ray(jobs, workers, cache, ray_address)
