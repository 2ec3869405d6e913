"""On-demand benchmark of the tabular RL layer: ``python benchmarks/bench_pi.py [--transitions N]``.

Builds synthetic transitions on an 8**4 = 4,096-cell grid with 3 actions and cart-pole-like local
structure (each step moves every coordinate by at most one cell, mean-reverting towards the centre,
actions push dims 1 and 3; leaving the grid is a failure), then times ``estimate_model`` and
``policy_iteration`` cold and warm-started from the policy of the model one online step (1,000
transitions) earlier. Prints JSON with medians in milliseconds and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy

from mpen.rl.policy_iteration import policy_iteration
from mpen.rl.tabular import estimate_model
from mpen.stages.table import online

BINS, DIMS, ACTIONS = 8, 4, 3


def synthetic_transitions(n: int, seed: int = 0, walkers: int = 500) -> dict[str, np.ndarray]:
    """n transitions from parallel random-action walkers; failed walkers restart near the centre."""
    rng = np.random.default_rng(seed)
    centre = (BINS - 1) / 2

    def restart(k: int) -> np.ndarray:
        return rng.integers(BINS // 2 - 1, BINS // 2 + 1, size=(k, DIMS))

    cells = restart(walkers)
    push = np.array([0.0, 0.12, 0.0, 0.12])
    out: dict[str, list[np.ndarray]] = {"s": [], "a": [], "r": [], "s_next": [], "terminal": []}
    steps = -(-n // walkers)
    weights = BINS ** np.arange(DIMS - 1, -1, -1)
    for _ in range(steps):
        actions = rng.integers(0, ACTIONS, size=walkers)
        bias = -0.03 * (cells - centre) + push * (actions[:, None] - 1)
        p_up = np.clip(0.25 + bias, 0.02, 0.9)
        p_down = np.clip(0.25 - bias, 0.02, 0.9)
        u = rng.random(cells.shape)
        nxt = cells + (u < p_up) - ((u >= p_up) & (u < p_up + p_down))
        failed = ((nxt < 0) | (nxt >= BINS)).any(axis=1)
        out["s"].append(cells @ weights)
        out["a"].append(actions)
        out["r"].append(np.where(failed, -1.0, 0.0))
        out["s_next"].append(np.where(failed, -1, np.clip(nxt, 0, BINS - 1) @ weights))
        out["terminal"].append(failed)
        cells = np.where(failed[:, None], restart(walkers), nxt)
    return {k: np.concatenate(v)[:n] for k, v in out.items()}


def cartpole_transitions(n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions the online protocol collects on the full state (one trial), discretized."""
    import dataclasses

    from mpen.experiments import agent as ag
    from mpen.experiments import protocol as pr
    from mpen.rl.table import TableConfig

    captured: dict = {}
    real_plan = pr.plan_table

    def spy(records, grid, table, n_actions, init_policy=None):
        captured["data"], captured["grid"] = records, grid
        return real_plan(records, grid, table, n_actions, init_policy)

    pr.plan_table = spy
    try:
        cfg = dataclasses.replace(pr.ProtocolConfig(), budget=n, eval_runs=1, eval_cap=1_000)
        pr.run_online(ag.AgentSpec("full", 0, False), pr.raw_agents(4, 1), [seed], cfg, online(TableConfig()))
    finally:
        pr.plan_table = real_plan
    d, grid = captured["data"], captured["grid"]
    return {
        "s": grid.transform(d["x"]),
        "a": d["action"],
        "r": d["reward"],
        "s_next": grid.transform(d["x_next"]),
        "terminal": d["terminal"],
    }


def median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    result = fn()  # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--gamma", type=float, default=0.9)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--cartpole",
        action="store_true",
        help="real data instead: epsilon-greedy (0.15) transitions of the online protocol on the full state, "
        "discretized on the default 8^4 grid",
    )
    args = parser.parse_args()

    n_states = BINS**DIMS
    data = (
        cartpole_transitions(args.transitions, args.seed)
        if args.cartpole
        else synthetic_transitions(args.transitions, seed=args.seed)
    )
    prev = {k: v[: max(args.transitions - 1_000, 1)] for k, v in data.items()}

    def estimate(d: dict[str, np.ndarray] = data) -> Any:
        return estimate_model(**d, n_states=n_states, n_actions=ACTIONS)

    t_est, model = median_ms(estimate, args.repeats)
    prev_policy = policy_iteration(estimate(prev), gamma=args.gamma).policy
    t_cold, cold = median_ms(lambda: policy_iteration(model, gamma=args.gamma), args.repeats)
    t_warm, warm = median_ms(
        lambda: policy_iteration(model, gamma=args.gamma, init_policy=prev_policy), args.repeats
    )
    t_direct, direct = median_ms(
        lambda: policy_iteration(model, gamma=args.gamma, solver="direct"), max(args.repeats // 3, 1)
    )
    has_successors = np.diff(model.transitions.indptr).reshape(n_states, ACTIONS) > 0
    live_states = int(has_successors.any(axis=1).sum())
    report = {
        "data": "cart-pole online protocol" if args.cartpole else "synthetic",
        "transitions": args.transitions,
        "n_states": n_states,
        "n_actions": ACTIONS,
        "gamma": args.gamma,
        "failure_rate": float(data["terminal"].mean()),
        "visited_states": int(np.unique(data["s"]).size),
        "states_with_successors": live_states,
        "transition_nnz": int(model.transitions.nnz),
        "estimate_model_ms": round(t_est, 3),
        "policy_iteration_cold_ms": round(t_cold, 3),
        "policy_iteration_cold_iterations": cold.iterations,
        "policy_iteration_warm_ms": round(t_warm, 3),
        "policy_iteration_warm_iterations": warm.iterations,
        "warm_equals_cold": bool(np.allclose(warm.values, cold.values, atol=1e-10)),
        "estimate_plus_warm_ms": round(t_est + t_warm, 3),
        "policy_iteration_cold_direct_lu_ms": round(t_direct, 3),
        "direct_lu_max_value_diff": float(np.abs(direct.values - cold.values).max()),
        "repeats": args.repeats,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
        },
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
