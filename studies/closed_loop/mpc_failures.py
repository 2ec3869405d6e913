"""How do the runs of ``mpen-mpc`` fail? Greedy model-predictive control (the condition's own controller;
default: nudge plans, rest action 1, F + 1 steps, gamma 1) through every network of a run's ``--cache``
(the networks of the random data), 10 runs of N steps each (a failed run restarts); per failure, which
bound was nearer: the cart's |x| / 2.4 or the pole's |theta| / 12 degrees.

    python studies/closed_loop/mpc_failures.py CACHE_DIR [--steps 3000] [--candidates both] [--gamma 0.9]
        [--json FILE]     # also the counts per network, the settings and the provenance as JSON

A run's five networks of the random data, without the run (`mpen reproduce --preset recommended` trains
the same ones for seeds 1000-1004):

    python studies/distractors/analyze_mpen.py --cache CACHE_DIR --trials 5 --seed 1000 --preset recommended
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mpen.experiments import agent as ag
from mpen.experiments.conditions.control import MPCSettings
from mpen.experiments.protocol import stack_agents
from mpen.models.checkpoint import load_model
from mpen.provenance import provenance

RUNS = 10


def failures(model_dir: Path, steps: int, mpc: MPCSettings) -> dict:
    """Failures of RUNS side-by-side greedy runs of ``steps`` steps: by the cart, by the pole, and lengths."""
    m = load_model(model_dir)
    one = {
        "mean": np.asarray(m.obs_normalizer.mean, np.float32),
        "std": np.asarray(m.obs_normalizer.std, np.float32),
        **mpc.agent_arrays(m.config.future),
    }
    agents = stack_agents([one] * RUNS)
    agents["mpen"] = stack_agents([m.params] * RUNS)
    spec = ag.AgentSpec("partial", m.config.past, True, controller="mpc")
    keys = jnp.stack([jax.random.PRNGKey(1000 + i) for i in range(RUNS)])
    state, buf = ag.start_batch(spec, agents, keys)
    _, _, _, rec = ag.explore(spec, agents, state, buf, keys, steps, 0.0)
    term, s = np.asarray(rec["terminal"]), np.asarray(rec["state"])
    x_limit, theta_limit = 2.4, 12 * np.pi / 180
    cart = pole = 0
    lengths: list[int] = []
    for r in range(RUNS):
        ends = np.flatnonzero(term[r])
        lengths += np.diff(np.r_[-1, ends]).tolist()
        by_cart = np.abs(s[r, ends, 0]) / x_limit > np.abs(s[r, ends, 2]) / theta_limit
        cart, pole = cart + int(by_cart.sum()), pole + int((~by_cart).sum())
    return {"cart": cart, "pole": pole, "median_length": float(np.median(lengths)) if lengths else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cache", type=Path, help="a run's --cache directory of trained networks")
    p.add_argument("--steps", type=int, default=3000, help="steps per run (a failed run restarts)")
    p.add_argument("--candidates", default="nudge", help="nudge, held or both (mpc.candidates)")
    p.add_argument("--horizon", type=int, default=0, help="steps of a plan (0: F + 1)")
    p.add_argument("--gamma", type=float, default=1.0, help="weight gamma^h of step h")
    p.add_argument("--json", type=Path, help="also write the counts, the settings and the provenance here")
    args = p.parse_args()
    mpc = MPCSettings(candidates=args.candidates, horizon=args.horizon, gamma=args.gamma)
    networks = []
    for d in sorted(args.cache.glob("*-seed*")):
        f = failures(d, args.steps, mpc)
        networks.append({"network": d.name, **f})
        print(
            f"{d.name}: {f['cart'] + f['pole']} failures, {f['cart']} by the cart, {f['pole']} by the pole; "
            f"median run {f['median_length']}"
        )
    if args.json is not None:
        settings = {"steps": args.steps, "runs": RUNS, "candidates": args.candidates}
        settings |= {"horizon": args.horizon, "gamma": args.gamma}
        doc = {
            "provenance": provenance(),
            "settings": settings,
            "networks": networks,
            "failures": sum(n["cart"] + n["pole"] for n in networks),
            "by_cart": sum(n["cart"] for n in networks),
            "by_pole": sum(n["pole"] for n in networks),
        }
        args.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
