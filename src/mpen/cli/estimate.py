"""`mpen evaluate-policy`: off-policy estimates of a policy's value from a log (also the settings `plan
--incumbent` uses)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from mpen.cli.common import (
    ActionOverride,
    DataOpt,
    EpisodeOverride,
    ObsOverride,
    Opt,
    OverwriteOpt,
    Progress,
    RewardOverride,
    TerminalOnLastOverride,
    TerminalOverride,
    TimeOverride,
    column_overrides,
    note,
    run_body,
    warn_unnamed_failures,
)
from mpen.dotted import at_least

BootstrapOpt = Annotated[
    int, Opt(help="bootstrap replicates over episodes, each a refit of FQE (0 = no interval)")
]


FQEIterationsOpt = Annotated[
    int, Opt("--fqe-iterations", help="FQE iterations (0 = 5 / (1 - gamma), enough to reach the horizon)")
]


FQEStepsOpt = Annotated[int, Opt("--fqe-steps", help="FQE optimizer steps per iteration")]


ModelLagsOpt = Annotated[
    int,
    Opt("--model-lags", help="--method model: earlier rows the one-step model sees beside the current one"),
]


ModelStepsOpt = Annotated[int, Opt("--model-steps", help="--method model: Adam steps of each one-step model")]


LevelOpt = Annotated[float, Opt(help="central mass of the bootstrap interval")]


def fqe_settings(gamma: float, bootstrap: int, iterations: int, steps: int, level: float):
    """FQEConfig of the evaluate-policy / plan --incumbent options (ValueError with the option's name)."""
    from mpen.rl.fqe import FQEConfig

    if not 0 < gamma < 1:
        raise ValueError(f"--gamma must be in (0, 1), got {gamma}")
    at_least("--bootstrap", bootstrap, 0)
    at_least("--fqe-iterations", iterations, 0)
    at_least("--fqe-steps", steps, 1)
    if not 0 < level < 1:
        raise ValueError(f"--level must be in (0, 1), got {level}")
    return FQEConfig(gamma=gamma, bootstrap=bootstrap, iterations=iterations, steps=steps, level=level)


def estimate_settings(
    method: str,
    gamma: float,
    bootstrap: int,
    iterations: int,
    steps: int,
    level: float,
    lags: int,
    model_steps: int,
):
    """The settings of the off-policy method named by --method / --eval-method (after
    :func:`mpen.offpolicy.chosen_method`): FQEConfig (fqe) or ModelEvalConfig (model); ValueError with the
    option's name."""
    from mpen.offpolicy import METHODS

    if method not in METHODS:
        raise ValueError(f"the off-policy method must be one of {', '.join(METHODS)}, got {method!r}")
    fqe_cfg = fqe_settings(gamma, bootstrap, iterations, steps, level)
    if method == "fqe":
        return fqe_cfg
    from mpen.rl.model_ope import ModelEvalConfig

    at_least("--model-lags", lags, 0)
    at_least("--model-steps", model_steps, 1)
    return ModelEvalConfig(gamma=gamma, bootstrap=bootstrap, level=level, lags=lags, steps=model_steps)


def describe_method(name: str, why: str, cfg) -> str:
    """One line: the off-policy method used, why, and (model) where its rollouts halt."""
    said = f"{name} ({why})"
    if name == "model":
        said += (
            f"; rollouts halt {cfg.halt:g} support radii off the log"
            if cfg.halt > 0
            else "; rollouts never halt"
        )
    return said


def estimate_bar(cfg, n_policies: int = 1) -> Progress:
    """The progress bar of an off-policy estimate of ``n_policies``: FQE's iterations, or the one-step
    models' Adam steps and then the policies' rollout steps."""
    if hasattr(cfg, "n_iterations"):
        return Progress("fitted Q evaluation", cfg.n_iterations, "iteration")
    from mpen.offpolicy import model_work

    return Progress("one-step models of the log, then the rollouts", model_work(cfg, n_policies), "step")


def _policy_and_log(
    data: Path, policy: Path | None, choices: str | None, model: Path | None, given: dict
) -> tuple:
    """The policy to evaluate, the log read for it, and its columns described: a policy directory, or the
    logged ``choices`` column on ``model``'s recall."""
    if policy is not None:
        from mpen.deploy.policy import load_policy
        from mpen.offpolicy import policy_columns, read_for_policy

        p = load_policy(policy)
        return p, read_for_policy(data, p, **given), policy_columns(p, **given).describe()
    from mpen.data.io import DataError, read_table
    from mpen.models.checkpoint import load_model
    from mpen.offpolicy import logged_policy
    from mpen.pipeline import columns_for_model, read_for_model

    m = load_model(model)
    table = read_table(data)  # read once: the log for the model, and the choices beside it
    dataset = read_for_model(table, m, name=str(data), **given)
    if choices not in table.columns:
        raise DataError(f"{data}: no column {choices!r} (--choices)")
    if choices in (*dataset.columns.obs, *dataset.columns.action):
        raise ValueError(f"--choices {choices!r} is a column the model reads, not another policy's actions")
    return (
        logged_policy(m, dataset, table[choices], choices),
        dataset,
        columns_for_model(m, **given).describe(),
    )


def _estimate_with_progress(policies: list, dataset, cfg, seed: int, features: str = "state") -> list[dict]:
    from mpen.offpolicy import estimate

    with estimate_bar(cfg, len(policies)) as bar:
        return estimate(policies, dataset, cfg, seed, features, lambda k, n: bar.update(k))


# size: typer reads the command's options from this signature (one parameter per option)
def evaluate_policy(
    data: DataOpt,
    gamma: Annotated[float, Opt(help="discount of the value estimated, in (0, 1)")],
    out: Annotated[Path, Opt(help="JSON file to write: gamma, value, ci_low, ci_high, episodes, method")],
    policy: Annotated[
        Path | None, Opt("--policy", help="policy directory written by `mpen plan` (or --choices)")
    ] = None,
    choices: Annotated[
        str | None,
        Opt(
            help="instead of --policy, a policy that is not mpen's: a column of the log with its action at "
            "every row (labels of the action column); needs --model, whose recall gives FQE its states"
        ),
    ] = None,
    model: Annotated[
        Path | None, Opt("--model", help="--choices: model directory written by `mpen fit` on such a log")
    ] = None,
    bootstrap: BootstrapOpt = 20,
    seed: Annotated[int, Opt(help="random seed of the fits and the resampling (same seed, same result)")] = 0,
    fqe_iterations: FQEIterationsOpt = 0,
    fqe_steps: FQEStepsOpt = 20,
    level: LevelOpt = 0.9,
    method: Annotated[
        str,
        Opt(
            help="auto (model for --policy, fqe for --choices), fqe (fitted Q evaluation of the policy's "
            "value) or model (the policy rolled out through one-step models of the log, one per bootstrap "
            "resample, halting where it leaves the log: model.halt)"
        ),
    ] = "auto",
    model_lags: ModelLagsOpt = 1,
    model_steps: ModelStepsOpt = 60000,
    features: Annotated[
        str,
        Opt(
            help="fqe: inputs of the evaluation's Q function: state (the policy's recalled state), state+obs "
            "(and the observation), state+stack (and the previous observation and action)"
        ),
    ] = "state",
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
    set_: Annotated[
        list[str] | None,
        Opt(
            "--set",
            help="set any field of the method's settings, after the options above (repeatable; KEY or "
            "METHOD.KEY), e.g. --set fqe.hidden=64,64 or --set model.hidden=64 with --method model",
        ),
    ] = None,
) -> None:
    """Off-policy evaluation: the expected discounted return of a policy from the first rows of a log's
    episodes, estimated by fitted Q evaluation on the logged transitions (the policy's own recall encodes
    the log), with a bootstrap interval over episodes. Another library's policy is given by its action at
    every row (--choices, a column of the log) and evaluated on --model's recall. No plant needed; see
    docs/your-own-data.md."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_output, write_atomically
        from mpen.dotted import key_values, override_group
        from mpen.offpolicy import FEATURES, check_estimate_memory, chosen_method

        name, why = chosen_method(method, acts=choices is None)
        cfg = estimate_settings(
            name, gamma, bootstrap, fqe_iterations, fqe_steps, level, model_lags, model_steps
        )
        cfg = override_group(cfg, key_values(set_ or []), name)  # KEY or METHOD.KEY
        if features not in FEATURES:
            raise ValueError(f"--features must be one of {', '.join(FEATURES)}, got {features!r}")
        if features != "state" and name != "fqe":
            raise ValueError(f"--features is fitted Q evaluation's (--method fqe); the {name} method got it")
        if out.suffix.lower() != ".json":
            raise ValueError(f"--out {out}: use a .json file")
        if (policy is None) == (choices is None):
            raise ValueError("give --policy, or --choices with --model (another policy's logged actions)")
        if choices is not None and (model is None or name != "fqe"):
            raise ValueError(
                "--choices needs --model and --method fqe (logged choices cannot act on simulated states)"
                if name != "fqe"
                else "--choices needs --model (its recall gives the states to evaluate on)"
            )
        if policy is not None and model is not None:
            raise ValueError("--model is for --choices; a policy directory carries its own recall")
        check_not_input(out, [data], [d for d in (policy, model) if d is not None])
        check_output(out, "--out", overwrite)
        given = column_overrides(obs, action, reward, episode, time, terminal, terminal_on_last)
        p, dataset, described = _policy_and_log(data, policy, choices, model, given)
        note(f"mpen: columns: {described}")
        check_estimate_memory([p], dataset, cfg)  # refused before anything else is said
        note(f"mpen: estimate: {describe_method(name, why, cfg)}")
        warn_unnamed_failures(dataset)
        (result,) = _estimate_with_progress([p], dataset, cfg, seed, features)
        source = {"policy": str(policy)} if policy is not None else {"choices": choices, "model": str(model)}
        doc = result | {"data": str(data)} | source
        doc_text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
        write_atomically(out, doc_text, inputs=[data], overwrite=overwrite)
        said = (
            f"value {result['value']:.4g} ({100 * cfg.level:.0f} % interval [{result['ci_low']:.4g}, "
            f"{result['ci_high']:.4g}]) from {result['episodes']:,} episodes in {out}"
        )
        if result["outside"] is not None:
            said += (
                f"; the Q fits lie outside the feasible values on {100 * result['outside']:.0f} % of the "
                "rows (high: a diverged fit, see studies/off_policy/README.md)"
            )
        note(said)

    run_body(body)
