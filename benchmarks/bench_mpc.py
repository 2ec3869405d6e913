"""Decision time of the deployed mpc policy (`mpen plan --method mpc`), in NumPy as on a plant's computer.

Run on demand: ``python benchmarks/bench_mpc.py [--members 4 --plans 27 --horizon 26 --repeats 5]``. The
networks have the IB preset's sizes (6 observations, 3 actions, 11 recalled rows, width 32, state 8,
linear skip) with random weights; what a decision costs does not depend on the weights. Prints one JSON
object: the median milliseconds per ``act`` (one step, the recall window of one plant) and per row of
``predict`` on a logged episode (windows batched), over ``--repeats`` runs, with the machine and the load.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import time

import jax
import numpy as np

from mpen.data.windows import Normalizer
from mpen.deploy.mpc import PARTS, MPCController, candidate_plans
from mpen.deploy.policy import Policy, RecallNet
from mpen.models.checkpoint import MPENModel
from mpen.models.mpen import MPENConfig, init_params


def make_policy(members: int, n_plans: int, horizon: int) -> Policy:
    cfg = MPENConfig(
        obs_dim=6, action_dim=3, past=10, future=horizon - 1, state_dim=8, hidden_dim=32, linear_skip=True
    )
    each = [init_params(jax.random.PRNGKey(i), cfg) for i in range(members)]
    stacked = jax.tree.map(lambda *v: np.stack([np.asarray(x, np.float64) for x in v]), *each)
    model = MPENModel(cfg, each[0], Normalizer(np.zeros(6), np.ones(6)), None)
    actions = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=3)))
    plans = candidate_plans("nudge", len(actions), horizon, 13)[:n_plans]  # 13: the zero action
    mpc = MPCController({k: v for k, v in stacked.items() if k in PARTS}, plans, np.ones(horizon), actions)
    names = [f"z{i}" for i in range(6)]
    return Policy(RecallNet.from_model(model), None, names, mpc, action_set=actions)


def median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=4)
    parser.add_argument("--plans", type=int, default=27)
    parser.add_argument("--horizon", type=int, default=26)
    parser.add_argument("--steps", type=int, default=200, help="act calls, and rows of the logged episode")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    policy = make_policy(args.members, args.plans, args.horizon)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(args.steps, 6))
    applied = policy.action_set[rng.integers(0, 27, args.steps)]

    def act() -> None:
        policy.reset()
        for z in obs:
            policy.act(z)

    act_s = median_s(act, args.repeats) / args.steps
    predict_s = median_s(lambda: policy.predict(obs, actions=applied), args.repeats) / args.steps
    print(
        json.dumps(
            {
                "members": args.members,
                "plans": args.plans,
                "horizon": args.horizon,
                "network_steps_per_decision": args.members * args.plans * args.horizon,
                "act_ms": 1e3 * act_s,
                "predict_ms_per_row": 1e3 * predict_s,
                "machine": {
                    "platform": platform.platform(),
                    "processor": platform.processor(),
                    "cpu_count": os.cpu_count(),
                    "load": os.getloadavg()[0],
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
