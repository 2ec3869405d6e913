"""`mpen plan`: plan on a model's recalled states and write a deployable policy directory."""

from __future__ import annotations

import inspect
import typing
from pathlib import Path
from typing import Annotated, Any

from mpen import planners
from mpen.cli.common import (
    ActionOverride,
    DataOpt,
    EpisodeOverride,
    ModelOpt,
    ObsOverride,
    Opt,
    Progress,
    RewardOverride,
    TerminalOnLastOverride,
    TerminalOverride,
    TimeOverride,
    check_out_dir,
    column_list,
    given_values,
    load_model_dir,
    note,
    parse_levels,
    read_with_model,
    run_body,
    setting_options,
    warn_unnamed_failures,
)
from mpen.cli.estimate import (
    FQEIterationsOpt,
    FQEStepsOpt,
    ModelLagsOpt,
    ModelStepsOpt,
    describe_method,
    estimate_bar,
    estimate_settings,
)


# size: typer reads the command's options from this signature (one parameter per option; the planners'
# settings options, ``settings``, are generated from their fields: _signature)
def plan(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[Path, Opt(help="policy directory to write (load it with mpen.load_policy)")],
    incumbent: Annotated[
        Path | None,
        Opt(
            help="the policy deployed now: keep it unless the off-policy estimate on --data (--eval-method) "
            "rates the new one better beyond doubt (its ci_low above the incumbent's value); --out gets the "
            "one kept"
        ),
    ] = None,
    eval_gamma: Annotated[
        float, Opt(help="--incumbent: discount of the off-policy estimates, in (0, 1)")
    ] = 0.99,
    bootstrap: Annotated[int, Opt(help="--incumbent: bootstrap replicates of the estimates")] = 20,
    eval_method: Annotated[
        str,
        Opt(
            help="--incumbent: the off-policy method, auto (model), fqe or model (as `mpen evaluate-policy "
            "--method`)"
        ),
    ] = "auto",
    fqe_iterations: FQEIterationsOpt = 0,
    fqe_steps: FQEStepsOpt = 20,
    model_lags: ModelLagsOpt = 1,
    model_steps: ModelStepsOpt = 60000,
    action_levels: Annotated[
        str | None,
        Opt(
            help="continuous actions: comma-separated levels per action dimension; the policy chooses among "
            "their product set, e.g. -1,0,1 (the default) gives 27 actions for 3 action columns"
        ),
    ] = None,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    set_: Annotated[
        list[str] | None,
        Opt(
            "--set",
            help="set any field of the method's settings, after the options above, e.g. --set "
            "nfq.batch_size=256 (repeatable; KEY or METHOD.KEY; table.* and nfq.* are the fields of mpen "
            "reproduce's keys of the same name)",
        ),
    ] = None,
    **settings: Any,
) -> None:
    """Plan on the recalled states and write a policy directory: a grid with policy iteration (--method
    fixed, uniform, sigma or quantile), neural fitted Q iteration (nfq), a policy trained through the
    MPEN's future network (rcnn), model-predictive control through the MPEN at every step (mpc), or a linear
    regulator on the state that keeps the --regulate observables at their set-point (lqr; discrete actions,
    each label's input value from --action-values or the label itself); the planners are the table of
    mpen.planners. Continuous actions (every method but lqr): the policy chooses among a discrete set of
    actions (--action-levels) and emits the chosen action's vector; every logged action counts as the set's
    nearest (rcnn feeds the MPEN the set's actions weighted by the policy's probabilities)."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_writable
        from mpen.deploy.policy import replace_problem, save_policy
        from mpen.pipeline import plan as plan_policy
        from mpen.stages.common import action_grid

        config = _config(settings, set_)
        m = load_model_dir(model)
        config, method_line = _resolved(config, m)
        planner, chosen = config.planner, config.planner_settings()
        check_out_dir(out, replace_problem)
        check_not_input(out, [data], [model] + ([incumbent] if incumbent is not None else []))
        check_writable(out)
        fqe_cfg = old = None
        if incumbent is not None:
            from mpen.deploy.policy import load_policy
            from mpen.offpolicy import chosen_method

            name, why = chosen_method(eval_method, acts=True)
            fqe_cfg = estimate_settings(
                name, eval_gamma, bootstrap, fqe_iterations, fqe_steps, 0.9, model_lags, model_steps
            )
            old = load_policy(incumbent)
        action_set = None
        if action_levels is not None:
            if m.discrete:
                raise ValueError("--action-levels is for models trained on continuous actions")
            action_set = action_grid(parse_levels(action_levels), m.config.action_dim)
        if not m.discrete and incumbent is not None:
            raise ValueError("--incumbent compares policies of discrete actions; this model's are continuous")
        _check_against_model(planner, m, chosen, obs)
        _, dataset, _ = read_with_model(
            data, m, obs, action, reward, episode, time, terminal, terminal_on_last
        )
        if planner.needs_rewards:  # refused at once, the hint in its one line (not warned, then refused)
            from mpen.data.failures import check_reward_signal

            check_reward_signal(dataset.transitions)
        warn_unnamed_failures(dataset)
        if old is not None:
            from mpen.offpolicy import check_comparable

            check_comparable(old, dataset.columns.obs, m.action_labels)
        _say_preset(config)
        args = (m, dataset, config.method, chosen, config.seed)
        if planner.work is None:
            policy = plan_policy(*args, None, action_set, config.with_observation)
        else:
            field, unit = planner.work
            with Progress(planner.name, getattr(chosen, field), unit) as bar:
                policy = plan_policy(*args, lambda k, n: bar.update(k), action_set, config.with_observation)
        if old is not None:
            how = describe_method(name, why, fqe_cfg)
            policy, kept_incumbent = _keep_better(old, policy, dataset, fqe_cfg, config.seed, eval_gamma, how)
            if kept_incumbent:
                _say_method(method_line)
                save_policy(out, policy)
                note(f"incumbent policy kept in {out} (both estimates in its policy.json, meta.deployment)")
                return
        _say_method(method_line)
        save_policy(out, policy)
        note(_written(policy, planner.name, out))

    run_body(body)


def _config(options: dict, sets: list[str] | None) -> Any:
    """The plan's settings from the options given (None: not given) and ``--set``, checked."""
    from mpen.dotted import key_values
    from mpen.plan_config import OWN_KEYS, PlanConfig

    given = {k: v for k, v in given_values(options, OWN_KEYS).items() if v is not None}
    chosen = {k: options.get(k) for k in SETTING_OPTIONS if options.get(k) is not None}
    return PlanConfig(**given, settings=chosen).with_sets(key_values(sets or []))


