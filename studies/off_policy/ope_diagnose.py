"""Why FQE values one policy of a studies/off_policy/ope_truth.py run as it does: the policy's own rollouts
against
the held-out log it is evaluated on.

For one saved policy and its view's saved log (the run's ``--out`` directory), it prints:

- the FQE fits (the run's settings: the fit on all episodes and ``--bootstrap`` refits): each fit's value
  before the feasible-range clip, and the share of the log's rows whose fitted Q of the logged action lies
  outside the feasible range (``outside``: a fit that diverged and is held only by the target clip);
- the same evaluation with a k-nearest-neighbour averager in place of the network (Q(x, a) = the mean
  target of the k logged rows with action a nearest to x, in standardized inputs; an averager cannot
  expand, so this iteration always converges: Gordon 1995, Ormoneit and Sen 2002), to tell divergence from
  missing data;
- along the policy's true rollouts (the truth's start states and seed), by steps left to the failure:
  the true return-to-go, both fits' Q(x, pi(x)), the distance to the nearest logged rows (in units of the
  log's own neighbour spacing) and how many of those neighbours fail; and how the rollouts fail.

    .venv/bin/python studies/off_policy/ope_diagnose.py runs/ope-stack-s3 full/random/table-4 --seed 3
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ope_truth import columns
from scipy import sparse
from scipy.spatial import cKDTree

from mpen.data.io import read_dataset
from mpen.deploy.policy import load_policy
from mpen.envs import cartpole
from mpen.envs.cartpole import PARTIAL_INDICES
from mpen.envs.plant import CartPolePlant, NumpyPlant
from mpen.offpolicy import fqe_features, policy_log
from mpen.rl import fqe, nfq

NEVER = 10**9  # steps to failure of a rollout that did not fail within the cap
BINS = ((0, 3), (3, 10), (10, 20), (20, 50), (50, 100), (100, NEVER), (NEVER, NEVER + 1))


def q_of(nets: list[dict], x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Q(x, a) of every net (reps, N)."""
    x = jnp.asarray(x, jnp.float32)
    out = [np.asarray(nfq.q_values(jax.tree.map(jnp.asarray, n), x)) for n in nets]
    return np.stack(out)[:, np.arange(len(a)), a]


def averager_fqe(d: dict, gamma: float, k: int, n_actions: int, counts: np.ndarray | None = None):
    """FQE with a k-nearest-neighbour averager: (value, targets y per row, scaling, per-action trees).
    ``counts`` (E,): episode draws of a bootstrap replicate (rows of undrawn episodes are left out, a drawn
    row counts as often as its episode is drawn); None: every episode once."""
    x = np.asarray(d["x"], np.float64)
    mean, std = x.mean(0), x.std(0) + 1e-6
    z, zn, zs = ((np.asarray(v, np.float64) - mean) / std for v in (d["x"], d["x_next"], d["x_start"]))
    n, term = len(x), np.asarray(d["terminal"], bool)
    weight = np.ones(n) if counts is None else np.asarray(counts, np.float64)[d["episode"]]
    start_w = np.ones(len(zs)) if counts is None else np.asarray(counts, np.float64)
    drawn = weight > 0
    trees, parts, starts = {}, [], []
    for a in range(n_actions):
        src = np.flatnonzero(drawn & (d["action"] == a))
        if not len(src):
            continue
        trees[a] = (cKDTree(z[src]), src)
        kk = min(k, len(src))
        for rows_of, query, out in (
            (np.flatnonzero(drawn & ~term & (d["next_action"] == a)), zn, parts),
            (np.flatnonzero((start_w > 0) & (d["start_action"] == a)), zs, starts),
        ):
            idx = src[trees[a][0].query(query[rows_of], k=kk)[1].reshape(len(rows_of), kk)]
            w = weight[idx] / weight[idx].sum(1, keepdims=True)
            out.append((np.repeat(rows_of, kk), idx.ravel(), w.ravel()))
    r, c, v = (np.concatenate(c) for c in zip(*parts, strict=True))
    w = sparse.csr_matrix((v, (r, c)), shape=(n, n))
    r, c, v = (np.concatenate(c) for c in zip(*starts, strict=True))
    s = sparse.csr_matrix((v, (r, c)), shape=(len(zs), n))
    y = np.zeros(n)
    reward = np.asarray(d["reward"], np.float64)
    for _ in range(math.ceil(math.log(1e-6) / math.log(gamma))):  # a gamma-contraction: gamma^K < 1e-6
        y = reward + gamma * (w @ y)  # failing rows have no successor entries
    value = float(np.sum(start_w * (s @ y)) / start_w.sum())
    return value, y, (mean, std), trees


