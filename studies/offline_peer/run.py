"""From a plant's log to a policy, mpen against d3rlpy on the same logs (issue 39), measured on the plant.

    python studies/offline_peer/run.py --out runs/offline-dev --seeds 5000,5001 --kinds random,pd,pd-d16
    python studies/offline_peer/run.py --out runs/offline-dev --report        # results.json and table.md

For every log (``logs.py``: a kind and a seed, 25,000 rows) it runs, each as one resumable cell
(``OUT/cells/LOG/NAME.json``, skipped when there):

- ``behaviour``: the logging controller itself on the plant (the random actions, or the PD rule with its
  random actions), the row to beat;
- every mpen variant of :data:`MPEN_VARIANTS`: ``mpen fit`` + ``mpen plan`` on the log as a user runs them
  (the command line, the failure column named), then the policy directory on the plant;
- every d3rlpy algorithm and frame stack of ``--d3rlpy`` and ``--stacks`` (``d3rlpy_run.py`` in its own
  virtual environment, ``venv.sh``; left out with ``--d3rlpy ''``).

Every policy is measured the same way: ``--runs`` greedy runs on the partially observed cart-pole (and the
log's distractors) from fresh starts, capped at ``--cap`` balanced steps (``mpen.data.simulate.
balanced_steps``, with a seed of its own per log that no log or fit uses).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from logs import KINDS, TRANSITIONS, obs_columns, write_log
from per_log import run_per_log, without

from mpen.data.simulate import balanced_steps, pd_action
from mpen.deploy.files import write_atomically
from mpen.deploy.policy import load_policy

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
EVAL_SEED_OFFSET = 7_919  # the plant runs' seed: the log's seed plus this (no log or fit draws from it)
COLUMNS = ["--action", "action", "--reward", "reward", "--episode", "episode", "--time", "t"]
COLUMNS += ["--terminal", "terminal"]
PAPER = ["--preset", "default"]  # the paper's network: fit's default for a log with failures is the regulator
# name -> (mpen fit options, mpen plan options): the defaults first, then the documented variants
MPEN_VARIANTS: dict[str, tuple[list[str], list[str]]] = {
    "mpen defaults": ([], []),  # what fit and plan do with nothing named but the columns
    "mpen table": (PAPER, ["--method", "fixed"]),
    "mpen nfq": (PAPER, ["--method", "nfq"]),
    "mpen mpc": (PAPER, ["--method", "mpc", "--rest-action", "1"]),  # 1: no force
    "mpen lqr (head)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "0.1"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    # the development search on the regulator (documented on the page): a stronger observation head, a
    # shorter window, one-step fits
    "mpen lqr (head 1)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "1"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    "mpen lqr (head 1 regulated)": (  # the head forecasts only the columns the regulator keeps
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "1", "--observation-columns", "x,x_dot,theta"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    "mpen lqr (head 1 regulated patience 60)": (
        [
            *PAPER,
            "--hidden-dim",
            "24",
            "--observation-weight",
            "1",
            "--observation-columns",
            "x,x_dot,theta",
            "--patience",
            "60",
        ],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    "mpen lqr (head 3 regulated)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "3", "--observation-columns", "x,x_dot,theta"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    # the regulator read from the log: the fit's head on the columns the actions move, the regulator on
    # them with Bryson weights from the log's spread, at the log's medians (nothing named but the columns)
    "mpen lqr (auto)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "3", "--observation-columns", "auto"],
        ["--method", "lqr", "--regulate", "auto"],
    ),
    "mpen lqr (head 1 state 8)": (
        [*PAPER, "--hidden-dim", "32", "--state-dim", "8", "--observation-weight", "1"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    "mpen lqr (head past 4)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "0.1", "--past", "4"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
    ),
    "mpen lqr (head one-step)": (
        [*PAPER, "--hidden-dim", "24", "--observation-weight", "0.1"],
        ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10", "--fit-horizon", "1"],
    ),
}
DEFAULT_MPEN = ("mpen defaults", "mpen table", "mpen nfq", "mpen mpc", "mpen lqr (head)")  # without --mpen
D3RLPY_ALGOS = ("DQN", "DoubleDQN", "DiscreteCQL", "DiscreteBCQ")


class Behaviour:
    """The logging controller as a policy on the plant: uniformly random actions, or the PD rule on the
    observed angle with its random actions (``reset``/``act`` as :func:`balanced_steps` steps it)."""

    def __init__(self, kind: str, seed: int):
        self.spec, self.rng = KINDS[kind], np.random.default_rng(seed)
        self.prev: float | None = None

    def reset(self) -> None:
        self.prev = None

    def act(self, observation: np.ndarray) -> int:
        angle = float(observation[2])
        prev, self.prev = (angle if self.prev is None else self.prev), angle
        if self.spec.controller is None or self.rng.random() < self.spec.epsilon:
            return int(self.rng.integers(3))
        return pd_action(angle, prev)


def steps_summary(steps: np.ndarray, cap: int) -> dict:
    steps = [int(s) for s in steps]
    return {
        "steps": steps,
        "median": float(statistics.median(steps)),
        "at_cap": sum(s >= cap for s in steps),
        "runs": len(steps),
    }


def mpen(cmd: list[str], log: Path) -> None:
    """One `mpen` command of the user's path; its messages go to a log file beside the cell."""
    with open(log, "a") as f:
        subprocess.run([sys.executable, "-m", "mpen", *cmd], check=True, stdout=f, stderr=f, cwd=ROOT)