def _resolved(config, model) -> tuple[Any, str]:
    """``--method auto`` resolved against the model (:meth:`mpen.plan_config.PlanConfig.resolved`)."""
    from mpen.deploy.files import label_names
    from mpen.stages.common import centred_label_values

    labels = label_names(model.action_labels) if model.discrete else []
    numeric = model.discrete and centred_label_values(labels) is not None
    return config.resolved(model.meta.get("preset"), model.discrete, numeric)


def _say_method(line: str) -> None:
    """The line that says which method ``--method auto`` took and why (after every refusal: a refused
    plan says only why)."""
    if line:
        note(f"mpen: {line}")


def _say_preset(config) -> None:
    """The line that says what a named preset set (nothing for the paper's)."""
    if config.preset == "paper":
        return
    keys = config.preset_settings()
    what = ", ".join(f"{k} {v}" for k, v in keys.items()) or "nothing"
    note(f"mpen: preset {config.preset} for --method {config.method}: {what}")


def _check_against_model(planner, model, settings, obs: str | None) -> None:
    """A planner's own check of its settings against the model and its observation columns (lqr's
    regulated columns), before the data are read; columns that cannot be named are left to the reading."""
    check = getattr(planner.load(), "check", None)
    if check is None:
        return
    from mpen.pipeline import columns_for_model

    try:
        names = list(columns_for_model(model, obs=column_list(obs)).obs)
    except ValueError:
        return  # reading the data says why
    check(model, settings, names)


def _keep_better(old, new, dataset, cfg, seed: int, gamma: float, how: str):
    """The policy to deploy, the incumbent ``old`` or the ``new`` one, by their off-policy estimates on the
    log (said on stderr, after ``how`` they are made), and whether it is the incumbent."""
    from mpen.offpolicy import check_estimate_memory, choose

    check_estimate_memory([old, new], dataset, cfg)  # refused before anything else is said
    note(f"mpen: --incumbent estimate: {how}")

    with estimate_bar(cfg, 2) as bar:
        kept, record = choose(old, new, dataset, cfg, seed, lambda k, n: bar.update(k))
    inc, cand = record["incumbent"], record["candidate"]
    note(
        f"mpen: off-policy estimates (gamma {gamma}): incumbent {inc['value']:.4g} "
        f"[{inc['ci_low']:.4g}, {inc['ci_high']:.4g}], new {cand['value']:.4g} "
        f"[{cand['ci_low']:.4g}, {cand['ci_high']:.4g}]; kept the "
        + ("new policy" if record["kept"] == "candidate" else "incumbent")
    )
    return kept, record["kept"] == "incumbent"


