"""Off-policy evaluation against the truth: `mpen evaluate-policy`'s estimate of policies of different
quality, planned from cart-pole files, against their true discounted return in the simulator.

For each view (partial: x, x_dot, theta; full: also theta_dot) two training files are simulated (uniformly
random episodes; random plus epsilon-greedy episodes of the linear controller), an MPEN is fit on each and
policies are planned from it by several planners and settings (table, nfq, rcnn). Every policy is then
evaluated on a held-out log of its view (random and epsilon-greedy episodes, other seed) by
:func:`mpen.offpolicy.evaluate_policies` (the function behind `mpen evaluate-policy`), and its truth is the
mean discounted return of Monte Carlo rollouts of the deployed policy (its own recall, greedy) from the
simulator's start distribution, which is the log's. Reported: per policy truth, value and interval;
coverage (truth inside [ci_low, ci_high]) and the Spearman rank correlation of value and truth.

    # about 10 minutes, 2 cores
    .venv/bin/python studies/off_policy/ope_truth.py --out runs/ope_truth
    .venv/bin/python studies/off_policy/ope_truth.py --out /tmp/t --small           # the test's tiny version
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from mpen import planners
from mpen.data.io import Columns, read_dataset
from mpen.data.simulate import discounted_return, run_lengths, simulate_cartpole, write_dataset
from mpen.deploy.policy import Policy, save_policy
from mpen.models.training import TrainConfig
from mpen.offpolicy import evaluate_policies
from mpen.pipeline import fit, plan
from mpen.rl.fqe import FQEConfig

OBS = {"partial": ("x", "x_dot", "theta"), "full": ("x", "x_dot", "theta", "theta_dot")}

# (name, method, settings): the planners and settings of every training file
PLANS = (
    ("table-4", "fixed", {"bins": 4}),
    ("table-8", "quantile", {"bins": 8}),
    ("nfq-3", "nfq", {"iterations": 3, "steps": 50}),
    ("nfq-40", "nfq", {"iterations": 40, "steps": 100}),
)


@dataclass(frozen=True)
class Sizes:
    random_episodes: int = 300  # random-only training file
    mixed_random: int = 150  # the mixed file: random episodes ...
    mixed_greedy: int = 20  # ... and epsilon-greedy controller episodes
    epsilon: float = 0.3
    max_steps: int = 300
    eval_random: int = 100  # held-out log
    eval_greedy: int = 40
    eval_epsilon: float = 0.3  # random-action probability of the held-out log's controller episodes
    eval_max_steps: int = 300
    eval_spread: float = 0.0  # the held-out controller episodes steer to cart positions in +-this (0: centre)
    past: int = 3
    future: int = 10
    epochs: int = 40
    rollouts: int = 300
    cap: int = 1000
    plans: tuple = PLANS
    views: tuple = ("partial", "full")


SMALL = Sizes(
    random_episodes=60,
    mixed_random=40,
    mixed_greedy=4,
    max_steps=120,
    eval_random=40,
    eval_greedy=10,
    eval_max_steps=150,
    past=2,
    future=4,
    epochs=5,
    rollouts=100,
    cap=400,
    plans=(PLANS[0], ("nfq-3", "nfq", {"iterations": 3, "steps": 30})),
    views=("full",),
)


def columns(view: str) -> Columns:
    return Columns(OBS[view], ("action",), "reward", "episode", "t", "terminal")


def dataset(view: str, random_eps: int, greedy_eps: int, sz: Sizes, seed: int, save: Path | None = None):
    """A simulated log (training files: ``sz.epsilon``, ``sz.max_steps``; ``save``: the held-out log, with
    its own epsilon and length, also written there as CSV for `mpen evaluate-policy`)."""
    held_out = save is not None
    eps, steps = (sz.eval_epsilon, sz.eval_max_steps) if held_out else (sz.epsilon, sz.max_steps)
    spread = sz.eval_spread if held_out else 0.0
    df = simulate_cartpole(random_eps, greedy_eps, eps, steps, seed, view, target_spread=spread)
    if save is not None:
        write_dataset(save, df)
    return read_dataset(df, columns(view), name=f"{view}-{seed}.csv")


def policies(view: str, sz: Sizes, seed: int) -> list[tuple[str, Policy]]:
    """The policies planned from the view's two training files."""
    files = {
        "random": dataset(view, sz.random_episodes, 0, sz, seed),
        "mixed": dataset(view, sz.mixed_random, sz.mixed_greedy, sz, seed + 1),
    }
    out = []
    for fname, data in files.items():
        net = {"past": sz.past, "future": sz.future, "state_dim": len(OBS[view])}
        model = fit(data, net, TrainConfig(max_epochs=sz.epochs, patience=10), seed=seed)
        for name, method, given in sz.plans:
            planner, fixed = planners.resolve(method)
            settings = planner.settings(**({"gamma": 0.99} | given | fixed))
            out.append((f"{view}/{fname}/{name}", plan(model, data, method, settings, seed)))
    return out


def truth(policy: Policy, view: str, sz: Sizes, gamma: float, seed: int) -> tuple[float, float, float]:
    """(mean discounted return, its standard error, median balanced steps) of rollouts from fresh starts."""
    steps = run_lengths(policy, sz.rollouts, sz.cap, seed=seed, view=view)
    g = discounted_return(steps, gamma, sz.cap)
    return float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g))), float(np.median(steps))


