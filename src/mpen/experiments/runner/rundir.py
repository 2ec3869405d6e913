"""A run's output directory: its identity (``run.json``), a file per finished task, the assembled results.

A run's trials are cut into fixed **chunks** of consecutive seeds (``chunk`` trials each, the last one
shorter); one chunk of one condition is one :class:`Task`. The chunks depend only on the configuration and
``chunk``, never on the executor or the worker count (a trial's result is not bitwise independent of its
batch partners: the MPEN's training agrees only to float rounding between batch compositions).

Output directory (``out``)::

    run.json                         format, configuration and chunk: the identity of the run
    trials/<condition>/seeds-A-B.json  one file per finished task, written atomically
    results.json curves.csv summary.json figure.png   assembled from the trial files at the end

Settings that change a trial's result (everything except ``conditions``, ``trials`` and ``seed``, which only
choose which trials to run) must match ``run.json``, else the run is refused (``RunDirError``) unless
``overwrite``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpen.deploy.files import write_atomically
from mpen.dotted import added_keys
from mpen.experiments.config import ExperimentConfig
from mpen.provenance import provenance

RUN_FORMAT = "mpen-run"
TRIALS_FORMAT = "mpen-trials"
VERSION = 1
DEFAULT_CHUNK = 5
SELECTION = ("conditions", "trials", "seed")  # which trials to run; everything else defines a trial
PRESENTATION = ("preset", "axis")  # how the settings were named and the results are shown (not a trial's)
# settings added later (marked ``added("run")``), by dotted key: at these values (as JSON has them) the
# same as not recorded, so run directories from before they existed resume
LATER_DEFAULTS: dict[str, Any] = added_keys(ExperimentConfig(), "run")
OUTPUTS = ("results.json", "curves.csv", "summary.json", "figure.png", "state_r2.png")


class RunDirError(ValueError):
    """An output directory that cannot be used for this run (one-line message)."""


@dataclass(frozen=True)
class Task:
    condition: str
    seeds: tuple[int, ...]

    @property
    def name(self) -> str:
        return f"seeds-{self.seeds[0]}-{self.seeds[-1]}"


def trials_problem(doc: dict, task: Task) -> str | None:
    """Why a task file's trials cannot be the results of ``task``, or None: one record per seed, in order,
    each with its seed, a curve of points (transitions and balanced steps as numbers) and a solved_at that
    is a count or null, and the task's seconds a number."""
    trials = doc.get("trials")
    if not isinstance(trials, list) or len(trials) != len(task.seeds):
        return f"not one trial record per seed of {task.name}"
    if isinstance(doc.get("seconds"), bool) or not isinstance(doc.get("seconds"), int | float):
        return "its seconds are not a number"
    for trial, seed in zip(trials, task.seeds, strict=True):
        if not isinstance(trial, dict) or trial.get("seed") != seed:
            return f"the record of seed {seed} is not one"
        curve = trial.get("curve")
        points = curve if isinstance(curve, list) else [None]
        for point in points:
            if not isinstance(point, dict) or not all(
                isinstance(point.get(k), int | float) and not isinstance(point.get(k), bool)
                for k in ("transitions", "balanced_mean", "balanced_median", "balanced_min", "solved_runs")
            ):
                return f"the curve of seed {seed} is not a list of curve points"
        solved = trial.get("solved_at")
        if solved is not None and (isinstance(solved, bool) or not isinstance(solved, int)):
            return f"solved_at of seed {seed} is not a transition count"
    return None


def chunk_seeds(seeds: list[int], chunk: int) -> list[tuple[int, ...]]:
    if chunk < 1:
        raise ValueError(f"--chunk must be at least 1, got {chunk}")
    return [tuple(seeds[i : i + chunk]) for i in range(0, len(seeds), chunk)]


def _deciding(config: dict) -> dict:
    """The part of a configuration (as a dict) that decides a trial's result, without the later settings at
    their defaults (:data:`LATER_DEFAULTS`)."""
    out = plain({k: v for k, v in config.items() if k not in SELECTION + PRESENTATION})
    for key, default in LATER_DEFAULTS.items():
        *parents, leaf = key.split(".")
        section = out
        for name in parents:
            section = section.get(name) if isinstance(section, dict) else None
        if isinstance(section, dict) and leaf in section and section[leaf] == default:
            del section[leaf]
    return out


def trial_settings(cfg) -> dict:
    """The part of the configuration that decides a trial's result."""
    return _deciding(cfg.to_dict())


