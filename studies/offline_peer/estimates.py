"""What a policy is worth, estimated from the log alone, against its truth on the plant (issue 39's second
table): `mpen evaluate-policy` with its defaults beside d3rlpy's own FQE, on the logs of a `run.py` run.

    python studies/offline_peer/estimates.py --run runs/offline-dev --model-of "mpen lqr (head 3 regulated)"
    python studies/offline_peer/estimates.py --run runs/offline-dev --d3rlpy DQN,DiscreteCQL --stacks 1,2
    python studies/offline_peer/estimates.py --run runs/offline-dev --report    # estimates.json, .md

For every log of the run (``RUN/logs``, ``RUN/cells``), each a resumable cell ``RUN/estimates/LOG/NAME.json``:

- every mpen cell of the run: the truth is the mean discounted return of its plant runs (the reward -1 on
  failure, :func:`mpen.data.simulate.discounted_return`), the estimate `mpen evaluate-policy` on the log
  with its defaults (the model method for a policy directory, a bootstrap interval; ``--evaluate
  "--method fqe"``: fitted Q evaluation on the policy's own recall);
- every d3rlpy algorithm and frame stack of ``--d3rlpy`` / ``--stacks``: ``d3rlpy_run.py`` again with the
  run's settings and seed, which also writes the policy's action at every logged row and d3rlpy's own FQE
  value; its plant runs give the truth, and `mpen evaluate-policy --choices` its estimate on the recall of
  the log's model of ``--model-of`` (an mpen variant of the run).

The report: per policy the truth, the estimate and its interval, d3rlpy's FQE value where there is one; in
all and per log kind the share of truths inside the intervals, their median width, the Spearman rank
correlation of estimates and truths, and every pair in which a policy whose plant runs fail within 100 steps
(median) is rated above one that balances 1,000.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
from logs import obs_columns
from per_log import run_per_log, without
from run import COLUMNS, D3RLPY_ALGOS, MPEN_VARIANTS, d3rlpy_method, model_tag, mpen, policy_dir, run_d3rlpy

from mpen.data.simulate import discounted_return
from mpen.deploy.files import write_atomically

FAILS, BALANCES = 100, 1_000  # "fails within 100 steps", "balances 1,000" (median balanced steps)


def truth(steps: list[int], gamma: float, cap: int) -> float:
    """The expected discounted return of a policy from fresh starts: the mean over its plant runs (a run at
    the cap returns 0; the rest is at most gamma^cap)."""
    return float(np.mean(discounted_return(np.asarray(steps), gamma, cap)))


def mpen_estimate(
    log: Path, out: Path, gamma: float, extra: list[str], policy: Path | None = None, **choices
) -> dict:
    """`mpen evaluate-policy` with its defaults (and the options ``extra``): of a policy directory, or of
    ``choices`` (``model``, the log with the column ``choice``)."""
    source = (
        ["--policy", policy] if policy is not None else ["--choices", "choice", "--model", choices["model"]]
    )
    data = log if policy is not None else choices["data"]
    cmd = ["evaluate-policy", "--data", data, *source, *COLUMNS, "--gamma", gamma, *extra]
    mpen([str(c) for c in [*cmd, "--out", out, "--overwrite"]], out.with_suffix(".log"))
    return json.loads(out.read_text())


def d3rlpy_cell(
    algo: str, stack: int, log: Path, kind: str, seed: int, work: Path, args, export: Path | None = None
) -> dict:
    """``d3rlpy_run.py`` as ``run.py`` runs it, with the choices at every row and d3rlpy's FQE (and with
    ``export``, its networks as NumPy arrays there)."""
    raw, choices = d3rlpy_files(work, algo, stack)
    args.log_seed = seed
    extra = ("--choices", choices, "--fqe-steps", args.fqe_steps, "--gamma", args.gamma)
    extra += ("--export", export) if export is not None else ()
    return run_d3rlpy(algo, stack, log, kind, raw, args, extra) | {"choices": choices}


def d3rlpy_files(work: Path, algo: str, stack: int) -> tuple[Path, Path]:
    """A d3rlpy cell's own JSON (``d3rlpy_run.py --out``) and its log with the choices at every row."""
    name = f"d3rlpy_{algo}_k{stack}"
    return work / f"{name}-raw.json", work / f"{name}-choices.csv"


