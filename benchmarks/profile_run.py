"""Where the wall time of a `mpen reproduce` task goes, stage by stage (run on demand).

    python benchmarks/profile_run.py --condition mpen-nfq --preset recommended --trials 5 \
        --set protocol.budget=20000 --out runs/profile/mpen-nfq.json

Runs one task (the given trials of one condition, stepped together as `mpen reproduce` steps a chunk) in this
process, with a timer around each stage of the pipeline: the network's first data, windows, first training,
retraining (the closed loop), re-encoding the records, the state diagnostics, exploration (acting with
recall), fitted Q iteration, grids and policy iteration, the deployment rule, greedy evaluation, and
writing the results. JAX dispatches asynchronously, so every timed call waits for its outputs. Times are
exclusive (a stage called inside another counts for itself only; the first data's exploration counts as
first data), and the compile time XLA reports while a stage runs is shown beside it. The evaluations run at
their curve points (``--overlap``: in a thread beside the learning, as `mpen reproduce` runs them, and then
shown apart). What no stage holds
(the protocol's bookkeeping: records, concatenations, stacking the agents) is "other". The results are
those of the untimed run: the timers only wait.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import jax

# (stage, module, attribute): a module-level name or Class.method, patched where the pipeline looks it up
STAGES: list[tuple[str, str, str]] = [
    ("first data", "mpen.experiments.conditions.mpen_state", "initial_rollouts"),
    ("windows", "mpen.experiments.conditions.mpen_state", "windows_for"),
    ("windows", "mpen.experiments.closed_loop", "windows_for"),
    ("network training", "mpen.experiments.conditions.mpen_state", "train_mpens"),
    ("retraining", "mpen.experiments.closed_loop", "train_mpens"),
    ("re-encoding", "mpen.experiments.conditions.mpen_state", "encode_windows"),
    ("state diagnostics", "mpen.experiments.closed_loop", "StateLog.record"),
    ("exploration (acting, recall)", "mpen.experiments.agent", "explore"),
    ("fitted Q iteration", "mpen.rl.nfq", "fit_q"),
    ("grids", "mpen.experiments.protocol", "fit_grid"),
    ("policy iteration", "mpen.experiments.protocol", "plan_table"),
    ("deployment rule", "mpen.experiments.protocol", "Deployment.choose"),
    ("greedy evaluation", "mpen.experiments.agent", "evaluate"),
]
OPAQUE = {"first data"}  # stages whose inner timed calls count for them


class Profiler:
    """Exclusive wall time and XLA compile time per stage. A stage timed in another thread than the main one
    (the protocol's evaluations beside the learning, with ``--overlap``) is named "NAME (beside)": its time
    overlaps the main thread's, which alone adds up to the wall time."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.compile: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.local = threading.local()
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    @property
    def stack(self) -> list[list]:  # per thread: [stage, start, time spent in children]
        if not hasattr(self.local, "stack"):
            self.local.stack = []
        return self.local.stack

    def _on_event(self, event: str, seconds: float, **_) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            self.compile[self.stack[-1][0] if self.stack else "other"] += seconds

    @contextmanager
    def stage(self, name: str):
        if self.stack and self.stack[-1][0] in OPAQUE:
            yield
            return
        if threading.current_thread() is not threading.main_thread():
            name = f"{name} (beside)"
        entry = [name, time.perf_counter(), 0.0]
        self.stack.append(entry)
        try:
            yield
        finally:
            self.stack.pop()
            spent = time.perf_counter() - entry[1]
            self.seconds[name] += spent - entry[2]
            self.calls[name] += 1
            if self.stack:
                self.stack[-1][2] += spent

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            with self.stage(name):
                return jax.block_until_ready(fn(*args, **kwargs))

        timed.__wrapped__ = fn
        return timed

    def install(self) -> None:
        import importlib

        for name, module, attr in STAGES:
            mod = importlib.import_module(module)
            owner, _, method = attr.rpartition(".")
            target = getattr(mod, owner) if owner else mod
            setattr(target, method or attr, self.wrap(name, getattr(target, method or attr)))


def table(prof: Profiler, total: float) -> list[dict]:
    beside = [s for s in prof.seconds if s.endswith("(beside)")]
    rows = [
        {
            "stage": s,
            "seconds": prof.seconds[s],
            "share": prof.seconds[s] / total,
            "compile_seconds": prof.compile.get(s, 0.0),
            "calls": prof.calls[s],
        }
        for s in prof.seconds
    ]
    rest = total - sum(v for s, v in prof.seconds.items() if s not in beside)
    other = prof.compile.get("other", 0.0)
    rows.append(
        {"stage": "other", "seconds": rest, "share": rest / total, "compile_seconds": other, "calls": 0}
    )
    return sorted(rows, key=lambda r: -r["seconds"])


def markdown(paths: list[str]) -> str:
    """One table of several profiles (their JSON files): a column per profile, a row per stage."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    order = sorted({r["stage"] for d in docs for r in d["stages"]}, key=lambda s: (s == "other", s))
    head = [f"{d['condition']} ({d['preset']}), {d['trials']} trials" for d in docs]
    lines = ["| stage | " + " | ".join(head) + " |", "|---" * (len(docs) + 1) + "|"]
    for stage in order:
        cells = []
        for d in docs:
            r = next((r for r in d["stages"] if r["stage"] == stage), None)
            cells.append(f"{r['seconds']:,.0f} s ({100 * r['share']:.1f} %)" if r else "-")
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    walls = [f"**{d['wall_seconds']:,.0f} s** ({d['load_before']:.1f}-{d['load_after']:.1f})" for d in docs]
    lines.append("| **wall time** (load before-after) | " + " | ".join(walls) + " |")
    lines.append("| of it compiling | " + " | ".join(f"{d['compile_seconds']:,.0f} s" for d in docs) + " |")
    lines.append("| settings | " + " | ".join(", ".join(d["sets"]) or "-" for d in docs) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--condition", default="mpen-nfq")
    p.add_argument("--preset", default="recommended")
    p.add_argument("--trials", type=int, default=5, help="trials in the task (a reproduce chunk: 5)")
    p.add_argument("--seed", type=int, default=1000, help="first trial seed (development seeds)")
    p.add_argument("--quick", action="store_true", help="mpen reproduce --quick's reductions")
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE, as reproduce --set")
    p.add_argument(
        "--overlap",
        action="store_true",
        help="evaluate beside the learning, as mpen reproduce does (default: at each point, so that the "
        "shares add up to the wall time)",
    )
    p.add_argument("--out", help="write the JSON here")
    p.add_argument("--markdown", nargs="+", metavar="JSON", help="print a table of these profiles (no run)")
    args = p.parse_args()
    if args.markdown:
        print(markdown(args.markdown), end="")
        return
    from mpen.experiments import protocol

    protocol.OVERLAP_EVALUATION = args.overlap

    from mpen.experiments.config import ExperimentConfig, override
    from mpen.experiments.presets import apply_preset
    from mpen.experiments.presets import quick as make_quick

    cfg = apply_preset(ExperimentConfig(), args.preset)
    if args.quick:
        cfg = make_quick(cfg)
    cfg = override(cfg, "conditions", args.condition)
    cfg = override(cfg, "trials", str(args.trials))
    cfg = override(cfg, "seed", str(args.seed))
    for item in args.sets:
        key, _, value = item.partition("=")
        cfg = override(cfg, key, value)

    prof = Profiler()
    prof.install()
    from mpen.experiments.conditions import run_condition
    from mpen.experiments.runner.rundir import plain

    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    results = run_condition(args.condition, cfg.seeds, cfg)
    with prof.stage("writing results"):
        text = json.dumps(plain([r.to_dict() for r in results]))
        Path(os.devnull).write_text(text)
    total = time.perf_counter() - t0
    rows = table(prof, total)
    solved = [r.solved_at for r in results]
    report = {
        "condition": args.condition,
        "preset": args.preset,
        "trials": args.trials,
        "seed": args.seed,
        "sets": args.sets,
        "quick": args.quick,
        "overlap": args.overlap,
        "wall_seconds": total,
        "compile_seconds": sum(prof.compile.values()),
        "load_before": load,
        "load_after": os.getloadavg()[0],
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__},
        "solved_at": solved,
        "stages": rows,
    }
    print(f"{args.condition} ({args.preset}), {args.trials} trials: {total:.1f} s", file=sys.stderr)
    for r in rows:
        print(
            f"  {r['stage']:<30} {r['seconds']:8.1f} s {100 * r['share']:5.1f} %"
            f"  (compile {r['compile_seconds']:.1f} s, {r['calls']} calls)",
            file=sys.stderr,
        )
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
