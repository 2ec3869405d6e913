"""One table and one figure across runs: each argument is LABEL=PATH[:CONDITION], PATH a results.json of
`mpen reproduce` (CONDITION picks one of its conditions; default: the only one).

    python studies/tools/compare.py --out docs/control "full-nfq=runs/nfq/results.json:full-nfq" ...

Writes OUT.md (the README table: trials solved, median transitions to the first solve, trials solved at the
end, how long solved trials stay solved, final and late balanced steps, wall time per trial; then the
command and the commit of each run, from the run.json beside its results.json), OUT.csv and OUT.png (mean
balanced steps against transitions, one line per label).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

from mpen.deploy.files import write_atomically
from mpen.experiments.results import figure_png, summary_rows
from mpen.provenance import command_line


def run_commit(path: str) -> str:
    """The commit of the run whose results.json is ``path`` (the provenance of the run.json beside it)."""
    run = Path(path).parent / "run.json"
    git = (json.loads(run.read_text()).get("provenance") or {}).get("git") if run.exists() else None
    return str(git["commit"])[:10] if git and git.get("commit") else "not recorded"


def commits_line(specs: list[str]) -> str:
    """The command and the commit of every run, the labels of one commit together."""
    by: dict[str, list[str]] = {}
    for spec in specs:
        label, path, _ = split(spec)
        by.setdefault(run_commit(path), []).append(label)
    parts = [f"{commit} ({', '.join(labels)})" for commit, labels in by.items()]
    return f"`{command_line()}`; runs at commit {'; '.join(parts)}."


def split(spec: str) -> tuple[str, str, str]:
    """LABEL=PATH[:CONDITION] -> (label, path, condition or "")."""
    label, _, rest = spec.partition("=")
    path, _, cond = rest.partition(":")
    return label, path, cond


def load(spec: str) -> tuple[str, dict, float | None]:
    label, path, cond = split(spec)
    doc = json.loads(Path(path).read_text())
    if "conditions" in doc:
        names = list(doc["conditions"])
        cond = cond or (names[0] if len(names) == 1 else "")
        if cond not in doc["conditions"]:
            raise SystemExit(f"{path}: choose a condition with :NAME from {', '.join(names)}")
        wall = doc.get("wall_seconds", {}).get(cond)
        return label, doc["conditions"][cond], wall
    return label, {"trials": doc["trials"]}, doc.get("wall")  # a plain {"trials": [...]} file


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=PATH[:CONDITION]")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("--cap", type=int, default=100_000)
    args = p.parse_args()
    loaded = [load(s) for s in args.runs]
    doc = {"conditions": {label: cond for label, cond, _ in loaded}}
    rows = summary_rows(doc, args.cap)
    lines = [
        "| condition | trials ever solved | median transitions to first solve | solved at the end "
        "| kept solved | final mean | final median | late mean | late median | wall per trial |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row, (_, _, wall) in zip(rows, loaded, strict=True):
        n = row["trials"]
        med = row["median_transitions_to_solve"]
        kept = row["kept_solved"]
        per_trial = f"{wall / n:,.0f} s" if wall else ""
        lines.append(
            f"| {row['condition']} | {round(row['solved_fraction'] * n)} of {n} | "
            f"{'not reached' if med is None else f'{med:,.0f}'} | "
            f"{round(row['final_solved_fraction'] * n)} of {n} | {'' if kept is None else f'{kept:.0%}'} | "
            f"{row['final_balanced_mean']:,.0f} | {row['final_balanced_median']:,.0f} | "
            f"{row['late_balanced_mean']:,.0f} | {row['late_balanced_median']:,.0f} | {per_trial} |"
        )
    lines += ["", commits_line(args.runs)]
    out = Path(args.out)
    write_atomically(out.with_suffix(".md"), "\n".join(lines) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_atomically(out.with_suffix(".csv"), buf.getvalue())
    write_atomically(out.with_suffix(".png"), figure_png(doc, args.cap))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
