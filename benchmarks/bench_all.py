"""All throughput benchmarks in one go, plus (optionally) the wall time of a whole `mpen reproduce`.

    python benchmarks/bench_all.py [--fast] [--reproduce "--quick"] [--out runs/bench/all.json]

Runs the existing benchmark scripts one after another, each in its own process (so none inherits another's
compiled programs or threads), and collects their headline numbers: batched JAX cart-pole steps/s against
gymnasium's own CartPole-v1 stepped in the same run (bench_env), tabular model + policy iteration on
4,096 states (bench_pi --cartpole), MPEN training epoch time at 1 and N vmapped networks and online recall
steps/s (bench_mpen), one 10 x 100,000-step greedy evaluation (bench_protocol), and the stages of one task of
the recommended run (profile_run: network training, retraining, exploration, fitted Q, evaluation, ...; on a
reduced budget unless ``--stages-args`` says otherwise). ``--reproduce ARGS`` also
times ``mpen reproduce ARGS`` end to end in a fresh output directory (no ``--cache`` unless ARGS has one).
The load average before and after each part is recorded: on a shared machine the numbers are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_json(script: str, args: list[str]) -> tuple[dict, dict]:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, str(HERE / script), *args], check=True, capture_output=True, text=True
    ).stdout
    info = {"seconds": time.perf_counter() - t0, "load_before": load, "load_after": os.getloadavg()[0]}
    return json.loads(out[out.index("{") :]), info


def headline(name: str, r: dict) -> dict:
    if name == "env":
        keys = (
            "jax_scan_vmap_steps_per_s",
            "mpen_gym_class_steps_per_s",
            "gymnasium_cartpole_v1_steps_per_s",
        )
        out = {k: r[k] for k in keys}
        out["jax_vs_gymnasium"] = r[keys[0]] / r[keys[2]]
        return out
    if name == "pi":
        return {
            "estimate_model_ms": r["estimate_model_ms"],
            "policy_iteration_cold_ms": r["policy_iteration_cold_ms"],
            "policy_iteration_warm_ms": r["policy_iteration_warm_ms"],
        }
    if name == "mpen":
        return {k: v for k, v in r.items() if k != "machine"}
    if name == "protocol":
        return {"seconds": r["seconds"], "env_steps_per_s": r["env_steps_per_s"]}
    if name == "stages":
        return {"wall_seconds": r["wall_seconds"]} | {s["stage"]: s["seconds"] for s in r["stages"]}
    return r


# one task of the recommended run, small enough to time on demand (a few minutes on 2 cores); the issue's
# own runs are `profile_run.py --trials 5 --set protocol.budget=20000` (mpen-nfq) and `--condition mpen`
STAGES_ARGS = (
    "--condition mpen-nfq --preset recommended --trials 2 --set protocol.budget=5000 "
    "--set mpen.training.max_epochs=30"
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fast", action="store_true", help="fewer repeats and 5 instead of 25 vmapped networks")
    p.add_argument("--reproduce", metavar="ARGS", help='also time `mpen reproduce ARGS`, e.g. "--quick"')
    p.add_argument("--skip", default="", help="parts to leave out: env,pi,mpen,protocol,stages")
    p.add_argument("--stages-args", default=STAGES_ARGS, help="profile_run.py's arguments (the stages part)")
    p.add_argument("--out", help="write the JSON here too")
    args = p.parse_args()
    rep = ["--repeats", "2"] if args.fast else []
    parts = {
        "env": ("bench_env.py", rep),
        "pi": ("bench_pi.py", ["--cartpole", *(["--repeats", "5"] if args.fast else [])]),
        "mpen": ("bench_mpen.py", ["--trials", "5", "--repeats", "1"] if args.fast else []),
        "protocol": ("bench_protocol.py", rep),
        "stages": ("profile_run.py", shlex.split(args.stages_args)),
    }
    skip = {s for s in args.skip.split(",") if s}
    report: dict = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },
        "parts": {},
    }
    for name, (script, extra) in parts.items():
        if name in skip:
            continue
        print(f"bench_all: {script} {' '.join(extra)}", file=sys.stderr, flush=True)
        result, info = run_json(script, extra)
        report["parts"][name] = {"args": extra, **info, "headline": headline(name, result), "full": result}
    if args.reproduce:
        with tempfile.TemporaryDirectory(prefix="bench-reproduce-") as tmp:
            cmd = [sys.executable, "-m", "mpen.cli", "reproduce", *shlex.split(args.reproduce)]
            cmd += ["--out", str(Path(tmp) / "out")]
            print(f"bench_all: {' '.join(cmd[2:])}", file=sys.stderr, flush=True)
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            doc = json.loads((Path(tmp) / "out" / "results.json").read_text())
        report["reproduce"] = {
            "args": args.reproduce,
            "wall_seconds": wall,
            "task_seconds_per_condition": doc["wall_seconds"],
            "load_before": load,
            "load_after": os.getloadavg()[0],
        }
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