def trained_d3rlpy(
    algo: str, stack: int, log: Path, kind: str, seed: int, work: Path, args, export: Path
) -> dict:
    """:func:`d3rlpy_cell` with ``export``, or its cell where an earlier call finished it (its JSON and its
    exported networks written): d3rlpy's training is the slow part, and resumable this way."""
    raw, choices = d3rlpy_files(work, algo, stack)
    if raw.exists() and export.exists():
        cell = json.loads(raw.read_text())
        if cell.get("export") == str(export):
            return cell | {"choices": choices}
    print(f"estimates: {log.stem}: d3rlpy {algo} k={stack} (trained for the model method)", file=sys.stderr)
    return d3rlpy_cell(algo, stack, log, kind, seed, work, args, export=export)


def model_dir(cells: Path, variant: str, fit_extra: str) -> Path:
    """The model directory ``run.py`` fitted for the mpen variant ``variant`` in a log's cells."""
    fit_opts = MPEN_VARIANTS[variant][0] + fit_extra.split()
    return cells / f"model-{model_tag(fit_opts)}"


def _write(path: Path, doc: dict) -> None:
    write_atomically(path, json.dumps(doc, indent=1) + "\n")


def pending_mpen_cells(cells: Path, work: Path) -> list[tuple[Path, dict]]:
    """(estimate file, run.py cell) of every mpen cell of a log whose estimate is not written yet."""
    out = []
    for path in sorted(cells.glob("*.json")):
        cell = json.loads(path.read_text())
        if (
            "-raw" not in path.name
            and cell.get("method") in MPEN_VARIANTS
            and not (work / path.name).exists()
        ):
            out.append((work / path.name, cell))
    return out


def model_settings(gamma: float, **given):
    """`mpen evaluate-policy --method model`'s default settings (read from the command's signature), with
    the options ``given`` (``bootstrap``, ``model_steps``; None: the default) and ``halt`` (model.halt)."""
    import dataclasses
    import inspect

    from mpen.cli.estimate import estimate_settings, evaluate_policy

    halt = given.pop("halt", None)
    d = {k: v.default for k, v in inspect.signature(evaluate_policy).parameters.items()}
    d |= {k: v for k, v in given.items() if v is not None}
    keys = ("bootstrap", "fqe_iterations", "fqe_steps", "level", "model_lags", "model_steps")
    cfg = estimate_settings("model", gamma, *(d[k] for k in keys))
    return cfg if halt is None else dataclasses.replace(cfg, halt=halt)


def model_together(log: Path, cells: Path, work: Path, kind: str, seed: int, args) -> None:
    """``--model-together``: the model method (`mpen evaluate-policy --method model`'s settings, with
    ``--halt``) for every policy of the log on one set of one-step models of it: mpen's policy directories,
    and d3rlpy's policies of ``--d3rlpy`` / ``--stacks`` (trained again as ``run.py`` trains them, exported,
    and stepped through the rollouts by :class:`numpy_q.RolloutPolicy`), each with d3rlpy's own FQE beside."""
    from frames import N_ACTIONS
    from numpy_q import QPolicy, RolloutPolicy, log_actions

    from mpen.deploy.policy import load_policy
    from mpen.offpolicy import fit_log_models, policy_to_log_actions, read_for_policy

    mpen_todo = pending_mpen_cells(cells, work)
    d3_todo = [
        (algo, k, work / f"d3rlpy_{algo}_k{k}.json")
        for algo in args.d3rlpy
        for k in args.stacks
        if not (work / f"d3rlpy_{algo}_k{k}.json").exists()
    ]
    if not mpen_todo and not d3_todo:
        return
    policies = {out: load_policy(cells / policy_dir(cell["method"])) for out, cell in mpen_todo}
    reader = next(iter(policies.values()), None) or load_policy(cells / policy_dir(args.model_of))
    data = read_for_policy(log, reader)
    if list(data.columns.obs) != obs_columns(kind):
        raise SystemExit(f"{log}: the policies read {data.columns.obs}, d3rlpy's frames {obs_columns(kind)}")
    todo = [(out, cell, policies[out], policy_to_log_actions(policies[out], data)) for out, cell in mpen_todo]
    to_log = log_actions(data.action_labels)
    for algo, k, out in d3_todo:
        cell = trained_d3rlpy(algo, k, log, kind, seed, work, args, export=out.with_suffix(".npz"))
        cell |= {"method": d3rlpy_method(algo, k), "log": log.stem, "kind": kind, "seed": seed}
        todo.append((out, cell, RolloutPolicy(QPolicy.load(cell["export"]), k, N_ACTIONS), to_log))
    if args.train_only:
        return
    print(f"estimates: {log.stem}: the model method for {len(todo)} policies", file=sys.stderr, flush=True)
    given = {"halt": args.halt, "bootstrap": args.model_bootstrap, "model_steps": args.model_steps}
    cfg = model_settings(args.gamma, **given)
    models = fit_log_models(data, cfg, seed=0)
    for out, cell, policy, actions in todo:
        _write(out, _row(cell, models.estimate(policy, actions), cell.get("fqe"), args) | {"halt": cfg.halt})