def model_tag(fit_opts: list[str]) -> str:
    """The name of a fit's model directory in a log's cells (variants with the same fit share the model):
    after ``--preset default`` its other options (so that the paper's network keeps the directory it had
    when it was fit's default, ``model-default``), else ``auto`` (fit's own preset) and the options."""
    if fit_opts[: len(PAPER)] == PAPER:
        return "-".join(fit_opts[len(PAPER) :]).replace("--", "") or "default"
    return "-".join(["auto", *fit_opts]).replace("--", "")


def policy_dir(name: str) -> str:
    """The policy directory of the mpen variant ``name`` in a log's cells."""
    return "policy-" + name.replace(" ", "-").replace("(", "").replace(")", "")


def run_mpen(name: str, data: Path, kind: str, work: Path, args) -> dict:
    fit_opts, plan_opts = MPEN_VARIANTS[name]
    fit_opts = fit_opts + args.fit_extra.split()
    model = work / f"model-{model_tag(fit_opts)}"
    policy = work / policy_dir(name)
    t0 = time.time()
    if not (model / "config.json").exists():
        fit = ["fit", "--data", data, "--obs", ",".join(obs_columns(kind)), *COLUMNS, *fit_opts]
        mpen([*fit, "--out", model], work / "mpen.log")
    t1 = time.time()
    shutil.rmtree(policy, ignore_errors=True)  # left by an interrupted cell (plan refuses to replace it)
    mpen(["plan", "--data", data, "--model", model, *plan_opts, "--out", policy], work / "mpen.log")
    t2 = time.time()
    steps = evaluate(load_policy(policy), kind, args)
    return {"fit_s": t1 - t0, "plan_s": t2 - t1, "eval_s": time.time() - t2, **steps_summary(steps, args.cap)}


def evaluate(policy, kind: str, args) -> np.ndarray:
    return balanced_steps(
        policy,
        args.runs,
        args.cap,
        seed=args.log_seed + EVAL_SEED_OFFSET,
        distractors=KINDS[kind].distractors,
    )


def run_d3rlpy(algo: str, stack: int, data: Path, kind: str, out: Path, args, extra: tuple = ()) -> dict:
    """``d3rlpy_run.py`` on one log in its own environment (``extra``: more of its options); its JSON."""
    python = subprocess.run([HERE / "venv.sh"], capture_output=True, text=True, check=True).stdout.strip()
    cmd = [
        python,
        HERE / "d3rlpy_run.py",
        "--data",
        data,
        "--obs",
        ",".join(obs_columns(kind)),
        "--algo",
        algo,
    ]
    cmd += ["--stack", stack, "--steps", args.d3rlpy_steps, "--runs", args.runs, "--cap", args.cap]
    cmd += ["--seed", args.log_seed, "--eval-seed", args.log_seed + EVAL_SEED_OFFSET]
    cmd += ["--distractors", KINDS[kind].distractors, "--out", out, *extra]
    with open(out.with_suffix(".log"), "w") as f:
        subprocess.run([str(c) for c in cmd], check=True, stdout=f, stderr=f, cwd=ROOT)
    return json.loads(out.read_text())


def d3rlpy_method(algo: str, stack: int) -> str:
    """The name of a d3rlpy policy in the study's cells and tables."""
    return f"d3rlpy {algo} k={stack}"


def cells(args) -> list[tuple[str, str]]:
    """(cell name, what) of one log, in the order they run."""
    out = [("behaviour", "behaviour")] + [(n, "mpen") for n in args.mpen]
    return out + [(d3rlpy_method(a, k), "d3rlpy") for a in args.d3rlpy for k in args.stacks]


