"""What the trained MPENs encode (on demand): linear read-out R^2 of the true cart-pole variables from the
MPEN state on held-out episodes, and the reward-prediction error per horizon against predicting zero.

    python studies/distractors/analyze_mpen.py --cache runs/cache --trials 25 --seed 0 \
        [--set mpen.network.hidden_dim=24]

Uses the networks `mpen reproduce --cache DIR` trained (same settings and seeds), training any that are
missing. The held-out rows are each network's own validation episodes. Writes JSON to stdout.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mpen.envs.cartpole import STATE_NAMES
from mpen.experiments.analysis import linear_r2, reward_error_per_horizon
from mpen.experiments.conditions.mpen_state import train_condition_mpens
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.presets import apply_preset
from mpen.experiments.protocol import random_rollouts
from mpen.models.recall import encode_windows
from mpen.models.training import split_by_episode
from mpen.provenance import provenance


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--trials", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--preset", default="paper", help="mpen reproduce's preset, applied before --set")
    args = p.parse_args()
    cfg = apply_preset(ExperimentConfig(), args.preset)
    for item in args.sets:
        k, _, v = item.partition("=")
        cfg = override(cfg, k, v)
    seeds = [args.seed + i for i in range(args.trials)]
    data, _, windows, trained, _ = train_condition_mpens(seeds, cfg.mpen, None, args.cache)
    truth = random_rollouts(seeds, cfg.mpen.transitions)["state"]  # the same keys as the training data
    r2s, mse, zero = [], [], []
    for i, (d, w, r) in enumerate(zip(data, windows, trained, strict=True)):
        s = encode_windows(r.params, w.obs, w.prev_action, w.valid)
        val = split_by_episode(d.episode, cfg.mpen.training.val_fraction, seeds[i])
        r2s.append(linear_r2(s[~val], truth[i][~val], s[val], truth[i][val]))
        e = reward_error_per_horizon(r.params, w, np.flatnonzero(val))
        mse.append(e["mse"])
        zero.append(e["mse_zero"])
    r2s, mse, zero = np.array(r2s), np.array(mse), np.array(zero)
    out = {
        "provenance": provenance(),
        "settings": {"trials": args.trials, "seed": args.seed, "preset": args.preset, "set": args.sets},
        "networks": len(seeds),
        "r2_median": dict(zip(STATE_NAMES, np.median(r2s, 0).round(3).tolist(), strict=True)),
        "r2_min": dict(zip(STATE_NAMES, r2s.min(0).round(3).tolist(), strict=True)),
        "r2_max": dict(zip(STATE_NAMES, r2s.max(0).round(3).tolist(), strict=True)),
        "reward_mse_per_horizon_median": np.median(mse, 0).round(4).tolist(),
        "predict_zero_mse_per_horizon_median": np.median(zero, 0).round(4).tolist(),
        "reward_mse_all_horizons_median": float(np.median(mse.mean(1))),
        "predict_zero_all_horizons_median": float(np.median(zero.mean(1))),
        "per_network": [
            {
                "seed": s,
                "r2": dict(zip(STATE_NAMES, r.round(3).tolist(), strict=True)),
                "best_epoch": t.best_epoch,
            }
            for s, r, t in zip(seeds, r2s, trained, strict=True)
        ],
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
