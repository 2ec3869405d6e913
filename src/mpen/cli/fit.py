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


class ActionType(StrEnum):
    auto = "auto"
    discrete = "discrete"
    continuous = "continuous"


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
    observation_columns: Annotated[
        str | None,
        Opt(
            help="with --observation-weight: the observation columns whose forecast error counts, comma-"
            "separated (the ones to keep in the state, e.g. those a regulator keeps at a set-point; "
            "default: every --obs column), or auto: the columns the log's actions move (said in one line)"
        ),
    ] = None,
    tensorboard: Annotated[
        Path | None, Opt(help="also log the losses per epoch here for TensorBoard (needs mpen[tensorboard])")
    ] = None,
    set_: Annotated[
        list[str] | None,
        Opt(
            "--set",
            help="set any network or training field or an option above, after the options, e.g. --set "
            "network.mlp_hidden=32, --set training.max_epochs=50 or --set restarts=2 (repeatable; mpen "
            "reproduce's mpen.network.KEY and mpen.training.KEY name the same fields)",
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
        config = _config(options)  # every setting checked before anything is read
        _check_out(o.out, o.data)
        writer_class = _tensorboard_writer() if o.tensorboard is not None else None
        dataset = read_dataset(o.data, cols)
        warn_unnamed_failures(dataset)
        from mpen.models.checkpoint import save_model
        from mpen.pipeline import training_files

        setup, chosen = config.prepare(dataset, warn)
        if chosen:
            note(f"mpen: {chosen}")
        t = setup.data.transitions
        note(
            f"{o.data}: {t.n:,} rows, {setup.data.n_episodes:,} episodes, {int(t.terminal.sum()):,} failures"
        )
        model = _train(setup, config.seed, None if writer_class is None else writer_class(str(o.tensorboard)))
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


def _config(options: dict) -> Any:
    """The fit's settings from the options given (None: not given) and ``--set``, checked."""
    from mpen.dotted import key_values
    from mpen.fit_config import OWN_KEYS, FitConfig

    given = {k: v for k, v in given_values(options, OWN_KEYS).items() if v is not None}
    names = options["observation_columns"]
    network = {k: v for k, v in given_values(options, NETWORK_OPTIONS).items() if v is not None}
    training = {k: v for k, v in given_values(options, TRAINING_OPTIONS).items() if v is not None}
    config = FitConfig(
        **given,
        observation_columns=None if names is None else tuple(column_list(names)),
        network=network,
        training=training,
    )
    return config.with_sets(key_values(options["set_"] or []))


def _signature() -> inspect.Signature:
    """mpen fit's options: those of :func:`_fit_options` (the data's columns, the output), with the settings
    offered as options, generated from their fields: --preset and the network's after --action-type, the
    training's and the fit's own after --observation-columns."""
    from mpen.fit_config import OWN_KEYS, FitConfig
    from mpen.models.settings import MPENConfig, TrainConfig

    keyword = inspect.Parameter.KEYWORD_ONLY
    out = []
    for p in inspect.signature(_fit_options, eval_str=True).parameters.values():
        out.append(p.replace(kind=keyword))
        if p.name == "action_type":
            out += setting_options(FitConfig, ("preset",)) + setting_options(MPENConfig, NETWORK_OPTIONS)
        elif p.name == "observation_columns":
            out += setting_options(TrainConfig, TRAINING_OPTIONS)
            out += setting_options(FitConfig, [k for k in OWN_KEYS if k != "preset"])
    return inspect.Signature(out)


fit.__signature__ = _signature()  # type: ignore[attr-defined]
