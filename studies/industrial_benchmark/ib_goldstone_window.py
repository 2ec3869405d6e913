"""How many past rows determine the IB's hidden goldstone state, and what not knowing it costs.

    python studies/industrial_benchmark/ib_goldstone_window.py [--windows 10,20,30,45,60] [--episodes 6]
    [--stride 7]

The goldstone state (domain, response, phase index phi) is a deterministic function of the effective shifts,
which the observations give (h and p), from the known start of an episode. A forecaster that reads only the
last W rows does not know the start: here every one of the 52 states (domain and response +-1, phi -6..6) is
run from row t-W on the observed shifts to row t. "determined" is the share of rows where all of them end
in the same state; "penalty variance" is the variance over the 52 ends of the mis-calibration term of the
consumption (weight 25 times the Goldstone penalty) at row t: with the 52 starts equally likely, an upper
bound of what the window adds to the reward-forecast MSE at horizon 0 (the true posterior is narrower).
Random-action episodes of 1,000 steps at setpoints 10, 50 and 90. Prints one JSON object and a table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mpen.envs import industrial_benchmark as ib
from mpen.envs.industrial_benchmark import NUMPY_OPS, _goldstone_potential, _goldstone_step, effective_shift

STARTS = np.array([(d, r, p) for d in (-1.0, 1.0) for r in (-1.0, 1.0) for p in range(-6, 7)], float)


def episodes(setpoints: list[float], per_setpoint: int, steps: int, seed: int) -> list[np.ndarray]:
    """Full states (steps + 1, STATE_DIM) of uniformly random-action episodes, one generator for all."""
    rng = np.random.default_rng(seed)
    out = []
    for p in setpoints:
        for _ in range(per_setpoint):
            s = ib.reset_numpy(p, rng)
            states = [s]
            for _ in range(steps):
                s = ib.step_numpy(s, rng.uniform(-1, 1, 3), rng)[0]
                states.append(s)
            out.append(np.array(states))
    return out


def window_ends(shifts: np.ndarray, t: int, window: int) -> tuple[np.ndarray, ...]:
    """The goldstone states at row t of the 52 starts run on the shifts of rows t-W+1..t."""
    d, r, phi = STARTS[:, 0].copy(), STARTS[:, 1].copy(), STARTS[:, 2].copy()
    for k in range(t - window + 1, t + 1):
        d, r, phi = _goldstone_step(d, r, phi, np.full(len(d), shifts[k]), NUMPY_OPS)
    return d, r, phi


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", default="10,20,30,45,60")
    parser.add_argument("--episodes", type=int, default=6, help="per setpoint")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--stride", type=int, default=7, help="every stride-th row")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    logs = episodes([10.0, 50.0, 90.0], args.episodes, args.steps, args.seed)
    weight = ib.DEFAULT_PARAMS.miscalibration_weight
    out: dict = {"windows": {}}
    for w in (int(x) for x in args.windows.split(",")):
        same, var = [], []
        for x in logs:
            shifts = effective_shift(x[:, ib.H], x[:, ib.P])
            for t in range(w + 1, len(x), args.stride):
                d, _, phi = window_ends(shifts, t, w)
                same.append(bool(np.all(phi == phi[0]) and np.all(d == d[0])))
                penalty = -_goldstone_potential(phi, np.full(len(phi), shifts[t]), NUMPY_OPS) * weight
                var.append(float(np.var(penalty)))
        out["windows"][w] = {"determined": float(np.mean(same)), "penalty_variance": float(np.mean(var))}
    out["config"] = vars(args) | {"seconds": time.perf_counter() - start, "rows_per_window": len(same)}
    print(json.dumps(out, indent=1))
    print("\n| past rows W | goldstone state determined | penalty variance (upper bound of the MSE added) |")
    print("|---|---|---|")
    for w, d in out["windows"].items():
        print(f"| {w} | {100 * d['determined']:.1f} % | {d['penalty_variance']:.1f} |")


if __name__ == "__main__":
    main()
