"""MPEN speed (on demand): training epoch time, vmapped trials, and online recall steps per second.

    python benchmarks/bench_mpen.py [--trials 25] [--repeats 3]

Epoch time is measured for the jitted, lax.scan-ed, trial-vmapped program at 1 and --trials networks,
beside a straightforward reference in the same run: the same loss and gradient step without jit
(op-by-op JAX, a Python loop over minibatches), timed over a few minibatches and scaled to an epoch.
Recall: exploration steps per second with the MPEN state recalled online at every step (the past network
re-run over its window), beside the same loop on the raw observation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np
import optax

from mpen.data.windows import Normalizer, make_windows
from mpen.experiments import agent as ag
from mpen.experiments.protocol import random_transitions, stack_agents
from mpen.models import mpen as net
from mpen.models.training import BATCH_FIELDS, TrainConfig, _stack, _val_rows, make_epoch_fn
from mpen.rl.discretize import Discretizer
from mpen.rl.table import grid_arrays


def epoch_seconds(windows, cfg, tcfg, repeats):
    data, m = _stack(windows)
    t = len(windows)
    held = np.tile(np.arange(m) % 5 == 0, (t, 1))  # a fifth of the rows validate, as by default
    w = jax.numpy.asarray(~held, jax.numpy.float32)
    val = _val_rows(held.astype(np.float32))
    fn = make_epoch_fn(tcfg, m, int(w.sum(1).max()))
    params = jax.vmap(net.init_params, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), t), cfg)
    opt = optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), optax.adam(tcfg.learning_rate))
    state = jax.vmap(opt.init)(params)
    keys = jax.random.split(jax.random.PRNGKey(1), t)
    jax.block_until_ready(fn(params, state, data, w, *val, keys))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, state, data, w, *val, keys))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def reference_epoch_seconds(window, cfg, tcfg, n_batches=5):
    """Op-by-op (no jit) gradient steps, scaled from ``n_batches`` minibatches to a full epoch."""
    opt = optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), optax.adam(tcfg.learning_rate))
    params = net.init_params(jax.random.PRNGKey(0), cfg)
    state = opt.init(params)
    bs = tcfg.batch_size

    def loss(p, batch):
        se, wsum = net.masked_sq_error(p, batch, np.ones(bs, np.float32))
        return se / wsum

    with jax.disable_jit():
        t0 = time.perf_counter()
        for i in range(n_batches):
            batch = {f: getattr(window, f)[i * bs : (i + 1) * bs] for f in BATCH_FIELDS}
            grads = jax.grad(loss)(params, batch)
            upd, state = opt.update(grads, state, params)
            params = optax.apply_updates(params, upd)
        jax.block_until_ready(params)
    return (time.perf_counter() - t0) / n_batches * (len(window) / bs)


def recall_steps_per_second(cfg, params, norm, trials, n_steps):
    """Exploration steps per second (recall at every step): MPEN state vs raw observation."""
    out = {}
    for name, spec, feat in [
        (
            "raw observation",
            ag.AgentSpec("partial", 0, False),
            {"mean": np.zeros(3), "std": np.ones(3), "mpen": {}},
        ),
        (
            "mpen state",
            ag.AgentSpec("partial", cfg.past, True),
            {"mean": norm.mean, "std": norm.std, "mpen": params},
        ),
    ]:
        d = feat_dim(spec, cfg)
        grid = Discretizer.from_ranges(-np.ones(d), np.ones(d), 8)
        agent = {**feat, **grid_arrays(grid), "policy": np.ones(grid.n_states, np.int32)}
        agents = stack_agents([agent] * trials)
        keys = jax.random.split(jax.random.PRNGKey(0), trials)
        state, buf = ag.start_batch(spec, agents, keys)
        jax.block_until_ready(ag.explore(spec, agents, state, buf, keys, n_steps, 0.15))
        t0 = time.perf_counter()
        jax.block_until_ready(ag.explore(spec, agents, state, buf, keys, n_steps, 0.15))
        out[name] = {"env_steps_per_s": trials * n_steps / (time.perf_counter() - t0), "batch": trials}
    return out


def feat_dim(spec, cfg):
    return cfg.state_dim if spec.use_mpen else spec.obs_dim


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=25)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    cfg = net.MPENConfig(obs_dim=3, action_dim=3)
    tcfg = TrainConfig()
    data = random_transitions(list(range(args.trials)), 25_000)
    windows = [make_windows(d, cfg.past, cfg.future, Normalizer.fit(d.obs), 3) for d in data]
    one = epoch_seconds(windows[:1], cfg, tcfg, args.repeats)
    many = epoch_seconds(windows, cfg, tcfg, args.repeats)
    ref = reference_epoch_seconds(windows[0], cfg, tcfg)
    params = net.init_params(jax.random.PRNGKey(0), cfg)
    recall = recall_steps_per_second(cfg, params, Normalizer.fit(data[0].obs), args.trials, 10_000)
    print(
        json.dumps(
            {
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__},
                "epoch_s_1_network": one,
                f"epoch_s_{args.trials}_networks_vmapped": many,
                "vmapped_cost_per_network_vs_single": many / args.trials / one,
                "epoch_s_reference_no_jit": ref,
                "speedup_jit_vs_reference": ref / one,
                "recall": recall,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
