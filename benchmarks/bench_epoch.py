"""One MPEN training epoch: time and a digest of the weights, for one setting (run on demand).

    python benchmarks/bench_epoch.py --trials 1 --hidden 24 --observation-weight 0.1 --batch-size 128
    XLA_FLAGS=--xla_cpu_use_onednn=true python benchmarks/bench_epoch.py ...   # an XLA option, same digest?

Trains ``--trials`` networks (vmapped as one program, as a reproduce chunk does) on 25,000 random-action
cart-pole windows each for ``--epochs`` epochs and prints the time of the first epoch (compiling included),
the median epoch after it, and a digest of the trained weights: two settings with the same digest computed
the same weights bit for bit. The load average is printed beside it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time

import jax
import numpy as np

from mpen.data.windows import Normalizer
from mpen.experiments.protocol import random_transitions
from mpen.models import mpen as net
from mpen.models.mpen import windows_for
from mpen.models.training import TrainConfig, train_mpens


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--hidden", type=int, default=24, help="hidden_dim (0: the paper's merged 4-wide network)")
    p.add_argument("--observation-weight", type=float, default=0.1)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--epochs", type=int, default=4)
    args = p.parse_args()
    data = random_transitions(list(range(args.trials)), 25_000)
    cfg = net.MPENConfig(
        obs_dim=3, action_dim=3, hidden_dim=args.hidden, observation_weight=args.observation_weight
    )
    windows = [windows_for(cfg, d, Normalizer.fit(d.obs), 3) for d in data]
    stamps: list[float] = []
    tcfg = TrainConfig(max_epochs=args.epochs, patience=args.epochs, batch_size=args.batch_size)
    t0 = time.perf_counter()
    seeds = list(range(args.trials))
    trained = train_mpens(windows, cfg, tcfg, seeds, lambda *_: stamps.append(time.perf_counter()))
    digest = hashlib.sha256()
    for r in trained:
        for leaf in jax.tree.leaves(r.params):
            digest.update(np.asarray(leaf).tobytes())
    report = {
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        **vars(args),
        "first_epoch_seconds": stamps[0] - t0,
        "epoch_seconds": float(np.median(np.diff(stamps))),
        "weights_digest": digest.hexdigest()[:16],
        "load": os.getloadavg()[0],
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
