"""Where an Industrial Benchmark forecaster loses to the floor: the horizon-0 reward error split by the
hidden fatigue regime of each test row.

    python studies/industrial_benchmark/ib_fit.py --log-seed 1 --variants plant --no-floor --keep kept1
    python studies/industrial_benchmark/ib_gap.py --kept kept1 --log-seed 1 --model model-plant-seed0
    [--observed]
    python studies/industrial_benchmark/ib_gap.py --kept kept1 --log-seed 1 --model M --rows train
    [--noise-window W]

The test rows of ``ib_fit.py``'s protocol (episodes 21-29 of ``mpen simulate --plant ib --setpoint
10,50,90 --episodes 30 --seed S``) are rebuilt with their hidden states (``ib_episodes``); each row's floor
is Var(r_t | s_t, a_t) by Monte Carlo (:func:`ib_floor.conditional_reward_variance`). Regimes by
the larger fatigue latent max(h_v, h_g) at the row: "calm" (< 1.2: no amplification under way), "rising"
(1.2 to 5: the latent grows by 10 % a step, not yet seen in f) and "amplified" (at 5: the fatigue is
amplified). Per regime: its share of the rows, the MSE of the model, of the ridge fitted on train.csv
(``mse_ridge_train`` of ``mpen evaluate``) and the floor, and the regime's share of the model's excess over
the floor. Prints JSON and a markdown table. ``--observed`` adds the floor from the observations
(:mod:`ib_filter`) and the model's mean squared distance to the best forecast E[r | history]
(what it could still gain), in all and per regime. ``--noise-window W`` adds per regime the mean weight that
``mpen fit --noise-window W`` gives its rows, beside the weight 1 / the row's true noise variance.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

REGIMES = {"calm": (0.0, 1.2), "rising": (1.2, 5.0 - 1e-9), "amplified": (5.0 - 1e-9, np.inf)}


def test_windows(kept: Path, model_name: str, file: str = "test.csv"):
    """A model of a ``ib_fit.py --keep`` directory, its test set (or another ``file`` of the
    directory), that set's reward windows, and ``position(rows)``: the (episode, t) of window rows in the
    file."""
    import pandas as pd

    from mpen.models.checkpoint import load_model
    from mpen.pipeline import _n_actions, as_dataset, windows_for

    model = load_model(kept / model_name)
    test = as_dataset(kept / file, model)
    w = windows_for(model.config, test.transitions, model.obs_normalizer, _n_actions(model), target="reward")
    df = pd.read_csv(kept / file)

    def position(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        file_rows = np.asarray(test.rows)[rows]
        return df.episode.to_numpy()[file_rows], df.t.to_numpy()[file_rows]

    return model, test, w, position


def row_errors(kept: Path, loaded: tuple) -> tuple[np.ndarray, ...]:
    """Per scored row of the file that ``loaded`` = what :func:`test_windows` returns, at horizon 0:
    its (episode, t), the model's and the ridge's squared errors (the ridge fitted on ``kept``'s
    train.csv), and the model's forecast."""
    from mpen.pipeline import (
        _n_actions,
        _ridge_features,
        _ridge_sq_errors,
        as_dataset,
        make_windows,
        predict_rewards,
    )

    model, test, w, position = loaded
    train = as_dataset(kept / "train.csv", model)
    t = test.transitions
    rows = np.flatnonzero(w.mask[:, 0] > 0)
    y = t.reward[rows]
    forecast = predict_rewards(model, w)[rows, 0]
    model_err = (forecast - y) ** 2
    lags = model.config.past + 1
    tr = train.transitions
    w_tr = make_windows(tr, lags - 1, model.config.future, model.obs_normalizer, _n_actions(model))
    tr_rows = np.flatnonzero(w_tr.mask[:, 0] > 0)
    fit_on = (_ridge_features(w_tr.take(tr_rows), lags, 0), tr.reward[tr_rows])
    ridge_err = _ridge_sq_errors(_ridge_features(w.take(rows), lags, 0), y, 1.0, fit_on)
    return (*position(rows), model_err, ridge_err, forecast)


def estimated_weights(loaded: tuple, window: int) -> np.ndarray:
    """Per scored row of the file that ``loaded`` = what :func:`test_windows` returns (as
    :func:`row_errors` orders them) the weight that ``mpen fit --noise-window window`` gives its horizon-0
    target when it trains on that file."""
    from mpen.pipeline import noise_weighted

    model, data, w, _ = loaded
    weighted, _ = noise_weighted(w, data.transitions.episode_starts, model.config, window)
    rows = np.flatnonzero(w.mask[:, 0] > 0)
    return weighted.mask[rows, 0] / w.mask[rows, 0]


