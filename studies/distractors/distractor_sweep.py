"""Irrelevant observables (issue 4): the MPEN against the observation-predicting RNN (dcrnn) and stacked
observations + PCA (stack) as the number D of distractor observables grows (on demand).

    python studies/distractors/distractor_sweep.py --out runs/distractors --cache runs/cache-distractors \
        --distractors 0,4,16,64 --trials 10 --seed 0 --budget 20000 --set mpen.training.max_epochs=100

Per D: `mpen reproduce --distractors D --conditions mpen,dcrnn,stack` (``full`` once, at D = 0: it sees the
true state only, so it does not depend on D), written to OUT/D<D>/ (results.json, figure.png, ...; an
existing OUT/D<D>/results.json is reused, so an interrupted sweep resumes). Then, per condition and trial,
on the held-out episodes of the state estimator's own random-action training data:

- R^2 of a linear read-out (least squares with intercept, fitted on the training episodes) from the 4-D
  state to each true cart-pole variable and to each distractor observable;
- reward prediction: a ridge read-out (alpha 1e-3) of r_{t+h}, h = 0..F, from quadratic features of the
  state times the one-hot action a_t (later actions are the random behaviour's), reported as R^2 against
  the mean; for the MPEN also its own network's reward MSE.

Writes OUT/distractors.json, OUT/distractors.csv and OUT/figure-distractors.png (copy them to docs/).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from mpen.data.windows import make_windows
from mpen.envs import cartpole
from mpen.envs import distractors as ds
from mpen.experiments.analysis import linear_r2, reward_error_per_horizon, reward_readout_r2
from mpen.experiments.conditions import run_condition
from mpen.experiments.conditions.mpen_state import train_condition_mpens, with_plant_inputs
from mpen.experiments.conditions.stacking import stack_features
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.protocol import random_rollouts
from mpen.experiments.results import summary_rows, write_all
from mpen.models.recall import encode_windows
from mpen.models.training import split_by_episode
from mpen.rl.table import fit_grid


def analyse(cfg: ExperimentConfig, d: int, cache: Path | None, workers: int) -> dict:
    """R^2 of the states to the true variables and distractors; reward read-out; per condition."""
    seeds = cfg.seeds
    rec = random_rollouts(seeds, cfg.mpen.transitions, "partial", d)
    names = list(cartpole.STATE_NAMES) + ds.column_names(ds.make_params(d))
    kinds = ["cart"] * 4 + ds.column_kinds(ds.make_params(d))
    out = {}
    for cond in cfg.conditions:
        if cond == "full":
            continue
        per_trial = []
        if cond in ("mpen", "dcrnn"):
            m = with_plant_inputs(cfg.mpen, cfg.protocol)
            if cond == "dcrnn":
                m = dataclasses.replace(m, network=dataclasses.replace(m.network, target="observation"))
            data, norms, _, trained, _ = train_condition_mpens(seeds, m, None, cache, workers, d)
        else:
            data = None
        for i, s in enumerate(seeds):
            if cond == "stack":
                from mpen.experiments.protocol import random_transitions

                tr = random_transitions([s], cfg.mpen.transitions, "partial", d)[0]
                _, _, _, states = stack_features(tr, cfg.mpen.stack, cfg.mpen.network.state_dim)
            else:
                tr = data[i]
                w0 = make_windows(tr, cfg.mpen.network.past, 0, norms[i], cartpole.N_ACTIONS)
                states = encode_windows(trained[i].params, w0.obs, w0.prev_action, w0.valid)
            val = split_by_episode(tr.episode, cfg.mpen.training.val_fraction, s)
            truth = np.c_[rec["state"][i], rec["obs"][i][:, 3:]]
            r2 = linear_r2(states[~val], truth[~val], states[val], truth[val])
            wr = make_windows(tr, 0, cfg.mpen.network.future, _unit(tr), cartpole.N_ACTIONS)
            rr = reward_readout_r2(states, tr.action, wr, val, cartpole.N_ACTIONS)
            grid = fit_grid(states, cfg.table.bins or 8, cfg.table)
            cells = grid.transform(states)
            _, inv, cnt = np.unique(
                cells * cartpole.N_ACTIONS + tr.action, return_inverse=True, return_counts=True
            )
            row = {
                "seed": s,
                "r2": r2.tolist(),
                "reward_readout_r2": rr.tolist(),
                "cells_visited": len(np.unique(cells)),
                "rows_in_trusted_pairs": float(np.mean(cnt[inv] >= cfg.table.min_count)),
            }
            if cond == "mpen":
                m_ = with_plant_inputs(cfg.mpen, cfg.protocol).network
                wf = make_windows(tr, m_.past, m_.future, norms[i], cartpole.N_ACTIONS)
                e = reward_error_per_horizon(trained[i].params, wf, np.flatnonzero(val))
                row["own_reward_mse"] = float(e["mse"].mean())
                row["own_reward_mse_mean"] = float(e["mse_mean"].mean())
            per_trial.append(row)
        r2 = np.array([t["r2"] for t in per_trial])
        kinds_a = np.array(kinds)
        out[cond] = {
            "names": names,
            "kinds": kinds,
            "r2_median": np.median(r2, 0).round(3).tolist(),
            "r2_cart_median": dict(
                zip(cartpole.STATE_NAMES, np.median(r2[:, :4], 0).round(3).tolist(), strict=True)
            ),
            "r2_distractor_by_kind_median": {
                k: float(np.median(r2[:, kinds_a == k].mean(1))) for k in ds.KINDS if np.any(kinds_a == k)
            },
            "r2_distractor_mean_median": float(np.median(r2[:, 4:].mean(1))) if d else None,
            "reward_readout_r2_median": float(
                np.median([np.mean(t["reward_readout_r2"]) for t in per_trial])
            ),
            "cells_visited_median": float(np.median([t["cells_visited"] for t in per_trial])),
            "rows_in_trusted_pairs_median": float(np.median([t["rows_in_trusted_pairs"] for t in per_trial])),
            "trials": per_trial,
        }
        if cond == "mpen":
            out[cond]["own_reward_mse_median"] = float(np.median([t["own_reward_mse"] for t in per_trial]))
            out[cond]["own_reward_mse_mean_median"] = float(
                np.median([t["own_reward_mse_mean"] for t in per_trial])
            )
    return out


def _unit(tr):
    from mpen.data.windows import Normalizer

    return Normalizer(np.zeros(tr.obs.shape[1]), np.ones(tr.obs.shape[1]))


RANDOM_STEPS = 21


def _table_note(settings: dict) -> str:
    t, m = settings["table"], settings["mpen"]
    return f"; table: gamma {t['gamma']}, failure prior {t['failure_prior']}, table seed {m['table_seed']}"


def figure(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    ds_ = sorted({r["distractors"] for r in rows})
    colors = {"full": "k", "mpen": "C0", "dcrnn": "C3", "stack": "C2"}
    for cond in ("full", "mpen", "dcrnn", "stack"):
        sel = [r for r in rows if r["condition"] == cond]
        if not sel:
            continue
        if cond == "full":  # independent of D: a horizontal reference
            sel = [{**sel[0], "distractors": d} for d in ds_]
        sel.sort(key=lambda r: r["distractors"])
        x = [r["distractors"] for r in sel]
        style = "--" if cond == "full" else "-o"
        c = colors[cond]
        axes[0].plot(x, [r["late_balanced_mean"] for r in sel], style, color=c, label=cond)
        axes[1].plot(x, [r["late_balanced_median"] for r in sel], style, color=c, label=cond)
        if cond != "full":
            axes[2].plot(x, [r["r2_cart_mean"] for r in sel], "-o", color=c, label=f"{cond}: cart-pole vars")
            xd = [r["distractors"] for r in sel if r["r2_distractors"] is not None]
            yd = [r["r2_distractors"] for r in sel if r["r2_distractors"] is not None]
            axes[2].plot(xd, yd, ":s", color=c, label=f"{cond}: distractors")
    for ax, t in zip(
        axes,
        ("late mean balanced steps", "late median balanced steps", "R^2 of linear read-out"),
        strict=True,
    ):
        ax.set_xscale("symlog", linthresh=4)
        ax.set_xticks(ds_)
        ax.set_xticklabels([str(d) for d in ds_])
        ax.set_xlabel("distractor observables D")
        ax.set_title(t)
        ax.grid(alpha=0.3)
    for ax in axes[:2]:  # README: uniformly random actions balance a median of 21 steps
        ax.axhline(RANDOM_STEPS, color="0.6", ls=":", label="random actions")
    axes[0].set_yscale("log")
    axes[1].set_yscale("log")
    axes[0].legend()
    axes[2].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _fmt(v, pat="{:,.0f}") -> str:
    return "–" if v is None else pat.format(v)


def markdown(doc: dict) -> str:
    """The README tables from OUT/distractors.json."""
    rows = doc["rows"]
    out = [
        "| D | condition | trials solved | median transitions to solve | late mean | late median"
        " | runs at cap (late) | reward read-out R^2 | MPEN reward MSE | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        med = r["median_transitions_to_solve"]
        solved = f"{round(r['solved_fraction'] * r['trials'])} of {r['trials']}"
        out.append(
            f"| {r['distractors']} | {r['condition']} | {solved}"
            f" | {'not reached' if med is None else f'{med:,.0f}'} | {r['late_balanced_mean']:,.0f}"
            f" | {r['late_balanced_median']:,.0f} | {r['late_runs_at_cap']:.1%}"
            f" | {_fmt(r['reward_readout_r2'], '{:.3f}')} | {_fmt(r['own_reward_mse'], '{:.4f}')}"
            f" | {r['wall_seconds']:,.0f} s |"
        )
    out += [
        "",
        "| D | state | x | x_dot | angle | angular velocity | distractors: all | cp | osc | ar | ou"
        " | cells visited | rows in pairs seen >= min_count |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["condition"] == "full":
            continue
        out.append(
            f"| {r['distractors']} | {r['condition']} | "
            + " | ".join(_fmt(r.get(f"r2_{k}"), "{:.2f}") for k in ("x", "x_dot", "theta", "theta_dot"))
            + f" | {_fmt(r['r2_distractors'], '{:.2f}')} | "
            + " | ".join(_fmt(r.get(f"r2_d_{k}"), "{:.2f}") for k in ds.KINDS)
            + f" | {_fmt(r.get('cells_visited'))} | {_fmt(r.get('rows_in_trusted_pairs'), '{:.0%}')} |"
        )
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cache", type=Path, default=None)
    p.add_argument("--distractors", default="0,4,16,64")
    p.add_argument("--conditions", default="mpen,dcrnn,stack")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=20_000)
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-full", action="store_true", help="skip the full-state reference")
    p.add_argument("--report", action="store_true", help="only print the tables of OUT/distractors.json")
    p.add_argument("--skip-analysis", action="store_true", help="no R^2 / read-outs (e.g. table variants)")
    args = p.parse_args()
    if args.report:
        doc = json.loads((args.out / "distractors.json").read_text())
        print(markdown(doc))
        t = doc["settings"]
        title = f"{t['trials']} trials, {t['protocol']['budget']:,} transitions" + _table_note(t)
        figure(doc["rows"], args.out / "figure-distractors.png", title)
        return
    base = ExperimentConfig()
    base = override(base, "trials", str(args.trials))
    base = override(base, "seed", str(args.seed))
    base = override(base, "protocol.budget", str(args.budget))
    for item in args.sets:
        k, _, v = item.partition("=")
        base = override(base, k.strip(), v.strip())
    rows, analysis, wall = [], {}, {}
    for d in [int(v) for v in args.distractors.split(",")]:
        conds = args.conditions.split(",") + (["full"] if d == 0 and not args.no_full else [])
        cfg = override(override(base, "protocol.distractors", str(d)), "conditions", ",".join(conds))
        out = args.out / f"D{d}"
        path = out / "results.json"
        if path.exists():
            doc = json.loads(path.read_text())
        else:
            doc = {"config": cfg.to_dict(), "conditions": {}, "wall_seconds": {}}
            for name in conds:
                t0 = time.perf_counter()
                print(f"D={d} {name} ...", flush=True)
                res = run_condition(name, cfg.seeds, cfg, None, args.cache, args.workers)
                doc["wall_seconds"][name] = time.perf_counter() - t0
                doc["conditions"][name] = {"trials": [r.to_dict() for r in res]}
                print(f"D={d} {name}: {doc['wall_seconds'][name]:.0f} s", flush=True)
            write_all(out, doc, cfg.protocol.eval_cap)
        t0 = time.perf_counter()
        an = {} if args.skip_analysis else analyse(cfg, d, args.cache, args.workers)
        analysis[d] = an
        wall[d] = {**doc["wall_seconds"], "analysis": time.perf_counter() - t0}
        for r in summary_rows(doc, cfg.protocol.eval_cap):
            a = an.get(r["condition"], {})
            r2c = a.get("r2_cart_median")
            rows.append(
                {
                    "distractors": d,
                    **r,
                    "wall_seconds": doc["wall_seconds"][r["condition"]],
                    "reward_readout_r2": a.get("reward_readout_r2_median"),
                    "own_reward_mse": a.get("own_reward_mse_median"),
                    "cells_visited": a.get("cells_visited_median"),
                    "rows_in_trusted_pairs": a.get("rows_in_trusted_pairs_median"),
                    "r2_cart_mean": None if r2c is None else float(np.mean(list(r2c.values()))),
                    **{f"r2_{k}": v for k, v in (r2c or {}).items()},
                    "r2_distractors": a.get("r2_distractor_mean_median"),
                    **{f"r2_d_{k}": v for k, v in a.get("r2_distractor_by_kind_median", {}).items()},
                }
            )
        print(json.dumps([r for r in rows if r["distractors"] == d], indent=1), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "distractors.json").write_text(
        json.dumps({"settings": base.to_dict(), "rows": rows, "analysis": analysis, "wall": wall}, indent=1)
    )
    keys = sorted({k for r in rows for k in r}, key=lambda k: list(rows[0]).index(k) if k in rows[0] else 99)
    with open(args.out / "distractors.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    title = f"{args.trials} trials, {args.budget:,} transitions" + _table_note(base.to_dict())
    figure(rows, args.out / "figure-distractors.png", title)
    print(markdown({"rows": rows}))


if __name__ == "__main__":
    main()
