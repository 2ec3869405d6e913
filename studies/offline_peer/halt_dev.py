"""The model method's halt off the log's support (``model.halt``) on the mpen policies of a `run.py` run, for
several halts at once: per log, one set of one-step models (`mpen evaluate-policy --method model`'s
defaults), every policy rolled out through them once for all halts, against its truth on the plant.

    python studies/offline_peer/halt_dev.py --run runs/offline-dev --halts 0,1,2,4 [--logs pd-5000]
    python studies/offline_peer/halt_dev.py --run runs/offline-report --halts 2,3,4,6 \
        --d3rlpy-from estimates-report --name width-dev   # and d3rlpy's exported policies

``--d3rlpy-from NAME`` adds the d3rlpy policies that `estimates.py --model-together` trained and exported
in ``RUN/NAME/LOG/`` (their plant runs are their truth), stepped through the rollouts as estimates.py
steps them.

Writes ``RUN/NAME/LOG.json`` per log (resumable: a written log is skipped) and ``RUN/NAME.json`` / ``.md``:
per halt, the summary of estimates.py (coverage, median width, Spearman, misordered pairs), in all and per
log kind, how many of the estimate goals each halt meets in all, and the halt the rule chooses: the one
that meets the most goals over all policies, the larger one on a tie (written down before the random
logs' numbers were seen). Development work: run it on development logs only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from estimates import _row, _write, by_kind, model_settings, summary, summary_cells, write_table
from run import MPEN_VARIANTS, d3rlpy_method, policy_dir


def mpen_cells(cells: Path) -> list[dict]:
    """The run.py cells of a log's mpen policies."""
    out = []
    for path in sorted(cells.glob("*.json")):
        cell = json.loads(path.read_text())
        if "-raw" not in path.name and cell.get("method") in MPEN_VARIANTS:
            out.append(cell)
    return out


def d3rlpy_exports(work: Path, log: str, kind: str) -> list[tuple[dict, Path]]:
    """The d3rlpy cells of one log that `estimates.py --model-together` exported in ``work`` (as run.py
    cells: method, log, kind, steps), each with its exported networks."""
    out = []
    for raw in sorted(work.glob("d3rlpy_*-raw.json")):
        cell = json.loads(raw.read_text())
        export = raw.with_name(raw.name.replace("-raw.json", ".npz"))
        if export.exists():
            method = d3rlpy_method(cell["algo"], cell["stack"])
            out.append((cell | {"method": method, "log": log, "kind": kind}, export))
    return out


def halt_log(log: Path, cells: Path, halts: list[float], args) -> dict:
    """Every mpen policy of one log (and with ``--d3rlpy-from`` d3rlpy's exported ones), estimated by the
    model method at each halt (one model fit)."""
    from frames import N_ACTIONS
    from numpy_q import QPolicy, RolloutPolicy, log_actions

    from mpen.deploy.policy import load_policy
    from mpen.offpolicy import fit_log_models, policy_to_log_actions, read_for_policy

    todo = mpen_cells(cells)
    policies = [load_policy(cells / policy_dir(c["method"])) for c in todo]
    data = read_for_policy(log, policies[0])
    actions = [policy_to_log_actions(p, data) for p in policies]
    if args.d3rlpy_from:
        to_log = log_actions(data.action_labels)
        for cell, export in d3rlpy_exports(args.run / args.d3rlpy_from / log.stem, log.stem, todo[0]["kind"]):
            todo.append(cell)
            policies.append(RolloutPolicy(QPolicy.load(export), cell["stack"], N_ACTIONS))
            actions.append(to_log)
    cfg = model_settings(args.gamma, bootstrap=args.bootstrap, model_steps=args.model_steps)
    start = time.monotonic()
    models = fit_log_models(data, cfg, seed=0)
    fit_s = time.monotonic() - start
    rows: dict[str, list[dict]] = {str(h): [] for h in halts}
    for cell, policy, acts in zip(todo, policies, actions, strict=True):
        for h, est in zip(halts, models.estimate_by_halt(policy, acts, halts), strict=True):
            rows[str(h)].append(_row(cell, est, None, args))
        print(f"halt_dev: {log.stem}: {cell['method']}", file=sys.stderr, flush=True)
    return {"log": log.stem, "fit_s": fit_s, "seconds": time.monotonic() - start, "rows": rows,
            "radius": models.support().radius.tolist(), "settings": cfg.to_dict()}  # fmt: skip


