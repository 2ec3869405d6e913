"""Pool several runs of studies/off_policy/ope_truth.py (one truth.json per policy set): per set and over all
policies, the coverage (truth inside [ci_low, ci_high]), the Spearman rank correlation of value and truth,
the mean |value - truth| and the median interval width; then where the misses and mis-rankings are (by
view, training file and planner), how many intervals touch the feasible bound 0, and how many of the
discordant pairs have near-tied truths.

    .venv/bin/python studies/off_policy/ope_pool.py runs/ope-s0/truth.json runs/ope-s1/truth.json ... \
        --out runs/ope-pool.json [--tie 0.05]

Prints markdown; writes the numbers as JSON to ``--out``. A set is named by its truth.json's directory.
"""

from __future__ import annotations

import argparse
import json
from itertools import combinations
from pathlib import Path

import numpy as np
from scipy.stats import rankdata, spearmanr

BOUND = 1e-9  # an interval end this close to 0 (or -1) sits at the feasible bound of the return


def spearman(value, truth) -> float:
    return float(spearmanr(value, truth).statistic) if len(value) > 2 else float("nan")


def summary(rows: list[dict]) -> dict:
    """Coverage, Spearman, mean abs. error, median width (np.median: the mean of the two middle widths of
    an even count), intervals whose upper end is the bound 0 and intervals collapsed at [0, 0]."""
    truth = np.array([r["truth"] for r in rows])
    value = np.array([r["value"] for r in rows])
    width = np.array([r["ci_high"] - r["ci_low"] for r in rows])
    return {
        "policies": len(rows),
        "inside": int(sum(r["inside"] for r in rows)),
        "coverage": float(np.mean([r["inside"] for r in rows])),
        "spearman": spearman(value, truth),
        "mean_abs_error": float(np.mean(np.abs(value - truth))),
        "median_width": float(np.median(width)),
        "high_at_zero": int(sum(r["ci_high"] >= -BOUND for r in rows)),
        "collapsed": int(sum(r["ci_low"] >= -BOUND for r in rows)),
    }


def annotate(name: str, res: dict) -> list[dict]:
    """The set's rows with its name, view/file/planner and the rank error (rank of value - rank of truth,
    within the set; 1 = worst)."""
    rows = res["rows"]
    rv = rankdata([r["value"] for r in rows])
    rt = rankdata([r["truth"] for r in rows])
    out = []
    for r, a, b in zip(rows, rv, rt, strict=True):
        view, file, planner = r["policy"].split("/")
        side = "" if r["inside"] else ("above" if r["truth"] > r["ci_high"] else "below")
        out.append(
            r
            | {"set": name, "view": view, "file": file, "planner": planner, "rank_error": float(a - b)}
            | {"miss": side, "width": r["ci_high"] - r["ci_low"], "high_at_zero": r["ci_high"] >= -BOUND}
        )
    return out


