"""Re-run only the evaluation of a finished studies/off_policy/ope_truth.py run: its saved policies on its
saved
held-out logs, with other FQE settings, against the truths it stored (which do not depend on FQE). The
training files, fits, plans and Monte Carlo truths are not redone, so a setting is compared with the
original on exactly the same policies and logs.

    .venv/bin/python studies/off_policy/ope_reeval.py runs/ope-stack-s2 --seed 2 --out runs/ope-stack-s2-m0 \
        --target-margin 0

Writes truth.json and truth.md in ``--out`` in ope_truth's format (studies/off_policy/ope_pool.py pools them).
``--seed`` must be the run's own seed: FQE's random numbers are drawn from it, as in the run.
``--averager K``: a k-nearest-neighbour averager in place of the Q network
(studies/off_policy/ope_diagnose.py),
the value its fit on all episodes, the interval the percentile interval of ``--bootstrap`` refits on
episode resamples.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from ope_diagnose import averager_fqe
from ope_truth import columns, markdown
from scipy.stats import spearmanr

from mpen.data.io import read_dataset
from mpen.deploy.policy import load_policy
from mpen.offpolicy import evaluate_policies, evaluate_with_model, policy_log
from mpen.rl.fqe import FQEConfig, episode_counts
from mpen.rl.model_ope import ModelEvalConfig


def averaged(policies: list, log, cfg: FQEConfig, seed: int, features: str, k: int) -> list[dict]:
    """evaluate_policies' rows, from the k-nearest-neighbour averager instead of the Q network."""
    out = []
    for p in policies:
        d = policy_log(p, log, features)
        n_actions = len(p.action_labels)
        v = averager_fqe(d, cfg.gamma, k, n_actions)[0]
        draws = episode_counts(len(d["x_start"]), cfg.bootstrap, np.random.default_rng(seed))[1:]
        boot = [averager_fqe(d, cfg.gamma, k, n_actions, c)[0] for c in draws]
        alpha = (1.0 - cfg.level) / 2
        lo, hi = np.quantile(boot, [alpha, 1 - alpha]) if boot else (v, v)
        row = {"value": v, "fit_value": v, "ci_low": float(lo), "ci_high": float(hi)}
        out.append(row | {"episodes": len(d["x_start"]), "outside": 0.0})
    return out


def reeval(
    run: Path,
    cfg: FQEConfig,
    seed: int,
    features: str,
    say=print,
    averager: int = 0,
    model: ModelEvalConfig | None = None,
) -> dict:
    old = json.loads((run / "truth.json").read_text())
    by_view: dict[str, list[dict]] = {}
    for r in old["rows"]:
        by_view.setdefault(r["policy"].split("/")[0], []).append(r)
    rows = []
    start = time.monotonic()
    for view, olds in by_view.items():
        log = read_dataset(str(run / f"eval-{view}.csv"), columns(view), name=f"eval-{view}.csv")
        policies = [load_policy(run / "policies" / r["policy"].replace("/", "-")) for r in olds]
        if model is not None:
            results = evaluate_with_model(policies, log, model, seed=seed)
        elif averager:
            results = averaged(policies, log, cfg, seed, features, averager)
        else:
            results = evaluate_policies(policies, log, cfg, seed=seed, features=features)
        for o, r in zip(olds, results, strict=True):
            t = o["truth"]
            rows.append(
                {k: o[k] for k in ("policy", "truth", "truth_se", "median_steps")}
                | {k: r[k] for k in ("value", "fit_value", "ci_low", "ci_high", "episodes", "outside")}
                | {"inside": bool(r["ci_low"] <= t <= r["ci_high"])}
            )
        say(f"{view}: evaluated, {time.monotonic() - start:.0f} s")
    truth_v = np.array([r["truth"] for r in rows])
    value_v = np.array([r["value"] for r in rows])
    fit_v = np.array([r["fit_value"] for r in rows])
    return {
        "gamma": cfg.gamma,
        "policies": len(rows),
        "coverage": float(np.mean([r["inside"] for r in rows])),
        "spearman": float(spearmanr(value_v, truth_v).statistic),
        "mean_abs_error": float(np.mean(np.abs(value_v - truth_v))),
        "spearman_single_fit": float(spearmanr(fit_v, truth_v).statistic),
        "mean_abs_error_single_fit": float(np.mean(np.abs(fit_v - truth_v))),
        "single_fit_outside_interval": int(
            np.sum([not r["ci_low"] <= r["fit_value"] <= r["ci_high"] for r in rows])
        ),
        "rows": rows,
        "settings": {"fqe": cfg.to_dict(), "features": features, "reevaluated": str(run), "seed": seed}
        | {"averager": averager, "model": model.to_dict() if model is not None else None},
        "seconds": round(time.monotonic() - start, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a directory written by ope_truth.py --out")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, required=True, help="the run's seed (ope_truth.py --seed)")
    ap.add_argument("--features", default=None, help="default: the run's own")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--bootstrap", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--target-margin", type=float, default=1.0)
    ap.add_argument("--averager", type=int, default=0, help="k of a nearest-neighbour averager (0: network)")
    ap.add_argument("--method", default="fqe", help="fqe, or model (mpen.rl.model_ope)")
    ap.add_argument("--model-lags", type=int, default=1)
    ap.add_argument("--model-steps", type=int, default=60000)
    ap.add_argument("--model-hidden", default="64,64")
    ap.add_argument(
        "--model-halt",
        type=float,
        default=0.0,
        help="model.halt (0, no halt: how the page's numbers were measured, before the halt existed)",
    )
    args = ap.parse_args()
    old = json.loads((args.run / "truth.json").read_text())
    features = args.features or old.get("settings", {}).get("features", "state")
    cfg = FQEConfig(
        gamma=args.gamma, bootstrap=args.bootstrap, steps=args.steps, target_margin=args.target_margin
    )
    model = None
    if args.method == "model":
        hidden = tuple(int(h) for h in args.model_hidden.split(","))
        model = ModelEvalConfig(
            gamma=args.gamma,
            bootstrap=args.bootstrap,
            lags=args.model_lags,
            steps=args.model_steps,
            hidden=hidden,
            halt=args.model_halt,
        )
    res = reeval(args.run, cfg, args.seed, features, lambda s: print(s, flush=True), args.averager, model)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "truth.json").write_text(json.dumps(res, indent=2))
    (args.out / "truth.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
