"""The offline study as the script of a pre-registered claim (claims/claims.toml, `mpen claims run NAME`):
fresh logs of a seed block, every policy on the plant, mpen's estimates beside their truths, one result.

    python studies/offline_peer/claim.py --seeds 5200-5204 --out RUN [--workers 2]   # 2: two logs at a time

In RUN, each step resumable (a finished cell is skipped): ``run.py`` (the logs, mpen's and d3rlpy's
policies, each measured on the plant) and its report; ``estimates.py``'s d3rlpy copies for the model method
(``--model-together --train-only``), its estimates of every policy (``--model-together``, the model method
at its default halt) and its report. Then RUN/result.json:

- ``estimates``: the estimate report's summary over all policies (``all``: coverage, median_width,
  spearman, misordered and misordered_pairs) and per log kind;
- ``policies``: per log the median balanced steps of the logging behaviour, of each mpen variant and of the
  best d3rlpy policy; per mpen variant the share of logs where it is at least the best d3rlpy policy and
  above the behaviour, and its median over logs.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ESTIMATED = "DQN,DoubleDQN,DiscreteCQL,DiscreteBCQ"  # the d3rlpy policies the estimates cover (k = 2)


def block(text: str) -> list[int]:
    """``FIRST-LAST`` (or one seed) as the list of seeds."""
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def step(script: str, args: list[str]) -> None:
    """Run a script of this study in a fresh process (its output to this one's); stop on a failure."""
    code = subprocess.run([sys.executable, str(HERE / script), *args]).returncode
    if code != 0:
        raise SystemExit(f"claim.py: {script} {' '.join(args[:4])} ... exited {code}")


def policies(rows: list[dict], cap: int = 100_000) -> dict:
    """Per log: the behaviour's, each mpen variant's and the best d3rlpy policy's median balanced steps; per
    mpen variant its share of logs at least the best d3rlpy policy, above the behaviour and at the cap
    (a median of ``cap`` balanced steps), over all logs (``variants``) and per log kind (``kinds``)."""
    logs: dict[str, dict] = {}
    for r in rows:
        entry = logs.setdefault(r["log"], {"kind": r["kind"], "mpen": {}, "best_d3rlpy": None})
        if r["method"] == "behaviour":
            entry["behaviour"] = r["median"]
        elif r["method"].startswith("d3rlpy"):
            best = entry["best_d3rlpy"]
            if best is None or r["median"] > best["median"]:
                entry["best_d3rlpy"] = {"method": r["method"], "median": r["median"]}
        else:
            entry["mpen"][r["method"]] = r["median"]
    kinds = sorted({e["kind"] for e in logs.values()})
    return {
        "logs": logs,
        "variants": _shares(list(logs.values()), cap),
        "kinds": {k: {"variants": _shares([e for e in logs.values() if e["kind"] == k], cap)} for k in kinds},
    }


def _shares(entries: list[dict], cap: int) -> dict:
    """Per mpen variant of ``entries`` (the logs' summaries): its shares of the logs (see policies)."""
    variants = sorted({m for e in entries for m in e["mpen"]})
    summary = {}
    for m in variants:
        have = [e for e in entries if m in e["mpen"]]
        summary[m] = {
            "logs": len(have),
            "at_least_best_d3rlpy": sum(
                e["best_d3rlpy"] is None or e["mpen"][m] >= e["best_d3rlpy"]["median"] for e in have
            )
            / len(have),
            "above_behaviour": sum(e["mpen"][m] > e.get("behaviour", float("inf")) for e in have) / len(have),
            "at_cap": sum(e["mpen"][m] >= cap for e in have) / len(have),
            "median_steps": statistics.median(e["mpen"][m] for e in have),
        }
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", required=True, help="the block of log seeds, FIRST-LAST")
    p.add_argument("--out", type=Path, required=True, help="the run directory")
    p.add_argument("--d3rlpy", default=None, help="run.py's d3rlpy algorithms (default: its own)")
    p.add_argument("--estimated", default=ESTIMATED, help="the d3rlpy policies estimated ('' for none)")
    p.add_argument("--no-estimates", action="store_true", help="the policies on the plant only, no estimate")
    p.add_argument("--cap", type=int, default=100_000, help="run.py's cap of balanced steps")
    p.add_argument("--run-extra", default="", help="more run.py options (a small test)")
    p.add_argument("--estimates-extra", default="", help="more estimates.py options (a small test)")
    p.add_argument("--workers", type=int, default=1, help="logs at a time in run.py and estimates.py")
    args = p.parse_args(argv)
    out = str(args.out)
    seeds = ",".join(str(s) for s in block(args.seeds))
    run = ["--out", out, "--seeds", seeds, "--cap", str(args.cap), *shlex.split(args.run_extra)]
    run += [] if args.d3rlpy is None else ["--d3rlpy", args.d3rlpy]
    workers = ["--workers", str(args.workers)]
    if args.workers > 1 and (args.d3rlpy is None or args.d3rlpy or args.estimated):
        subprocess.run([HERE / "venv.sh"], capture_output=True, check=True)  # installed once, not per log
    step("run.py", [*run, *workers])
    step("run.py", ["--out", out, "--report"])
    doc: dict = {"seeds": block(args.seeds)}
    if not args.no_estimates:
        est = ["--run", out, "--model-together", "--d3rlpy", args.estimated, "--stacks", "2"]
        est += shlex.split(args.estimates_extra) + workers
        if args.estimated:
            step("estimates.py", [*est, "--train-only"])
        step("estimates.py", est)
        step("estimates.py", ["--run", out, "--report"])
        estimates = json.loads((args.out / "estimates.json").read_text())
        doc["estimates"] = {"all": estimates["all"], "kinds": estimates["kinds"]}
    rows = json.loads((args.out / "results.json").read_text())
    doc["policies"] = policies(rows, args.cap)
    (args.out / "result.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc.get("estimates", {}).get("all", doc["policies"]["variants"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
