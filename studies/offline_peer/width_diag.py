"""A diagnosis of the model method's interval width (development work; run on spent logs only): per policy
and one-step model, the value as `mpen evaluate-policy --method model` computes it (``rew``: the reward
head's predictions) beside the value from the failure head alone (``fail``: the lowest reward times the
probability of failing at each step, as a reward paid only on failure allows), at several halts, with the
share of rollouts halted and of single rollouts valued below -1. A copy of
:func:`mpen.rl.model_ope.rollout_values_by_halt` with the second accumulator.

    python studies/offline_peer/width_diag.py --run runs/offline-report --estimates estimates-report \
        --out runs/width-diag pd-5100 pd-d16-5100

Writes OUT/LOG.json per log (skipped where written); analyse with ``--report OUT``.
"""

import argparse
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from estimates import model_settings
from frames import N_ACTIONS
from numpy_q import QPolicy, RolloutPolicy, log_actions
from run import policy_dir

from mpen.deploy.policy import load_policy
from mpen.offpolicy import fit_log_models, policy_to_log_actions, read_for_policy
from mpen.rl import model_ope as mo

HALTS = (2.0, 3.0, 4.0, 6.0)


def rollout(fitted, start_obs, policy, to_model_action, halts, sup):
    cfg, net = fitted.cfg, policy.net
    m, e, zdim = fitted.members, len(start_obs), fitted.n_obs
    b = m * e
    raw = np.broadcast_to(np.asarray(start_obs, np.float64), (m, e, zdim)).reshape(b, zdim).copy()
    width = net.past + 1
    p_obs = np.zeros((b, width, zdim))
    p_prev = np.zeros((b, width, net.action_dim))
    p_valid = np.zeros((b, width))
    lags = cfg.lags
    m_z = np.zeros((b, lags + 1, zdim))
    m_act = np.zeros((b, lags + 1, fitted.n_actions))
    m_valid = np.zeros((b, lags + 1))
    last = np.zeros((b, net.action_dim))
    eye_pi, eye_model = np.eye(net.action_dim), np.eye(fitted.n_actions)
    H = len(halts)
    alive = np.ones((H, b))
    v_rew = np.zeros((H, b))
    v_fail = np.zeros((H, b))
    halted_at = np.full((H, b), -1)
    ones = np.ones(b)
    for t in range(cfg.n_steps):
        p_obs, p_prev, p_valid = (
            mo._push(p_obs, net.normalize(raw)),
            mo._push(p_prev, last),
            mo._push(p_valid, ones),
        )
        a_pi = np.asarray(policy.choose(p_obs, p_prev, p_valid, raw), np.int64)
        last = eye_pi[a_pi]
        z = (raw - fitted.obs_mean) / fitted.obs_std
        m_z, m_valid = mo._push(m_z, z), mo._push(m_valid, ones)
        a_model = to_model_action[a_pi]
        m_act = mo._push(m_act, eye_model[a_model])
        q = np.flatnonzero((alive > 0).any(0))
        dist, radius = mo._support_distances(sup, z, a_model, q)
        for i, halt in enumerate(halts):
            keep = alive[i, q] > 0
            off = q[keep][mo._outside(dist[keep], radius[keep], halt)]
            v_rew[i, off] += cfg.gamma**t * alive[i, off] * sup.low
            v_fail[i, off] += cfg.gamma**t * alive[i, off] * sup.low
            halted_at[i, off] = t
            alive[i, off] = 0.0
        x = mo.features(m_z, m_act, m_valid).reshape(m, e, -1)
        out = np.asarray(mo._predict(fitted.nets, jnp.asarray(x)), np.float64).reshape(b, -1)
        reward = out[:, -2] * fitted.reward_std + fitted.reward_mean
        survive = np.exp(-np.logaddexp(0.0, out[:, -1]))
        v_rew += cfg.gamma**t * alive * reward
        v_fail += cfg.gamma**t * alive * (1 - survive) * sup.low
        alive = alive * survive
        if cfg.gamma ** (t + 1) * alive.max(initial=0) < 1e-9:
            break
        raw = (z + out[:, :zdim] * fitted.delta_std) * fitted.obs_std + fitted.obs_mean
    return v_rew.reshape(H, m, e), v_fail.reshape(H, m, e), halted_at.reshape(H, m, e)


def diagnose(rep: Path, estimates: str, name: str, out_dir: Path) -> None:
    cells = rep / "cells" / name
    work = rep / estimates / name
    mp = [p for p in work.glob("mpen*.json")]
    if not mp:
        return
    mcell = json.loads(mp[0].read_text())
    pol = load_policy(cells / policy_dir(mcell["method"]))
    data = read_for_policy(rep / "logs" / f"{name}.csv", pol)
    cfg = model_settings(0.99)
    t0 = time.monotonic()
    models = fit_log_models(data, cfg, seed=0)
    print("fit", round(time.monotonic() - t0), "s", flush=True)
    sup = models.support()
    counts = models.fitted.counts
    to_log = log_actions(data.action_labels)
    todo = [(mcell, pol, policy_to_log_actions(pol, data))]
    for p in sorted(work.glob("d3rlpy_*_k2.json")):
        c = json.loads(p.read_text())
        todo.append((c, RolloutPolicy(QPolicy.load(p.with_suffix(".npz")), 2, N_ACTIONS), to_log))
    out = []
    for c, policy, acts in todo:
        res = {
            "method": c["method"],
            "truth": c["truth"],
            "est": c["estimate"],
            "ci": [c["ci_low"], c["ci_high"]],
            "steps": c["median_steps"],
        }
        VR, VF, HA = rollout(models.fitted, models.starts, policy, acts, HALTS, sup)
        for h, vr, vf, ha in zip(HALTS, VR, VF, HA, strict=True):
            res[str(h)] = {
                "rew": np.clip(mo.resample_means(vr, counts), *models.bounds).round(3).tolist(),
                "rew_raw": mo.resample_means(vr, counts).round(3).tolist(),
                "fail": np.clip(mo.resample_means(vf, counts), *models.bounds).round(3).tolist(),
                "start_below_-1": float((vr < -1).mean()),
                "halt0": float((ha == 0).mean()),
                "halted": float((ha >= 0).mean()),
            }
        print(json.dumps(res), flush=True)
        out.append(res)
    (out_dir / f"{name}.json").write_text(json.dumps(out, indent=1))


def report(out_dir: Path) -> None:
    from estimates import summary, summary_cells

    from mpen.rl.fqe import bagged_estimate

    docs = {p.stem: json.loads(p.read_text()) for p in sorted(out_dir.glob("*.json"))}
    for var in ("rew", "fail"):
        for h in HALTS:
            rows = []
            for log, res in docs.items():
                for r in res:
                    e = bagged_estimate(np.array(r[str(h)][var]), 0.9)
                    rows.append({"truth": r["truth"], "estimate": e["value"], "ci_low": e["ci_low"],
                                 "ci_high": e["ci_high"], "median_steps": r["steps"], "method": r["method"],
                                 "log": log, "kind": log.rsplit("-", 1)[0]})  # fmt: skip
            print(f"{var} halt {h:g}: {summary_cells(summary(rows))}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, help="a run.py output directory")
    p.add_argument("--estimates", default="estimates-report", help="its estimates.py --model-together NAME")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--report", action="store_true", help="only summarize OUT")
    p.add_argument("logs", nargs="*")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.report:
        for name in args.logs:
            if not (args.out / f"{name}.json").exists():
                diagnose(args.run, args.estimates, name, args.out)
    report(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