def _written(policy, planner: str, out: Path) -> str:
    """The line that says what was written."""
    meta = policy.meta
    if policy.kind == "table":
        return (
            f"policy in {out} ({meta['visited_cells']:,} of {meta['cells']:,} cells visited, "
            f"{meta['transitions']:,} transitions, {meta['iterations']} policy iterations)"
        )
    if policy.kind == "lqr":
        inferred = meta["lqr"].get("inferred")
        return (
            ("" if inferred is None else f"mpen: --regulate auto: {inferred['why']}\n")
            + f"lqr policy in {out} (regulating {', '.join(meta['lqr']['regulate'])}; closed-loop spectral "
            f"radius of the model {meta['closed_loop_radius']:.4g}; fitted on {meta['rows']:,} rows)"
        )
    if policy.kind == "mpc":
        c = policy.controller
        return (
            f"mpc policy in {out} ({len(c.plans):,} plans of {c.horizon} steps, scored by {c.n_members} "
            f"network{'s' if c.n_members > 1 else ''} at every step)"
        )
    used = meta.get("transitions", meta.get("start_states"))
    return f"{planner} policy in {out} (trained on {used:,} rows)"


SETTING_OPTIONS = tuple(dict.fromkeys(o for p in planners.PLANNERS.values() for o in p.options))
# the fields of the planners' Settings that `mpen plan` offers as options, in the order of the planner table


def _cli_type(hint: Any) -> type:
    """The command-line type of a settings field's type: bool, int, float, or text for anything else (a
    text setting, or NAME=VALUE pairs that the settings parse)."""
    import types

    kinds = set(typing.get_args(hint)) - {type(None)} if isinstance(hint, types.UnionType) else {hint}
    for kind in (bool, int, float):
        if kinds == {kind}:
            return kind
    return str


def _shown(value: Any) -> str:
    """`` (default VALUE)`` of a help text, or nothing for a default that the help says in words."""
    if value is None or isinstance(value, bool):
        return ""
    if isinstance(value, int):
        return f" (default {value:,})"
    return f" (default {value:g})" if isinstance(value, float) else f" (default {value})"


def setting_option_parameters() -> list[inspect.Parameter]:
    """mpen plan's options for the planners' settings fields (each planner's ``options``), generated from
    the fields: one ``--field-name`` per name, its type the field's, its help each planner's own (from the
    field's metadata, with the planner's default), planners with the same help and default together."""
    import dataclasses

    from mpen.dotted import HELP

    uses: dict[str, list[tuple[str, str, Any]]] = {name: [] for name in SETTING_OPTIONS}
    for p in planners.PLANNERS.values():
        cls = p.settings_class()
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for name in p.options:
            default = p.defaults.get(name, fields[name].default)
            uses[name].append((p.name, fields[name].metadata[HELP] + _shown(default), hints[name]))
    out = []
    for name, per_planner in uses.items():
        kind = _cli_type(per_planner[0][2])
        groups: dict[str, list[str]] = {}
        for planner, text, _ in per_planner:
            groups.setdefault(text, []).append(planner)
        text = "; ".join(f"{', '.join(ps)}: {t}" for t, ps in groups.items())
        flag = "--" + name.replace("_", "-")
        decls = (f"{flag}/--no-{flag[2:]}",) if kind is bool else ()
        annotation = Annotated[kind | None, Opt(*decls, help=text)]
        out.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation)
        )
    return out


def _signature() -> inspect.Signature:
    """mpen plan's options: its own (:func:`plan`'s parameters), with the settings options after --out
    (PlanConfig's and the planners', generated from their fields)."""
    from mpen.plan_config import PlanConfig

    keyword = inspect.Parameter.KEYWORD_ONLY
    out = []
    for p in inspect.signature(plan, eval_str=True).parameters.values():
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            continue
        out.append(p.replace(kind=keyword))
        if p.name == "out":
            out += setting_options(PlanConfig, ("method", "preset"))
            out += setting_option_parameters()
            out += setting_options(PlanConfig, ("with_observation", "seed"))
    return inspect.Signature(out)


plan.__signature__ = _signature()  # type: ignore[attr-defined]
