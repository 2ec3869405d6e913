"""How soon the exact Bayes filter of the Industrial Benchmark sees a fatigue latent's rise (1.2 to 5: not
yet in f), on the test episodes 21-29 of ``mpen simulate --plant ib --setpoint 10,50,90 --episodes 30
--seed S``.

    python studies/industrial_benchmark/ib_filter_rises.py --log-seeds 0,1,2

Per rise (a run of rows whose larger latent is in [1.2, 5)): the posterior probability of rising on its
first row, and the rows until that probability first exceeds 0.5. Prints JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from ib_filter import filter_episode

from mpen.data.simulate_ib import ib_episodes
from mpen.envs import industrial_benchmark as ib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-seeds", default="0,1,2")
    parser.add_argument("--particles", type=int, default=2000)
    args = parser.parse_args()
    first, rising_rows, delay = [], [], []
    for log in (int(s) for s in args.log_seeds.split(",")):
        states, _, _ = ib_episodes(30, 1000, [10.0, 50.0, 90.0], log)
        for e in range(21, 30):
            post = filter_episode(states[e, :, : ib.N_OBS], args.particles, 64, seed=e).max(-1)
            latent = np.maximum(states[e, :, ib.HIDDEN_V], states[e, :, ib.HIDDEN_G])
            rising = (latent >= 1.2) & (latent < 5.0)
            p = ((post >= 1.2) & (post < 5.0)).mean(-1)
            starts = np.flatnonzero(rising & ~np.concatenate([[False], rising[:-1]]))
            first += p[starts].tolist()
            rising_rows += p[rising].tolist()
            delay += [int(np.argmax(p[s:] > 0.5)) if (p[s:] > 0.5).any() else None for s in starts]
    print(json.dumps({
        "rises": len(first),
        "first_row_above_half": int(np.sum(np.array(first) > 0.5)),
        "first_row_median": float(np.median(first)),
        "first_row_mean": float(np.mean(first)),
        "rising_rows_mean": float(np.mean(rising_rows)),
        "rows_until_above_half": delay,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
