"""`mpen learn`: the closed loop on a gymnasium plant."""

from __future__ import annotations

import math
import time as clock
from enum import StrEnum
from pathlib import Path
from typing import Annotated

from mpen.cli.common import Opt, Progress, note, one_line, run_body
from mpen.stages.presets import STAGE_PRESETS

StagePreset = StrEnum("StagePreset", {n: n for n in STAGE_PRESETS})


class Retrain(StrEnum):
    geometric = "geometric"
    never = "never"


MAX_ENV_KWARGS_BYTES = 64 * 1024  # --env-kwargs


# size: typer reads the command's options from this signature (one parameter per option)
def learn(
    env: Annotated[
        str, Opt(help="gymnasium environment id (mpen's own: mpen/CartPolePO-v0, mpen/CartPole-v0)")
    ],
    out: Annotated[
        Path, Opt(help="new directory: policy/, model/, log.csv, history.csv, history.png, learn.json")
    ],
    env_kwargs: Annotated[
        str | None, Opt(help="JSON object of gymnasium.make keyword arguments, e.g. '{\"distractors\": 4}'")
    ] = None,
    method: Annotated[
        str, Opt(help="the planner of every block (as mpen plan --method): lqr, nfq, fixed, mpc, ...")
    ] = "lqr",
    preset: Annotated[
        StagePreset,
        Opt(help="named settings of --method's planner, which the options override (as mpen plan --preset)"),
    ] = StagePreset.paper,
    random: Annotated[
        int, Opt(help="random-action transitions before the first plan (the network's data)")
    ] = 2000,
    budget: Annotated[int, Opt(help="transitions of the planned policy (exploring) after them")] = 8000,
    replan_every: Annotated[int, Opt(help="transitions per block: a new plan after each")] = 1000,
    epsilon: Annotated[float, Opt(help="random-action probability while acting")] = 0.15,
    retrain: Annotated[
        Retrain,
        Opt(help="fit the network again on all data once the online transitions reach --random, 2x, 4x, ..."),
    ] = Retrain.geometric,
    max_epochs: Annotated[int, Opt(help="epoch cap of every fit of the network")] = 150,
    hidden_dim: Annotated[int, Opt(help="width of the network's past and future parts")] = 24,
    state_dim: Annotated[int, Opt(help="size of the state")] = 4,
    past: Annotated[int, Opt(help="past lags the state reads")] = 10,
    future: Annotated[int, Opt(help="future lags of the rewards (and observations) it predicts")] = 25,
    observation_weight: Annotated[
        float, Opt(help="weight of the head that also predicts the observations (0: rewards only)")
    ] = 0.1,
    regulate: Annotated[
        str | None, Opt(help="lqr: COLUMN=WEIGHT,... observations kept at their set-point (default: all, 1)")
    ] = None,
    setpoint: Annotated[str | None, Opt(help="lqr: COLUMN=VALUE,... (default 0)")] = None,
    action_values: Annotated[
        str | None, Opt(help="lqr: LABEL=VALUE,... the input value of each action (default: numeric labels)")
    ] = None,
    fit_horizon: Annotated[
        int | None, Opt(help="lqr: steps ahead the model of the state is refined to predict (default 10)")
    ] = None,
    eval_runs: Annotated[
        int, Opt(help="greedy test runs of each block's policy on a second instance of the env (not data)")
    ] = 0,
    eval_cap: Annotated[int, Opt(help="steps of a test run at most")] = 10_000,
    seed: Annotated[int, Opt(help="random seed (same seed, same run)")] = 0,
    set_: Annotated[
        list[str] | None,
        Opt(
            "--set",
            help="set a field of --method's settings (plan.KEY, e.g. plan.min_count=3) or of the network "
            "(network.KEY, e.g. network.mlp_hidden=32), after the options above (repeatable)",
        ),
    ] = None,
) -> None:
    """The closed loop on a plant: random-action data, an MPEN fitted to it, then blocks of a policy planned
    on all data so far (--method) acting on the plant, the network refitted as data grows; every transition
    counted. Writes the last policy and model, the log and one history row per block."""

    def body() -> None:
        import dataclasses
        import time as wall

        import gymnasium

        from mpen.deploy.files import absent_or_empty
        from mpen.dotted import key_values
        from mpen.learn import LearnConfig, write_result
        from mpen.learn import learn as run_learn
        from mpen.provenance import provenance
        from mpen.registration import register_envs

        if absent_or_empty(out):
            raise ValueError(f"--out {out} exists and is not an empty directory; not replacing it")
        lqr_given = {"regulate": regulate, "setpoint": setpoint, "action_values": action_values}
        plan_sets, network_sets = _learn_sets(key_values(set_ or []), method)
        plan = _plan_fields(method, preset.value, lqr_given | {"fit_horizon": fit_horizon}, plan_sets)
        kwargs = _env_kwargs(env_kwargs)
        network = {"hidden_dim": hidden_dim, "state_dim": state_dim, "past": past, "future": future}
        network["observation_weight"] = observation_weight
        cfg = LearnConfig(
            random=random,
            budget=budget,
            replan_every=replan_every,
            epsilon=epsilon,
            method=method,
            plan=plan,
            network=network,
            max_epochs=max_epochs,
            retrain=retrain.value,
            eval_runs=eval_runs,
            eval_cap=eval_cap,
            seed=seed,
        )
        register_envs()
        try:
            plant = gymnasium.make(env, **kwargs)
            tester = gymnasium.make(env, **kwargs) if eval_runs else None
        except (gymnasium.error.Error, TypeError, ValueError) as e:
            raise ValueError(f"--env {env}: {one_line(e)}") from None
        if network_sets:  # checked on the plant's sizes, before any plant step
            cfg = dataclasses.replace(cfg, network=network | _network_fields(network, network_sets, plant))
        start = wall.perf_counter()
        with Progress("learning", budget, "online transitions") as bar:

            def block(row: dict) -> None:
                shown = f"longest episode {row.get('block_longest', '-')}"
                if "eval_median" in row:
                    shown += f", test median {row['eval_median']:,.0f}"
                bar.update(row["online"], shown)

            shown = {"at": -math.inf}

            def epoch(n: int) -> None:  # a plain line at most every MPEN_PROGRESS_SECONDS, the first at once
                if clock.monotonic() - shown["at"] >= bar.every:
                    shown["at"] = clock.monotonic()
                    note(f"mpen: learning: fitting the network, epoch {n + 1:,} of at most {max_epochs:,}")

            result = run_learn(plant, cfg, tester, progress=block, say=note, epoch=epoch)
        info = {
            "env": env,
            "env_kwargs": kwargs,
            "settings": {**dataclasses.asdict(cfg), "plan": dict(cfg.plan)},
            "preset": preset.value,
            "transitions": len(result.log),
            "wall_seconds": wall.perf_counter() - start,
            "provenance": provenance(),
        }
        write_result(out, result, info)
        note(f"{len(result.log):,} transitions; policy, model and log in {out}")

    run_body(body)