def estimate_log(log: Path, args) -> None:
    """Every estimate cell of one log (skipped where written)."""
    name = log.stem
    cells, work = args.run / "cells" / name, args.run / args.name / name
    work.mkdir(parents=True, exist_ok=True)
    kind, seed = name.rsplit("-", 1)[0], int(name.rsplit("-", 1)[1])
    if args.model_together:
        model_together(log, cells, work, kind, seed, args)
        return
    for out, cell in pending_mpen_cells(cells, work):
        print(f"estimates: {name}: {cell['method']}", file=sys.stderr, flush=True)
        policy = cells / policy_dir(cell["method"])
        est = mpen_estimate(log, out.with_suffix(".mpen.json"), args.gamma, args.extra, policy)
        _write(out, _row(cell, est, None, args))
    for algo in args.d3rlpy:
        for k in args.stacks:
            out = work / f"d3rlpy_{algo}_k{k}.json"
            if out.exists():
                continue
            print(f"estimates: {name}: d3rlpy {algo} k={k}", file=sys.stderr, flush=True)
            cell = d3rlpy_cell(algo, k, log, kind, seed, work, args)
            model = model_dir(cells, args.model_of, args.fit_extra)
            mpen_out = out.with_suffix(".mpen.json")
            est = mpen_estimate(log, mpen_out, args.gamma, args.extra, data=cell["choices"], model=model)
            cell |= {"method": d3rlpy_method(algo, k), "log": name, "kind": kind, "seed": seed}
            _write(out, _row(cell, est, cell.get("fqe"), args))


def _row(cell: dict, est: dict, fqe: dict | None, args) -> dict:
    return {
        "log": cell["log"],
        "kind": cell["kind"],
        "method": cell["method"],
        "median_steps": cell["median"],
        "truth": truth(cell["steps"], args.gamma, args.cap),
        "estimate": est["value"],
        "ci_low": est["ci_low"],
        "ci_high": est["ci_high"],
        "d3rlpy_fqe": None if fqe is None else fqe["value"],
        "gamma": args.gamma,
    }


def summary(rows: list[dict]) -> dict:
    """Coverage, median interval width, Spearman correlation and the misorderings of ``rows``."""
    from scipy.stats import spearmanr

    inside = [r["ci_low"] <= r["truth"] <= r["ci_high"] for r in rows]
    widths = [r["ci_high"] - r["ci_low"] for r in rows]
    rho = (
        float(spearmanr([r["estimate"] for r in rows], [r["truth"] for r in rows])[0])
        if len(rows) > 2
        else None
    )
    wrong = [
        (a["method"], b["method"], a["log"])
        for a in rows
        for b in rows
        if a["log"] == b["log"]
        and a["median_steps"] < FAILS <= BALANCES <= b["median_steps"]
        and a["estimate"] > b["estimate"]
    ]
    return {
        "policies": len(rows),
        "coverage": float(np.mean(inside)) if rows else None,
        "median_width": float(statistics.median(widths)) if rows else None,
        "spearman": rho,
        "misordered": wrong,
        "misordered_pairs": len(wrong),  # a number a claim's check can bound
    }


def summary_cells(s: dict) -> str:
    """A :func:`summary` as table cells: policies | truths inside | median width | Spearman | misordered."""
    cov = "" if s["coverage"] is None else f"{100 * s['coverage']:.0f} %"
    width = "" if s["median_width"] is None else f"{s['median_width']:.3f}"
    rho = "" if s["spearman"] is None else f"{s['spearman']:.2f}"
    return f"{s['policies']} | {cov} | {width} | {rho} | {len(s['misordered'])}"


