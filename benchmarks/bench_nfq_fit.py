"""One re-plan of fitted Q iteration as the online protocol runs it, timed (run on demand).

    python benchmarks/bench_nfq_fit.py --trials 5 --rows 20000

The recommended preset's Q stage (gamma 0.99, whitened inputs, 5 members, pessimism 1) on random data of
``--rows`` transitions per trial with 7 features (the MPEN state and the observation), padded as the
protocol pads them; prints the first fit (compiling included) and a second, warm-started one.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from mpen.rl import nfq


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--rows", type=int, default=20_000)
    p.add_argument("--features", type=int, default=7)
    args = p.parse_args()
    cfg = nfq.NFQConfig(gamma=0.99, scaling="whiten", ensemble=5, pessimism=1.0)
    rng = np.random.default_rng(0)
    n, d = args.rows, args.features
    data = [
        {
            "x": rng.normal(size=(n, d)),
            "x_next": rng.normal(size=(n, d)),
            "action": rng.integers(0, 3, n),
            "reward": -(rng.random(n) < 0.01).astype(float),
            "terminal": rng.random(n) < 0.01,
        }
        for _ in range(args.trials)
    ]
    keys = jax.random.split(jax.random.PRNGKey(0), args.trials)
    q = nfq.init_batch(keys, d, 3, cfg)
    t0 = time.perf_counter()
    q = jax.block_until_ready(nfq.fit_q(cfg, q, data, keys, capacity=n))
    t1 = time.perf_counter()
    jax.block_until_ready(nfq.fit_q(cfg, q, data, keys, capacity=n))
    t2 = time.perf_counter()
    updates = cfg.iterations * cfg.steps * cfg.batch_size * cfg.ensemble * args.trials
    print(
        json.dumps(
            {
                **vars(args),
                "first_fit_seconds": t1 - t0,
                "fit_seconds": t2 - t1,
                "row_updates": updates,
                "load": os.getloadavg()[0],
            }
        )
    )


if __name__ == "__main__":
    main()
