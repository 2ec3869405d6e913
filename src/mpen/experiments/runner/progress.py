"""Progress of a run while its tasks compute: what each task does, written by the task, read by the driver.

A task (in this process, a worker process or a local Ray worker) reports through a :class:`TaskProgress`:
the training epoch of its networks or the curve point it has reached, with the balanced steps so far. It
writes them to a small JSON file in a folder the driver made (at most once a second, atomically). The
driver's :class:`Reporter` reads the folder and shows it: on a terminal as a rich progress bar, otherwise
(stderr to a file or a pipe) as plain lines, one when something changed but at most one every
``MPEN_PROGRESS_SECONDS`` (default 10) seconds, and at least one a minute while anything runs. A task on a
remote Ray cluster writes where the driver cannot read: its progress shows only when it finishes.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpen.deploy.files import write_atomically

HEARTBEAT_SECONDS = 60.0  # a line at least this often while a task runs, changed or not
WRITE_SECONDS = 1.0  # a task writes its state at most this often (curve points always)


def report_seconds() -> float:
    """The least time between two progress lines (``MPEN_PROGRESS_SECONDS``, default 10; 0: every line)."""
    try:
        value = float(os.environ.get("MPEN_PROGRESS_SECONDS", "10"))
    except ValueError:
        return 10.0
    return min(max(value, 0.0), HEARTBEAT_SECONDS) if value == value else 10.0


class TaskProgress:
    """The ``progress(stage, info)`` of one task (see :data:`mpen.experiments.conditions.base.Progress`),
    kept as a JSON file ``path``: the task's condition and seeds, its stage ("training" or "curve"), the
    epoch of its networks (and how many still train), or its transitions so far, the median over trials of
    the balanced steps' median and how many trials are solved at the newest curve point."""

    def __init__(
        self,
        path: Path,
        condition: str,
        seeds: tuple[int, ...],
        budget: int,
        max_epochs: int,
        training_share: float = 0.0,
        retrain_epochs: int = 0,
    ):
        self.path = Path(path)
        self.state: dict[str, Any] = {
            "condition": condition,
            "seeds": [int(seeds[0]), int(seeds[-1])],
            "trials": len(seeds),
            "budget": int(budget),
            "max_epochs": int(max_epochs),
            "retrain_epochs": int(retrain_epochs),
            "training_share": float(training_share),
            "stage": "starting",
        }
        self.written = 0.0
        self._write()

    def __call__(self, stage: str, info: dict) -> None:
        if stage == "epoch":  # after a curve point: a retraining (the closed loop), at the curve's place
            active = np.asarray(info.get("active", []), bool)
            stage_name = "retraining" if "transitions" in self.state else "training"
            self.state |= {"stage": stage_name, "epoch": int(info["epoch"]) + 1, "active": int(active.sum())}
        elif stage == "point":
            self.state |= {"stage": "curve", "transitions": int(info["transitions"])}
            for k in ("balanced_median", "solved"):
                if k in info:
                    self.state[k] = info[k]
        else:
            return
        if stage == "point" or time.monotonic() - self.written >= WRITE_SECONDS:
            self._write()

    def _write(self) -> None:
        self.state["time"] = time.time()
        with contextlib.suppress(OSError):  # a courtesy: a full or vanished folder must not stop the task
            write_atomically(self.path, json.dumps(self.state).encode())
        self.written = time.monotonic()


def describe(state: dict) -> str:
    """One task's state in a few words, e.g. ``mpen 0-4: 12,000/50,000 transitions, median 310 steps, 1/5
    solved``."""
    name = f"{state['condition']} {state['seeds'][0]}-{state['seeds'][1]}"
    if state.get("stage") == "training":
        return f"{name}: training epoch {state['epoch']}/{state['max_epochs']} ({state['active']} networks)"
    if state.get("stage") == "retraining":
        cap = state.get("retrain_epochs") or state["max_epochs"]
        return (
            f"{name}: retraining at {state['transitions']:,}/{state['budget']:,} transitions, epoch "
            f"{state['epoch']}/{cap} ({state['active']} networks)"
        )
    if state.get("stage") == "curve":
        text = f"{name}: {state['transitions']:,}/{state['budget']:,} transitions"
        if "balanced_median" in state:
            median, solved = state["balanced_median"], state["solved"]
            text += f", median {median:,.0f} steps, {solved}/{state['trials']} solved"
        return text
    return f"{name}: starting"


