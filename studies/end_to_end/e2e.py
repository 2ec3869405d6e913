"""The manual's end-to-end runs (docs/your-own-data.md, "Measured end to end"): a simulated partially observed
cart-pole log, `mpen fit` with a few settings and seeds, `mpen evaluate`, the `mpen plan` methods, and each
planned policy run on the simulator. Every command runs as a subprocess, as a user would run it.

    python studies/end_to_end/e2e.py --run runs/e2e              # resumable: finished steps are kept
    python studies/end_to_end/e2e.py --run runs/e2e --tables     # the page's tables from a finished run

Writes RUN/result.json (provenance, the settings, one row per policy: the network's reward R^2 per horizon,
the balanced steps of 20 plant runs from the same starts, cap 100,000, and the wall time of each step) and
prints the page's tables. The logs are those of the page's commands (`mpen simulate ... --seed 0`); the
plant runs start from seed 123, which no log or fit draws from.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

RUNS, CAP, START_SEED = 20, 100_000, 123
HORIZONS = (0, 5, 10, 25)
SIMULATE = ["--episodes", "1000", "--behaviour-episodes", "50", "--epsilon", "0.2", "--max-steps", "500"]
SIMULATE += ["--seed", "0"]
DISTRACTORS = {"plain": 0, "d16": 16}  # log -> distractor observables in its file and on the plant
LOGS = {log: ["--distractors", str(d)] if d else [] for log, d in DISTRACTORS.items()}  # simulate options
COLUMNS = ["--action", "action", "--reward", "reward", "--episode", "episode", "--time", "t"]
COLUMNS += ["--terminal", "terminal"]
# name -> mpen fit options; the paper's network named (--preset default): fit's default for a log with
# failures is the regulator preset
NETWORKS = {
    "default": ["--preset", "default"],
    "hidden 24": ["--preset", "default", "--hidden-dim", "24"],
    "recipe": [
        "--preset", "default", "--hidden-dim", "24", "--observation-weight", "3",
        "--observation-columns", "x,x_dot,theta",
    ],
}  # fmt: skip
PLANNERS = {  # name -> mpen plan options
    "table": ["--method", "fixed"],
    "nfq": ["--method", "nfq", "--gamma", "0.99"],
    "rcnn": ["--method", "rcnn"],
    "mpc": ["--method", "mpc", "--rest-action", "1"],
    "lqr": ["--method", "lqr", "--regulate", "x=1,x_dot=1,theta=10"],
}
# (log, network, fit seeds, planners): the page's grid
GRID = [
    ("plain", "default", (0, 1, 2), ("table", "nfq", "rcnn", "mpc")),
    ("plain", "hidden 24", (0, 1, 2), ("table", "nfq", "rcnn", "mpc")),
    ("plain", "recipe", (0, 1, 2), ("lqr",)),
    ("d16", "default", (0,), ("table",)),
    ("d16", "hidden 24", (0,), ("table",)),
    ("d16", "recipe", (0,), ("lqr",)),
]


def slug(*parts: object) -> str:
    return "-".join(str(p).replace(" ", "") for p in parts)


def say(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {msg}", file=sys.stderr, flush=True)


def mpen(args: list[str], log: Path) -> None:
    with log.open("w") as f:
        subprocess.run([sys.executable, "-m", "mpen", *args], check=True, stdout=f, stderr=subprocess.STDOUT)


def step(run: Path, name: str, work: Any, *args: Any) -> dict[str, Any]:
    """Run ``work(*args)`` once: its record (with its wall time) is kept in RUN/steps/NAME.json."""
    done = run / "steps" / f"{name}.json"
    if done.exists():
        return json.loads(done.read_text())
    say(f"{name} ...")
    t0 = time.perf_counter()
    record = work(*args) or {}
    record["seconds"] = round(time.perf_counter() - t0, 1)
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps(record, indent=1))
    say(f"{name}: {record['seconds']} s")
    return record


def obs_columns(log: str) -> str:
    if not DISTRACTORS[log]:
        return "x,x_dot,theta"
    from mpen.envs import distractors as ds

    return ",".join(["x", "x_dot", "theta", *ds.column_names(ds.make_params(DISTRACTORS[log]))])


def plant_runs(policy_dir: Path, log: str) -> dict[str, Any]:
    """Balanced steps of RUNS plant runs (the batched runner where the plant shows no distractors)."""
    import mpen
    from mpen.data.simulate import balanced_steps, run_lengths

    policy = mpen.load_policy(policy_dir)
    if DISTRACTORS[log]:
        steps = balanced_steps(policy, RUNS, CAP, seed=START_SEED, distractors=DISTRACTORS[log])
    else:
        steps = run_lengths(policy, RUNS, CAP, seed=START_SEED)
    return {"steps": [int(s) for s in steps]}


def one_network(run: Path, log: str, net: str, seed: int, planners: tuple[str, ...]) -> list[dict[str, Any]]:
    data = run / f"cartpole-{log}.csv"
    cols = ["--obs", obs_columns(log), *COLUMNS]
    tag = slug(log, net, seed)
    model = run / f"model-{tag}"
    fit_args = ["fit", "--data", str(data), *cols, *NETWORKS[net], "--seed", str(seed), "--out", str(model)]
    fit = step(run, f"fit-{tag}", mpen, fit_args, run / f"fit-{tag}.log")
    report = run / f"evaluate-{tag}.json"
    eval_args = ["evaluate", "--data", str(data), "--model", str(model), "--out", str(report)]
    step(run, f"evaluate-{tag}", mpen, eval_args, run / f"evaluate-{tag}.log")
    horizons = {h["horizon"]: h for h in json.loads(report.read_text())["horizons"]}
    rows = []
    for planner in planners:
        policy = run / f"policy-{tag}-{planner}"
        plan_args = [
            "plan",
            "--data",
            str(data),
            "--model",
            str(model),
            *PLANNERS[planner],
            "--out",
            str(policy),
        ]
        plan = step(run, f"plan-{tag}-{planner}", mpen, plan_args, run / f"plan-{tag}-{planner}.log")
        runs = step(run, f"runs-{tag}-{planner}", plant_runs, policy, log)
        rows.append(
            {
                "log": log,
                "network": net,
                "fit_seed": seed,
                "planner": planner,
                "fit_options": NETWORKS[net],
                "plan_options": PLANNERS[planner],
                "r2": {str(h): horizons[h]["r2"] for h in HORIZONS},
                "steps": runs["steps"],
                "fit_seconds": fit["seconds"],
                "plan_seconds": plan["seconds"],
                "runs_seconds": runs["seconds"],
            }
        )
    return rows


def collect(run: Path) -> dict[str, Any]:
    from mpen.provenance import provenance

    run.mkdir(parents=True, exist_ok=True)
    prov, load_start = provenance(jax=False), os.getloadavg()  # the code that runs, before it runs
    for log, extra in LOGS.items():
        sim_args = ["simulate", "--out", str(run / f"cartpole-{log}.csv"), *SIMULATE, *extra]
        step(run, f"simulate-{log}", mpen, sim_args, run / f"simulate-{log}.log")
    rows = []
    for log, net, seeds, planners in GRID:
        for seed in seeds:
            rows += one_network(run, log, net, seed, planners)
    doc = {
        "provenance": prov,
        "settings": {
            "simulate": SIMULATE,
            "logs": LOGS,
            "networks": NETWORKS,
            "planners": PLANNERS,
            "runs": RUNS,
            "cap": CAP,
            "start_seed": START_SEED,
        },
        "load_average": {"start": load_start, "end": os.getloadavg()},
        "rows": rows,
    }
    (run / "result.json").write_text(json.dumps(doc, indent=1))
    return doc


def fmt(x: float) -> str:
    return f"{x:,.0f}"


def cell(steps: list[int]) -> str:
    """Median balanced steps of the plant runs, and how many reached the cap."""
    s = np.asarray(steps)
    return f"{fmt(statistics.median(s))} ({int((s >= CAP).sum())})"


def tables(doc: dict[str, Any]) -> str:
    """One table per log: a row per network, the reward R^2 per horizon, then per plan method the median
    balanced steps of the plant runs with the number at the cap in brackets; the provenance line last."""
    out = []
    for log in LOGS:
        rows = [r for r in doc["rows"] if r["log"] == log]
        planners = [p for p in PLANNERS if any(r["planner"] == p for r in rows)]
        out += [
            f"| network (fit seed) | R^2 at horizon {' / '.join(map(str, HORIZONS))} | "
            + " | ".join(f"`{p}`" for p in planners)
            + " |",
            "|---|---|" + "---|" * len(planners),
        ]
        for net in dict.fromkeys((r["network"], r["fit_seed"]) for r in rows):
            mine = {r["planner"]: r for r in rows if (r["network"], r["fit_seed"]) == net}
            r2 = next(iter(mine.values()))["r2"]
            shown = " / ".join("n/a" if r2[str(h)] is None else f"{r2[str(h)]:.2f}" for h in HORIZONS)
            cells = [cell(mine[p]["steps"]) if p in mine else "" for p in planners]
            out.append(f"| {net[0]} ({net[1]}) | {shown} | " + " | ".join(cells) + " |")
        out.append("")
    plan = [r["plan_seconds"] for r in doc["rows"]]
    fit = [r["fit_seconds"] for r in doc["rows"]]
    prov, load = doc["provenance"], doc["load_average"]
    commit = str((prov.get("git") or {}).get("commit", "unknown"))[:10]
    out.append(
        f"`{prov['command']}`; commit {commit}; {prov['cpu']}; fits {min(fit):.0f}-{max(fit):.0f} s, plans "
        f"{min(plan):.0f}-{max(plan):.0f} s; load average {load['start'][0]:.1f} at the start, "
        f"{load['end'][0]:.1f} at the end."
    )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="run directory (resumable)")
    ap.add_argument("--tables", action="store_true", help="print the tables of a finished run")
    a = ap.parse_args()
    doc = json.loads((a.run / "result.json").read_text()) if a.tables else collect(a.run)
    print(tables(doc))


if __name__ == "__main__":
    main()
