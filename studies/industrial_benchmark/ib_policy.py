"""Control of the Industrial Benchmark from a random-action log: a policy of `mpen plan` (continuous actions
on the discrete set {-1, 0, 1}^3) against the random behaviour and the best constant action, side by side.

    python studies/industrial_benchmark/ib_policy.py                 # the protocol of the docs table
    python studies/industrial_benchmark/ib_policy.py --model MODEL   # plan with an MPEN fitted before
    # today's preset; model-predictive control from a fitted MPEN
    python studies/industrial_benchmark/ib_policy.py --fit-options "--preset plant" --method mpc --members
    python studies/industrial_benchmark/ib_policy.py --model MODEL --method mpc --members

Protocol (studies/industrial_benchmark/README.md): ``mpen simulate --plant ib --setpoint 10,50,90 --episodes E
--max-steps 1000 --seed S`` (uniformly random actions), ``mpen fit --preset plant --past 10
--observation-weight 0 --val-fraction 0.2 --max-epochs 300 --patience 300`` on the whole log (the preset as
the doc's nfq tables had it; ``--fit-options``), ``mpen plan --method nfq --gamma 0.97 --ensemble 5
--pessimism 3 --with-observation`` (the defaults here;
every command a subprocess, as a user runs it). The policy directory is loaded with ``mpen.load_policy``
and deployed in ``gymnasium.make("mpen/IndustrialBenchmark-v0", setpoint=p)``, 1,000-step episodes,
``--episodes-per-setpoint`` per setpoint 10, 50, 90, each started by ``reset(seed=100_000 + i)`` (seeds the
log never used; the same starts and noise seeds for every controller). Beside it, on the same episodes:
uniformly random actions (the behaviour of the log), and every constant action of the grid
``--constant-levels``^3; the best constant is the one of highest mean reward per setpoint, picked on these
very episodes (a baseline favoured by the selection). The IB reward is a negative cost: higher is better.
Prints one JSON object and a markdown table (``--json`` also writes the JSON).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np
from ib_fit import COLUMNS, before  # the log's columns; the preset as the nfq tables had it

import mpen

SETPOINTS = (10.0, 50.0, 90.0)
SEED_BASE = 100_000

Controller = Callable[[np.ndarray], np.ndarray]  # observation -> action, reset per episode by a factory


def cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "mpen", *args], check=True, capture_output=True, text=True)


def run_episodes(make: Callable[[int], Controller], setpoint: float, episodes: int, steps: int) -> list:
    """Mean reward per step of each episode; ``make(i)`` returns the controller of episode i."""
    env = gymnasium.make("mpen/IndustrialBenchmark-v0", setpoint=setpoint, max_episode_steps=steps)
    out = []
    for i in range(episodes):
        act = make(i)
        obs, _ = env.reset(seed=SEED_BASE + i)
        total = 0.0
        for _ in range(steps):
            a = np.asarray(act(obs), np.float64)
            if a.shape != (3,) or not env.action_space.contains(a.astype(np.float32)):
                raise AssertionError(f"invalid action {a!r}")
            obs, r, terminated, _, _ = env.step(a)
            total += float(r)
            if terminated:
                raise AssertionError("the IB never terminates")
        out.append(total / steps)
    env.close()
    return out


def random_actions(setpoint: float) -> Callable[[int], Controller]:
    """The log's behaviour, uniformly random actions, as episode ``i``'s controller at ``setpoint`` (its own
    generator per setpoint and episode, so every study's random row is the same)."""

    def make(i: int) -> Controller:
        rng = np.random.default_rng([int(setpoint), i, 7])
        return lambda obs: rng.uniform(-1.0, 1.0, 3)

    return make


def summary(values: list[float]) -> dict:
    v = np.asarray(values)
    return {"mean": float(v.mean()), "se": float(v.std(ddof=1) / np.sqrt(len(v))), "episodes": v.tolist()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-seed", type=int, default=0)
    parser.add_argument("--log-episodes", type=int, default=30, help="episodes of the random-action log")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--model", type=Path, default=None, help="an MPEN fitted on the log (skips the fit)")
    parser.add_argument(
        "--fit-options",
        default=" ".join(before()),
        help="options of `mpen fit` (default: the plant preset before 2026-12, that of the docs' nfq tables)",
    )
    parser.add_argument(
        "--method", choices=("nfq", "rcnn", "mpc"), default="nfq", help="`mpen plan --method`"
    )
    parser.add_argument("--gamma", type=float, default=0.97, help="nfq's discount")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--ensemble", type=int, default=5, help="Q networks of nfq (`mpen plan --ensemble`)")
    parser.add_argument("--pessimism", type=float, default=3.0, help="`mpen plan --pessimism`")
    parser.add_argument(
        "--with-observation", action=argparse.BooleanOptionalAction, default=True, help="`mpen plan` option"
    )
    parser.add_argument("--rcnn-gamma", type=float, default=None, help="rcnn's discount (default 1)")
    parser.add_argument("--horizon", type=int, default=None, help="rcnn's and mpc's horizon (default F+1)")
    parser.add_argument("--rcnn-steps", type=int, default=None, help="rcnn's policy steps (default 1,500)")
    parser.add_argument("--members", action="store_true", help="rcnn / mpc: every network of the model")
    parser.add_argument("--rcnn-pessimism", type=float, default=None, help="rcnn / mpc --members: pessimism")
    parser.add_argument("--candidates", default=None, help="mpc's plans: nudge (default), held or both")
    parser.add_argument("--plan-seed", type=int, default=0)
    parser.add_argument("--episodes-per-setpoint", type=int, default=10)
    parser.add_argument("--constant-levels", default="-1,0,1")
    parser.add_argument("--keep", type=Path, default=None, help="copy the log, model and policy here")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    levels = [float(x) for x in args.constant_levels.split(",")]
    n = args.episodes_per_setpoint
    timings: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        log, policy_dir = work / "ib.csv", work / "policy"
        simulate = [
            "simulate",
            "--plant",
            "ib",
            "--setpoint",
            "10,50,90",
            "--episodes",
            str(args.log_episodes),
        ]
        simulate += ["--max-steps", str(args.steps), "--seed", str(args.log_seed)]
        cli(*simulate, "--out", str(log), "--overwrite")  # the work folder's own log (--keep: rerun)
        model = args.model
        fit_cmd = None
        if model is None:
            model = work / "model"
            fit_cmd = ["fit", "--data", str(log), *COLUMNS, *args.fit_options.split(), "--out", str(model)]
            start = time.perf_counter()
            cli(*fit_cmd)
            timings["fit_s"] = time.perf_counter() - start
        plan_cmd = ["plan", "--data", str(log), "--model", str(model), *COLUMNS, "--method", args.method]
        if args.method == "nfq":
            plan_cmd += ["--gamma", str(args.gamma), "--iterations", str(args.iterations)]
            plan_cmd += ["--ensemble", str(args.ensemble), "--pessimism", str(args.pessimism)]
            plan_cmd += ["--with-observation"] if args.with_observation else []
        else:  # rcnn and mpc: their own defaults (gamma 1 over the model's F+1 steps) unless given
            plan_cmd += [] if args.rcnn_gamma is None else ["--gamma", str(args.rcnn_gamma)]
            plan_cmd += [] if args.horizon is None else ["--horizon", str(args.horizon)]
            plan_cmd += [] if args.rcnn_steps is None else ["--steps", str(args.rcnn_steps)]
            plan_cmd += [] if args.candidates is None else ["--candidates", args.candidates]
            plan_cmd += ["--members"] if args.members else []
            plan_cmd += [] if args.rcnn_pessimism is None else ["--pessimism", str(args.rcnn_pessimism)]
        plan_cmd += [] if args.method == "mpc" else ["--seed", str(args.plan_seed)]  # mpc trains nothing
        start = time.perf_counter()
        cli(*plan_cmd, "--out", str(policy_dir))
        timings["plan_s"] = time.perf_counter() - start
        policy = mpen.load_policy(policy_dir)

        def deployed(i: int) -> Controller:
            policy.reset()
            return policy.act

        results: dict = {}
        start = time.perf_counter()
        for p in SETPOINTS:
            row: dict = {"policy": summary(run_episodes(deployed, p, n, args.steps))}
            row["random"] = summary(run_episodes(random_actions(p), p, n, args.steps))
            constants = {}
            for a in itertools.product(levels, repeat=3):
                const = np.asarray(a)
                constants[",".join(f"{x:g}" for x in a)] = summary(
                    run_episodes(lambda i, c=const: lambda obs: c, p, n, args.steps)
                )
            best = max(constants, key=lambda k: constants[k]["mean"])
            row["best_constant"] = {"action": best, **constants[best]}
            gain = np.subtract(row["policy"]["episodes"], constants[best]["episodes"])
            row["paired_gain"] = {**summary(gain), "won": int((gain > 0).sum())}  # over the best constant
            row["constants"] = {k: v["mean"] for k, v in constants.items()}
            results[f"{p:g}"] = row
            print(
                f"p={p:g}: policy {row['policy']['mean']:.1f}, random {row['random']['mean']:.1f}, "
                f"best constant {best} {constants[best]['mean']:.1f}",
                file=sys.stderr,
            )
        timings["deploy_s"] = time.perf_counter() - start
        action_counts = json.loads((policy_dir / "policy.json").read_text())["meta"].get("action_counts")
    doc = {
        "protocol": {
            "simulate": "mpen " + " ".join(simulate),
            "fit": None
            if fit_cmd is None
            else "mpen fit --data ib.csv " + " ".join(COLUMNS + args.fit_options.split()),
            "plan": "mpen " + " ".join([plan_cmd[0], "--data", "ib.csv", "--model", "MODEL", *plan_cmd[5:]]),
            "episode_seeds": f"reset(seed={SEED_BASE} + i), i < {n}, per setpoint",
        },
        "results": results,
        "action_counts": action_counts,
        "timings": timings,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "load": os.getloadavg()[0]},
    }
    text = json.dumps(doc, indent=1)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(text)
    print()
    print(
        f"| setpoint | MPEN + {args.method} policy | random actions | best constant action (grid) | "
        "paired gain, episodes won |"
    )
    print("|---|---|---|---|---|")
    for p, row in results.items():
        b, g = row["best_constant"], row["paired_gain"]
        print(
            f"| {p} | {row['policy']['mean']:.1f} ± {row['policy']['se']:.1f} | "
            f"{row['random']['mean']:.1f} ± {row['random']['se']:.1f} | "
            f"{b['mean']:.1f} ± {b['se']:.1f} ({b['action']}) | {g['mean']:+.1f} ± {g['se']:.1f}, "
            f"{g['won']} of {n} |"
        )
    means = {k: np.mean([row[k]["mean"] for row in results.values()]) for k in ("policy", "random")}
    best = np.mean([row["best_constant"]["mean"] for row in results.values()])
    print(f"| all | {means['policy']:.1f} | {means['random']:.1f} | {best:.1f} | |")


if __name__ == "__main__":
    main()
