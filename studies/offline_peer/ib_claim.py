"""The offline study on the Industrial Benchmark, as the script of a pre-registered claim: per fresh log,
the policy of mpen's defaults against d3rlpy's continuous-action algorithms and the log's own behaviour,
each trained on the same log and measured on the same plant episodes.

    python studies/offline_peer/ib_claim.py --seeds 7400-7401 --kinds random,mixed --out RUN
    python studies/offline_peer/ib_claim.py --seeds 1 --kinds mixed --d3rlpy CQL:1,IQL:1 --out RUN

The logs (one per kind and seed, ``mpen simulate --plant ib --setpoint 10,50,90 --episodes E --max-steps
1000``): ``random``, uniformly random actions; ``mixed``, the steerings held (action 0) with probability
0.5 and moved at random otherwise (``--action 0,0,0 --epsilon 0.5``). mpen: ``mpen fit`` and ``mpen plan``
with their defaults, given only the column names (each a subprocess, as a user runs them). d3rlpy:
``d3rlpy_ib.py`` per ALGO:K of ``--d3rlpy`` in the virtual environment of ``venv.sh``. Every policy, and
the behaviour the log was made with, runs the episodes of ``ib_policy.py``: 1,000 steps at setpoints 10, 50
and 90, ``reset(seed=100_000 + i)``; a policy's score is its mean reward per step over the three setpoints
(higher is better; the reward is a negative cost).

Per log RUN/cells/KIND-SEED/: ``log.csv``, ``mpen.json``, ``behaviour.json`` and ``d3rlpy_ALGO_kK.json``,
each written once (an interrupted run resumes; a written cell is kept). Then RUN/result.json: per log each
policy's score and its mean per setpoint; over the logs (``shares``, also per kind) the share of logs where
mpen is at least the best d3rlpy policy and above the behaviour, on the score and at every setpoint.
RUN/table.md: the same as a table.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mpen.deploy.files import write_atomically

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "industrial_benchmark"))
from claim import block  # noqa: E402
from ib_fit import COLUMNS  # noqa: E402
from ib_policy import SETPOINTS, run_episodes, summary  # noqa: E402

KINDS = {"random": [], "mixed": ["--action", "0,0,0", "--epsilon", "0.5"]}
D3RLPY = "CQL:1,IQL:1,TD3PlusBC:1"


def mpen_cli(*args: str) -> str:
    """``mpen ARGS`` in a fresh process; its stderr (the lines that say what a default chose)."""
    done = subprocess.run([sys.executable, "-m", "mpen", *args], capture_output=True, text=True)
    if done.returncode != 0:
        what = " ".join(args[:3])
        raise SystemExit(f"ib_claim.py: mpen {what} ... exited {done.returncode}: {done.stderr}")
    return done.stderr


def write(path: Path, doc: dict) -> None:
    write_atomically(path, json.dumps(doc, indent=1) + "\n")


def scores(make_at: Callable[[float], Callable], episodes: int, steps: int) -> dict:
    """Per setpoint p, the summary of ``run_episodes`` with ``make_at(p)``'s controllers; ``mean``: the
    mean over the setpoints."""
    rows = {f"{p:g}": summary(run_episodes(make_at(p), p, episodes, steps)) for p in SETPOINTS}
    return {"setpoints": rows, "mean": float(np.mean([r["mean"] for r in rows.values()]))}


def behaviour(kind: str, setpoint: float, steps: int):
    """The log's behaviour of ``kind`` as episode i's controller at ``setpoint`` (a generator of its own
    per setpoint and episode, none of the log's)."""
    from mpen.data.simulate_ib import behaviour_actions

    held = None if kind == "random" else (0.0, 0.0, 0.0)

    def make(i: int):
        actions = iter(behaviour_actions(np.random.default_rng([int(setpoint), i, 11]), steps, held, 0.5))
        return lambda obs: next(actions)

    return make


def mpen_cell(log: Path, cell: Path, args) -> dict:
    """mpen fit and mpen plan with their defaults on ``log``, the policy on the plant."""
    import mpen

    model, policy_dir = cell / "model", cell / "policy"
    for stale in (model, policy_dir):  # an interrupted cell's (mpen.json is written last)
        shutil.rmtree(stale, ignore_errors=True)
    t0 = time.perf_counter()
    said = mpen_cli("fit", "--data", str(log), *COLUMNS, "--out", str(model), *args.fit_extra)
    t1 = time.perf_counter()
    said += mpen_cli("plan", "--data", str(log), "--model", str(model), *COLUMNS, "--out", str(policy_dir))
    t2 = time.perf_counter()
    policy = mpen.load_policy(policy_dir)

    def deployed(i: int):
        policy.reset()
        return policy.act

    out = scores(lambda p: deployed, args.episodes_per_setpoint, args.episode_steps)
    meta = json.loads((policy_dir / "policy.json").read_text()).get("meta", {})
    return out | {
        "method": meta.get("method"),
        "said": [line for line in said.splitlines() if line.strip()],
        "fit_s": t1 - t0,
        "plan_s": t2 - t1,
        "deploy_s": time.perf_counter() - t2,
    }


def d3rlpy_cell(algo: str, k: int, log: Path, out: Path, args) -> dict:
    """``d3rlpy_ib.py`` for ``algo`` at k stacked frames on ``log`` (its own JSON at ``out``), in the
    environment of ``venv.sh`` (``args.python``)."""
    cmd = [args.python, str(HERE / "d3rlpy_ib.py"), "--data", str(log), "--algo", algo, "--stack", str(k)]
    cmd += ["--steps", str(args.steps), "--episodes-per-setpoint", str(args.episodes_per_setpoint)]
    cmd += ["--episode-steps", str(args.episode_steps), "--out", str(out)]
    said = out.with_suffix(".log")
    with said.open("w") as f:
        if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode != 0:
            raise SystemExit(f"ib_claim.py: d3rlpy {algo} k={k} on {log} failed (see {said})")
    raw = json.loads(out.read_text())
    rows = {p: r["policy"] for p, r in raw["setpoints"].items()}
    return {"setpoints": rows, "mean": raw["mean_per_step"], "train_s": raw["train_s"], "raw": raw}


Job = tuple[str, str, Path, Callable[[], dict]]  # log, cell name, its file, what computes it


def log_jobs(kind: str, seed: int, args) -> list[Job]:
    """Every cell of one log as a :data:`Job`; the log is simulated here when missing."""
    cell = args.out / "cells" / f"{kind}-{seed}"
    cell.mkdir(parents=True, exist_ok=True)
    log = cell / "log.csv"
    if not log.exists():
        sim = ["simulate", "--plant", "ib", "--setpoint", "10,50,90", "--episodes", str(args.episodes)]
        sim += ["--max-steps", str(args.log_steps), "--seed", str(seed), *KINDS[kind], "--out", str(log)]
        mpen_cli(*sim)
    jobs = {
        "behaviour": lambda: scores(
            lambda p: behaviour(kind, p, args.episode_steps), args.episodes_per_setpoint, args.episode_steps
        ),
        "mpen": lambda: mpen_cell(log, cell, args),
    }
    for algo, k in args.d3rlpy:
        raw = cell / f"d3rlpy_{algo}_k{k}-raw.json"
        jobs[f"d3rlpy {algo} k={k}"] = lambda a=algo, s=k, r=raw: d3rlpy_cell(a, s, log, r, args)
    files = {name: cell / (name.replace(" ", "_").replace("=", "") + ".json") for name in jobs}
    return [(f"{kind}-{seed}", name, files[name], job) for name, job in jobs.items()]


def run_cells(jobs: list[Job], workers: int) -> dict[str, dict]:
    """Every cell not written yet, ``workers`` at a time (the heavy ones are subprocesses); then every
    log's cells read back: {log: {"behaviour", "mpen", "d3rlpy ALGO k=K", ...}}."""

    def one(job: Job) -> None:
        log, name, path, make = job
        print(f"ib_claim: {log}: {name}", file=sys.stderr, flush=True)
        write(path, make())

    with ThreadPoolExecutor(max_workers=workers) as pool:
        for done in [pool.submit(one, j) for j in jobs if not j[2].exists()]:
            done.result()
    out: dict[str, dict] = {}
    for log, name, path, _ in jobs:
        out.setdefault(log, {})[name] = json.loads(path.read_text())
    return out


def result(logs: dict[str, dict]) -> dict:
    """Per log the scores; over all logs and per kind, the shares of logs where mpen is at least the best
    d3rlpy policy and above the behaviour: on the mean over the setpoints, and at every setpoint (against
    the best d3rlpy policy of that setpoint)."""
    per_log = {}
    for name, cells in logs.items():
        d3 = {m: c["mean"] for m, c in cells.items() if m.startswith("d3rlpy")}
        best = max(d3, key=d3.get) if d3 else None
        at = {m: {p: r["mean"] for p, r in c["setpoints"].items()} for m, c in cells.items()}
        mpen_at = at["mpen"]
        per_log[name] = {
            "kind": name.rsplit("-", 1)[0],
            "mpen": cells["mpen"]["mean"],
            "mpen_method": cells["mpen"].get("method"),
            "behaviour": cells["behaviour"]["mean"],
            "d3rlpy": d3,
            "best_d3rlpy": None if best is None else {"method": best, "mean": d3[best]},
            "setpoints": at,
            "every_setpoint": {
                "at_least_best_d3rlpy": all(
                    mpen_at[p] >= max((at[m][p] for m in d3), default=-math.inf) for p in mpen_at
                ),
                "above_behaviour": all(mpen_at[p] > at["behaviour"][p] for p in mpen_at),
            },
        }

    def shares(entries: list[dict]) -> dict:
        n = len(entries)
        each = [e["every_setpoint"] for e in entries]
        return {
            "logs": n,
            "at_least_best_d3rlpy": sum(
                e["best_d3rlpy"] is None or e["mpen"] >= e["best_d3rlpy"]["mean"] for e in entries
            )
            / n,
            "above_behaviour": sum(e["mpen"] > e["behaviour"] for e in entries) / n,
            "at_least_best_d3rlpy_every_setpoint": sum(e["at_least_best_d3rlpy"] for e in each) / n,
            "above_behaviour_every_setpoint": sum(e["above_behaviour"] for e in each) / n,
        }

    kinds = sorted({e["kind"] for e in per_log.values()})
    return {
        "logs": per_log,
        "shares": shares(list(per_log.values())),
        "kinds": {k: shares([e for e in per_log.values() if e["kind"] == k]) for k in kinds},
    }


def table(doc: dict) -> str:
    methods = {m for e in doc["logs"].values() for m in e["setpoints"]}
    methods = sorted(methods, key=lambda m: (m != "mpen", m))
    lines = ["| log | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for name, e in doc["logs"].items():
        cells = []
        for m in methods:
            s = e["setpoints"].get(m)
            mean = e["mpen"] if m == "mpen" else e["behaviour"] if m == "behaviour" else e["d3rlpy"].get(m)
            cells.append("" if s is None else f"{mean:.1f} ({' / '.join(f'{v:.1f}' for v in s.values())})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Mean reward per step over the setpoints 10, 50, 90 (each in brackets); higher is better.")
    return "\n".join(lines) + "\n"


def parse_d3rlpy(text: str) -> list[tuple[str, int]]:
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        algo, _, k = item.partition(":")
        out.append((algo, int(k or 1)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", required=True, help="the block of log seeds, FIRST-LAST")
    p.add_argument("--kinds", default="random,mixed", help=f"kinds of log: {', '.join(KINDS)}")
    p.add_argument("--out", type=Path, required=True, help="the run directory")
    p.add_argument("--d3rlpy", default=D3RLPY, help="ALGO:K,... of d3rlpy_ib.py ('' for none)")
    p.add_argument("--steps", type=int, default=20_000, help="d3rlpy's gradient steps")
    p.add_argument("--episodes", type=int, default=30, help="episodes of each log")
    p.add_argument("--log-steps", type=int, default=1000, help="steps of each log episode")
    p.add_argument("--episodes-per-setpoint", type=int, default=10, help="plant episodes per policy")
    p.add_argument("--episode-steps", type=int, default=1000)
    p.add_argument("--workers", type=int, default=1, help="cells at a time (not what any cell computes)")
    p.add_argument("--fit-extra", default="", help="more mpen fit options (a small test)")
    args = p.parse_args(argv)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    if not kinds or any(k not in KINDS for k in kinds):
        raise SystemExit(f"--kinds: a comma-separated list of {', '.join(KINDS)}, got {args.kinds!r}")
    args.d3rlpy = parse_d3rlpy(args.d3rlpy)
    args.fit_extra = args.fit_extra.split()
    args.python = None  # venv.sh's python, found (or installed) once before cells run at once
    if args.d3rlpy:
        args.python = subprocess.run([HERE / "venv.sh"], capture_output=True, text=True, check=True).stdout
        args.python = args.python.strip()
    jobs = [j for seed in block(args.seeds) for kind in kinds for j in log_jobs(kind, seed, args)]
    logs = run_cells(jobs, args.workers)
    doc = {"seeds": block(args.seeds), "log_kinds": kinds, "d3rlpy": [f"{a}:{k}" for a, k in args.d3rlpy]}
    doc |= result(logs)
    write(args.out / "result.json", doc)
    (args.out / "table.md").write_text(table(doc))
    print(json.dumps({"shares": doc["shares"], "kinds": doc["kinds"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
