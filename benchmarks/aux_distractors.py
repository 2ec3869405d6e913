"""What the auxiliary observation head costs with irrelevant observables (on demand).

    python benchmarks/aux_distractors.py --distractors 4 [--weights 0,0.1] [--seed 1000 --trials 5]

Trains the networks of `mpen-nfq` under `--preset recommended` with `mpen.transitions=5000` (as the closed
loop's 5,000-transition runs do) on the partial view plus D distractor observables, once per
`mpen.network.observation_weight`, and prints per weight the median over trials of the R^2 of a linear
read-out (fitted on the training episodes, scored on the held-out ones of the random-action data) from the
state to the four cart-pole variables and to the distractors (mean and largest over the D of them).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from distractors import random_rollouts

from mpen.data.windows import make_windows
from mpen.envs import cartpole
from mpen.experiments.analysis import linear_r2
from mpen.experiments.conditions.mpen_state import train_condition_mpens, with_plant_inputs
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.presets import apply_preset
from mpen.models.recall import encode_windows
from mpen.models.training import split_by_episode


def state_r2(d: int, weight: float, seeds: list[int], workers: int) -> dict:
    """Median R^2 of the states to the cart-pole variables and the distractors, for one weight."""
    cfg = apply_preset(ExperimentConfig(), "recommended")
    for key, value in (
        ("mpen.transitions", "5000"),
        ("protocol.distractors", str(d)),
        ("mpen.network.observation_weight", str(weight)),
    ):
        cfg = override(cfg, key, value)
    m = with_plant_inputs(cfg.mpen, cfg.protocol)
    data, norms, _, trained, _ = train_condition_mpens(seeds, m, None, None, workers, d)
    rec = random_rollouts(seeds, cfg.mpen.transitions, "partial", d)
    r2 = []
    for i, s in enumerate(seeds):
        w = make_windows(data[i], m.network.past, 0, norms[i], cartpole.N_ACTIONS)
        states = encode_windows(trained[i].params, w.obs, w.prev_action, w.valid)
        val = split_by_episode(data[i].episode, cfg.mpen.training.val_fraction, s)
        truth = np.c_[rec["state"][i], rec["obs"][i][:, 3:]]
        r2.append(linear_r2(states[~val], truth[~val], states[val], truth[val]))
    r2 = np.array(r2)
    out = {"cart": dict(zip(cartpole.STATE_NAMES, np.median(r2[:, :4], 0).round(2).tolist(), strict=True))}
    if d:
        out["distractor_mean"] = round(float(np.median(r2[:, 4:].mean(1))), 3)
        out["distractor_max"] = round(float(np.median(r2[:, 4:].max(1))), 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--distractors", type=int, default=4)
    ap.add_argument("--weights", default="0,0.1", help="observation weights, comma-separated")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    seeds = list(range(args.seed, args.seed + args.trials))
    for w in (float(x) for x in args.weights.split(",")):
        row = {
            "distractors": args.distractors,
            "observation_weight": w,
            **state_r2(args.distractors, w, seeds, args.workers),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