#: issue 39's estimate goals: truths inside the intervals, their median width, Spearman, misordered pairs
GOALS = (
    ("coverage", lambda s: s["coverage"] is not None and s["coverage"] >= 0.8),
    ("median_width", lambda s: s["median_width"] is not None and s["median_width"] <= 0.2),
    ("spearman", lambda s: s["spearman"] is not None and s["spearman"] >= 0.8),
    ("misordered", lambda s: not s["misordered"]),
)


def goals_met(s: dict) -> int:
    """How many of :data:`GOALS` a summary meets."""
    return sum(bool(ok(s)) for _, ok in GOALS)


def chosen_halt(summaries: dict[str, dict]) -> float:
    """The rule: the halt whose summary over all policies meets the most goals; the larger on a tie."""
    return max((goals_met(s["all"]), float(h)) for h, s in summaries.items())[1]


def report(run: Path, name: str, halts: list[float]) -> str:
    docs = [json.loads(p.read_text()) for p in sorted((run / name).glob("*.json"))]
    lines = ["| halt | kinds | policies | truths inside | median width | Spearman | misordered |"]
    lines.append("|---" * 7 + "|")
    out = {}
    for h in halts:
        rows = [r for d in docs for r in d["rows"].get(str(h), [])]
        out[str(h)] = {g: summary(rs) for g, rs in by_kind(rows).items()}
        for g, s in out[str(h)].items():
            lines.append(f"| {h:g} | {g} | {summary_cells(s)} |")
    choice = chosen_halt(out) if out else None
    lines += ["", "| halt | goals met (all policies) |", "|---|---|"]
    lines += [f"| {float(h):g} | {goals_met(s['all'])} of {len(GOALS)} |" for h, s in out.items()]
    lines += ["", f"chosen by the rule: halt {choice:g}" if choice is not None else "no halts"]
    doc = {"halts": out, "goals_met": {h: goals_met(s["all"]) for h, s in out.items()}, "chosen": choice}
    (run / f"{name}.json").write_text(json.dumps(doc | {"logs": docs}, indent=1) + "\n")
    return write_table(run, name, lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a run.py output directory")
    p.add_argument("--halts", default="0,1,2,4", help="model.halt values (0: no halt)")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--cap", type=int, default=100_000)
    p.add_argument("--logs", default="", help="only these logs (comma-separated names)")
    p.add_argument("--bootstrap", type=int, default=None, help="models on resamples (default: the command's)")
    p.add_argument("--model-steps", type=int, default=None, help="Adam steps per model (default: its)")
    p.add_argument("--d3rlpy-from", default="", help="also the d3rlpy policies exported in RUN/NAME/LOG/")
    p.add_argument("--name", default="halt-dev")
    p.add_argument("--report", action="store_true", help="only write NAME.json and NAME.md")
    args = p.parse_args(argv)
    halts = [float(h) for h in args.halts.split(",")]
    if not args.report:
        (args.run / args.name).mkdir(parents=True, exist_ok=True)
        only = {n for n in args.logs.split(",") if n}
        for log in sorted((args.run / "logs").glob("*.csv")):
            out = args.run / args.name / f"{log.stem}.json"
            if (only and log.stem not in only) or out.exists():
                continue
            cells = args.run / "cells" / log.stem
            if not mpen_cells(cells):
                continue
            _write(out, halt_log(log, cells, halts, args))
    print(report(args.run, args.name, halts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
