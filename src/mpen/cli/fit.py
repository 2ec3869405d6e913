"""`mpen fit`: train an MPEN on a data file and write a model directory."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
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
    note,
    run_body,
    warn,
    warn_unnamed_failures,
)
from mpen.presets import AUTO, PRESETS, presets_help


class ActionType(StrEnum):
    auto = "auto"
    discrete = "discrete"
    continuous = "continuous"


class Connector(StrEnum):
    linear = "linear"
    mlp = "mlp"


PresetName = StrEnum("PresetName", {n: n for n in (AUTO, *PRESETS)})


class LRSchedule(StrEnum):
    constant = "constant"
    cosine = "cosine"


class ValSplit(StrEnum):
    shared = "shared"
    folds = "folds"


# size: typer reads the command's options from this signature (one parameter per option); generating them from
# a FitConfig is issue 42's open part
def fit(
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
    past: Annotated[int | None, Opt(help="past lags P (default 10, at most 1,000)")] = None,
    future: Annotated[int | None, Opt(help="future reward steps F (default 25, at most 1,000)")] = None,
    state_dim: Annotated[int | None, Opt(help="size of the extracted state (default 4)")] = None,
    hidden_dim: Annotated[
        int | None, Opt(help="width of past/future networks; 0 = state_dim (default 0)")
    ] = None,
    connector: Annotated[Connector | None, Opt(help="transition connectors (default linear)")] = None,
    linear_skip: Annotated[
        bool | None,
        Opt(
            "--linear-skip/--no-linear-skip",
            help="a linear path beside every tanh layer of the network (default off)",
        ),
    ] = None,
    reward_hidden: Annotated[int | None, Opt(help="hidden width of the reward output (default 16)")] = None,
    observation_weight: Annotated[
        float | None,
        Opt(
            help="> 0: a second head also predicts the observations, its error times this weight added to "
            "the reward loss (keeps more of them in the state, irrelevant ones too; default 0 = off)"
        ),
    ] = None,
    observation_columns: Annotated[
        str | None,
        Opt(
            help="with --observation-weight: the observation columns whose forecast error counts, comma-"
            "separated (the ones to keep in the state, e.g. those a regulator keeps at a set-point; "
            "default: every --obs column)"
        ),
    ] = None,
    max_epochs: Annotated[int | None, Opt(help="epoch cap (default 300)")] = None,
    patience: Annotated[int | None, Opt(help="early-stopping patience in epochs (default 20)")] = None,
    batch_size: Annotated[int | None, Opt(help="minibatch size (default 128)")] = None,
    learning_rate: Annotated[float | None, Opt(help="Adam step size (default 3e-3)")] = None,
    val_fraction: Annotated[float | None, Opt(help="share of episodes held out (default 0.2)")] = None,
    lr_schedule: Annotated[
        LRSchedule | None,
        Opt(help="constant, or cosine: decay to 1 % of --learning-rate over --max-epochs (default constant)"),
    ] = None,
    horizon_decay: Annotated[
        float | None,
        Opt(help="loss weight of horizon k is this ** k, in (0, 1]; 1 = all horizons alike (default 1)"),
    ] = None,
    weight_decay: Annotated[
        float | None, Opt(help="decoupled weight decay per step (AdamW), >= 0 (default 0)")
    ] = None,
    input_noise: Annotated[
        float | None,
        Opt(
            help="sd of Gaussian noise added to the standardized past observations in training, >= 0 "
            "(a regularizer; default 0)"
        ),
    ] = None,
    weight_average: Annotated[
        float | None,
        Opt(
            help="in [0, 1): > 0 validates and keeps a moving average of the weights over the updates, "
            "this decay per update (e.g. 0.999; default 0 = the weights themselves)"
        ),
    ] = None,
    noise_window: Annotated[
        int | None,
        Opt(
            help="> 0: weigh each reward target by 1 / its noise variance, estimated from a linear "
            "regression's squared errors over this many rows around it (noisy rows count less; default 0 "
            "= all alike)"
        ),
    ] = None,
    val_split: Annotated[
        ValSplit | None,
        Opt(
            help="validation episodes of the restarts: shared (the same for all, the lowest validation loss "
            "kept) or folds (restart k holds out the k-th block of episodes, so together they train on all; "
            "the first restart is kept for the state) (default: the preset's; shared)"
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
    """Train an MPEN on a file to predict present and future rewards; write a model directory (config.json,
    weights.safetensors, metrics.csv, loss.png)."""

    def body() -> None:

        from mpen.data.io import Columns, read_dataset

        cols = Columns(
            obs=column_list(obs),
            action=column_list(action),
            reward=reward,
            episode=episode,
            time=time,
            terminal=terminal,
            terminal_on_last=terminal_on_last,
            sort_by_time=sort_by_time,
            action_type=action_type.value,
        )
        train_set = dict(
            max_epochs=max_epochs,
            patience=patience,
            batch_size=batch_size,
            learning_rate=learning_rate,
            val_fraction=val_fraction,
            lr_schedule=None if lr_schedule is None else lr_schedule.value,
            horizon_decay=horizon_decay,
            weight_decay=weight_decay,
            val_split=None if val_split is None else val_split.value,
            input_noise=input_noise,
            weight_average=weight_average,
            noise_window=noise_window,
        )
        _check_out(out, data)
        writer_class = _tensorboard_writer() if tensorboard is not None else None
        dataset = read_dataset(data, cols)
        warn_unnamed_failures(dataset)
        from mpen.dotted import key_values
        from mpen.presets import fit_overrides, get_preset

        name, chosen = _preset(preset.value, dataset.continuous)
        named = get_preset(name)
        network = named.network_settings(
            past=past,
            future=future,
            state_dim=state_dim,
            hidden_dim=hidden_dim,
            connector=None if connector is None else connector.value,
            linear_skip=linear_skip,
            reward_hidden=reward_hidden,
            observation_weight=observation_weight,
            observation_columns=_head_columns(observation_columns, dataset.columns.obs),
        )

        from dataclasses import replace

        from mpen.models.checkpoint import save_model
        from mpen.pipeline import prepare_fit, training_files

        try:
            tcfg = named.train_config(**train_set)
            network, tcfg = fit_overrides(network, tcfg, key_values(set_ or []))
            setup = prepare_fit(
                dataset,
                network,
                tcfg,
                min_episode_length,
                warn=warn,
                restarts=named.restarts_given(restarts),
                forecast=named.forecast_given(forecast),
            )
        except ValueError as e:
            raise ValueError(f"{e} (with the {chosen})" if chosen else str(e)) from None
        if chosen:
            note(f"mpen: {chosen}")
        setup = replace(setup, preset=None if name == "default" else name)
        t = setup.data.transitions
        note(f"{data}: {t.n:,} rows, {setup.data.n_episodes:,} episodes, {int(t.terminal.sum()):,} failures")
        model = _train(setup, seed, None if writer_class is None else writer_class(str(tensorboard)))
        save_model(out, model, training_files(model))
        _report(out, model, setup.restarts)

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
