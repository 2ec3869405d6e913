"""What a window of P past rows costs a forecaster of the Industrial Benchmark's reward at horizon 0.

    python studies/industrial_benchmark/ib_window_floor.py --log-seed 1 [--windows 5,10,20,30] [--stride 5]

For the test rows of ``ib_fit.py``'s protocol (episodes 21-29 of ``mpen simulate --plant ib
--setpoint 10,50,90 --episodes 30 --seed S``): the exact Bayes filter of the hidden fatigue
(:func:`ib_filter.filter_episode`) sees only the rows t - P .. t, starting from the latents'
marginal law at the row's setpoint (drawn from all rows of the training episodes 0-20 at that setpoint),
or from the known start where the window reaches it; "all" is the whole history. Its Var(r_t | window) in
closed form (:func:`ib_filter.reward_variance_now` of the posterior draws). The rest of the
hidden state (goldstone, cost history) is taken as known, so each number is a lower bound of that
window's floor. An MPEN with ``--past P`` reads P + 1 rows. Prints JSON
and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from ib_filter import filter_episode, reward_variance_now

from mpen.data.simulate_ib import ib_episodes
from mpen.envs import industrial_benchmark as ib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-seed", type=int, required=True)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--train", type=int, default=21)
    parser.add_argument("--windows", default="5,10,20,30")
    parser.add_argument("--stride", type=int, default=5, help="every stride-th test row")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    windows = [int(w) for w in args.windows.split(",")]
    states, actions, _ = ib_episodes(args.episodes, 1000, [10.0, 50.0, 90.0], args.log_seed)
    rng = np.random.default_rng(args.seed)
    latent_pool = {
        p: states[: args.train][states[: args.train, :, ib.P] == p][:, [ib.HIDDEN_V, ib.HIDDEN_G]]
        for p in np.unique(states[: args.train, 0, ib.P])
    }
    sums = {str(w): [] for w in windows} | {"all": []}
    for e in range(args.train, args.episodes):
        obs, p = states[e, :, : ib.N_OBS], states[e, 0, ib.P]
        whole = filter_episode(obs, args.particles, 64, args.seed + e)
        for t in range(0, len(obs), args.stride):
            sums["all"].append(reward_variance_now(states[e, t], actions[e, t], whole[t]))
            for w in windows:
                first = t - w
                if first <= 0:
                    initial, first = None, 0
                else:
                    pool = latent_pool[p]
                    initial = pool[rng.integers(len(pool), size=args.particles)]
                post = filter_episode(obs[first : t + 1], args.particles, 64, args.seed + e, initial=initial)
                sums[str(w)].append(reward_variance_now(states[e, t], actions[e, t], post[-1]))
    out = {
        "log_seed": args.log_seed,
        "rows": len(sums["all"]),
        "floor_h0": {k: float(np.mean(v)) for k, v in sums.items()},
        "config": vars(args) | {"seconds": time.perf_counter() - start},
    }
    print(json.dumps(out, indent=1))
    print("| past rows seen | " + " | ".join(f"P = {w}" for w in windows) + " | whole history |")
    print("|---|" + "---|" * (len(windows) + 1))
    print(
        f"| floor at h=0, log {args.log_seed} | "
        + " | ".join(f"{v:.0f}" for v in out["floor_h0"].values())
        + " |"
    )


if __name__ == "__main__":
    main()
