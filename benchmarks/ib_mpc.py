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
(``ib_policy.run_episodes`` runs the episodes.)
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ib_policy import SETPOINTS, run_episodes  # the same episodes, scored the same way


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
    from mpen.models.recall import filter_push, filter_reset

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

    @jax.jit
    def choose(obs, prev, valid):
        def one(params):
            s0 = net.encode(params, obs, prev, valid)
            return jax.vmap(net.rollout_rewards, in_axes=(None, None, 0))(params, s0, plans).sum(-1)

        return first[jnp.argmax(jax.vmap(one)(members).mean(0))]

    def make_mpc(i: int):
        """The controller of one episode: the recall window of the deployed policy (normalized, clipped
        observations; the action before each, zeros at the start), re-planned at every step."""
        buf, last = filter_reset(cfg.past, cfg.obs_dim, cfg.action_dim), None

        def act(obs: np.ndarray) -> np.ndarray:
            nonlocal buf, last
            z = net.clip_inputs(model.obs_normalizer(np.asarray(obs, np.float64)[None])[0], cfg.input_clip)
            buf = filter_push(buf, jnp.asarray(z), jnp.zeros(3) if last is None else jnp.asarray(last))
            last = np.asarray(choose(*buf), np.float64)
            return last

        return act

    results: dict = {}
    start = time.perf_counter()
    for p in SETPOINTS:
        n = args.episodes_per_setpoint
        mpc = run_episodes(make_mpc, p, n, args.steps)
        still = run_episodes(lambda i: lambda obs: np.zeros(3), p, n, args.steps)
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
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