def settings_digest(cfg, chunk: int) -> str:
    text = json.dumps({"settings": trial_settings(cfg), "chunk": chunk}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def plain(doc: Any) -> Any:
    """JSON round trip: tuples become lists, as they are in the files."""
    return json.loads(json.dumps(doc))


class RunDir:
    """One run's output directory: its identity, its finished tasks, and the assembled results."""

    def __init__(self, out: Path, cfg, chunk: int = DEFAULT_CHUNK):
        self.out, self.cfg, self.chunk = Path(out), cfg, chunk
        self.digest = settings_digest(cfg, chunk)
        self.tasks = [Task(c, s) for c in cfg.conditions for s in chunk_seeds(cfg.seeds, chunk)]

    # ---------------------------------------------------------------------------------- identity
    def check(self, overwrite: bool = False) -> None:
        """Refuse a directory of another run (or not of a run at all) unless ``overwrite``; writes nothing."""
        out = self.out
        if out.exists() and not out.is_dir():
            raise RunDirError(f"--out {out} exists and is not a directory")
        if overwrite or not out.is_dir() or not any(out.iterdir()):
            return
        marker = out / "run.json"
        if not marker.exists():
            raise RunDirError(
                f"--out {out} is a non-empty directory without run.json (not a resumable mpen run); "
                "use another directory or --overwrite"
            )
        try:
            doc = json.loads(marker.read_text())
            ok = doc.get("format") == RUN_FORMAT and doc.get("version") == VERSION
        except (OSError, ValueError, AttributeError):
            ok = False
        if not ok:
            raise RunDirError(
                f"{marker} is not a version-{VERSION} mpen run file; use --overwrite to replace"
            )
        old = _deciding(doc.get("config", {}))
        changed = _diff(old, trial_settings(self.cfg))
        if changed:
            shown = ", ".join(changed[:4]) + (f" and {len(changed) - 4} more" if len(changed) > 4 else "")
            raise RunDirError(
                f"--out {out} holds a run with other settings ({shown} changed); "
                "use another directory or --overwrite to discard it"
            )
        self.pending()  # a damaged file of a finished task is refused now, before anything is written

    def prepare(self, overwrite: bool = False) -> None:
        """Check, then (with ``overwrite``) discard the previous run's files, and write run.json."""
        self.check(overwrite)
        if overwrite:
            shutil.rmtree(self.out / "trials", ignore_errors=True)
            for name in (*OUTPUTS, "run.json"):
                (self.out / name).unlink(missing_ok=True)
        for stale in (self.out / "trials").glob("*/.seeds-*"):  # temporaries of a killed write
            stale.unlink(missing_ok=True)
        doc = {"format": RUN_FORMAT, "version": VERSION, "config": self.cfg.to_dict(), "chunk": self.chunk}
        doc["provenance"] = provenance(jax=False)  # the devices come from the tasks (write_results)
        earlier = self._earlier_provenance(doc["provenance"])
        if earlier:
            doc["earlier_provenance"] = earlier
        write_atomically(self.out / "run.json", json.dumps(doc, indent=1, default=list))

    def _earlier_provenance(self, now: dict) -> list[dict]:
        """The provenance of the runs this directory resumes, when their code or packages differ from now."""
        try:
            old = json.loads((self.out / "run.json").read_text())
        except (OSError, ValueError):
            return []
        if not isinstance(old, dict):
            return []
        earlier = list(old.get("earlier_provenance", []))
        prev = old.get("provenance")
        same = ("mpen", "git", "packages", "python", "platform", "cpu")
        if isinstance(prev, dict) and any(prev.get(k) != now.get(k) for k in same):
            earlier.append(prev)
        return earlier

    # ---------------------------------------------------------------------------------- tasks
    def path(self, task: Task) -> Path:
        return self.out / "trials" / task.condition / f"{task.name}.json"

    def load(self, task: Task) -> dict | None:
        """The finished task's file, or None if it is missing or belongs to other settings."""
        try:
            doc = json.loads(self.path(task).read_text())
        except (OSError, ValueError):
            return None
        if (
            not isinstance(doc, dict)
            or doc.get("format") != TRIALS_FORMAT
            or doc.get("digest") != self.digest
            or doc.get("condition") != task.condition
            or doc.get("seeds") != list(task.seeds)
        ):
            return None
        why = trials_problem(doc, task)
        if why is not None:  # our own file, of these settings, changed since it was written
            raise RunDirError(
                f"{self.path(task)}: this finished task's file is damaged ({why}); delete it to run the task "
                "again, or use --overwrite"
            )
        return doc

    def pending(self) -> list[Task]:
        return [t for t in self.tasks if self.load(t) is None]

    def save(self, task: Task, result: dict) -> None:
        doc = {
            "format": TRIALS_FORMAT,
            "version": VERSION,
            "digest": self.digest,
            "condition": task.condition,
            "seeds": list(task.seeds),
            "seconds": result["seconds"],
            "trials": result["trials"],
        }
        if "provenance" in result:
            doc["provenance"] = result["provenance"]
        write_atomically(self.path(task), json.dumps(doc, indent=1))

    # ---------------------------------------------------------------------------------- results
    def assemble(self) -> dict:
        """The results document from the trial files (every task must be finished)."""
        from mpen.experiments.config import condition_settings

        doc: dict = {"config": plain(self.cfg.to_dict()), "chunk": self.chunk, "conditions": {}}
        doc["wall_seconds"] = {}
        for name in self.cfg.conditions:
            trials, seconds = [], 0.0
            for task in (t for t in self.tasks if t.condition == name):
                part = self.load(task)
                if part is None:
                    raise RuntimeError(f"task {name} {task.name} is not finished")
                trials += part["trials"]
                seconds += part["seconds"]
            doc["conditions"][name] = {"trials": trials}
            own = condition_settings(self.cfg, name)
            if own:  # what this condition ran with beyond the run's settings
                doc["conditions"][name]["settings"] = own
            doc["wall_seconds"][name] = seconds  # summed over its tasks (parallel workers overlap)
        return doc

    def write_results(self) -> tuple[dict, list[dict]]:
        """Write the results files, and into run.json's provenance the JAX devices the tasks ran on."""
        from mpen.experiments.results import write_all

        doc = self.assemble()
        rows = write_all(self.out, doc, self.cfg.protocol.eval_cap, self.cfg.axis)
        self._record_devices()
        return doc, rows

    def _record_devices(self) -> None:
        devices: list = []
        for task in self.tasks:
            seen = ((self.load(task) or {}).get("provenance") or {}).get("jax")
            if seen is not None and seen not in devices:
                devices.append(seen)
        run = json.loads((self.out / "run.json").read_text())
        run.setdefault("provenance", {})["jax"] = devices
        write_atomically(self.out / "run.json", json.dumps(run, indent=1))
