"""Forecasting the Industrial Benchmark: reward MSE per horizon and fit time of `mpen fit` settings, against
the ridge references and the forecast floor, on held-out episodes.

    # the protocol of the docs table
    python studies/industrial_benchmark/ib_fit.py
    python studies/industrial_benchmark/ib_fit.py --variants defaults,plant --seeds 0,1,2 --log-seed 1

Protocol (studies/industrial_benchmark/README.md): ``mpen simulate --plant ib --setpoint 10,50,90 --episodes
30
--max-steps 1000 --seed S`` (setpoints in turn), episodes 0-20 into train.csv and 21-29 into test.csv (7 and 3
per setpoint); ``mpen fit`` sees only train.csv, ``mpen evaluate --data test.csv --ridge-train train.csv``
scores the test episodes: the network's MSE, the in-sample ridge ``mse_ridge`` (fitted on the test rows
themselves) and the out-of-sample ridge ``mse_ridge_train`` (fitted on train.csv). The floor is that of the
test episodes themselves (:mod:`ib_floor`, every row, 64 noise paths; as
``studies/industrial_benchmark/forecast_floor.py
--log-seed S --episodes 30 --select 21:30 --stride 1``). Every command runs as a subprocess, as a user would
run it; the fit time is the wall-clock time of `mpen fit` (start-up, reading, compiling and training).
Prints one JSON object and a markdown table (``--json`` also writes the JSON to a file).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

SHOWN = (0, 1, 5, 10, 15, 20, 25)
COLUMNS = ["--obs", "p,v,g,h,f,c", "--action", "delta_v,delta_g,delta_h", "--reward", "reward"]
COLUMNS += ["--episode", "episode", "--time", "t"]


def pinned(base: dict[str, str], extra: tuple[str, ...]) -> list[str]:
    """``--preset plant`` with the options ``base`` and then ``extra`` (a flag of ``base`` given in ``extra``
    replaces its value there)."""
    base, rest = dict(base), list(extra)
    for flag in base:
        if flag in rest:
            i = rest.index(flag)
            base[flag] = rest[i + 1]
            del rest[i : i + 2]
    return ["--preset", "plant", *[x for kv in base.items() for x in kv], *rest]


# the preset until 2026-12-21: 5 of the 21 episodes held out, the cosine over 300 epochs, the best validation
# epoch kept (the tables measured before it trained on every episode over 200 epochs)
VALIDATED = {"--val-fraction": "0.2", "--max-epochs": "300", "--patience": "300", "--noise-window": "0"}


def validated(*extra: str) -> list[str]:
    """The options of ``--preset plant`` as it was from 2026-12 (the head and 30 lags) until 2026-12-21."""
    return pinned(VALIDATED, extra)


# the preset from 2026-12-21 until it weighed its targets by their noise: every episode, 200 epochs
EVERY_EPISODE = {**VALIDATED, "--val-fraction": "0", "--max-epochs": "200", "--patience": "200"}


def every_episode(*extra: str) -> list[str]:
    """The options of ``--preset plant`` as it was from 2026-12-21 until it weighed its targets by their noise
    over 300 epochs (later that day), then ``extra``."""
    return pinned(EVERY_EPISODE, extra)


def before(*extra: str) -> list[str]:
    """The options of ``--preset plant`` as it was before it took the observation head and 30 lags (10 lags,
    no head), then ``extra`` (its --past or --observation-weight replaces the value here)."""
    return pinned({"--past": "10", "--observation-weight": "0", **VALIDATED}, extra)


EPOCHS_300 = ["--max-epochs", "300", "--patience", "300"]

VARIANTS = {  # name: the options of `mpen fit` beyond the data and columns
    "defaults": [],
    "state 8, hidden 32": ["--state-dim", "8", "--hidden-dim", "32"],
    "plant": ["--preset", "plant"],  # the preset as it is now: noise weights 25, 300 epochs (2026-12-21)
    # the preset from 2026-12 (the observation head and 30 lags) until then, and the variants built on it
    "plant, validated": validated(),
    # the variants of the tables measured before that: the preset with 10 lags and no observation head
    "plant, 10 lags, no observation head": before(),  # the preset's rows of those tables
    "plant, kept forecast": before("--forecast", "kept"),  # the preset before the mean
    "plant, 4 restarts": before("--restarts", "4"),  # the same, by name (older tables)
    "plant, 8 restarts": before("--restarts", "8"),  # twice the networks in the mean
    "plant, 1 restart": before("--restarts", "1"),  # the preset before it had restarts
    # longer memories: the exact filter shows the fatigue's rise (15 steps) and the goldstone's phase in the
    # log's history (studies/industrial_benchmark/ib_filter.py); 10 lags hold neither whole
    "plant, past 20": before("--past", "20"),
    "plant, past 30": before("--past", "30"),
    # a second head that also forecasts the observations: a model for planning
    # (studies/industrial_benchmark/ib_sustained.py)
    "plant, observation weight 1": before("--observation-weight", "1"),
    # both: the head for the far horizons, the longer memory for the near ones (the preset since 2026-12)
    "plant, observation weight 1, past 30": before("--observation-weight", "1", "--past", "30"),
    # the restarts hold out different blocks of episodes: together they train on every one (a fit of 16 of
    # the 21 training episodes each, instead of the same 16)
    "plant, folds": validated("--val-split", "folds"),
    # regularizers against the noise the network learns by heart (its training error is below the floor)
    "plant, input noise 0.1": validated("--input-noise", "0.1"),
    "plant, weight average 0.999": validated("--weight-average", "0.999"),
    # every training episode trained on, none held out: the epoch of lowest training loss is kept (under the
    # cosine schedule, one of the last); a third more data than the 16 of the split
    "plant, all episodes": validated("--val-fraction", "0"),
    # all episodes trained on, over 200 epochs: the median of the epochs the validated preset kept (its 16
    # restarts on logs 0-3), so that the training stops about where early stopping would
    "plant, all episodes, 200 epochs": every_episode(),  # the preset from 2026-12-21 until the noise weights
    # twice the networks in the mean forecast of the validated preset
    "plant, 8 members": validated("--restarts", "8"),
    # twice the networks in the mean of the preset as it was then (every episode, 200 epochs)
    "plant, every episode, 8 members": every_episode("--restarts", "8"),
    # the preset over 150 epochs (the cosine ends sooner): 300 -> 200 lowered horizon 0 by 11 % on log 3
    "plant, every episode, 150 epochs": every_episode("--max-epochs", "150", "--patience", "150"),
    # every reward target weighed by 1 / its noise variance, estimated over the 25 rows around it from a
    # ridge regression's residuals (on log 2 the horizon-0 noise variance is 40 on the median training row
    # and 1,400 on the 95th percentile; an unweighted loss spends the network on the noisy rows)
    "plant, noise weights 25": every_episode("--noise-window", "25"),
    # the same over 300 epochs: the weighted network underfits its training rows (log 2: 2.02x the floor on
    # the amplified ones), and the weights stop the noise learning that made 300 epochs hurt the preset
    "plant, noise weights 25, 300 epochs": every_episode("--noise-window", "25", *EPOCHS_300),  # the preset
    "plant, no linear skip": before("--restarts", "1", "--no-linear-skip"),
    "plant, all horizons alike": before("--restarts", "1", "--horizon-decay", "1"),
    "plant, constant step size (patience 50)": before(
        "--restarts", "1", "--lr-schedule", "constant", "--patience", "50"
    ),
}


def variant_names(text: str) -> list[str] | None:
    """The variants of a comma-separated list whose names may hold commas ("defaults,plant, 4 restarts"),
    the longest name first; None when the list does not split into names."""
    tokens = text.split(",")

    def split(i: int) -> list[str] | None:
        if i == len(tokens):
            return []
        for j in range(len(tokens), i, -1):
            name = ",".join(tokens[i:j]).strip()
            rest = split(j) if name in VARIANTS else None
            if rest is not None:
                return [name, *rest]
        return None

    return split(0) or None


def mpen(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mpen", *args], check=True, capture_output=True, text=True)


def make_log(
    work: Path, log_seed: int, episodes: int, train: int, steps: int, extra: int = 0
) -> tuple[Path, Path, str]:
    """train.csv: episodes 0..train-1 and, with ``extra``, the further episodes episodes..episodes+extra-1
    (a prefix of a log does not depend on its length, so the test episodes stay the same); test.csv: the
    episodes train..episodes-1."""
    log = work / "ib.csv"
    cmd = ["simulate", "--plant", "ib", "--setpoint", "10,50,90", "--episodes", str(episodes + extra)]
    cmd += ["--max-steps", str(steps), "--seed", str(log_seed), "--out", str(log)]
    mpen(*cmd, "--overwrite")  # the work folder's own log (a rerun into the same folder writes it again)
    df = pd.read_csv(log)
    paths = work / "train.csv", work / "test.csv"
    is_test = (df.episode >= train) & (df.episode < episodes)
    df[~is_test].to_csv(paths[0], index=False)
    df[is_test].to_csv(paths[1], index=False)
    return *paths, "mpen " + " ".join(cmd[:-2])


def run_variant(work: Path, name: str, options: list[str], seed: int, train: Path, test: Path) -> dict:
    out = work / f"model-{''.join(c if c.isalnum() else '-' for c in name)}-seed{seed}"
    start = time.perf_counter()
    mpen("fit", "--data", str(train), *COLUMNS, *options, "--seed", str(seed), "--out", str(out))
    fit_s = time.perf_counter() - start
    report = work / f"eval-{out.name}.json"
    mpen(
        "evaluate",
        "--data",
        str(test),
        "--model",
        str(out),
        "--ridge-train",
        str(train),
        "--out",
        str(report),
    )
    doc = json.loads(report.read_text())
    meta = json.loads((out / "config.json").read_text())["meta"]
    return {
        "variant": name,
        "options": options,
        "seed": seed,
        "model": out.name,
        "fit_seconds": fit_s,
        "epochs": len(meta["val_loss"]),
        "best_epoch": meta["best_epoch"] + 1,
        "restarts": meta.get("restarts"),
        "mse": [h["mse"] for h in doc["horizons"]],
        "mse_ridge": [h["mse_ridge"] for h in doc["horizons"]],
        "mse_state_network": [h.get("mse_state_network") for h in doc["horizons"]],
        "mse_ridge_train": [h["mse_ridge_train"] for h in doc["horizons"]],
    }


def test_floor(log_seed: int, episodes: int, train: int, steps: int, continuations: int) -> list[float]:
    from ib_floor import floor_for_episodes

    from mpen.data.simulate_ib import ib_episodes

    states, actions, _ = ib_episodes(episodes, steps, [10.0, 50.0, 90.0], log_seed)
    r = floor_for_episodes(states[train:], actions[train:], max(SHOWN), 1, continuations, 0)
    return np.asarray(r["floor"]).tolist()


def table(results: list[dict], floor: list[float] | None) -> str:
    head = "| | " + " | ".join(f"h={h}" for h in SHOWN) + " | fit (s) |"
    lines = [head, "|---|" + "---|" * (len(SHOWN) + 1)]

    def row(name: str, values: list[float], fit: str = "") -> None:
        lines.append(f"| {name} | " + " | ".join(f"{values[h]:,.0f}" for h in SHOWN) + f" | {fit} |")

    names = list(dict.fromkeys(r["variant"] for r in results))
    for name in names:
        runs = [r for r in results if r["variant"] == name]
        mse = np.mean([r["mse"] for r in runs], axis=0)
        fit = statistics.median(r["fit_seconds"] for r in runs)
        seeds = ",".join(str(r["seed"]) for r in runs)
        label = f"MPEN, {name}" + (f" (mean of seeds {seeds})" if len(runs) > 1 else "")
        row(label, mse.tolist(), f"{fit:,.0f}")
        if runs[0]["mse_state_network"][0] is not None:  # a mean forecast: its state's network alone
            alone = np.mean([r["mse_state_network"] for r in runs], axis=0)
            row(f"MPEN, {name}: the state's network alone", alone.tolist())
    row("ridge, in sample (`mse_ridge`)", results[0]["mse_ridge"])
    row("ridge, fitted on train.csv (`mse_ridge_train`)", results[0]["mse_ridge_train"])
    if floor is not None:
        row("floor of the test episodes", floor)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--train", type=int, default=21, help="episodes 0..train-1 train, the rest test")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument(
        "--extra-train",
        type=int,
        default=0,
        help="also train on this many further episodes of the log (the test episodes stay the same)",
    )
    parser.add_argument(
        "--variants",
        default=",".join(v for v in VARIANTS if v != "plant, 4 restarts"),
        help=f"comma-separated of: {', '.join(VARIANTS)}",
    )
    parser.add_argument("--seeds", default="0", help="model seeds (`mpen fit --seed`)")
    parser.add_argument("--floor", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--continuations", type=int, default=64, help="noise paths per row for the floor")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--keep", type=Path, default=None, help="copy logs and models to this new folder")
    args = parser.parse_args()
    names = variant_names(args.variants)
    if names is None:
        parser.error(f"unknown variants in {args.variants!r}; choose from {'; '.join(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        train, test, simulate = make_log(
            work, args.log_seed, args.episodes, args.train, args.steps, args.extra_train
        )
        results = []
        for name in names:
            for seed in seeds:
                results.append(run_variant(work, name, VARIANTS[name], seed, train, test))
                r = results[-1]
                print(f"{name} seed {seed}: h0 {r['mse'][0]:,.0f}, {r['fit_seconds']:.0f} s", file=sys.stderr)
        if args.keep is not None:
            shutil.copytree(work, args.keep)
    floor = (
        test_floor(args.log_seed, args.episodes, args.train, args.steps, args.continuations)
        if args.floor
        else None
    )
    doc = {
        "protocol": {
            "simulate": simulate,
            "train_episodes": f"0-{args.train - 1}"
            + (f", {args.episodes}-{args.episodes + args.extra_train - 1}" if args.extra_train else ""),
            "test_episodes": f"{args.train}-{args.episodes - 1}",
            "fit": "mpen fit --data train.csv " + " ".join(COLUMNS) + " OPTIONS --seed SEED --out MODEL",
            "evaluate": "mpen evaluate --data test.csv --model MODEL --ridge-train train.csv",
        },
        "results": results,
        "floor": floor,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg()[0],
        },
    }
    text = json.dumps(doc, indent=1)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(text)
    print()
    print(table(results, floor))


if __name__ == "__main__":
    main()
