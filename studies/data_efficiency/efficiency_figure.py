"""The data-efficiency figure: per condition, the share of trials solved and the median balanced steps against
plant transitions in all, from `mpen reproduce` run directories (their ``curves.csv``) and, optionally, the
RecurrentPPO peer's per-seed JSON files (``studies/data_efficiency/peer_ppo.py``; a check counts as solved
when it passed).

    python studies/data_efficiency/efficiency_figure.py runs/efficient [runs/other ...] --peer runs/peer \\
        --out figure.png --csv curves.csv

A trial is solved at a curve point when every greedy run balanced the cap (``solved_runs`` = 1). The CSV has
one row per condition and transitions-in-all value: trials, trials solved, the median of the trials' median
balanced steps.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from collections import defaultdict
from pathlib import Path


def reproduce_points(run: Path) -> dict[str, dict[int, list[tuple[float, bool]]]]:
    """condition -> transitions in all -> per trial (median balanced steps, solved)."""
    out: dict[str, dict[int, list[tuple[float, bool]]]] = defaultdict(lambda: defaultdict(list))
    with open(run / "curves.csv", newline="") as f:
        for row in csv.DictReader(f):
            total = int(float(row["transitions_total"]))
            solved = float(row["solved_runs"]) >= 1.0
            out[row["condition"]][total].append((float(row["balanced_median"]), solved))
    return out


def peer_points(folder: Path) -> dict[int, list[tuple[float, bool]]]:
    """transitions -> per seed (median balanced steps of the check, solved); a check that stopped at its
    screen run counts with that run's steps."""
    out: dict[int, list[tuple[float, bool]]] = defaultdict(list)
    for path in sorted(folder.glob("seed-*.json")):
        for c in json.loads(path.read_text())["checks"]:
            steps = c["steps"] if c["steps"] else [c["screen_steps"]]
            out[int(c["transitions"])].append((float(statistics.median(steps)), bool(c["passed"])))
    return out


def rows(lines: dict[str, dict[int, list[tuple[float, bool]]]]) -> list[dict]:
    table = []
    for name, points in lines.items():
        for total in sorted(points):
            trials = points[total]
            table.append(
                {
                    "condition": name,
                    "transitions_total": total,
                    "trials": len(trials),
                    "solved": sum(s for _, s in trials),
                    "median_balanced": statistics.median(b for b, _ in trials),
                }
            )
    return table


def draw(table: list[dict], out: Path, cap: float, title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name in dict.fromkeys(r["condition"] for r in table):
        mine = [r for r in table if r["condition"] == name]
        x = [r["transitions_total"] for r in mine]
        left.plot(x, [r["solved"] / r["trials"] for r in mine], marker=".", label=name)
        right.plot(x, [r["median_balanced"] for r in mine], marker=".", label=name)
    left.set(xlabel="plant transitions in all", ylabel="share of trials solved", ylim=(-0.02, 1.02))
    right.set(xlabel="plant transitions in all", ylabel="median balanced steps", yscale="log")
    right.axhline(cap, color="grey", lw=0.8, ls=":")
    for ax in (left, right):
        ax.axvline(10_000, color="grey", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
    left.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="mpen reproduce run directories")
    ap.add_argument("--peer", type=Path, help="folder of peer_ppo.py seed-*.json files")
    ap.add_argument("--peer-name", default="RecurrentPPO")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--csv", type=Path, help="the table to write")
    ap.add_argument("--cap", type=float, default=100_000)
    ap.add_argument("--title", help="a line above both panels (the seeds; development or claim)")
    args = ap.parse_args()
    lines: dict[str, dict[int, list[tuple[float, bool]]]] = {}
    for run in args.runs:
        for name, points in reproduce_points(run).items():
            if name in lines:
                raise SystemExit(f"condition {name} is in two of the runs")
            lines[name] = points
    if args.peer:
        lines[args.peer_name] = peer_points(args.peer)
    table = rows(lines)
    draw(table, args.out, args.cap, args.title)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)
    print(f"wrote {args.out}" + (f" and {args.csv}" if args.csv else ""))


if __name__ == "__main__":
    main()
