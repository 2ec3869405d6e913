"""`mpen fit`: train an MPEN on a data file and write a model directory."""

from __future__ import annotations

import inspect
from enum import StrEnum
from pathlib import Path
from types import SimpleNamespace
from typing import Annotated, Any

from mpen.cli.common import (
    DataOpt,
    EpisodeOpt,
    Opt,
    Progress,
    TerminalOpt,
    TimeOpt,
    check_out_dir,
    column_list,
    given_values,
    note,
    run_body,
    setting_options,
    warn,
    warn_unnamed_failures,
)
from mpen.presets import AUTO, PRESETS, presets_help


class ActionType(StrEnum):
    auto = "auto"
    discrete = "discrete"
    continuous = "continuous"


PresetName = StrEnum("PresetName", {n: n for n in (AUTO, *PRESETS)})


# size: the options that are not network or training fields, one parameter each (typer reads the signature)
def _fit_options(
    data: DataOpt,
    obs: Annotated[str, Opt(help="observation columns, comma-separated (any number of numeric columns)")],
    action: Annotated[
        str, Opt(help="one column of discrete labels, or numeric columns of continuous actions")
    ],
    reward: Annotated[str, Opt(help="reward column (higher is better)")],
    out: Annotated[Path, Opt(help="model directory to write")],
    episode: EpisodeOpt = None,
    time: TimeOpt = None,
    terminal: TerminalOpt = None,
    terminal_on_last: Annotated[
        bool,
        Opt("--terminal-on-last", help="without --terminal: a negative reward on a last row is a failure"),
    ] = False,
    sort_by_time: Annotated[bool, Opt("--sort-by-time", help="order each episode's rows by --time")] = False,
    action_type: Annotated[
        ActionType, Opt(help="auto: one integer or string column = labels, else continuous")
    ] = ActionType.auto,
    preset: Annotated[
        PresetName,
        Opt(help=f"named settings, which the options below override. {presets_help()}"),
    ] = PresetName.auto,
    observation_columns: Annotated[
        str | None,
        Opt(
            help="with --observation-weight: the observation columns whose forecast error counts, comma-"
            "separated (the ones to keep in the state, e.g. those a regulator keeps at a set-point; "
            "default: every --obs column)"
        ),
    ] = None,
    min_episode_length: Annotated[
        int | None, Opt(help="skip shorter episodes (default: the past window, P+1 rows)")
    ] = None,
    seed: Annotated[int, Opt(help="initialization, split and minibatch seed")] = 0,
    restarts: Annotated[
        int | None,
        Opt(
            min=1,
            max=64,
            help="train this many networks from different initializations (one program, the same "
            "validation episodes) and keep the one of lowest validation loss (default: the preset's; "
            "plant 4, else 1)",
        ),
    ] = None,
    forecast: Annotated[
        str | None,
        Opt(
            help="the reward forecast of a fit with restarts: 'kept' (the kept restart's) or 'mean' (the "
            "mean of every restart's; all networks are stored, the state stays the kept one's) (default: "
            "the preset's; plant mean, else kept)",
        ),
    ] = None,
    tensorboard: Annotated[
        Path | None, Opt(help="also log the losses per epoch here for TensorBoard (needs mpen[tensorboard])")
    ] = None,
    set_: Annotated[
        list[str] | None,
        Opt(
            "--set",
            help="set any network or training field, after the options above, e.g. --set "
            "network.mlp_hidden=32 or --set training.max_epochs=50 (repeatable; mpen reproduce's "
            "mpen.network.KEY and mpen.training.KEY name the same fields)",
        ),
    ] = None,
) -> None:
    """The options of mpen fit (its signature only; :func:`fit` runs the command)."""


NETWORK_OPTIONS = (
    "past",
    "future",
    "state_dim",
    "hidden_dim",
    "connector",
    "linear_skip",
    "reward_hidden",
    "observation_weight",
)  # MPENConfig fields offered as options, before --observation-columns
TRAINING_OPTIONS = (
    "max_epochs",
    "patience",
    "batch_size",
    "learning_rate",
    "val_fraction",
    "lr_schedule",
    "horizon_decay",
    "weight_decay",
    "input_noise",
    "weight_average",
    "noise_window",
    "val_split",
)  # TrainConfig fields offered as options, after it


def fit(**options: Any) -> None:
    """Train an MPEN on a file to predict present and future rewards; write a model directory (config.json,
    weights.safetensors, metrics.csv, loss.png)."""
    o = SimpleNamespace(**options)

    def body() -> None:
        from mpen.data.io import Columns, read_dataset

        cols = Columns(
            obs=column_list(o.obs),
            action=column_list(o.action),
            reward=o.reward,
            episode=o.episode,
            time=o.time,
            terminal=o.terminal,
            terminal_on_last=o.terminal_on_last,
            sort_by_time=o.sort_by_time,
            action_type=o.action_type.value,
        )
        train_set = given_values(options, TRAINING_OPTIONS)
        _check_out(o.out, o.data)
        writer_class = _tensorboard_writer() if o.tensorboard is not None else None
        dataset = read_dataset(o.data, cols)
        warn_unnamed_failures(dataset)
        from mpen.dotted import key_values
        from mpen.presets import fit_overrides, get_preset

        name, chosen = _preset(o.preset.value, dataset.continuous)
        named = get_preset(name)
        network = named.network_settings(
            **given_values(options, NETWORK_OPTIONS),
            observation_columns=_head_columns(o.observation_columns, dataset.columns.obs),
        )

        from dataclasses import replace

        from mpen.models.checkpoint import save_model
        from mpen.pipeline import prepare_fit, training_files

        try:
            tcfg = named.train_config(**train_set)
            network, tcfg = fit_overrides(network, tcfg, key_values(o.set_ or []))
            setup = prepare_fit(
                dataset,
                network,
                tcfg,
                o.min_episode_length,
                warn=warn,
                restarts=named.restarts_given(o.restarts),
                forecast=named.forecast_given(o.forecast),
            )
        except ValueError as e:
            raise ValueError(f"{e} (with the {chosen})" if chosen else str(e)) from None
        if chosen:
            note(f"mpen: {chosen}")
        setup = replace(setup, preset=None if name == "default" else name)
        t = setup.data.transitions
        note(
            f"{o.data}: {t.n:,} rows, {setup.data.n_episodes:,} episodes, {int(t.terminal.sum()):,} failures"
        )
        model = _train(setup, o.seed, None if writer_class is None else writer_class(str(o.tensorboard)))
        save_model(o.out, model, training_files(model))
        _report(o.out, model, setup.restarts)

    run_body(body)


