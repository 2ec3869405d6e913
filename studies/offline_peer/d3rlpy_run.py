"""One d3rlpy algorithm on one cart-pole log with k stacked frames, trained offline and measured on the
plant (run by ``run.py`` in the virtual environment of ``venv.sh``; mpen is installed there too). With
``--choices`` and ``--fqe-steps`` also what ``estimates.py`` needs: the policy's action at every logged
row, and d3rlpy's own fitted Q evaluation of it.

    .venv-offline/bin/python studies/offline_peer/d3rlpy_run.py --data log.csv --obs x,x_dot,theta \\
        --algo DiscreteCQL --stack 2 --steps 20000 --runs 20 --cap 100000 --seed 5000 --out cell.json

The frames: the input at row t is the observation z_t, then for j = 1..k-1 the observation z_{t-j} and
the one-hot action a_{t-j} (zeros before the episode's first row), so k = 1 is the observation alone.
The log's failures are d3rlpy's terminals; an episode's last row that is not a failure (a truncated
episode) is a timeout. On the plant the policy keeps the same frames of what it saw and did.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import d3rlpy
import numpy as np
import pandas as pd
import torch
from frames import N_ACTIONS, Stacked, frames

from mpen.data.simulate import balanced_steps


def make(name: str, seed: int, scaler: str, **settings):
    """d3rlpy's algorithm ``name`` at its defaults but ``settings``, with the standard observation scaler
    where ``scaler`` is "standard"."""
    d3rlpy.seed(seed)
    torch.manual_seed(seed)
    kw = (
        {"observation_scaler": d3rlpy.preprocessing.StandardObservationScaler()}
        if scaler == "standard"
        else {}
    )
    config = getattr(d3rlpy.algos, f"{name}Config")(**kw, **settings)
    return config.create(device="cpu:0")


def fit(learner, dataset, steps: int) -> None:
    """d3rlpy's offline training of ``learner`` (an algorithm or an FQE) for ``steps`` gradient steps, without
    its logs and progress bar."""
    learner.fit(
        dataset,
        n_steps=steps,
        n_steps_per_epoch=min(steps, 10_000),
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        show_progress=False,
    )


def estimates(algo, dataset, log: pd.DataFrame, x: np.ndarray, first: np.ndarray, args) -> dict:
    """For the off-policy estimates (``estimates.py``): the policy's action at every row of the log, written
    as the log's column "choice" (``--choices``), and d3rlpy's fitted Q evaluation of it (``--fqe-steps``):
    its value Q(s0, pi(s0)) averaged over the log's episode starts."""
    out: dict = {}
    if args.choices is not None:
        log.assign(choice=algo.predict(x)).to_csv(args.choices, index=False)
        out["choices"] = str(args.choices)
    if args.fqe_steps:
        fqe = d3rlpy.ope.DiscreteFQE(algo=algo, config=d3rlpy.ope.FQEConfig(gamma=args.gamma), device="cpu:0")
        fit(fqe, dataset, args.fqe_steps)
        starts = x[first]
        value = float(np.mean(fqe.predict_value(starts, fqe.predict(starts))))
        out["fqe"] = {"gamma": args.gamma, "steps": args.fqe_steps, "value": value}
    return out


def export(algo, path: Path) -> None:
    """The trained networks as NumPy arrays for ``numpy_q.QPolicy``: the critics ("q.CRITIC.*"), and for
    DiscreteBCQ its imitator ("imitator.*") and action flexibility. Refused with an observation scaler,
    which the NumPy policy does not apply."""
    if algo.observation_scaler is not None:
        raise SystemExit("--export: the NumPy policy has no observation scaler; use --scaler none")
    mods = algo.impl.modules
    params = {f"q.{k}": v.detach().cpu().numpy() for k, v in mods.q_funcs.state_dict().items()}
    if hasattr(mods, "imitator"):
        params |= {f"imitator.{k}": v.detach().cpu().numpy() for k, v in mods.imitator.state_dict().items()}
        params["flexibility"] = np.float64(algo.config.action_flexibility)
    np.savez(path, **params)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--obs", required=True, help="observation columns, comma-separated")
    p.add_argument("--algo", required=True, help="DQN, DoubleDQN, DiscreteCQL or DiscreteBCQ")
    p.add_argument("--stack", type=int, default=1)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--scaler", default="none", help="none (d3rlpy's default) or standard")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--cap", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--distractors", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--choices", type=Path, help="also write the log with the policy's action at every row")
    p.add_argument("--fqe-steps", type=int, default=0, help="> 0: d3rlpy's own FQE of the policy, this long")
    p.add_argument("--gamma", type=float, default=0.99, help="the discount of the FQE value")
    p.add_argument("--export", type=Path, help="also write the trained networks as NumPy arrays (.npz)")
    args = p.parse_args()
    torch.set_num_threads(1)
    log = pd.read_csv(args.data)
    cols = args.obs.split(",")
    obs, action = log[cols].to_numpy(np.float32), log["action"].to_numpy(np.int64)
    episode = log["episode"].to_numpy()
    first = np.r_[True, episode[1:] != episode[:-1]]
    last = np.r_[episode[1:] != episode[:-1], True]
    failed = log["terminal"].to_numpy(bool)
    x = frames(obs, action, first, args.stack)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=x,
        actions=action,
        rewards=log["reward"].to_numpy(np.float32),
        terminals=failed.astype(np.float32),
        timeouts=(last & ~failed).astype(np.float32),
        action_space=d3rlpy.ActionSpace.DISCRETE,
        action_size=N_ACTIONS,
    )
    algo = make(args.algo, args.seed, args.scaler)
    t0 = time.time()
    fit(algo, dataset, args.steps)
    t1 = time.time()
    steps = balanced_steps(
        Stacked(algo, args.stack, len(cols)),  # the plant shows the view, then the distractors, as the log
        args.runs,
        args.cap,
        seed=args.eval_seed,
        distractors=args.distractors,
    )
    out = estimates(algo, dataset, log, x, first, args) | {
        "algo": args.algo,
        "stack": args.stack,
        "steps_trained": args.steps,
        "scaler": args.scaler,
        "train_s": t1 - t0,
        "eval_s": time.time() - t1,
        "steps": [int(s) for s in steps],
        "median": float(np.median(steps)),
        "at_cap": int((steps >= args.cap).sum()),
        "runs": args.runs,
        "d3rlpy": d3rlpy.__version__,
        "torch": torch.__version__,
    }
    if args.export is not None:
        export(algo, args.export)
        out["export"] = str(args.export)
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
