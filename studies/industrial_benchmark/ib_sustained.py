"""How well an Industrial Benchmark MPEN forecasts what a planner asks of it: the return of a *sustained*
action, which a random-action log never shows.

    python studies/industrial_benchmark/ib_fit.py --log-seed 3 --variants plant --no-floor --keep kept3
    python studies/industrial_benchmark/ib_sustained.py --kept kept3 --log-seed 3 --model model-plant-seed0

On every ``--stride``-th test row of ``ib_fit.py``'s protocol whose future window lies inside its
episode, the logged future actions are replaced by one constant action held for the model's F+1 steps; the
model's forecast of the summed rewards is compared with the plant's expected sum from the row's hidden state
(``--paths`` noise paths of the simulator from ``ib_episodes``' state). Per action: the mean predicted and
true sum, their gap (bias) and the correlation over rows of the predicted and true *gain* over holding
(0, 0, 0) (what a planner uses to choose). The logged random actions themselves come first, as a reference
the model was trained on. Prints JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ib_gap import test_windows  # the model's test windows and their rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kept", type=Path, required=True, help="a --keep directory of ib_fit.py")
    parser.add_argument("--log-seed", type=int, required=True)
    parser.add_argument("--model", default="model-plant-seed0")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--stride", type=int, default=25)
    parser.add_argument("--paths", type=int, default=64)
    parser.add_argument("--levels", default="-1,0,1", help="the constant actions: levels^3")
    args = parser.parse_args()

    from mpen.data.simulate_ib import ib_episodes
    from mpen.envs import industrial_benchmark as ib
    from mpen.pipeline import predict_rewards

    model, _, w, position = test_windows(args.kept, args.model)
    full = np.flatnonzero(w.mask.min(axis=1) > 0)[:: args.stride]
    w = w.take(full)
    episode, t = position(full)
    states, _, rewards = ib_episodes(args.episodes, args.steps, [10.0, 50.0, 90.0], args.log_seed)
    s0 = states[episode, t]
    horizon = model.config.future + 1
    logged_true = np.stack([rewards[e, i : i + horizon] for e, i in zip(episode, t, strict=True)]).sum(1)

    def true_sum(action: np.ndarray) -> np.ndarray:
        acts = jnp.broadcast_to(jnp.asarray(action, jnp.float64), (horizon, 3))

        def one(state, key):
            keys = jax.random.split(key, args.paths)
            _, r = jax.vmap(ib.rollout, in_axes=(None, None, 0))(state, acts, keys)
            return r.sum(1).mean()

        keys = jax.random.split(jax.random.key(args.log_seed), len(s0))
        return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(s0), keys))

    levels = [float(x) for x in args.levels.split(",")]
    out: dict = {"log_seed": args.log_seed, "model": args.model, "rows": len(full), "horizon": horizon}
    pred_logged = predict_rewards(model, w).sum(1)
    out["logged random actions"] = {
        "predicted": float(pred_logged.mean()),
        "true": float(logged_true.mean()),
        "rmse": float(np.sqrt(((pred_logged - logged_true) ** 2).mean())),
    }
    with jax.enable_x64(True):
        rows = {}
        for a in itertools.product(levels, repeat=3):
            held = np.broadcast_to(np.asarray(a, np.float32), w.future_action.shape).copy()
            pred = predict_rewards(model, dataclasses.replace(w, future_action=held)).sum(1)
            rows[",".join(f"{x:g}" for x in a)] = (pred, true_sum(np.asarray(a)))
    p0, t0 = rows["0,0,0"]
    for name, (pred, true) in rows.items():
        gain_p, gain_t = pred - p0, true - t0
        out[name] = {
            "predicted": float(pred.mean()),
            "true": float(true.mean()),
            "rmse": float(np.sqrt(((pred - true) ** 2).mean())),
            "predicted_gain": float(gain_p.mean()),
            "true_gain": float(gain_t.mean()),
            "gain_correlation": None if name == "0,0,0" else float(np.corrcoef(gain_p, gain_t)[0, 1]),
            "sign_agreement": None if name == "0,0,0" else float(np.mean(np.sign(gain_p) == np.sign(gain_t))),
        }
    print(json.dumps(out, indent=1))
    print()
    print(f"Sums of rewards over {horizon} steps, {len(full)} test rows (log seed {args.log_seed}):")
    print()
    print("| future actions | predicted | true | RMSE | predicted gain | true gain | corr. of gains |")
    print("|---|---|---|---|---|---|---|")
    r = out["logged random actions"]
    print(f"| logged (random) | {r['predicted']:,.0f} | {r['true']:,.0f} | {r['rmse']:,.0f} | | | |")
    for name in sorted(rows, key=lambda k: -out[k]["true"]):
        r = out[name]
        corr = "" if r["gain_correlation"] is None else f"{r['gain_correlation']:.2f}"
        print(
            f"| {name} held | {r['predicted']:,.0f} | {r['true']:,.0f} | {r['rmse']:,.0f} | "
            f"{r['predicted_gain']:+,.0f} | {r['true_gain']:+,.0f} | {corr} |"
        )


if __name__ == "__main__":
    main()
