"""The best achievable reward-forecast MSE on random-action Industrial Benchmark data, per horizon.

    python studies/industrial_benchmark/forecast_floor.py [--setpoints 10,50,90] [--episodes 200] \\
        [--stride 10] [--continuations 64]
    # a log's test rows (and with --observed: from the observations)
    python studies/industrial_benchmark/forecast_floor.py --log-seed S --episodes 30 --select 21:30 \\
        --stride 1 [--observed]

Monte Carlo of Var(r_{t+h} | s_t, a_t..a_{t+h}) over the benchmark's noise, given the true hidden state
and the actions (:mod:`ib_floor`), averaged over rows of random-action episodes: a lower bound
for any forecaster. Without ``--log-seed``: ``--episodes`` fresh episodes per setpoint. With it: the
episodes of ``mpen simulate --plant ib --setpoint <setpoints> --episodes <episodes> --max-steps <steps>
--seed S`` (setpoints taken in turn), of which ``--select a:b`` (Python slice of episode numbers), so the
floor is that of the very rows a model is evaluated on. ``pooled``: all chosen episodes together. Prints
one JSON object and a markdown table (floor ± standard error over episodes).

``--observed`` adds the floor of a forecaster that sees only the observations and actions
(:func:`ib_filter.observation_floor`: the exact Bayes filter of the hidden fatigue, then noise
paths from its posterior), computed on the same rows, and their ratio to the full-state floor.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np
from ib_filter import observation_floor
from ib_floor import floor_for_episodes, random_action_episodes
from ib_gap import REGIMES  # the fatigue regime of a row by its larger latent

from mpen.data.simulate_ib import ib_episodes
from mpen.envs import industrial_benchmark as ib

SHOWN = (0, 1, 2, 5, 10, 15, 20, 25)


def summary(per_episode: np.ndarray) -> dict[str, list[float]]:
    n = len(per_episode)
    se = per_episode.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.full(per_episode.shape[1], np.nan)
    return {"floor": per_episode.mean(0).tolist(), "se": se.tolist(), "episodes": n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setpoints", default="10,50,90")
    parser.add_argument("--episodes", type=int, default=200, help="per setpoint; with --log-seed: in the log")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=25)
    parser.add_argument("--stride", type=int, default=10, help="every stride-th row of an episode")
    parser.add_argument("--continuations", type=int, default=64, help="noise paths per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-seed", type=int, default=None, help="the episodes of `mpen simulate --seed S`")
    parser.add_argument("--select", default=":", help="with --log-seed: episodes a:b of the log")
    parser.add_argument("--observed", action="store_true", help="also the floor from the observations")
    parser.add_argument("--particles", type=int, default=2000, help="with --observed: filter particles")
    args = parser.parse_args()
    start = time.perf_counter()
    setpoints = [float(x) for x in args.setpoints.split(",")]
    rewards = None
    if args.log_seed is None:
        parts = [random_action_episodes(p, args.episodes, args.steps, args.seed) for p in setpoints]
        states, actions = (np.concatenate(x) for x in zip(*parts, strict=True))
    else:
        states, actions, rewards = ib_episodes(args.episodes, args.steps, setpoints, args.log_seed)
        chosen = np.arange(args.episodes)[slice(*(int(x) if x else None for x in args.select.split(":")))]
        states, actions, rewards = states[chosen], actions[chosen], rewards[chosen]
    r = floor_for_episodes(states, actions, args.horizon, args.stride, args.continuations, args.seed)
    episode_p = states[:, 0, ib.P]
    out: dict = {"setpoints": {}}
    for p in setpoints:
        out["setpoints"][f"{p:g}"] = summary(r["per_episode"][episode_p == p])
    out["pooled"] = summary(r["per_episode"])
    out["pooled"]["consumption_part_h0"] = float(r["consumption_part"])
    out["rows_per_horizon"] = r["rows"].tolist()
    if args.log_seed is not None:  # per episode of the log (its number in the log), e.g. to split train rows
        h0 = r["per_episode"][:, 0]
        out["per_episode_h0"] = {int(e): float(v) for e, v in zip(chosen, h0, strict=True)}
    rows = [(name, d) for name, d in out["setpoints"].items()] + [("pooled", out["pooled"])]
    if args.observed:
        o = observation_floor(
            states,
            actions,
            args.horizon,
            args.stride,
            args.particles,
            args.continuations,
            args.seed,
            rewards=rewards,
        )
        out["observed"] = {"setpoints": {}, "pooled": summary(o["per_episode"])}
        for p in setpoints:
            out["observed"]["setpoints"][f"{p:g}"] = summary(o["per_episode"][episode_p == p])
        out["observed"]["ratio_to_full_state"] = (o["floor"] / r["floor"]).tolist()
        diff = (o["per_row"] - r["per_row"])[..., 0].ravel()  # paired by row: its Monte Carlo error
        out["observed"]["difference_h0"] = {
            "mean": float(diff.mean()),
            "se": float(diff.std() / np.sqrt(len(diff))),
        }
        if "mse" in o:  # the forecaster that attains the floor, scored on the log's rewards
            out["observed"]["mse_of_posterior_mean"] = o["mse"].tolist()
        latent = np.maximum(states[..., ib.HIDDEN_V], states[..., ib.HIDDEN_G])[:, :: args.stride]
        out["observed"]["regimes_h0"] = {
            name: {
                "rows": float(np.mean(inside)),
                "full_state": float(r["per_row"][..., 0][inside].mean()),
                "observed": float(o["per_row"][..., 0][inside].mean()),
            }
            for name, (lo, hi) in REGIMES.items()
            if np.any(inside := (latent >= lo) & (latent < hi))
        }
        bad = latent == ib.DEFAULT_PARAMS.amplification_max
        out["observed"]["p_bad"] = {
            "when_bad": float(o["p_bad"][:, :: args.stride][bad].mean()) if bad.any() else None,
            "when_not": float(o["p_bad"][:, :: args.stride][~bad].mean()),
        }
        rows += [(f"{name}, from observations", d) for name, d in out["observed"]["setpoints"].items()]
        rows += [("pooled, from observations", out["observed"]["pooled"])]
    out["config"] = vars(args) | {"seconds": time.perf_counter() - start}
    out["machine"] = {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg()[0],
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
    }
    print(json.dumps(out, indent=1))
    shown = [h for h in SHOWN if h <= args.horizon]
    print("\n| setpoint | " + " | ".join(f"h={h}" for h in shown) + " |")
    print("|---|" + "---|" * len(shown))
    for name, d in rows:
        cells = [f"{d['floor'][h]:.0f} ± {d['se'][h]:.0f}" for h in shown]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