def run(
    sz: Sizes, cfg: FQEConfig, seed: int = 0, say=print, out: Path | None = None, features: str = "state"
) -> dict:
    """The truth check; ``out``: also write the held-out logs (eval-VIEW.csv) and the policies there;
    ``features``: the Q function's inputs (`mpen evaluate-policy --features`)."""
    rows = []
    start = time.monotonic()
    for v, view in enumerate(sz.views):
        planned = policies(view, sz, seed + 10 * v)
        say(f"{view}: {len(planned)} policies planned, {time.monotonic() - start:.0f} s")
        if out is not None:
            for name, policy in planned:
                save_policy(out / "policies" / name.replace("/", "-"), policy)
        save = out / f"eval-{view}.csv" if out is not None else None
        log = dataset(view, sz.eval_random, sz.eval_greedy, sz, seed + 1000 + v, save)
        results = evaluate_policies([p for _, p in planned], log, cfg, seed=seed, features=features)
        say(f"{view}: evaluated, {time.monotonic() - start:.0f} s")
        for (name, policy), r in zip(planned, results, strict=True):
            t, se, med = truth(policy, view, sz, cfg.gamma, seed + 2000)
            rows.append(
                {"policy": name, "truth": t, "truth_se": se, "median_steps": med}
                | {k: r[k] for k in ("value", "fit_value", "ci_low", "ci_high", "episodes", "outside")}
                | {"inside": bool(r["ci_low"] <= t <= r["ci_high"])}
            )
            say(
                f"  {name}: truth {t:.3f} (median {med:.0f} steps), value {r['value']:.3f} "
                f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
            )
    truth_v = np.array([r["truth"] for r in rows])
    value_v = np.array([r["value"] for r in rows])
    fit_v = np.array([r["fit_value"] for r in rows])
    rho = float(spearmanr(value_v, truth_v).statistic) if len(rows) > 2 else float("nan")
    rho_fit = float(spearmanr(fit_v, truth_v).statistic) if len(rows) > 2 else float("nan")
    return {
        "gamma": cfg.gamma,
        "policies": len(rows),
        "coverage": float(np.mean([r["inside"] for r in rows])),
        "spearman": rho,
        "mean_abs_error": float(np.mean(np.abs(value_v - truth_v))),
        "spearman_single_fit": rho_fit,
        "mean_abs_error_single_fit": float(np.mean(np.abs(fit_v - truth_v))),
        "single_fit_outside_interval": int(
            np.sum([not r["ci_low"] <= r["fit_value"] <= r["ci_high"] for r in rows])
        ),
        "rows": rows,
        "settings": {
            "fqe": cfg.to_dict(),
            "sizes": {k: getattr(sz, k) for k in sz.__dataclass_fields__},
            "features": features,
        },
        "seconds": round(time.monotonic() - start, 1),
    }


def markdown(res: dict) -> str:
    lines = [
        "| policy | median steps | truth | value | single fit | ci_low | ci_high | inside |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['policy']} | {r['median_steps']:.0f} | {r['truth']:.3f} | {r['value']:.3f} | "
            f"{r['fit_value']:.3f} | "
            f"{r['ci_low']:.3f} | {r['ci_high']:.3f} | {'yes' if r['inside'] else 'no'} |"
        )
    lines.append(
        f"\ncoverage {100 * res['coverage']:.0f} % of {res['policies']}, Spearman {res['spearman']:.2f}, "
        f"mean |value - truth| {res['mean_abs_error']:.3f} (gamma {res['gamma']}, {res['seconds']:.0f} s); "
        f"single fit on all episodes: Spearman {res['spearman_single_fit']:.2f}, mean |error| "
        f"{res['mean_abs_error_single_fit']:.3f}, outside the interval for "
        f"{res['single_fit_outside_interval']}"
    )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="directory for truth.json and truth.md")
    ap.add_argument("--small", action="store_true", help="the tiny version of the test suite")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--bootstrap", type=int, default=10, help="FQE bootstrap replicates (each a refit)")
    ap.add_argument("--steps", type=int, default=10, help="FQE optimizer steps per iteration")
    ap.add_argument("--eval-greedy", type=int, help="controller episodes of the held-out log (default 40)")
    ap.add_argument("--eval-epsilon", type=float, help="their random-action probability (default 0.3)")
    ap.add_argument(
        "--eval-spread", type=float, help="their target cart positions, uniform in +-this (default 0: centre)"
    )
    ap.add_argument(
        "--features", default="state", help="the Q function's inputs (state, state+obs, state+stack)"
    )
    args = ap.parse_args()
    sz = SMALL if args.small else Sizes()
    given = {k: getattr(args, k) for k in ("eval_greedy", "eval_epsilon", "eval_spread")}
    sz = dataclasses.replace(sz, **{k: v for k, v in given.items() if v is not None})
    cfg = FQEConfig(gamma=args.gamma, bootstrap=args.bootstrap, steps=args.steps)
    args.out.mkdir(parents=True, exist_ok=True)
    res = run(sz, cfg, args.seed, say=lambda s: print(s, flush=True), out=args.out, features=args.features)
    (args.out / "truth.json").write_text(json.dumps(res, indent=2))
    (args.out / "truth.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
