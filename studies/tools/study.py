"""Named variants of `mpen reproduce` as one sweep of the runner (one executor, resumable, one table).

    python studies/tools/study.py --out runs/study-table --conditions full --trials 10 --seed 1000 \
        --variant default --variant "gamma0.99:table.gamma=0.99" \
        --variant "plain:table.min_count=1,table.failure_prior=0"

A variant is NAME or NAME:KEY=VALUE[,KEY=VALUE...]: a point of :func:`mpen.experiments.runner.run_points`,
which runs it into OUT/NAME (a resumable run directory: results.json, figure.png, ...) and writes
OUT/sweep.csv, OUT/sweep.md (also printed) and OUT/sweep.json, one row per variant and condition. Unlike
`mpen reproduce --grid`, the variants need not form a product. Development studies use seeds other than
the reported ones (the final tables use seed 0).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.runner import DEFAULT_CHUNK, run_points


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    name, _, rest = text.partition(":")
    sets = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        sets[key.strip()] = value.strip()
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
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="tasks in parallel")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="trials per task")
    args = p.parse_args()

    cfg = ExperimentConfig()
    cfg = override(cfg, "conditions", args.conditions)
    cfg = override(cfg, "trials", str(args.trials))
    cfg = override(cfg, "seed", str(args.seed))
    if args.budget:
        cfg = override(cfg, "protocol.budget", str(args.budget))
    for item in args.common:
        key, _, value = item.partition("=")
        cfg = override(cfg, key.strip(), value.strip())
    points = dict(parse_variant(v) for v in args.variant)
    if len(points) != len(args.variant):
        p.error("two variants share a name")
    run_points(cfg, points, args.out, cache_dir=args.cache, workers=args.workers, chunk=args.chunk)
    print((args.out / "sweep.md").read_text(), end="")


if __name__ == "__main__":
    main()
