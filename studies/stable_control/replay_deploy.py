"""Replay the trial rule with ties kept (``protocol.deploy_ties=deployed``) from a run with the default
(ties to the newest policy), without running anything again.

    python studies/stable_control/replay_deploy.py runs/DIR [--condition full-nfq]

Both tie rules deploy a policy whose exploration block had the fewest failures so far: the default the
newest such policy, ``deployed`` the oldest. The oldest one was deployed, and so evaluated, by the default
rule at the point where it first reached that count, so its curve can be rebuilt from the run's own
evaluations: a point where the replayed rule deploys a policy reuses an evaluation of that policy (the
point's own where the default rule deployed the same policy there, else its first). Exploration follows the
newest policy under both rules, so nothing else changes. The reused evaluations are one sample of each
policy (10 runs from fresh starts) where a real run draws new starts at every point: an estimate, not a run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mpen.experiments.results import summary_rows


def deployed_index(curve: list[dict]) -> list[int]:
    """Which re-plan's policy each curve point evaluated under the default rule (0 = the first policy)."""
    out = [0]
    for j in range(1, len(curve)):
        out.append(j - 1 if curve[j]["deployed"] == "tried" else out[-1])
    return out


def ties_kept_index(curve: list[dict]) -> list[int]:
    """Which re-plan's policy each curve point would evaluate with ties kept: the oldest policy whose block
    had the fewest failures so far."""
    fails = [p.get("explore_failures") for p in curve]
    out, low = [0], fails[0]
    for j in range(1, len(curve)):
        if fails[j - 1] < low:  # at j = 1 never: low is the first block's count
            out.append(j - 1)
            low = fails[j - 1]
        else:
            out.append(out[-1])
    return out


def replay_ties_kept(curve: list[dict]) -> list[dict]:
    """The curve the trial rule would give with ties kept, from a curve of the default rule."""
    base = deployed_index(curve)
    first_eval: dict[int, int] = {}
    for j, i in enumerate(base):
        first_eval.setdefault(i, j)
    return [
        {**curve[j if base[j] == i else first_eval[i]], "transitions": curve[j]["transitions"]}
        for j, i in enumerate(ties_kept_index(curve))
    ]


def replayed_trial(trial: dict, cap: int) -> dict:
    """A trial of the run with its curve replayed under ties kept, and its first solved point recomputed."""
    curve = replay_ties_kept(trial["curve"])
    solved = next((p["transitions"] for p in curve if p["balanced_min"] >= cap), None)
    return {**trial, "curve": curve, "solved_at": solved}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "run", type=Path, help="a run directory (its results.json) made with protocol.deploy=trial"
    )
    p.add_argument("--condition", default="full-nfq")
    args = p.parse_args()
    doc = json.loads((args.run / "results.json").read_text())
    trials = doc["conditions"][args.condition]["trials"]
    curves = [t["curve"] for t in trials]
    if not all("deployed" in p for c in curves for p in c):
        raise SystemExit("the run was not made with protocol.deploy=trial (its points lack 'deployed')")
    cap = doc["config"]["protocol"]["eval_cap"]
    both = {
        "ties to the newest (as run)": trials,
        "ties kept (replayed)": [replayed_trial(t, cap) for t in trials],
    }
    keys = ("solved_fraction", "median_transitions_to_solve", "final_solved_fraction", "kept_solved")
    rows = summary_rows({"conditions": {k: {"trials": v} for k, v in both.items()}}, cap)
    out = {"run": str(args.run), "condition": args.condition, "seeds": [t["seed"] for t in trials]}
    out |= {r["condition"]: {k: r[k] for k in keys} for r in rows}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