def fraction(state: dict) -> float:
    """How far a task is, 0..1: its networks' first training counts as ``training_share`` of the task (by
    epochs), the rest by transitions."""
    share = state.get("training_share", 0.0)
    if state.get("stage") in ("curve", "retraining") and state.get("budget"):
        return share + (1 - share) * min(1.0, state["transitions"] / state["budget"])
    if state.get("stage") == "training" and state.get("max_epochs"):
        return share * min(1.0, state["epoch"] / state["max_epochs"])
    return 0.0


@dataclass
class Reporter:
    """The driver's view of the tasks in flight (their files in ``folder``) and of those finished.

    ``console``: a rich console; a terminal gets a progress bar, anything else plain lines (see the module
    docstring); ``quiet``: nothing is shown."""

    folder: Path
    total: int
    console: Any = None
    quiet: bool = False
    finished: int = 0
    started: float = field(default_factory=time.monotonic)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _last_line: str = ""
    _last_time: float = 0.0
    _bar: Any = None
    _bar_task: Any = None

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def states(self) -> list[dict]:
        out = []
        for p in sorted(self.folder.glob("*.json")):
            try:
                out.append(json.loads(p.read_text()))
            except (OSError, ValueError):  # being replaced right now: next time
                continue
        return out

    def line(self) -> str:
        running = self.states()
        done = self.finished + sum(fraction(s) for s in running)
        elapsed = time.monotonic() - self.started
        parts = [f"{self.finished}/{self.total} tasks done"] + [describe(s) for s in running]
        text = "; ".join(parts) + f"; {elapsed:.0f} s elapsed"
        if self.total and 0.02 <= done / self.total < 1:
            left = elapsed * (self.total - done) / done
            text += f", about {left:.0f} s left"
        return text

    def task_done(self, key: str, message: str) -> None:
        """A task finished: its file goes, and the message is shown."""
        self.finished += 1
        self.path(key).unlink(missing_ok=True)
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.console.print(message)
            self._bar.update(self._bar_task, completed=self.finished)
        else:
            self._print(message)

    def _print(self, text: str) -> None:
        if self.console is not None:
            self.console.print(text, highlight=False, markup=False, soft_wrap=True)
        else:
            print(text, file=sys.stderr, flush=True)

    def _tick(self) -> None:
        text = self.line()
        now = time.monotonic()
        if self._bar is not None:
            running = [describe(s) for s in self.states()]
            done = self.finished + sum(fraction(s) for s in self.states())
            self._bar.update(self._bar_task, completed=done, description="; ".join(running) or "tasks")
            return
        changed = text.split("; ")[:-1] != self._last_line.split("; ")[:-1]
        wait = report_seconds() if changed else HEARTBEAT_SECONDS
        if now - self._last_time >= wait:
            self._print(f"progress: {text}")
            self._last_line, self._last_time = text, now

    def _loop(self) -> None:
        while not self._stop.wait(min(max(report_seconds(), 0.05), 1.0)):
            self._tick()

    def __enter__(self) -> Reporter:
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.quiet:
            return self
        terminal = self.console is not None and self.console.is_terminal
        if terminal:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed:.1f}/{task.total} tasks"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
                transient=True,
            )
            self._bar.start()
            self._bar_task = self._bar.add_task("tasks", total=self.total)
        self._last_time = time.monotonic()  # the driver's own first line was just printed
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._bar is not None:
            self._bar.stop()