def _tensorboard_writer():
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ValueError(
            "--tensorboard needs the optional extra: pip install 'mpen[tensorboard]' (tensorboardX)"
        ) from None
    return SummaryWriter


def _head_columns(names: str | None, obs: tuple[str, ...]) -> tuple[int, ...] | None:
    """--observation-columns as indices into the observation columns (None: not given)."""
    if names is None:
        return None
    given = column_list(names)
    if not given:
        raise ValueError("--observation-columns names no column")
    unknown = [n for n in given if n not in obs]
    if unknown:
        raise ValueError(f"--observation-columns: {unknown[0]!r} is not an --obs column ({', '.join(obs)})")
    return tuple(obs.index(n) for n in given)


def _check_out(out: Path, data: Path) -> None:
    """Refuse an --out that is not a model directory mpen may replace, is the data file or holds it."""
    from mpen.deploy.files import check_not_input, check_writable
    from mpen.models.checkpoint import replace_problem

    check_out_dir(out, replace_problem)
    check_not_input(out, [data])
    check_writable(out)
    if data.resolve().is_relative_to(out.resolve()):
        raise ValueError(f"--data {data} is inside --out {out}; write the model somewhere else")


def _train(setup, seed: int, writer) -> Any:
    """Train the prepared fit with a progress bar, every epoch's losses to ``writer`` (a TensorBoard
    SummaryWriter, or None), which is closed at the end."""
    import numpy as np

    from mpen.pipeline import train_prepared

    try:
        with Progress("training", setup.training.max_epochs, "epoch") as bar:

            def progress(epoch: int, best, active) -> None:
                bar.update(epoch + 1, f"best val loss {float(np.min(best)):.4g}")

            def history(epoch: int, train_loss, val_loss) -> None:
                if writer is None:
                    return
                for k in range(setup.restarts):  # NaN once a restart has stopped early
                    tag = "" if setup.restarts == 1 else f"/restart{k}"
                    if np.isfinite(train_loss[k]):
                        writer.add_scalar(f"loss/train{tag}", float(train_loss[k]), epoch + 1)
                        writer.add_scalar(f"loss/validation{tag}", float(val_loss[k]), epoch + 1)

            return train_prepared(setup, seed, progress, history)
    finally:
        if writer is not None:
            writer.close()


def _report(out: Path, model, restarts: int) -> None:
    """The lines that say what was written and which restart was kept."""
    m = model.meta
    # with nothing held out (val_fraction 0, or a single episode) the epoch and the restart of lowest loss
    # on the training episodes are kept: read from what the fit recorded, not from the settings
    held = m["validation_episodes"] or any(m.get("restarts", {}).get("validation_episodes", []))
    which = "validation" if held else "training"
    note(
        f"model in {out} (best epoch {m['best_epoch'] + 1} of {len(m['val_loss'])}, "
        f"{which} loss {m['val_loss'][m['best_epoch']]:.4g} in standardized reward units; "
        f"{len(m['validation_episodes']):,} validation episodes)"
    )
    kept = 1
    if "restarts" in m:
        vals = m["restarts"]["best_val_loss"]
        losses = ", ".join("diverged" if v is None else f"{v:.4g}" for v in vals)
        kept = m["restarts"]["chosen"] + 1
        note(f"kept restart {kept} of {restarts}; {which} losses {losses}")
    if model.forecast_members is not None:
        n = model.n_forecast_members
        note(f"reward forecast: the mean of {n} networks (the state: restart {kept}'s)")


def _preset(given: str, continuous: bool) -> tuple[str, str]:
    """The preset's name, and for --preset auto the line that says which it chose and why (said once the
    settings are known to be valid, so that an error stays one line; empty when named)."""
    from mpen.presets import preset_for

    if given != AUTO:
        return given, ""
    name, why = preset_for(continuous)
    other = "default" if name == "plant" else "plant"
    return name, f"preset {name} ({why}; --preset {other} for the other settings)"


def _signature() -> inspect.Signature:
    """mpen fit's options: those of :func:`_fit_options`, with the network and training settings offered as
    options (generated from their fields' help) after --preset and after --observation-columns."""
    from mpen.models.settings import MPENConfig, TrainConfig

    keyword = inspect.Parameter.KEYWORD_ONLY
    out = []
    for p in inspect.signature(_fit_options, eval_str=True).parameters.values():
        out.append(p.replace(kind=keyword))
        if p.name == "preset":
            out += setting_options(MPENConfig, NETWORK_OPTIONS)
        elif p.name == "observation_columns":
            out += setting_options(TrainConfig, TRAINING_OPTIONS)
    return inspect.Signature(out)


fit.__signature__ = _signature()  # type: ignore[attr-defined]