def discordant(rows: list[dict], tie: float) -> dict:
    """Pairs ordered one way by value and the other by truth; how many of them have truths within ``tie``
    of each other, and which policies take part most often."""
    pairs, near, who = 0, 0, {}
    for a, b in combinations(rows, 2):
        if (a["value"] - b["value"]) * (a["truth"] - b["truth"]) < 0:
            pairs += 1
            near += abs(a["truth"] - b["truth"]) < tie
            for r in (a, b):
                who[r["policy"]] = who.get(r["policy"], 0) + 1
    n = len(rows)
    return {"pairs": n * (n - 1) // 2, "discordant": pairs, "near_tied": int(near), "by_policy": who}


def decisions(rows: list[dict], tie: float) -> dict:
    """`mpen plan --incumbent`'s rule on every ordered pair of policies of one set and view (estimated on
    one log in one call, as the rule estimates them): the candidate replaces the incumbent when its ci_low
    is above the incumbent's value. Counts the replacements, those by a policy truly worse by more than
    ``tie`` (harmful), and of the pairs where the candidate is truly better by more than ``tie``, how many
    were taken."""
    pairs = replaced = harmful = better = taken = 0
    gain = []
    for a in rows:
        for b in rows:
            if a is b or (a["set"], a["view"]) != (b["set"], b["view"]):
                continue
            pairs += 1
            swap = b["ci_low"] > a["value"]
            replaced += swap
            harmful += swap and b["truth"] < a["truth"] - tie
            if b["truth"] > a["truth"] + tie:
                better += 1
                taken += swap
            if swap:
                gain.append(b["truth"] - a["truth"])
    return {
        "pairs": pairs,
        "replaced": int(replaced),
        "harmful": int(harmful),
        "better": better,
        "better_taken": int(taken),
        "mean_truth_gain_of_replacements": float(np.mean(gain)) if gain else 0.0,
    }


def groups(rows: list[dict], key: str) -> dict:
    out = {}
    for g in sorted({r[key] for r in rows}):
        sel = [r for r in rows if r[key] == g]
        out[g] = summary(sel) | {"mean_abs_rank_error": float(np.mean([abs(r["rank_error"]) for r in sel]))}
        # the Spearman of a group pools sets, whose policies differ: read it as ranking within the group
    return out


def pool(paths: list[Path], tie: float) -> dict:
    sets, rows = {}, []
    for p in paths:
        res = json.loads(p.read_text())
        name = p.parent.name
        ann = annotate(name, res)
        rows += ann
        sets[name] = (
            summary(res["rows"])
            | {"seconds": res.get("seconds"), "features": res.get("settings", {}).get("features")}
            | {"discordant": discordant(ann, tie)}
        )
    rhos = [s["spearman"] for s in sets.values()]
    # the share of a policy's log rows whose fitted Q left the feasible range (fqe.evaluate's "outside"; runs
    # from before it was reported, and the model method's, have none)
    out = {
        m: [r["outside"] for r in rows if r.get("outside") is not None and r["miss"] == m]
        for m in ("", "below", "above")
    }
    pooled = summary(rows) | {
        "sets": len(sets),
        "spearman_per_set_mean": float(np.mean(rhos)),
        "spearman_per_set_min": float(np.min(rhos)),
        "spearman_per_set_max": float(np.max(rhos)),
        "discordant": int(sum(s["discordant"]["discordant"] for s in sets.values())),
        "near_tied": int(sum(s["discordant"]["near_tied"] for s in sets.values())),
        "pairs": int(sum(s["discordant"]["pairs"] for s in sets.values())),
        "decisions": decisions(rows, tie),
        "outside_median": {
            {"": "inside", "below": "truth below", "above": "truth above"}[m]: float(np.median(v))
            for m, v in out.items()
            if v
        },
    }
    keep = ("set", "policy", "truth", "value", "ci_low", "ci_high", "miss", "high_at_zero", "rank_error")
    return {
        "tie": tie,
        "sets": sets,
        "pooled": pooled,
        "by_view": groups(rows, "view"),
        "by_file": groups(rows, "file"),
        "by_planner": groups(rows, "planner"),
        "misses": [{k: r[k] for k in keep} for r in rows if r["miss"]],
        "worst_ranked": [
            {k: r[k] for k in keep} for r in sorted(rows, key=lambda r: -abs(r["rank_error"]))[:10]
        ],
    }


def markdown(res: dict) -> str:
    head = "| set | coverage | Spearman | mean abs. error | median width | ci_high 0 | [0, 0] | discordant |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for name, s in res["sets"].items():
        d = s["discordant"]
        lines.append(
            f"| {name} | {100 * s['coverage']:.0f} % ({s['inside']} of {s['policies']}) | "
            f"{s['spearman']:.2f} | "
            f"{s['mean_abs_error']:.3f} | {s['median_width']:.2f} | {s['high_at_zero']} | {s['collapsed']} | "
            f"{d['discordant']} of {d['pairs']} ({d['near_tied']}) |"
        )
    p = res["pooled"]
    lines.append(
        f"| **pooled** | **{100 * p['coverage']:.0f} % ({p['inside']} of {p['policies']})** | "
        f"**{p['spearman']:.2f}** | **{p['mean_abs_error']:.3f}** | **{p['median_width']:.2f}** | "
        f"{p['high_at_zero']} | {p['collapsed']} | {p['discordant']} of {p['pairs']} ({p['near_tied']}) |"
    )
    lines.append(
        f"\nper-set Spearman: mean {p['spearman_per_set_mean']:.2f}, range "
        f"{p['spearman_per_set_min']:.2f} to {p['spearman_per_set_max']:.2f} over {p['sets']} sets; "
        f"discordant: pairs ranked the other way (in brackets: of them near-tied, truths within "
        f"{res['tie']} of each other)\n"
    )
    d = p["decisions"]
    lines.append(
        f"the incumbent rule on the {d['pairs']} ordered pairs of one set and view: {d['replaced']} "
        f"replacements, {d['harmful']} of them by a policy worse by more than {res['tie']} (mean true "
        f"gain of a replacement {d['mean_truth_gain_of_replacements']:+.3f}); of the {d['better']} pairs "
        f"whose candidate is better by more than {res['tie']}, {d['better_taken']} taken\n"
    )
    if p["outside_median"]:
        shares = ", ".join(f"{k} {v:.2f}" for k, v in p["outside_median"].items())
        lines.append(
            f"median share of a policy's log rows with its fitted Q outside the feasible range: {shares}\n"
        )
    for key in ("by_view", "by_file", "by_planner"):
        lines += [
            f"| {key[3:]} | coverage | Spearman | mean abs. error | median width | mean abs. rank error |",
            "|---|---|---|---|---|---|",
        ]
        for g, s in res[key].items():
            lines.append(
                f"| {g} | {100 * s['coverage']:.0f} % ({s['inside']} of {s['policies']}) | "
                f"{s['spearman']:.2f} | {s['mean_abs_error']:.3f} | {s['median_width']:.2f} | "
                f"{s['mean_abs_rank_error']:.1f} |"
            )
        lines.append("")
    lines += [
        "| missed | truth | value | ci_low | ci_high | truth is | rank error |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["misses"]:
        lines.append(
            f"| {r['set']} {r['policy']} | {r['truth']:.3f} | {r['value']:.3f} | {r['ci_low']:.3f} | "
            f"{r['ci_high']:.3f} | {r['miss']} | {r['rank_error']:+.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("truth", type=Path, nargs="+", help="truth.json files of studies/off_policy/ope_truth.py")
    ap.add_argument("--out", type=Path, help="write the numbers here as JSON")
    ap.add_argument("--tie", type=float, default=0.05, help="truths this close count as near-tied")
    args = ap.parse_args()
    res = pool(args.truth, args.tie)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2))
    print(markdown(res))


if __name__ == "__main__":
    main()