def _plan_fields(method: str, preset: str, lqr_given: dict, plan_sets: list[tuple[str, str]]) -> dict:
    """The planner's settings fields of the preset, the options (the lqr ones, None: not given) and
    ``--set``, in that order, checked by the planner's settings before any plant step."""
    from mpen.planners import resolve
    from mpen.stages.presets import stage_preset

    planner, fixed = resolve(method)
    given = {k: v for k, v in lqr_given.items() if v is not None}
    if given and method != "lqr":
        raise ValueError(f"--{next(iter(given)).replace('_', '-')} is an lqr option; --method is {method}")
    named = list(stage_preset(preset, planner.name).items())
    plan = _set_fields(planner.settings(**fixed), named, f"{planner.name}.") | given
    return plan | _set_fields(planner.settings(**plan, **fixed), plan_sets, "plan.")


def _learn_sets(sets: list[tuple[str, str]], method: str) -> tuple[list, list]:
    """``--set`` pairs split into the planner's (``plan.KEY``, or ``METHOD.KEY``) and the network's
    (``network.KEY``), each without its prefix."""
    plan, network = [], []
    for key, value in sets:
        head, dot, rest = key.partition(".")
        if dot and head in ("plan", method):
            plan.append((rest, value))
        elif dot and head == "network":
            network.append((rest, value))
        else:
            raise ValueError(
                f"--set {key}: use plan.KEY (a field of --method {method}'s settings) or network.KEY (a "
                "field of the network); the options set the rest"
            )
    return plan, network


def _set_fields(settings, pairs: list[tuple[str, str]], prefix: str, reserved: dict | None = None) -> dict:
    """The fields that ``pairs`` set on the settings dataclass ``settings``, each parsed and checked as the
    settings check their fields (one line naming the key, with the closest known one)."""
    from mpen.dotted import override

    out = {}
    for key, value in pairs:
        settings = override(settings, key, value, prefix, reserved)
        name = key.partition(".")[0]
        out[name] = getattr(settings, name)
    return out


def _network_fields(network: dict, pairs: list[tuple[str, str]], plant) -> dict:
    """The network fields that ``pairs`` set, checked on an MPENConfig of the plant's sizes."""
    from mpen.learn import plant_spaces
    from mpen.models.settings import MPENConfig

    obs_names, action_names, n_actions = plant_spaces(plant)
    action_dim = n_actions if n_actions is not None else len(action_names)
    base = MPENConfig(obs_dim=len(obs_names), action_dim=action_dim, **network)
    sized = "the plant sets the network's sizes"
    return _set_fields(base, pairs, "network.", {"network.obs_dim": sized, "network.action_dim": sized})


def _env_kwargs(text: str | None) -> dict:
    """--env-kwargs: a JSON object of at most MAX_ENV_KWARGS_BYTES bytes (none: {})."""
    from mpen.deploy.files import parse_json

    if text is None or not text:
        return {}
    if len(text.encode()) > MAX_ENV_KWARGS_BYTES:
        raise ValueError(f"--env-kwargs is longer than {MAX_ENV_KWARGS_BYTES:,} bytes")
    kwargs = parse_json(text.encode(), "--env-kwargs", ValueError)
    if not isinstance(kwargs, dict):
        raise ValueError("--env-kwargs must be a JSON object")
    return kwargs
