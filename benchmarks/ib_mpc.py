"""A prototype, not a library controller: model-predictive control of the Industrial Benchmark through an
MPEN, re-planning at every step among the actions of {-1, 0, 1}^3 held for the model's F+1 steps
(``--candidates held``), or applied once and followed by holding still (``nudge``), or both.

    python benchmarks/ib_mpc.py --model MODEL [--episodes-per-setpoint 10]

At every step the window of the last P+1 observations and actions (as the deployed policy's recall sees
it) is encoded, the model forecasts the rewards of each of the 27 held sequences (the mean of its forecast
networks where it has several), and the first action of the best sum is applied. Scored as
``ib_policy.py`` scores a policy: the same episodes (``reset(seed=100000 + i)``), against holding still
(0, 0, 0), the best constant there. It tests whether a model that ranks held actions right
(``ib_sustained.py``) controls the plant when it is asked only what it is good at.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

import mpen  # noqa: F401  (registers the environment)

SETPOINTS = (10.0, 50.0, 90.0)
SEED_BASE = 100_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--episodes-per-setpoint", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--candidates", choices=("held", "nudge", "both"), default="held")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    from mpen.models import mpen as net
    from mpen.models.checkpoint import load_model

    model = load_model(args.model)
    cfg = model.config
    actions = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=3)), np.float32)
    held = np.repeat(actions[:, None, :], cfg.future + 1, axis=1)  # (27, F+1, 3): each action held
    nudge = np.zeros_like(held)
    nudge[:, 0] = actions  # each action once, then holding still (one step of improvement on holding still)
    plans = {"held": held, "nudge": nudge, "both": np.concatenate([held, nudge])}[args.candidates]
    first = jnp.asarray(plans[:, 0])
    plans = jnp.asarray(plans)
    members = model.forecast_members or jax.tree.map(lambda v: np.asarray(v)[None], model.params)
    offset, scale = model.reward_scale

    @jax.jit
    def choose(obs, prev, valid):
        def one(params):
            s0 = net.encode(params, obs, prev, valid)
            return jax.vmap(net.rollout_rewards, in_axes=(None, None, 0))(params, s0, plans).sum(-1)

        return first[jnp.argmax(jax.vmap(one)(members).mean(0))]

    past = cfg.past + 1
    results: dict = {}
    start = time.perf_counter()
    for p in SETPOINTS:
        env = gymnasium.make("mpen/IndustrialBenchmark-v0", setpoint=p, max_episode_steps=args.steps)
        mpc, still = [], []
        for i in range(args.episodes_per_setpoint):
            for controller, out in (("mpc", mpc), ("still", still)):
                obs_w = np.zeros((past, cfg.obs_dim), np.float32)
                prev_w = np.zeros((past, 3), np.float32)
                valid = np.zeros(past, np.float32)
                obs, _ = env.reset(seed=SEED_BASE + i)
                last, total = np.zeros(3, np.float32), 0.0
                for t in range(args.steps):
                    obs_w = np.concatenate([obs_w[1:], model.obs_normalizer(obs[None]).astype(np.float32)])
                    prev_w = np.concatenate([prev_w[1:], (last if t else np.zeros(3, np.float32))[None]])
                    valid = np.r_[valid[1:], 1.0].astype(np.float32)
                    a = np.asarray(choose(obs_w, prev_w, valid)) if controller == "mpc" else np.zeros(3)
                    obs, r, *_ = env.step(np.asarray(a, np.float64))
                    total += float(r)
                    last = np.asarray(a, np.float32)
                out.append(total / args.steps)
        gain = np.subtract(mpc, still)
        results[f"{p:g}"] = {
            "mpc": float(np.mean(mpc)),
            "hold_still": float(np.mean(still)),
            "paired_gain": float(gain.mean()),
            "se": float(gain.std(ddof=1) / np.sqrt(len(gain))) if len(gain) > 1 else None,
            "won": int((gain > 0).sum()),
            "episodes": len(gain),
        }
        print(f"p={p:g}: {results[f'{p:g}']}", flush=True)
    doc = {
        "model": str(args.model),
        "candidates": args.candidates,
        "results": results,
        "seconds": time.perf_counter() - start,
    }
    doc["reward_scale"] = [offset, scale]
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
