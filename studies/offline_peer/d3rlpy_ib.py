"""One d3rlpy algorithm for continuous actions (CQL, IQL, TD3PlusBC) on one Industrial Benchmark log with k
stacked frames, trained offline and measured on the plant as `studies/industrial_benchmark/ib_policy.py`
measures mpen's policies: mean reward per step of 1,000-step episodes at the setpoints 10, 50 and 90, each
started by ``reset(seed=100_000 + i)``, beside the log's random behaviour on the same episodes. Run in the
virtual environment of ``venv.sh`` (mpen is installed there too):

    .venv-offline/bin/python studies/offline_peer/d3rlpy_ib.py --data ib.csv --algo IQL --stack 2 \\
        --steps 20000 --out cell.json

The log: the columns of ``mpen simulate --plant ib`` (observations p, v, g, h, f, c; actions delta_v,
delta_g, delta_h in [-1, 1]; reward; episode). The benchmark never fails, so every episode's last row is a
timeout. Frames as in ``frames.py``, with the action vectors.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import d3rlpy
import numpy as np
import pandas as pd
import torch
from d3rlpy_run import fit, make
from frames import Stacked, stack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "industrial_benchmark"))
from ib_policy import SETPOINTS, random_actions, run_episodes, summary

OBS = ("p", "v", "g", "h", "f", "c")
ACTIONS = ("delta_v", "delta_g", "delta_h")
ALGOS = ("CQL", "IQL", "TD3PlusBC")


def make_ib(name: str, seed: int, scaler: str, reward_scale: float):
    """A continuous-action algorithm of d3rlpy (``d3rlpy_run.make``; the standard observation scaler:
    the IB's observations span 0-100 and more, its costs about -200 a step), rewards times
    ``reward_scale``."""
    if name not in ALGOS:
        raise SystemExit(f"--algo must be one of {', '.join(ALGOS)}, got {name!r}")
    scaled = reward_scale != 1.0
    extra = {"reward_scaler": d3rlpy.preprocessing.MultiplyRewardScaler(reward_scale)} if scaled else {}
    return make(name, seed, scaler, **extra)


def dataset_of(log: pd.DataFrame, k: int):
    """The log as d3rlpy's MDPDataset of k stacked frames."""
    obs, actions = log[list(OBS)].to_numpy(np.float32), log[list(ACTIONS)].to_numpy(np.float32)
    episode = log["episode"].to_numpy()
    first = np.r_[True, episode[1:] != episode[:-1]]
    last = np.r_[episode[1:] != episode[:-1], True]
    return d3rlpy.dataset.MDPDataset(
        observations=stack(obs, actions, first, k),
        actions=actions,
        rewards=log["reward"].to_numpy(np.float32),
        terminals=np.zeros(len(log), np.float32),
        timeouts=last.astype(np.float32),
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--algo", required=True, help=", ".join(ALGOS))
    p.add_argument("--stack", type=int, default=1)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--scaler", default="standard", help="standard or none (d3rlpy's default)")
    p.add_argument("--reward-scale", type=float, default=1.0, help="d3rlpy's MultiplyRewardScaler (1: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes-per-setpoint", type=int, default=10)
    p.add_argument("--episode-steps", type=int, default=1000)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    log = pd.read_csv(args.data)
    data = dataset_of(log, args.stack)
    algo = make_ib(args.algo, args.seed, args.scaler, args.reward_scale)
    t0 = time.time()
    fit(algo, data, args.steps)
    t1 = time.time()
    policy = Stacked(algo, args.stack, len(OBS), action_dim=len(ACTIONS))

    def deployed(i: int):
        policy.reset()
        return lambda obs: np.clip(policy.act(obs), -1.0, 1.0)

    n, steps = args.episodes_per_setpoint, args.episode_steps
    rows = {}
    for sp in SETPOINTS:
        rows[f"{sp:g}"] = {
            "policy": summary(run_episodes(deployed, sp, n, steps)),
            "random": summary(run_episodes(random_actions(sp), sp, n, steps)),
        }
    out = {
        "algo": args.algo,
        "stack": args.stack,
        "steps_trained": args.steps,
        "scaler": args.scaler,
        "reward_scale": args.reward_scale,
        "seed": args.seed,
        "setpoints": rows,
        "mean_per_step": float(np.mean([r["policy"]["mean"] for r in rows.values()])),
        "random_mean_per_step": float(np.mean([r["random"]["mean"] for r in rows.values()])),
        "train_s": t1 - t0,
        "eval_s": time.time() - t1,
        "d3rlpy": d3rlpy.__version__,
        "torch": torch.__version__,
    }
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "setpoints"}))


if __name__ == "__main__":
    main()
