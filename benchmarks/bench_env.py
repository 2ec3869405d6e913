"""Cart-pole throughput: JAX core (jit + vmap + scan) vs our gymnasium class vs gymnasium's CartPole-v1.

Run on demand: ``python benchmarks/bench_env.py [--repeats 5]``. Prints one JSON object (medians).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from mpen.envs import N_ACTIONS, CartPoleEnv, reset, step


def make_jax_rollout(batch: int, n_steps: int) -> Callable[[jax.Array], jax.Array]:
    """Jitted rollout of ``batch`` envs for ``n_steps`` random actions, auto-resetting on failure."""

    def one_step(carry: tuple[jax.Array, jax.Array], _: None) -> tuple[tuple[jax.Array, jax.Array], None]:
        states, key = carry
        key, k_act, k_reset = jax.random.split(key, 3)
        actions = jax.random.randint(k_act, (batch,), 0, N_ACTIONS)
        nxt, _, term = jax.vmap(step)(states, actions)
        fresh = jax.vmap(reset)(jax.random.split(k_reset, batch))
        return (jnp.where(term[:, None], fresh, nxt), key), None

    @jax.jit
    def rollout(key: jax.Array) -> jax.Array:
        k0, key = jax.random.split(key)
        states = jax.vmap(reset)(jax.random.split(k0, batch))
        (states, _), _ = jax.lax.scan(one_step, (states, key), None, length=n_steps)
        return states

    return rollout


def time_gym(env: gymnasium.Env, actions: np.ndarray) -> float:
    """Seconds to take ``actions`` in ``env`` (python ints), resetting on termination."""
    env.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, _, _ = env.step(a)
        if terminated:
            env.reset()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--jax-steps", type=int, default=1000)
    parser.add_argument("--gym-steps", type=int, default=20_000)
    args = parser.parse_args()

    rollout = make_jax_rollout(args.batch, args.jax_steps)
    rollout(jax.random.key(0)).block_until_ready()  # compile
    jax_times = []
    for r in range(args.repeats):
        start = time.perf_counter()
        rollout(jax.random.key(r + 1)).block_until_ready()
        jax_times.append(time.perf_counter() - start)

    rng = np.random.default_rng(0)
    ours_actions = [int(a) for a in rng.integers(0, N_ACTIONS, size=args.gym_steps)]
    ref_actions = [int(a) for a in rng.integers(0, 2, size=args.gym_steps)]
    ours, ref = CartPoleEnv(), gymnasium.make("CartPole-v1").unwrapped
    ours_times, ref_times = [], []
    for _ in range(args.repeats):  # interleaved so both see the same machine load
        ours_times.append(time_gym(ours, ours_actions))
        ref_times.append(time_gym(ref, ref_actions))

    result = {
        "jax_scan_vmap_steps_per_s": args.batch * args.jax_steps / statistics.median(jax_times),
        "mpen_gym_class_steps_per_s": args.gym_steps / statistics.median(ours_times),
        "gymnasium_cartpole_v1_steps_per_s": args.gym_steps / statistics.median(ref_times),
        "config": {
            "repeats": args.repeats,
            "batch": args.batch,
            "jax_steps": args.jax_steps,
            "gym_steps": args.gym_steps,
            "gym_envs": "unwrapped classes (no TimeLimit/PassiveEnvChecker/OrderEnforcing wrappers)",
        },
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "jax_backend": jax.default_backend(),
            "jax_devices": [str(d) for d in jax.devices()],
            "gymnasium": gymnasium.__version__,
            "numpy": np.__version__,
        },
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