def by_kind(rows: list[dict]) -> dict[str, list[dict]]:
    """The rows in all, then per log kind: {"all": rows, KIND: rows of that kind, ...}."""
    return {"all": rows} | {k: [r for r in rows if r["kind"] == k] for k in sorted({r["kind"] for r in rows})}


def write_table(run: Path, name: str, lines: list[str]) -> str:
    """The table ``lines`` as RUN/NAME.md; its text."""
    table = "\n".join(lines) + "\n"
    (run / f"{name}.md").write_text(table)
    return table


def report(run: Path, name: str = "estimates") -> str:
    rows = [
        json.loads(p.read_text())
        for p in sorted((run / name).glob("*/*.json"))
        if ".mpen" not in p.name and "-raw" not in p.name
    ]
    groups = {g: summary(rs) for g, rs in by_kind(rows).items()}
    doc = {"rows": rows, "all": groups.pop("all"), "kinds": groups}
    (run / f"{name}.json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [
        "| log | policy | median steps | truth | mpen estimate [interval] | d3rlpy FQE |",
        "|---" * 6 + "|",
    ]
    for r in rows:
        fqe = "" if r["d3rlpy_fqe"] is None else f"{r['d3rlpy_fqe']:.3f}"
        lines.append(
            f"| {r['log']} | {r['method']} | {r['median_steps']:,.0f} | {r['truth']:.3f} | "
            f"{r['estimate']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}] | {fqe} |"
        )
    lines += [
        "",
        "| kinds | policies | truths inside | median width | Spearman | misordered |",
        "|---" * 6 + "|",
    ]
    for group, s in [("all", doc["all"]), *doc["kinds"].items()]:
        lines.append(f"| {group} | {summary_cells(s)} |")
    return write_table(run, name, lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a run.py output directory")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--d3rlpy", default="", help="d3rlpy algorithms to estimate ('' for none)")
    p.add_argument("--stacks", default="2", help="their frame stacks k")
    p.add_argument(
        "--model-of",
        default="mpen lqr (head 3 regulated)",
        help="the mpen variant whose model recalls the states on which the d3rlpy policies are estimated",
    )
    p.add_argument("--d3rlpy-steps", type=int, default=20_000)
    p.add_argument("--fqe-steps", type=int, default=20_000, help="d3rlpy FQE gradient steps")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--cap", type=int, default=100_000)
    p.add_argument("--fit-extra", default="", help="as given to run.py (it names the model directories)")
    p.add_argument("--evaluate", default="", help="more mpen evaluate-policy options, e.g. '--method model'")
    p.add_argument("--name", default="estimates", help="the cells' folder and the report's file names")
    p.add_argument(
        "--model-together",
        action="store_true",
        help="every policy (mpen's and --d3rlpy's) by the model method, a log's on one set of model fits",
    )
    p.add_argument("--halt", type=float, default=None, help="--model-together: model.halt (default: its)")
    p.add_argument("--model-bootstrap", type=int, default=None, help="--model-together: models on resamples")
    p.add_argument("--model-steps", type=int, default=None, help="--model-together: Adam steps per model")
    p.add_argument(
        "--train-only",
        action="store_true",
        help="--model-together: train and export d3rlpy's policies, no more",
    )
    p.add_argument("--logs", default="", help="only these logs (comma-separated names, e.g. pd-5000)")
    p.add_argument("--report", action="store_true", help="only write NAME.json and NAME.md")
    p.add_argument("--workers", type=int, default=1, help="logs at a time, each in its own process")
    args = p.parse_args(argv)
    if not args.report:
        args.d3rlpy = [a for a in args.d3rlpy.split(",") if a]
        args.stacks = [int(k) for k in args.stacks.split(",") if k]
        unknown = [a for a in args.d3rlpy if a not in D3RLPY_ALGOS] + (
            [] if args.model_of in MPEN_VARIANTS else [args.model_of]
        )
        if unknown:
            p.error(f"unknown {', '.join(unknown)}")
        args.extra = args.evaluate.split()
        chosen = [n for n in args.logs.split(",") if n]
        logs = [log for log in sorted((args.run / "logs").glob("*.csv")) if not chosen or log.stem in chosen]
        if args.workers > 1 and len(logs) > 1:
            base = without(sys.argv[1:] if argv is None else argv, "--logs", "--workers")
            run_per_log(Path(__file__), base, [["--logs", log.stem] for log in logs], args.workers)
        else:
            for log in logs:
                estimate_log(log, args)
    print(report(args.run, args.name), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
