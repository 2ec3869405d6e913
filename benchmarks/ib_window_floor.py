"""What a window of P past rows costs a forecaster of the Industrial Benchmark's reward at horizon 0.

    python benchmarks/ib_window_floor.py --log-seed 1 [--windows 5,10,20,30] [--stride 5]

For the test rows of ``bench_ib_fit.py``'s protocol (episodes 21-29 of ``mpen simulate --plant ib
--setpoint 10,50,90 --episodes 30 --seed S``): the exact Bayes filter of the hidden fatigue
(:func:`mpen.envs.ib_filter.filter_episode`) sees only the rows t - P .. t, starting from the latents'
marginal law at the row's setpoint (drawn from all rows of the training episodes 0-20 at that setpoint),
or from the known start where the window reaches it; "all" is the whole history. Its Var(r_t | window) in
closed form: 9 (2 f_b / 3)^2 Var(a) + (1 + 0.005 c_hat)^2 of the next state, Var(a) that of the mixture
of the bad state's sigmoid(N(2.4, 0.4)) (posterior probability of being bad after the step) and
max(eta_v, eta_g). The rest of the hidden state (goldstone, cost history) is taken as known, so each
number is a lower bound of that window's floor. An MPEN with ``--past P`` reads P + 1 rows. Prints JSON
and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mpen.data.simulate_ib import ib_episodes
from mpen.envs import industrial_benchmark as ib
from mpen.envs.ib_filter import _GRID, _is_bad, eta_cdf, filter_episode


def bad_moments(params: ib.IBParams = ib.DEFAULT_PARAMS) -> tuple[float, float]:
    """Mean and variance of sigmoid(N(mean, sd)) (the bad state's noise) by quadrature."""
    z = np.linspace(-8.0, 8.0, 4001)
    w = np.exp(-0.5 * z * z)
    w /= w.sum()
    a = 1.0 / (1.0 + np.exp(-(params.bad_alpha_mean + params.bad_alpha_sd * z)))
    mean = float(np.sum(w * a))
    return mean, float(np.sum(w * a * a) - mean**2)


def max_moments(alpha: float, beta: float) -> tuple[float, float]:
    """Mean and variance of max(eta_v, eta_g) under the effective actions."""
    tail = 1.0 - eta_cdf(_GRID, alpha) * eta_cdf(_GRID, beta)
    mean = float(np.trapezoid(tail, _GRID))
    return mean, float(np.trapezoid(2.0 * _GRID * tail, _GRID) - mean**2)


def row_variance(
    latents: np.ndarray, state: np.ndarray, action: np.ndarray, bad: tuple[float, float]
) -> float:
    """Var(r_t | the posterior draws ``latents`` (K, 2) of the row's latents) in closed form."""
    nxt = ib.transition_numpy(state, action, np.zeros(ib.NOISE_DIM))
    alpha, beta = ib.effective_actions(nxt[ib.V], nxt[ib.G], nxt[ib.P])
    p_bad = float(_is_bad(latents[:, 0], latents[:, 1], float(alpha), float(beta), ib.DEFAULT_PARAMS).mean())
    m_n, v_n = max_moments(float(alpha), float(beta))
    m_b, v_b = bad
    var_a = p_bad * v_b + (1.0 - p_bad) * v_n + p_bad * (1.0 - p_bad) * (m_b - m_n) ** 2
    scale = 2.0 * float(ib.fatigue_base(nxt[ib.V], nxt[ib.G])) / 3.0
    c_hat = float(ib.hidden_quantities(nxt)["consumption_mean"])
    return 9.0 * scale**2 * var_a + (1.0 + 0.005 * c_hat) ** 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-seed", type=int, required=True)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--train", type=int, default=21)
    parser.add_argument("--windows", default="5,10,20,30")
    parser.add_argument("--stride", type=int, default=5, help="every stride-th test row")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    windows = [int(w) for w in args.windows.split(",")]
    states, actions, _ = ib_episodes(args.episodes, 1000, [10.0, 50.0, 90.0], args.log_seed)
    rng = np.random.default_rng(args.seed)
    latent_pool = {
        p: states[: args.train][states[: args.train, :, ib.P] == p][:, [ib.HIDDEN_V, ib.HIDDEN_G]]
        for p in np.unique(states[: args.train, 0, ib.P])
    }
    bad = bad_moments()
    sums = {str(w): [] for w in windows} | {"all": []}
    for e in range(args.train, args.episodes):
        obs, p = states[e, :, : ib.N_OBS], states[e, 0, ib.P]
        whole = filter_episode(obs, args.particles, 64, args.seed + e)
        for t in range(0, len(obs), args.stride):
            sums["all"].append(row_variance(whole[t], states[e, t], actions[e, t], bad))
            for w in windows:
                first = t - w
                if first <= 0:
                    initial, first = None, 0
                else:
                    pool = latent_pool[p]
                    initial = pool[rng.integers(len(pool), size=args.particles)]
                post = filter_episode(obs[first : t + 1], args.particles, 64, args.seed + e, initial=initial)
                sums[str(w)].append(row_variance(post[-1], states[e, t], actions[e, t], bad))
    out = {
        "log_seed": args.log_seed,
        "rows": len(sums["all"]),
        "floor_h0": {k: float(np.mean(v)) for k, v in sums.items()},
        "config": vars(args) | {"seconds": time.perf_counter() - start},
    }
    print(json.dumps(out, indent=1))
    print("| past rows seen | " + " | ".join(f"P = {w}" for w in windows) + " | whole history |")
    print("|---|" + "---|" * (len(windows) + 1))
    print(
        f"| floor at h=0, log {args.log_seed} | "
        + " | ".join(f"{v:.0f}" for v in out["floor_h0"].values())
        + " |"
    )


if __name__ == "__main__":
    main()
