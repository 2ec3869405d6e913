"""Run named variants of `mpen reproduce` and collect their summaries into one table (on demand).

    python benchmarks/study.py --out runs/study-table --conditions full --trials 10 --seed 1000 \
        --variant default --variant "gamma0.99:table.gamma=0.99" \
        --variant "plain:table.min_count=1,table.failure_prior=0"

A variant is NAME or NAME:KEY=VALUE[,KEY=VALUE...]. Each runs into OUT/NAME (results.json, figure.png, ...);
OUT/study.csv and OUT/study.md hold one row per variant and condition. Development studies use seeds other
than the reported ones (the README's final tables use seed 0).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

from rich.console import Console

from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.reproduce import run
from mpen.experiments.results import summary_rows


def parse_variant(text: str) -> tuple[str, list[tuple[str, str]]]:
    name, _, rest = text.partition(":")
    sets = []
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        sets.append((key.strip(), value.strip()))
    return name, sets


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--conditions", default="full")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--budget", type=int, default=None)
    p.add_argument("--set", dest="common", action="append", default=[], help="KEY=VALUE for every variant")
    p.add_argument("--variant", action="append", required=True)
    p.add_argument("--cache", type=Path, default=None, help="reuse trained MPENs across variants")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel training batches")
    args = p.parse_args()

    rows = []
    for text in args.variant:
        name, sets = parse_variant(text)
        cfg = ExperimentConfig()
        cfg = override(cfg, "conditions", args.conditions)
        cfg = override(cfg, "trials", str(args.trials))
        cfg = override(cfg, "seed", str(args.seed))
        if args.budget:
            cfg = override(cfg, "protocol.budget", str(args.budget))
        for key, value in [tuple(s.split("=", 1)) for s in args.common] + sets:
            cfg = override(cfg, key, value)
        out = args.out / name
        summary_path = out / "summary.json"
        if not summary_path.exists():
            Console(stderr=True).print(f"[bold]variant {name}[/bold]: {sets}")
            run(cfg, out, cache_dir=args.cache, workers=args.workers)
        doc = json.loads((out / "results.json").read_text())
        for row in summary_rows(doc, doc["config"]["protocol"]["eval_cap"]):
            rows.append(
                {
                    "variant": name,
                    "settings": " ".join(f"{k}={v}" for k, v in sets) or "(defaults)",
                    **row,
                    "wall_s": round(doc["wall_seconds"][row["condition"]], 1),
                }
            )
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = [
        "variant",
        "condition",
        "settings",
        "solved_fraction",
        "median_transitions_to_solve",
        "final_balanced_mean",
        "final_balanced_median",
        "late_balanced_mean",
        "late_balanced_median",
        "late_runs_at_cap",
        "wall_s",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    (args.out / "study.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.2f}" if abs(v) < 10 else f"{v:,.0f}"
    return "-" if v is None else str(v)


if __name__ == "__main__":
    main()
