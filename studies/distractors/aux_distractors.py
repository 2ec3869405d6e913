"""What the auxiliary observation head costs with irrelevant observables (on demand).

    python studies/distractors/aux_distractors.py --distractors 4 [--weights 0,0.1] [--seed 1000 --trials 5]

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
from distractor_sweep import analyse

from mpen.envs import cartpole
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.presets import apply_preset


def state_r2(d: int, weight: float, seed: int, trials: int, workers: int) -> dict:
    """Median R^2 of the states to the cart-pole variables and the distractors, for one weight (through
    the distractor sweep's own analysis, :func:`distractors.analyse`)."""
    cfg = apply_preset(ExperimentConfig(), "recommended")
    for key, value in (
        ("conditions", "mpen"),
        ("trials", str(trials)),
        ("seed", str(seed)),
        ("mpen.transitions", "5000"),
        ("protocol.distractors", str(d)),
        ("mpen.network.observation_weight", str(weight)),
    ):
        cfg = override(cfg, key, value)
    res = analyse(cfg, d, None, workers)["mpen"]
    r2 = np.array([t["r2"] for t in res["trials"]])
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
    for w in (float(x) for x in args.weights.split(",")):
        row = {
            "distractors": args.distractors,
            "observation_weight": w,
            **state_r2(args.distractors, w, args.seed, args.trials, args.workers),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