def observed_parts(
    states: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    episode: np.ndarray,
    t: np.ndarray,
    forecast: np.ndarray,
    latent: np.ndarray,
) -> dict:
    """The floor from the observations on the scored rows (:func:`ib_filter.observation_floor`)
    and the model's excess over the best forecast E[r | history] (its mean squared distance to it), in all
    and per regime."""
    from ib_filter import observation_floor

    seen = observation_floor(states, actions, horizon=0, stride=1)
    best, floor = seen["per_row_mean"][episode, t, 0], seen["per_row"][episode, t, 0]
    deviation = forecast - best
    regimes = {}
    for name, (lo, hi) in REGIMES.items():
        m = (latent >= lo) & (latent < hi)
        if m.any():
            regimes[name] = {
                "floor_observed": float(floor[m].mean()),
                "excess_over_best": float((deviation[m] ** 2).mean()),
            }
    return {
        "floor": float(floor.mean()),
        "mse_of_best_forecast": float(((best - rewards[episode, t]) ** 2).mean()),
        "excess_over_best": float((deviation**2).mean()),
        "regimes": regimes,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kept", type=Path, required=True, help="a ib_fit.py --keep folder")
    parser.add_argument("--model", required=True, help="the model folder's name inside --kept")
    parser.add_argument("--log-seed", type=int, required=True)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--train", type=int, default=21)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--continuations", type=int, default=64)
    parser.add_argument(
        "--rows", choices=("test", "train"), default="test", help="score test.csv's or train.csv's rows"
    )
    parser.add_argument(
        "--noise-window",
        type=int,
        default=0,
        help="also the mean weight per regime that `mpen fit --noise-window W` gives the rows, beside the "
        "weight 1 / the row's true noise variance (both scaled to mean 1 over the scored rows)",
    )
    parser.add_argument(
        "--observed",
        action="store_true",
        help="also the floor from the observations and the excess over the best forecast",
    )
    args = parser.parse_args()

    from ib_floor import conditional_reward_variance

    from mpen.data.simulate_ib import ib_episodes
    from mpen.envs import industrial_benchmark as ib

    if args.observed and args.rows == "train":
        parser.error("--observed scores the test rows only")
    loaded = test_windows(args.kept, args.model, f"{args.rows}.csv")  # read once, for errors and weights
    episode, t, model_err, ridge_err, forecast = row_errors(args.kept, loaded)
    states, actions, rewards = ib_episodes(args.episodes, args.steps, [10.0, 50.0, 90.0], args.log_seed)
    s, a = states[episode, t], actions[episode, t][:, None, :]
    with jax.enable_x64(True):
        var = np.concatenate(
            [
                np.asarray(
                    conditional_reward_variance(
                        jax.numpy.asarray(s[i : i + 1024]),
                        jax.numpy.asarray(a[i : i + 1024]),
                        jax.random.key(i),
                        args.continuations,
                    )
                )[:, 0]
                for i in range(0, len(s), 1024)
            ]
        )
    names = list(ib.STATE_NAMES)
    latent = np.maximum(s[:, names.index("hidden_v")], s[:, names.index("hidden_g")])
    excess = model_err.sum() - var.sum()
    out = {"log_seed": args.log_seed, "model": args.model, "scored": args.rows, "rows": len(var)}
    if args.noise_window:  # both weights scaled to mean 1 over the scored rows
        est = estimated_weights(loaded, args.noise_window)
        true = 1.0 / np.maximum(var, 1e-9)
        est, true = est / est.mean(), true / true.mean()
    out["regimes"] = {}
    for name, (lo, hi) in REGIMES.items():
        m = (latent >= lo) & (latent < hi)
        if not m.any():
            continue
        out["regimes"][name] = {
            "share": float(m.mean()),
            "mse_model": float(model_err[m].mean()),
            "mse_ridge_train": float(ridge_err[m].mean()),
            "floor": float(var[m].mean()),
            "share_of_excess": float((model_err[m].sum() - var[m].sum()) / excess),
        }
        if args.noise_window:
            weights = {"noise_weight": float(est[m].mean()), "true_weight": float(true[m].mean())}
            out["regimes"][name] |= weights
    out["all"] = {
        "mse_model": float(model_err.mean()),
        "mse_ridge_train": float(ridge_err.mean()),
        "floor": float(var.mean()),
    }
    if args.observed:
        out["observed"] = observed_parts(
            states[args.train :],
            actions[args.train :],
            rewards[args.train :],
            episode - args.train,
            t,
            forecast,
            latent,
        )
    print(json.dumps(out, indent=1))
    if args.noise_window:
        window = args.noise_window
        print(f"| regime | mean weight of --noise-window {window} | mean of 1 / true noise variance |")
        print("|---|---|---|")
        for name, r in out["regimes"].items():
            print(f"| {name} | {r['noise_weight']:.2f} | {r['true_weight']:.2f} |")
    print("| regime | rows | MPEN | ridge (train.csv) | floor | MPEN / floor | share of MPEN's excess |")
    print("|---|---|---|---|---|---|---|")
    for name, r in [*out["regimes"].items(), ("all", out["all"] | {"share": 1.0, "share_of_excess": 1.0})]:
        print(
            f"| {name} | {r['share']:.1%} | {r['mse_model']:,.0f} | {r['mse_ridge_train']:,.0f} | "
            f"{r['floor']:,.0f} | {r['mse_model'] / r['floor']:.2f} | {r['share_of_excess']:.0%} |"
        )


if __name__ == "__main__":
    main()
