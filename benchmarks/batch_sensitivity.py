"""How far one trial's MPEN drifts when trained alone instead of in its batch of trials (`--chunk 1` against
the default 5): the relative difference of its validation loss per epoch, and of its weights at the end.

    python benchmarks/batch_sensitivity.py --seed 0 --partners 1,2,3,4 --epochs 60

The network and training are those of ``mpen reproduce --preset recommended`` (the 24-wide network), with
early stopping off (``patience`` > epochs) so that both trainings run the same epochs. Every network gets its
own keys, rows and steps whatever its partners (``mpen.models.training``), so the two differ only in how the
compiled programs round. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import numpy as np

from mpen.experiments.conditions.mpen_state import train_condition_mpens, with_plant_inputs
from mpen.experiments.config import ExperimentConfig
from mpen.experiments.presets import apply_preset


def flat(params) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree_util.tree_leaves(params)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--partners", default="1,2,3,4", help="the other seeds of its batch")
    ap.add_argument("--epochs", type=int, default=60)
    args = ap.parse_args()
    cfg = apply_preset(ExperimentConfig(), "recommended")
    mpen = with_plant_inputs(cfg.mpen, cfg.protocol)
    training = dataclasses.replace(mpen.training, max_epochs=args.epochs, patience=args.epochs + 1)
    mpen = dataclasses.replace(mpen, training=training)
    partners = [int(s) for s in args.partners.split(",") if s]
    batch = train_condition_mpens([args.seed, *partners], mpen).trained[0]
    alone = train_condition_mpens([args.seed], mpen).trained[0]
    vb, va = np.array(batch.val_loss), np.array(alone.val_loss)
    rel = np.abs(vb - va) / vb
    shown = sorted({0, 1, 2, 5, 10, 20, 40, args.epochs - 1} & set(range(args.epochs)))
    out = {
        "seed": args.seed,
        "partners": partners,
        "val_loss_relative_difference": {str(e): float(rel[e]) for e in shown},
        "weights_max_abs_difference": float(np.max(np.abs(flat(batch.params) - flat(alone.params)))),
        "best_epoch": {"batch": int(batch.best_epoch), "alone": int(alone.best_epoch)},
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
