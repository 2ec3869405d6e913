"""`mpen evaluate` and `mpen encode`: a model's reward forecast scored on a file, and the recalled states of a
file."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mpen.cli.common import (
    ActionOverride,
    DataOpt,
    EpisodeOverride,
    ModelOpt,
    ObsOverride,
    Opt,
    OverwriteOpt,
    RewardOverride,
    TerminalOnLastOverride,
    TerminalOverride,
    TimeOverride,
    load_model_dir,
    note,
    read_with_model,
    run_body,
)


class Split(StrEnum):
    auto = "auto"
    validation = "validation"
    train = "train"
    all = "all"


# size: typer reads the command's options from this signature (one parameter per option)
def evaluate(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[
        Path | None, Opt(help="write the report here: .json (the document) or .csv (a row per horizon)")
    ] = None,
    figure: Annotated[Path | None, Opt(help="write a reward-by-horizon figure here (.png)")] = None,
    split: Annotated[
        Split,
        Opt(
            help="rows to score: validation or train (the episodes fit held out or trained on; training "
            "file only), all; auto = validation on the training file, else all"
        ),
    ] = Split.auto,
    ridge_lags: Annotated[
        int | None, Opt(help="observations/actions in the ridge reference (default P+1)")
    ] = None,
    ridge_alpha: Annotated[float, Opt(help="ridge penalty")] = 1.0,
    ridge_train: Annotated[
        Path | None,
        Opt(
            help="also fit the ridge on this file (e.g. the model's training file) and score it on --data: "
            "mse_ridge_train, an out-of-sample reference (mse_ridge is fitted on the rows it scores)"
        ),
    ] = None,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Reward-prediction quality (MSE, R^2 per horizon) against the mean and a ridge regression: JSON on
    stdout, or --out as JSON or CSV; --figure draws it."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_output, write_atomically
        from mpen.pipeline import check_ridge
        from mpen.pipeline import evaluate as evaluate_model
        from mpen.report import horizon_png, report_bytes, report_format

        fmt = report_format(out) if out is not None else "json"
        inputs = [data] + ([ridge_train] if ridge_train is not None else [])
        for path, flag in ((out, "--out"), (figure, "--figure")):
            if path is not None:
                check_not_input(path, inputs, [model], flag=flag)
                check_output(path, flag, overwrite)
        if figure is not None and figure.suffix.lower() != ".png":
            raise ValueError(f"--figure {figure}: use a .png file")
        if out is not None and figure is not None and same_path(out, figure):
            raise ValueError("--out and --figure name the same file")
        m = load_model_dir(model)
        check_ridge(m, ridge_lags, ridge_alpha)
        read = (data, m, obs, action, reward, episode, time, terminal, terminal_on_last)
        _, dataset, mapping = read_with_model(*read, say=False)
        fit_on = None
        if ridge_train is not None:
            fit_on = read_with_model(ridge_train, *read[1:], say=False)[1]
        report = evaluate_model(m, dataset, ridge_lags, ridge_alpha, split=split.value, ridge_train=fit_on)
        note(mapping)
        note(f"mpen: scoring {report['scored']}")
        text = report_bytes(report, fmt)
        png = horizon_png(report) if figure is not None else None
        if out is None:
            typer.echo(text.decode(), nl=False)
        else:
            write_atomically(out, text, inputs=inputs, overwrite=overwrite)
        if png is not None:
            write_atomically(figure, png, inputs=inputs, overwrite=overwrite)

    run_body(body)


def same_path(a: Path, b: Path) -> bool:
    from mpen.deploy.files import same_file

    return same_file(a, b)


# size: typer reads the command's options from this signature (one parameter per option)
def encode(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[Path, Opt(help="CSV, Parquet or NPZ file: row, episode, time and state_0.. per row")],
    keep_columns: Annotated[
        bool,
        Opt("--keep-columns", help="write every column of --data before the states (instead of row, ...)"),
    ] = False,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """The recalled MPEN state for every row of a file (the state for acting at that row), in file order."""

    def body() -> None:
        import numpy as np
        import pandas as pd

        from mpen.data.io import file_format, write_table
        from mpen.deploy.files import check_not_input, check_output
        from mpen.pipeline import encode as encode_states

        file_format(out)
        check_not_input(out, [data], [model])
        check_output(out, "--out", overwrite)
        m = load_model_dir(model)
        df, dataset, _ = read_with_model(
            data, m, obs, action, reward, episode, time, terminal, terminal_on_last
        )
        states = encode_states(m, dataset)
        order = np.argsort(dataset.rows)
        state_cols = {f"state_{j}": states[order, j] for j in range(states.shape[1])}
        if keep_columns:
            clash = [c for c in state_cols if c in df.columns]
            if clash:
                raise ValueError(f"--keep-columns: --data already has a column {clash[0]!r}")
            table = df.assign(**state_cols)
        else:
            cols: dict = {"row": dataset.rows[order]}
            c = dataset.columns
            if c.episode:
                ids = np.asarray(dataset.episode_ids, dtype=object)[dataset.transitions.episode]
                cols[c.episode] = pd.array(ids[order].tolist())
            if c.time and dataset.times is not None:
                cols[c.time] = dataset.times[order]
            table = pd.DataFrame(cols | state_cols)
        write_table(out, table, inputs=[data], overwrite=overwrite)

    run_body(body)
