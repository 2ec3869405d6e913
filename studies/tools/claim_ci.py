"""The paper's claim on a run, with its uncertainty: late medians with bootstrap intervals over trials, and
the share of paired bootstrap resamples in which the MPEN state's late median is at least the true state's
and at least 10x the raw observation's (``paper_claim``).

    python studies/tools/claim_ci.py runs/recommended/results.json [--a mpen --against full=1 observed=10]

Prints one markdown table and, per condition, the plant transitions in all at which its late points lie: a
comparison at equal data has them equal (``protocol.prior=random``); under the paper's protocol the network
conditions' lie further on by their networks' data. ``--json OUT`` also writes the numbers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from paper_claim import claim, late_by_seed

from mpen.deploy.files import write_atomically
from mpen.experiments.results import LATE_POINTS, point_count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--a", default="mpen")
    ap.add_argument("--against", nargs="*", default=["full=1", "observed=10"], help="CONDITION=FACTOR")
    ap.add_argument("--resamples", type=int, default=10_000)
    ap.add_argument("--level", type=float, default=0.9)
    ap.add_argument("--good", type=float, default=1_000.0, help="a trial counts as good above this late mean")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    doc = json.loads(args.results.read_text())
    out = []
    pct = f"{int(args.level * 100)} % interval"
    print(f"| claim | late median of {args.a} | {pct} | the other's | {pct} | holds | share of resamples |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.against:
        b, _, f = spec.partition("=")
        c = claim(doc, args.a, b, float(f or 1), args.resamples, args.level)
        out.append(c.to_dict())
        ia, ib = (f"{lo:,.0f}-{hi:,.0f}" for lo, hi in (c.interval_a, c.interval_b))
        holds = "yes" if c.holds else "no"
        print(
            f"| {args.a} >= {c.factor:g} x {b} | {c.median_a:,.0f} | {ia} | {c.median_b:,.0f} | {ib} "
            f"| {holds} | {c.share:.0%} |"
        )
    spans = {}
    for name, cond in doc["conditions"].items():
        late = sorted(late_by_seed(doc, name).values())
        good = sum(v > args.good for v in late)
        tails = [t["curve"][-LATE_POINTS:] for t in cond["trials"]]
        points = [point_count(p, "transitions_total") for tail in tails for p in tail]
        spans[name] = (min(points), max(points))
        print(
            f"{name}: {good} of {len(late)} trials above {args.good:,.0f} late (late points at "
            f"{spans[name][0]:,}-{spans[name][1]:,} transitions in all); sorted: "
            + " ".join(f"{v:,.0f}" for v in late)
        )
    if len(set(spans.values())) > 1:
        print("the late points lie at different transitions in all: not a comparison at equal data")
    if args.json:
        write_atomically(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