def rollouts(policy, view: str, runs: int, cap: int, seed: int) -> dict:
    """The truth's rollouts (mpen.data.simulate.run_lengths: same starts, recall and controller) with their
    observations, recalled states, actions and how they fail (1 cart off the track, 2 pole)."""
    params = NumpyPlant(CartPolePlant(view)).params
    idx = list(PARTIAL_INDICES) if view == "partial" else list(range(4))
    s = np.random.default_rng(seed).uniform(-params.reset_bound, params.reset_bound, size=(runs, 4))
    net, p = policy.net, policy.net.past + 1
    obs, prev = np.zeros((runs, p, net.obs_dim)), np.zeros((runs, p, net.action_dim))
    valid, last = np.zeros((runs, p)), np.zeros((runs, net.action_dim))
    alive, steps, how = np.ones(runs, bool), np.zeros(runs, np.int64), np.zeros(runs, np.int64)
    trace = {"obs": [], "state": [], "action": [], "alive": []}
    for _ in range(cap):
        if not alive.any():
            break
        obs = np.concatenate([obs[:, 1:], net.normalize(s[:, idx])[:, None]], axis=1)
        prev = np.concatenate([prev[:, 1:], last[:, None]], axis=1)
        valid = np.concatenate([valid[:, 1:], np.ones((runs, 1))], axis=1)
        state = net.encode(obs, prev, valid)
        action = policy.action_indices(state, s[:, idx])
        for key, val in (("obs", s[:, idx]), ("state", state), ("action", action), ("alive", alive.copy())):
            trace[key].append(val)
        last = np.eye(net.action_dim)[action]
        nxt = np.stack(cartpole._euler_step(*s.T, (action - 1) * params.force_mag, params, np), axis=1)
        failed = cartpole._failed(nxt[:, 0], nxt[:, 2], params) & alive
        how[failed] = np.where(np.abs(nxt[failed, 2]) > params.theta_threshold, 2, 1)
        steps += alive & ~failed
        alive &= ~failed
        s = nxt
    return {k: np.stack(v, 1) for k, v in trace.items()} | {"steps": steps, "how": how}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a directory written by ope_truth.py --out")
    ap.add_argument("policy", help="a policy of the run, e.g. full/random/table-4")
    ap.add_argument("--seed", type=int, required=True, help="the run's seed")
    ap.add_argument("--features", default="state+stack")
    ap.add_argument("--bootstrap", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--neighbours", type=int, default=10, help="k of the averager")
    ap.add_argument("--rollouts", type=int, default=300)
    args = ap.parse_args()
    gamma, cap = 0.99, 1000
    view = args.policy.split("/")[0]
    policy = load_policy(args.run / "policies" / args.policy.replace("/", "-"))
    data = read_dataset(str(args.run / f"eval-{view}.csv"), columns(view))
    d = policy_log(policy, data, args.features)
    n_actions = len(policy.action_labels)
    cfg = fqe.FQEConfig(gamma=gamma, bootstrap=args.bootstrap, steps=args.steps)
    values, outside, nets = fqe.fitted_networks(cfg, d, n_actions, args.seed)
    lo, hi = fqe.value_range(d["reward"], d["terminal"], gamma)
    print(f"{args.policy} ({args.features}), feasible range [{lo:.2f}, {hi:.2f}]")
    print(f"  network fits, value before the clip: {np.array2string(values, precision=2)}")
    print(f"  their rows outside the range:       {np.array2string(outside, precision=2)}")
    print(f"  reported value (mean of clipped fits) {np.clip(values, lo, hi).mean():.3f}")
    v_avg, y, (mean, std), trees = averager_fqe(d, gamma, args.neighbours, n_actions)
    print(f"  averager FQE (k = {args.neighbours}): {v_avg:.3f}")
    ro = rollouts(policy, view, args.rollouts, cap, args.seed + 2000)
    g = np.where(ro["steps"] < cap, -(gamma ** ro["steps"].astype(float)), 0.0)
    kinds = np.bincount(ro["how"], minlength=3)
    print(
        f"  truth {g.mean():.3f}, median {np.median(ro['steps']):.0f} steps; rollouts fail by the cart "
        f"{kinds[1]}, by the pole {kinds[2]}, not within {cap}: {kinds[0]}"
    )
    xs, acts, togo = [], [], []
    for r in range(args.rollouts):
        k = int(ro["alive"][r].sum())
        first = np.zeros(k, bool)
        first[0] = True
        xs.append(
            fqe_features(
                policy, ro["obs"][r, :k], ro["action"][r, :k], first, ro["state"][r, :k], args.features
            )
        )
        acts.append(ro["action"][r, :k])
        togo.append(np.full(k, NEVER) if ro["steps"][r] >= cap else ro["steps"][r] - np.arange(k))
    x_ro, a_ro, togo = np.concatenate(xs), np.concatenate(acts), np.concatenate(togo)
    q_net = q_of(nets, x_ro, a_ro).mean(0)
    z_ro, z_log = (x_ro - mean) / std, (np.asarray(d["x"], np.float64) - mean) / std
    q_avg, dist, fails = np.zeros(len(x_ro)), np.zeros(len(x_ro)), np.zeros(len(x_ro))
    for a, (tree, src) in trees.items():
        m = a_ro == a
        dd, ii = tree.query(z_ro[m], k=min(args.neighbours, len(src)))
        q_avg[m], dist[m], fails[m] = y[src[ii]].mean(1), dd.mean(1), d["terminal"][src[ii]].mean(1)
    spacing = np.median(cKDTree(z_log).query(z_log[::10], k=args.neighbours + 1)[0][:, 1:].mean(1))
    print(
        f"  along the rollouts (distance: mean to the {args.neighbours} nearest logged rows with the policy's"
    )
    print(f"  action, in units of the log's own spacing {spacing:.2f}):")
    print("  | steps to failure | rows | true return-to-go | network Q (bagged) | averager Q | distance | "
          "neighbours failing |")  # fmt: skip
    for a, b in BINS:
        m = (togo >= a) & (togo < b)
        if m.any():
            label = "none within the cap" if a == NEVER else f"{a}-{b - 1}" if b < NEVER else f">= {a}"
            rtg = np.where(togo[m] < NEVER, -(gamma ** togo[m].astype(float)), 0.0).mean()
            print(
                f"  | {label} | {m.sum()} | {rtg:.3f} | {q_net[m].mean():.3f} | {q_avg[m].mean():.3f} | "
                f"{np.median(dist[m]) / spacing:.1f} | {100 * fails[m].mean():.1f} % |"
            )


if __name__ == "__main__":
    main()
