"""The one experiment driver: every unfinished task of one or many runs on one executor, then each run's
results files (:func:`run_many`; :func:`run` for a single run). `mpen reproduce` and the sweeps use it."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from mpen.experiments.runner.executors import EXECUTORS, execute
from mpen.experiments.runner.progress import Reporter
from mpen.experiments.runner.rundir import DEFAULT_CHUNK, RunDir, RunDirError, Task


def slow_first(task: Task) -> int:
    """Conditions that train networks first, so that the short ones fill the gaps at the end."""
    from mpen.experiments.conditions import get

    return 0 if get(task.condition).trains_mpen else 1


# size: keyword-only settings of the runner, one per option of mpen reproduce
def run_many(
    runs: list[tuple[Any, Path]],
    *,
    cache_dir: Path | None = None,
    executor: str = "local",
    workers: int = 0,
    ray_address: str | None = None,
    chunk: int = DEFAULT_CHUNK,
    overwrite: bool = False,
    console=None,
    summary: bool = True,
    quiet: bool = False,
) -> list[tuple[dict, list[dict]]]:
    """Run every unfinished task of every (configuration, output directory) pair on one executor.

    ``workers``: processes (local) or CPUs of a local Ray; 0 = one per CPU core. Returns per run the results
    document and its summary rows. Directories are all checked before any work starts. While tasks run,
    their progress goes to ``console`` (stderr by default; :mod:`.progress`) unless ``quiet``."""
    from rich.console import Console

    if executor not in EXECUTORS:
        raise RunDirError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    console = console or Console(stderr=True)
    workers = workers or os.cpu_count() or 1
    from mpen.experiments.conditions import check_settings

    for cfg, _ in runs:  # a setting without effect on a condition is refused before any work
        check_settings(cfg)
    dirs = [RunDir(out, cfg, chunk) for cfg, out in runs]
    if len({d.out.resolve() for d in dirs}) != len(dirs):
        raise RunDirError("two runs share an output directory")
    for d in dirs:
        d.check(overwrite)
    for d in dirs:
        d.prepare(overwrite)
    jobs = [(i, d.cfg, t) for i, d in enumerate(dirs) for t in d.pending()]
    jobs.sort(key=lambda j: slow_first(j[2]))
    total = sum(len(d.tasks) for d in dirs)
    n_trials = sum(len(t.seeds) for _, _, t in jobs)
    where = f"Ray at {ray_address}" if executor == "ray" and ray_address else f"{executor}, {workers} workers"
    if not quiet:
        console.print(
            f"{total - len(jobs)} of {total} tasks already finished; running {len(jobs)} "
            f"({n_trials} trials, chunks of {chunk}) on {where}"
        )
    cache = None if cache_dir is None else str(Path(cache_dir).resolve())
    t0 = time.perf_counter()
    if jobs:
        with tempfile.TemporaryDirectory(prefix="mpen-progress-") as folder:
            reporter = Reporter(Path(folder), len(jobs), console, quiet)
            keyed = [(n, cfg, task, str(reporter.path(str(n)))) for n, (_, cfg, task) in enumerate(jobs)]
            with reporter:
                for n, (key, result) in enumerate(execute(keyed, executor, workers, cache, ray_address), 1):
                    i, _, task = jobs[key]
                    dirs[i].save(task, result)
                    reporter.task_done(
                        str(key),
                        f"[{n}/{len(jobs)}] {dirs[i].out.name}: {task.condition} {task.name} done "
                        f"in {result['seconds']:.0f} s ({time.perf_counter() - t0:.0f} s elapsed)",
                    )
    out = [d.write_results() for d in dirs]
    if summary:
        from mpen.experiments.results import print_summary

        for doc, rows in out:
            print_summary(rows, doc["wall_seconds"], Console())
    return out


def run(cfg, out: Path, **kw) -> dict:
    """One run (see :func:`run_many`); returns its results document."""
    return run_many([(cfg, Path(out))], **kw)[0][0]
