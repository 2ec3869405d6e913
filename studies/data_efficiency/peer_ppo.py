"""Peer: RecurrentPPO (sb3-contrib) on mpen/CartPolePO-v0 until its greedy policy balances 100,000 steps.

Same task as `mpen reproduce`: cart-pole observing (x, x_dot, angle), three actions, reward -1 on failure;
solved = every one of ``--eval-runs`` greedy runs from fresh starts balances ``--cap`` steps. Start from
rl-zoo's published CartPoleNoVel-v1 hyperparameters for ppo_lstm (8 envs, n_steps 32, batch 256, 20 epochs,
gamma 0.98, gae_lambda 0.8, lr and clip range linear from 1e-3 and 0.2, ent_coef 0, LSTM 64 for actor and
critic, net_arch pi/vf [64], ortho_init off, ReLU, VecNormalize on observations only). Training episodes are
truncated at 1,000 steps. Every ``--check-every`` transitions the deterministic policy is checked, staged:
one run capped at ``--screen-cap`` first (hopeless checkpoints stop there), then ``--eval-runs`` runs in one
batch capped at ``--cap``, stopping at the first failure.

Needs the peer environment (torch CPU, sb3-contrib; never installed for the tests):

    scripts/peer-venv.sh                                   # creates .venv-peer, prints its python
    # one seed, one JSON
    nice -n 10 .venv-peer/bin/python studies/data_efficiency/peer_ppo.py --seed 0 --out runs/peer
    # table over seeds
    python studies/data_efficiency/peer_ppo.py --summarize runs/peer \\
        --csv studies/data_efficiency/peer_ppo.csv
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ENV_ID = "mpen/CartPolePO-v0"


def hyperparameters(activation: str) -> dict:
    return {
        "n_envs": 8,
        "n_steps": 32,
        "batch_size": 256,
        "n_epochs": 20,
        "gamma": 0.98,
        "gae_lambda": 0.8,
        "learning_rate": "linear 1e-3 -> 0 over the budget",
        "clip_range": "linear 0.2 -> 0 over the budget",
        "ent_coef": 0.0,
        "policy": "MlpLstmPolicy",
        "policy_kwargs": {
            "ortho_init": False,
            "activation_fn": activation,
            "lstm_hidden_size": 64,
            "enable_critic_lstm": True,
            "net_arch": {"pi": [64], "vf": [64]},
        },
        "normalize": {"norm_obs": True, "norm_reward": False},
        "train_episode_cap": 1000,
    }


def greedy_steps(model, vec_norm, n_runs: int, cap: int, seed: int, stop_at_failure: bool) -> list[int]:
    """Balanced steps of the deterministic policy from ``n_runs`` fresh starts (the starts of
    ``mpen/CartPolePO-v0`` reset with seeds seed..seed+n-1), all runs stepped as one jitted JAX loop: a
    float32 replica of the trained policy (observation normalization, LSTM, actor MLP, argmax of the logits)
    and the float64 cart-pole equations, vectorized over runs (compared with ``model.predict`` on the
    gymnasium environment at every check, see :func:`fast_path_agrees`). ``cap`` for runs still balancing;
    with ``stop_at_failure`` everything stops at the first failure and the runs still going are reported at
    the step count reached then."""
    import jax
    import jax.numpy as jnp

    w = policy_weights(model, vec_norm)
    states = jnp.asarray(start_states(n_runs, seed), jnp.float64)
    steps = _rollout()(w, states, jnp.int64(cap), jnp.bool_(stop_at_failure))
    return [int(v) for v in jax.device_get(steps)]


def policy_weights(model, vec_norm) -> dict:
    import jax.numpy as jnp

    pol = model.policy
    lstm = pol.lstm_actor
    if lstm.num_layers != 1:
        raise ValueError("expected a one-layer LSTM actor")
    net = [m for m in pol.mlp_extractor.policy_net if hasattr(m, "weight")]
    acts = {type(m).__name__ for m in pol.mlp_extractor.policy_net if not hasattr(m, "weight")}
    f32 = lambda t: jnp.asarray(t.detach().cpu().numpy(), jnp.float32)  # noqa: E731
    return {
        "mean": jnp.asarray(vec_norm.obs_rms.mean, jnp.float64),
        "var": jnp.asarray(vec_norm.obs_rms.var, jnp.float64),
        "eps": float(vec_norm.epsilon),
        "clip": float(vec_norm.clip_obs),
        "w_ih": f32(lstm.weight_ih_l0),
        "w_hh": f32(lstm.weight_hh_l0),
        "b": f32(lstm.bias_ih_l0) + f32(lstm.bias_hh_l0),
        "layers": [(f32(m.weight), f32(m.bias)) for m in net],
        "relu": acts == {"ReLU"},
        "out": (f32(pol.action_net.weight), f32(pol.action_net.bias)),
    }


_ROLLOUT = []


def _rollout():
    if _ROLLOUT:
        return _ROLLOUT[0]
    import jax
    import jax.numpy as jnp

    from mpen.envs import cartpole

    p = cartpole.DEFAULT_PARAMS

    def act(w, states, h, c):
        obs = states[:, :3].astype(jnp.float32).astype(jnp.float64)  # x, x_dot, angle as the env gives them
        z = jnp.clip((obs - w["mean"]) / jnp.sqrt(w["var"] + w["eps"]), -w["clip"], w["clip"])
        gates = z.astype(jnp.float32) @ w["w_ih"].T + h @ w["w_hh"].T + w["b"]
        i, f, g, o = jnp.split(gates, 4, axis=1)  # PyTorch's gate order
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        y = h
        for wt, bias in w["layers"]:
            y = y @ wt.T + bias
            y = jnp.where(w["relu"], jnp.maximum(y, 0), jnp.tanh(y))
        logits = y @ w["out"][0].T + w["out"][1]
        return jnp.argmax(logits, axis=1), h, c

    def rollout(w, states, cap, stop):
        n = states.shape[0]
        hidden = w["w_hh"].shape[1]
        zeros = jnp.zeros((n, hidden), jnp.float32)

        def cond(carry):
            t, _, _, _, _, alive = carry
            return (t < cap) & alive.any() & ~(stop & ~alive.all())

        def body(carry):
            t, s, h, c, steps, alive = carry
            a, h, c = act(w, s, h, c)
            force = (a - 1).astype(jnp.float64) * p.force_mag
            nxt = jnp.stack(cartpole._euler_step(s[:, 0], s[:, 1], s[:, 2], s[:, 3], force, p, jnp), axis=1)
            s = jnp.where(alive[:, None], nxt, s)
            failed = alive & cartpole.is_failure(s, p)
            steps = jnp.where(failed, t + 1, steps)
            return t + 1, s, h, c, steps, alive & ~failed

        init = (jnp.int64(0), states, zeros, zeros, jnp.zeros(n, jnp.int64), jnp.ones(n, bool))
        t, _, _, _, steps, alive = jax.lax.while_loop(cond, body, init)
        return jnp.where(alive, t, steps)

    _ROLLOUT.append(jax.jit(rollout, static_argnames=()))
    return _ROLLOUT[0]


def start_states(n_runs: int, seed: int) -> np.ndarray:
    import gymnasium

    envs = [gymnasium.make(ENV_ID).unwrapped for _ in range(n_runs)]
    return np.stack([e.reset(seed=seed + i)[1]["state"] for i, e in enumerate(envs)]).astype(np.float64)


def fast_path_agrees(model, vec_norm, n_steps: int = 300, seed: int = 0) -> bool:
    """Whether :func:`greedy_steps` balances exactly as long as ``model.predict`` stepping the gymnasium
    environment, on one run capped at ``n_steps``."""
    import gymnasium

    env = gymnasium.make(ENV_ID).unwrapped
    obs, _ = env.reset(seed=seed)
    state, start, ref = None, np.ones(1, bool), n_steps
    for t in range(n_steps):
        a, state = model.predict(
            vec_norm.normalize_obs(obs[None]), state=state, episode_start=start, deterministic=True
        )
        start[:] = False
        obs, _, terminated, _, _ = env.step(int(a[0]))
        if terminated:
            ref = t + 1
            break
    return greedy_steps(model, vec_norm, 1, n_steps, seed, True)[0] == ref


def train(args) -> dict:
    import gymnasium
    import sb3_contrib
    import stable_baselines3
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import mpen  # noqa: F401  (registers the environments)
    from mpen.deploy.files import write_atomically

    torch.set_num_threads(1)
    import jax

    jax.config.update("jax_enable_x64", True)  # the cart-pole equations in float64, as the environment
    hp = hyperparameters(args.activation)
    out = Path(args.out) / f"seed-{args.seed}.json"
    env = make_vec_env(
        lambda: gymnasium.make(ENV_ID, max_episode_steps=hp["train_episode_cap"]),
        n_envs=hp["n_envs"],
        seed=args.seed,
    )
    env = VecNormalize(env, norm_obs=True, norm_reward=False)
    model = RecurrentPPO(
        "MlpLstmPolicy",
        env,
        n_steps=hp["n_steps"],
        batch_size=hp["batch_size"],
        n_epochs=hp["n_epochs"],
        gamma=hp["gamma"],
        gae_lambda=hp["gae_lambda"],
        learning_rate=lambda remaining: 1e-3 * remaining,
        clip_range=lambda remaining: 0.2 * remaining,
        ent_coef=0.0,
        policy_kwargs={
            "ortho_init": False,
            "activation_fn": {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[args.activation],
            "lstm_hidden_size": 64,
            "enable_critic_lstm": True,
            "net_arch": {"pi": [64], "vf": [64]},
        },
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    doc = {
        "peer": "RecurrentPPO",
        "env": ENV_ID,
        "seed": args.seed,
        "budget": args.budget,
        "check_every": args.check_every,
        "eval_runs": args.eval_runs,
        "cap": args.cap,
        "screen_cap": args.screen_cap,
        "hyperparameters": hp,
        "versions": {
            "torch": torch.__version__,
            "sb3_contrib": sb3_contrib.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__,
            "python": platform.python_version(),
        },
        "machine": f"{platform.machine()}, torch threads {torch.get_num_threads()}",
        "checks": [],
        "first_solved_at": None,
        "train_seconds": 0.0,
        "wall_seconds": 0.0,
        "done": False,
    }
    t_start = time.perf_counter()
    clock = {"check": 0.0}

    def check(transitions: int) -> None:
        t0 = time.perf_counter()
        agrees = fast_path_agrees(model, env, 300, args.eval_seed)  # the JAX replica vs model.predict
        screen = greedy_steps(model, env, 1, args.screen_cap, args.eval_seed, True)
        full = None
        if screen[0] >= args.screen_cap:
            full = greedy_steps(model, env, args.eval_runs, args.cap, args.eval_seed, True)
        passed = full is not None and min(full) >= args.cap
        seconds = time.perf_counter() - t0
        clock["check"] += seconds
        doc["checks"].append(
            {
                "transitions": transitions,
                "train_seconds": time.perf_counter() - t_start - clock["check"] + seconds,
                "screen_steps": screen[0],
                "steps": full,
                "passed": passed,
                "check_seconds": seconds,
                "replica_agrees_300_steps": agrees,
            }
        )
        if passed and doc["first_solved_at"] is None:
            doc["first_solved_at"] = transitions
            doc["train_seconds_to_solve"] = doc["checks"][-1]["train_seconds"]
        doc["wall_seconds"] = time.perf_counter() - t_start
        write_atomically(out, json.dumps(doc, indent=1))
        print(
            f"seed {args.seed}: {transitions:,} transitions, screen {screen[0]:,}, "
            f"full {full if full is None else min(full)}, passed {passed} ({seconds:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    class Checks(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = args.check_every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                check(self.num_timesteps)
                self.next += args.check_every
            return True

    model.learn(total_timesteps=args.budget, callback=Checks())
    if not doc["checks"] or doc["checks"][-1]["transitions"] < model.num_timesteps:
        check(model.num_timesteps)
    doc["wall_seconds"] = time.perf_counter() - t_start
    doc["train_seconds"] = doc["wall_seconds"] - clock["check"]
    doc["transitions"] = int(model.num_timesteps)
    first = doc["first_solved_at"]
    later = [c["passed"] for c in doc["checks"] if first is not None and c["transitions"] > first]
    doc["stayed_solved"] = None if first is None else all(later)
    doc["later_checks_failed"] = None if first is None else int(len(later) - sum(later))
    doc["done"] = True
    write_atomically(out, json.dumps(doc, indent=1))
    return doc


def summarize(folder: Path) -> tuple[list[dict], str]:
    """Per seed: transitions to the first passed check, later checks failed, wall time; as rows and CSV."""
    rows = []
    for path in sorted(Path(folder).glob("seed-*.json"), key=lambda p: int(p.stem.split("-")[1])):
        d = json.loads(path.read_text())
        first = d["first_solved_at"]
        later = [c["passed"] for c in d["checks"] if first is not None and c["transitions"] > first]
        rows.append(
            {
                "seed": d["seed"],
                "budget": d["budget"],
                "transitions_run": d.get("transitions", d["checks"][-1]["transitions"] if d["checks"] else 0),
                "first_solved_at": first,
                "train_seconds_to_solve": d.get("train_seconds_to_solve"),
                "checks": len(d["checks"]),
                "checks_passed": sum(c["passed"] for c in d["checks"]),
                "later_checks": len(later),
                "later_checks_failed": None if first is None else len(later) - sum(later),
                "final_check_passed": d["checks"][-1]["passed"] if d["checks"] else None,
                "train_seconds": d["train_seconds"] if d["done"] else None,
                "wall_seconds": d["wall_seconds"],
                "done": d["done"],
            }
        )
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return rows, buf.getvalue()


def markdown(rows: list[dict]) -> str:
    """README rows: per seed, then the median over seeds (a seed that never solved counts as infinite)."""
    out = []
    for r in rows:
        first = r["first_solved_at"]
        run = f"{r['transitions_run']:,}" + ("" if r["done"] else " so far, still running")
        later = r["later_checks_failed"]
        if first is None:
            stayed = "never solved"
        elif later == 0:
            stayed = "yes" + ("" if r["done"] else " so far")
        else:
            stayed = f"no: {later} of {r['later_checks']} later checks failed"
        to_solve = "not within " + run if first is None else f"{first:,}"
        t_solve = "-" if r["train_seconds_to_solve"] is None else f"{r['train_seconds_to_solve']:,.0f} s"
        wall = f"{r['wall_seconds']:,.0f} s" + ("" if r["done"] else f" ({run})")
        out.append(f"| RecurrentPPO | {r['seed']} | {to_solve} | {stayed} | {t_solve} | {wall} |")
    at = [np.inf if r["first_solved_at"] is None else r["first_solved_at"] for r in rows]
    if rows:
        med = statistics.median(at)
        solved = sum(np.isfinite(at))
        shown = "not reached" if not np.isfinite(med) else f"{med:,.0f}"
        out.append(
            f"| RecurrentPPO, median of {len(rows)} seeds | | {shown} "
            f"({solved} of {len(rows)} seeds solved) | | | |"
        )
    return "\n".join(out) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=200_000, help="training transitions")
    p.add_argument("--check-every", type=int, default=10_000)
    p.add_argument("--eval-runs", type=int, default=10)
    p.add_argument("--cap", type=int, default=100_000)
    p.add_argument("--screen-cap", type=int, default=10_000)
    p.add_argument("--eval-seed", type=int, default=10_000, help="fresh starts use seeds from here")
    p.add_argument("--activation", choices=["relu", "tanh"], default="relu", help="published: relu")
    p.add_argument("--out", default="runs/peer")
    p.add_argument("--summarize", metavar="DIR", help="only summarize the seed files in DIR")
    p.add_argument("--csv", help="with --summarize: also write the CSV here")
    p.add_argument("--markdown", action="store_true", help="with --summarize: README table rows instead")
    args = p.parse_args()
    if args.summarize:
        rows, text = summarize(Path(args.summarize))
        if args.csv:
            Path(args.csv).write_text(text)
        print(markdown(rows) if args.markdown else text, end="")
        solved = [r["first_solved_at"] for r in rows if r["first_solved_at"] is not None]
        if rows:
            at = [np.inf if r["first_solved_at"] is None else r["first_solved_at"] for r in rows]
            med = statistics.median(at)
            print(f"{len(solved)} of {len(rows)} seeds solved; median first {med:,.0f}", file=sys.stderr)
        return
    train(args)


if __name__ == "__main__":
    main()