def run_log(kind: str, seed: int, args) -> None:
    log_dir = args.out / "cells" / f"{kind}-{seed}"
    log_dir.mkdir(parents=True, exist_ok=True)
    data = write_log(kind, seed, args.out / "logs" / f"{kind}-{seed}.csv", args.transitions)
    args.log_seed = seed
    for name, what in cells(args):
        path = log_dir / (name.replace(" ", "_").replace("=", "") + ".json")
        if path.exists():
            continue
        print(f"offline_peer: {kind}-{seed}: {name}", file=sys.stderr, flush=True)
        t0 = time.time()
        if what == "behaviour":
            steps = evaluate(Behaviour(kind, seed + EVAL_SEED_OFFSET + 1), kind, args)
            cell = {"eval_s": time.time() - t0, **steps_summary(steps, args.cap)}
        elif what == "mpen":
            cell = run_mpen(name, data, kind, log_dir, args)
        else:
            algo, k = name.split()[1], int(name.split("k=")[1])
            cell = run_d3rlpy(algo, k, data, kind, path.with_name(path.stem + "-raw.json"), args)
        cell |= {"log": f"{kind}-{seed}", "kind": kind, "seed": seed, "method": name}
        write_atomically(path, json.dumps(cell, indent=1) + "\n")


def _order(method: str) -> tuple:
    """The table's rows: the logging controller, mpen's variants, then d3rlpy's algorithms by frame stack."""
    if method == "behaviour":
        return (0,)
    if method in MPEN_VARIANTS:
        return (1, list(MPEN_VARIANTS).index(method))
    algo, k = method.split()[1], int(method.split("k=")[1])
    return (2, D3RLPY_ALGOS.index(algo) if algo in D3RLPY_ALGOS else len(D3RLPY_ALGOS), k)


def report(out: Path) -> str:
    """results.json (every cell) and table.md: per log kind and method, the median over logs of the
    policies' median balanced steps, and of all their plant runs how many balanced to the cap."""
    rows = [
        json.loads(p.read_text()) for p in sorted((out / "cells").glob("*/*.json")) if "-raw" not in p.name
    ]
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    kinds = sorted({r["kind"] for r in rows})
    methods = sorted({r["method"] for r in rows}, key=_order)
    lines = ["| method | " + " | ".join(kinds) + " |", "|---" * (len(kinds) + 1) + "|"]
    for m in methods:
        parts = []
        for k in kinds:
            got = [r for r in rows if r["method"] == m and r["kind"] == k]
            if not got:
                parts.append("")
                continue
            med = statistics.median(r["median"] for r in got)
            at_cap, runs = sum(r["at_cap"] for r in got), sum(r["runs"] for r in got)
            logs = f"{len(got)} logs, " if len(got) > 1 else ""
            parts.append(f"{med:,.0f} ({logs}{at_cap}/{runs} runs at cap)")
        lines.append(f"| {m} | " + " | ".join(parts) + " |")
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seeds", default="5000", help="log seeds, comma-separated")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"log kinds ({', '.join(KINDS)})")
    p.add_argument("--mpen", default=",".join(DEFAULT_MPEN), help="mpen variants (MPEN_VARIANTS)")
    p.add_argument("--d3rlpy", default=",".join(D3RLPY_ALGOS), help="d3rlpy algorithms ('' for none)")
    p.add_argument("--stacks", default="1,2,4", help="d3rlpy frame stacks k")
    p.add_argument("--d3rlpy-steps", type=int, default=20_000, help="d3rlpy gradient steps")
    p.add_argument("--runs", type=int, default=20, help="greedy runs per policy on the plant")
    p.add_argument("--cap", type=int, default=100_000, help="balanced steps that count as solved")
    p.add_argument("--transitions", type=int, default=TRANSITIONS, help="rows per log")
    p.add_argument("--fit-extra", default="", help="options added to every mpen fit (e.g. for a quick try)")
    p.add_argument("--report", action="store_true", help="only write results.json and table.md")
    p.add_argument("--workers", type=int, default=1, help="logs at a time, each in its own process")
    args = p.parse_args(argv)
    if not args.report:
        args.mpen = [m for m in args.mpen.split(",") if m]
        args.d3rlpy = [a for a in args.d3rlpy.split(",") if a]
        args.stacks = [int(k) for k in args.stacks.split(",") if k]
        unknown = [m for m in args.mpen if m not in MPEN_VARIANTS] + [
            a for a in args.d3rlpy if a not in D3RLPY_ALGOS
        ]
        unknown += [k for k in args.kinds.split(",") if k not in KINDS]
        if unknown:
            p.error(f"unknown {', '.join(unknown)}")
        logs = [(kind, int(s)) for s in args.seeds.split(",") for kind in args.kinds.split(",")]
        if args.workers > 1 and len(logs) > 1:
            base = without(sys.argv[1:] if argv is None else argv, "--seeds", "--kinds", "--workers")
            run_per_log(
                Path(__file__), base, [["--seeds", str(s), "--kinds", k] for k, s in logs], args.workers
            )
        else:
            for kind, seed in logs:
                run_log(kind, seed, args)
    print(report(args.out), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
