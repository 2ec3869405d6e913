"""Where the time of a greedy evaluation step goes (on demand), for the agents of `--preset recommended`.

    python benchmarks/bench_eval_step.py [--trials 5] [--runs 10] [--steps 2000] [--repeats 3]

One program steps ``trials x runs`` greedy runs together (as the protocol's evaluation does for a chunk of
trials) for a fixed number of steps, with parts of the agent switched on one at a time: the plant alone
(a fixed rule), the MPEN recall (a 24-wide network, 10 lags), the Q ensemble (5 members of 32x32, whitened,
pessimistic) on the observation, and both (the mpen-nfq agent). Random weights: the cost of a step does not
depend on them. Prints microseconds per step (all lanes together) and per lane-step as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from functools import partial

import jax
import jax.numpy as jnp

from mpen.experiments import agent as ag
from mpen.models.mpen import MPENConfig, init_params
from mpen.models.recall import filter_push
from mpen.rl import nfq


def make_agents(trials: int) -> tuple[ag.AgentSpec, dict]:
    cfg = MPENConfig(obs_dim=3, action_dim=3, hidden_dim=24)
    spec = ag.AgentSpec("partial", cfg.past, True, controller="q", with_obs=True)
    keys = jax.random.split(jax.random.PRNGKey(0), trials)
    q_cfg = nfq.NFQConfig(ensemble=5, pessimism=1.0, scaling="whiten")
    agents = {
        "mean": jnp.zeros((trials, 3)),
        "std": jnp.ones((trials, 3)),
        "mpen": jax.vmap(lambda k: init_params(k, cfg))(keys),
        "q": nfq.init_batch(keys, cfg.state_dim + 3, 3, q_cfg),
    }
    return spec, agents


def stepper(spec: ag.AgentSpec, use_mpen: bool, use_q: bool, steps: int):
    """A jitted program: ``steps`` greedy steps of every lane, the parts switched on as given."""

    def feats(agent, buf):
        if use_mpen:
            return ag.features(spec, agent, buf)
        obs = buf.obs[-1]
        return jnp.concatenate([obs, obs, obs[:1]])  # the Q network's input width, without the recall

    def act(agent, x):
        return nfq.greedy_action(agent["q"], x) if use_q else (x[2] > 0).astype(jnp.int32) * 2

    def one(agent, state, buf, fails):
        action = act(agent, feats(agent, buf))
        nxt, _, term = spec.plant.step(state, action)
        pushed = filter_push(buf, ag._observe(spec, agent, nxt), jax.nn.one_hot(action, spec.n_actions))
        return nxt, pushed, fails + term

    batched = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0)))

    @jax.jit
    def run(agents, keys):
        start = partial(ag.start, spec, plant=spec.eval_plant)
        state, buf = jax.vmap(jax.vmap(start, in_axes=(None, 0)))(agents, keys)
        init = (state, buf, jnp.zeros(keys.shape[:2], jnp.int32))
        return jax.lax.fori_loop(0, steps, lambda i, c: batched(agents, *c), init)[2]

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=5, help="agents in one program (the runner's chunk)")
    p.add_argument("--runs", type=int, default=10, help="evaluation runs per agent")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    spec, agents = make_agents(args.trials)
    keys = jax.random.split(jax.random.PRNGKey(1), args.trials * args.runs).reshape(args.trials, args.runs, 2)
    parts = {"plant": (False, False), "mpen recall": (True, False), "q ensemble": (False, True)}
    parts["mpen-nfq agent"] = (True, True)
    out = {"trials": args.trials, "runs": args.runs, "steps": args.steps, "us_per_step": {}}
    for name, (use_mpen, use_q) in parts.items():
        run = stepper(spec, use_mpen, use_q, args.steps)
        run(agents, keys).block_until_ready()  # compile
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            run(agents, keys).block_until_ready()
            times.append(time.perf_counter() - t0)
        out["us_per_step"][name] = round(statistics.median(times) / args.steps * 1e6, 1)
    lanes = args.trials * args.runs
    out["us_per_lane_step"] = {k: round(v / lanes, 2) for k, v in out["us_per_step"].items()}
    out["seconds_per_100k_step_evaluation"] = round(out["us_per_step"]["mpen-nfq agent"] * 0.1, 1)
    out["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "load": os.getloadavg()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
