"""No silent wrong policy, no lost file, no exhausted machine: the column mapping later commands use, outputs
that would overwrite an input or something the user made, settings that would exhaust memory or silently
become defaults, and diverged training."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import MAPPING, SMALL_NET, assert_refused, invoke

import mpen
from mpen.data.io import read_dataset
from mpen.data.simulate import write_dataset
from mpen.deploy.files import OutputError, write_dir_atomically
from mpen.models.checkpoint import load_model
from mpen.pipeline import model_columns, plan
from mpen.rl.table import TableConfig


def tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------------------
# the column mapping of later commands


@pytest.fixture(scope="module")
def no_terminal_model(fitted, tmp_path_factory):
    """A model fit with --episode/--time and --terminal-on-last (no terminal column)."""
    base = tmp_path_factory.mktemp("mapping")
    df = fitted["df"].drop(columns=["terminal"])
    write_dataset(base / "plant.csv", df)
    cols = ["--obs", "x,x_dot,theta", "--action", "action", "--reward", "reward"]
    res = invoke(
        "fit",
        "--data",
        base / "plant.csv",
        *cols,
        "--episode",
        "episode",
        "--time",
        "t",
        "--terminal-on-last",
        *SMALL_NET,
        "--out",
        base / "m",
    )
    assert res.exit_code == 0, res.stderr
    return base


def test_plan_without_the_mapping_deploys_the_policy_planned_with_it(no_terminal_model):
    base = no_terminal_model
    common = ["--data", base / "plant.csv", "--model", base / "m", "--bins", "4"]
    implicit = invoke("plan", *common, "--out", base / "p1")
    explicit = invoke(
        "plan", *common, "--episode", "episode", "--time", "t", "--terminal-on-last", "--out", base / "p2"
    )
    assert implicit.exit_code == 0 and explicit.exit_code == 0, (implicit.stderr, explicit.stderr)
    assert tree(base / "p1") == tree(base / "p2")  # policy.json and weights, byte for byte
    # the whole file read as one episode (the reported failure) plans a different policy
    model = load_model(base / "m")
    cols = dataclasses.replace(model_columns(model), episode=None, time=None)
    one = plan(
        model, read_dataset(base / "plant.csv", cols, model.action_labels), "table", TableConfig(bins=4)
    )
    assert not np.array_equal(one.controller.table, mpen.load_policy(base / "p1").controller.table)
    # each command says which mapping it used, in one line
    line = [s for s in implicit.stderr.splitlines() if s.startswith("mpen: columns")]
    assert line == [
        "mpen: columns (the model's): obs x,x_dot,theta; action action; reward reward; episode episode; "
        "time t; terminal: negative reward on a last row"
    ]
    assert "with --episode --time --terminal-on-last from the command line" in explicit.stderr


@pytest.mark.parametrize("cmd", ["evaluate", "encode"])
def test_evaluate_and_encode_say_their_mapping(no_terminal_model, tmp_path, cmd):
    base = no_terminal_model
    out = ["--out", tmp_path / "s.csv"] if cmd == "encode" else []
    res = invoke(cmd, "--data", base / "plant.csv", "--model", base / "m", "--time", "t", *out)
    assert res.exit_code == 0, res.stderr
    lines = [s for s in res.stderr.splitlines() if s.startswith("mpen: columns")]
    assert len(lines) == 1 and "episode episode; time t" in lines[0] and "with --time" in lines[0]


def test_plan_terminal_on_last_replaces_the_models_terminal_column(fitted, tmp_path):
    """A model fit with --terminal; a file without that column plans with --terminal-on-last (the same
    failures here: the simulator's -1 ends its episode), and refuses without it."""
    df = fitted["df"].drop(columns=["terminal"])
    write_dataset(tmp_path / "d.csv", df)
    args = ["plan", "--data", tmp_path / "d.csv", "--model", fitted["model"], "--bins", "3"]
    assert_refused(
        invoke(*args, "--out", tmp_path / "p0"), r"terminal column 'terminal' not found", tmp_path / "p0"
    )
    res = invoke(*args, "--terminal-on-last", "--out", tmp_path / "p1")
    assert res.exit_code == 0, res.stderr
    ref = invoke(
        "plan", "--data", fitted["csv"], "--model", fitted["model"], "--bins", "3", "--out", tmp_path / "p2"
    )
    assert ref.exit_code == 0
    a, b = mpen.load_policy(tmp_path / "p1"), mpen.load_policy(tmp_path / "p2")
    np.testing.assert_array_equal(a.controller.table, b.controller.table)
    np.testing.assert_array_equal(a.controller.q, b.controller.q)


# --------------------------------------------------------------------------------------------------------
# outputs never replace an input


@pytest.mark.parametrize("how", ["same-path", "relative", "hard-link", "symlink"])
@pytest.mark.parametrize("cmd", ["encode", "evaluate"])
def test_an_output_never_overwrites_the_input(fitted, tmp_path, cmd, how):
    data = tmp_path / "s.csv"
    shutil.copy(fitted["csv"], data)
    before = data.read_bytes()
    out = {
        "same-path": data,
        "relative": Path(os.path.relpath(tmp_path, Path.cwd())) / "." / "s.csv",
        "hard-link": tmp_path / "link.csv",
        "symlink": tmp_path / "sym.csv",
    }[how]
    if how == "hard-link":
        os.link(data, out)
    elif how == "symlink":
        out.symlink_to(data)
    res = invoke(cmd, "--data", data, "--model", fitted["model"], "--out", out)
    assert_refused(res, r"--out .* is the input file")
    assert data.read_bytes() == before


def test_an_output_never_lands_in_the_model_directory(fitted, tmp_path):
    m = tmp_path / "m"
    shutil.copytree(fitted["model"], m)
    before = tree(m)
    for cmd, out in (("evaluate", m / "config.json"), ("encode", m / "s.csv"), ("plan", m)):
        res = invoke(cmd, "--data", fitted["csv"], "--model", m, "--out", out)
        assert_refused(res, r"is inside the input directory|not an mpen-policy directory")
    res = invoke("evaluate", "--data", fitted["csv"], "--model", m, "--figure", m / "loss.png")
    assert_refused(res, r"--figure .* is inside the input directory")
    assert tree(m) == before


def test_write_atomically_checks_the_inputs_again_before_the_rename(tmp_path):
    from mpen.deploy.files import write_atomically

    src = tmp_path / "in.csv"
    src.write_text("keep")
    with pytest.raises(OutputError, match="is the input file"):
        write_atomically(tmp_path / "in.csv", "x", inputs=[src])
    assert src.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


# --------------------------------------------------------------------------------------------------------
# never delete what the user made


def test_a_directory_made_at_out_during_fit_is_kept(fitted, tmp_path, monkeypatch):
    import mpen.pipeline as pipeline

    out = tmp_path / "m"
    real = pipeline.train_prepared

    def meanwhile(*args, **kwargs):
        model = real(*args, **kwargs)
        out.mkdir()
        (out / "results.txt").write_text("an hour of work")
        return model

    monkeypatch.setattr(pipeline, "train_prepared", meanwhile)
    res = invoke("fit", "--data", fitted["csv"], *MAPPING, *SMALL_NET, "--out", out)
    assert_refused(
        res,
        r"is a non-empty directory that is not an mpen-model directory; not replacing it",
        after_work=True,
    )
    assert tree(out) == {"results.txt": b"an hour of work"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_a_file_made_at_out_during_plan_is_kept(fitted, tmp_path, monkeypatch):
    import mpen.pipeline as pipeline

    out = tmp_path / "p"
    real = pipeline.plan

    def meanwhile(*args, **kwargs):
        policy = real(*args, **kwargs)
        out.write_text("mine")
        return policy

    monkeypatch.setattr(pipeline, "plan", meanwhile)
    res = invoke("plan", "--data", fitted["csv"], "--model", fitted["model"], "--bins", "3", "--out", out)
    assert_refused(res, r"exists and is not a directory; not replacing it", after_work=True)
    assert out.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def test_the_save_checks_again_what_it_moves_aside(tmp_path):
    """A directory that appears right after the last check is moved aside, found foreign, and put back."""
    from mpen.deploy.policy import replace_problem

    out, calls = tmp_path / "d", []

    def racing(p: Path) -> str | None:
        why = replace_problem(p)
        if not calls:  # someone creates the directory just after the first check
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
        calls.append(p)
        return why

    with pytest.raises(OutputError, match="is a non-empty directory that is not an mpen-policy directory"):
        write_dir_atomically(out, lambda tmp: (tmp / "policy.json").write_text("{}"), racing)
    assert tree(out) == {"theirs.txt": b"theirs"} and sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_the_final_rename_never_replaces_a_directory_that_appeared(tmp_path, monkeypatch):
    """The last race: the directory appears between the check and the rename; the rename itself refuses."""
    import mpen.deploy.files as files

    out = tmp_path / "d"

    def appears(p) -> bool:
        out.mkdir(exist_ok=True)
        (out / "theirs.txt").write_text("theirs")
        return False

    monkeypatch.setattr(files.os.path, "lexists", appears)
    with pytest.raises(OutputError, match="appeared while writing"):
        write_dir_atomically(out, lambda tmp: (tmp / "policy.json").write_text("{}"), lambda p: None)
    monkeypatch.undo()
    assert tree(out) == {"theirs.txt": b"theirs"} and sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_without_a_check_only_an_empty_directory_is_replaced(tmp_path):
    (tmp_path / "d").mkdir()
    write_dir_atomically(tmp_path / "d", lambda tmp: (tmp / "a").write_text("new"))
    assert tree(tmp_path / "d") == {"a": b"new"}
    with pytest.raises(OutputError, match="exists; not replacing it"):
        write_dir_atomically(tmp_path / "d", lambda tmp: (tmp / "a").write_text("newer"))
    assert tree(tmp_path / "d") == {"a": b"new"} and sorted(p.name for p in tmp_path.iterdir()) == ["d"]


@pytest.mark.parametrize("where", ["top", "nested"])
def test_refitting_never_deletes_foreign_files_in_the_model_directory(fitted, tmp_path, where):
    m = tmp_path / "m"
    shutil.copytree(fitted["model"], m)
    foreign = m / "notes.txt" if where == "top" else m / "runs" / "notes.txt"
    foreign.parent.mkdir(exist_ok=True)
    foreign.write_text("mine")
    before = tree(m)
    res = invoke("fit", "--data", fitted["csv"], *MAPPING, *SMALL_NET, "--out", m)
    shown = "notes.txt" if where == "top" else "runs"
    assert_refused(res, rf"holds files that are not part of an mpen-model directory \({shown}\)")
    assert tree(m) == before
    # a directory holding only a model's own files is replaced
    foreign.unlink()
    if where == "nested":
        foreign.parent.rmdir()
    res = invoke("fit", "--data", fitted["csv"], *MAPPING, *SMALL_NET, "--seed", "1", "--out", m)
    assert res.exit_code == 0, res.stderr
    assert sorted(tree(m)) == ["config.json", "loss.png", "metrics.csv", "weights.safetensors"]


def test_fit_refuses_data_inside_its_output(fitted, tmp_path):
    m = tmp_path / "m"
    shutil.copytree(fitted["model"], m)
    shutil.copy(fitted["csv"], m / "metrics.csv")  # named like a model's own file
    res = invoke("fit", "--data", m / "metrics.csv", *MAPPING, *SMALL_NET, "--out", m)
    assert_refused(res, r"--data .* is inside --out")
    assert (m / "metrics.csv").read_bytes() == fitted["csv"].read_bytes()


# --------------------------------------------------------------------------------------------------------
# settings: refused up front, never silently replaced


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (
            ["--batch-size", "1000000000"],
            r"training on .* rows with batch size 1,000,000,000 would need about ",
        ),
        (
            ["--hidden-dim", "1000000"],
            r"this MPEN would have [\d,]{13,} weights; the limit is 10,000,000",
        ),
        (["--past", "1000000000"], r"past must be at most 1,000"),
        (["--learning-rate", "inf"], r"learning_rate must be positive and finite"),
        (["--learning-rate", "nan"], r"learning_rate must be positive and finite"),
        (["--val-fraction", "nan"], r"val_fraction must be in \[0, 1\)"),
    ],
)
def test_fit_refuses_exhausting_or_invalid_settings_up_front(fitted, tmp_path, monkeypatch, extra, match):
    import mpen.models.training as training

    monkeypatch.setattr(training, "train_mpens", lambda *a, **k: pytest.fail("must not train"))
    args = dict(zip(SMALL_NET[::2], SMALL_NET[1::2], strict=True)) | dict(
        zip(extra[::2], extra[1::2], strict=True)
    )
    res = invoke(
        "fit",
        "--data",
        fitted["csv"],
        *MAPPING,
        *[x for kv in args.items() for x in kv],
        "--out",
        tmp_path / "m",
    )
    assert_refused(res, match, tmp_path / "m")


def test_memory_limit_is_documented_and_adjustable(fitted, tmp_path, monkeypatch):
    monkeypatch.setenv("MPEN_MEMORY_LIMIT_GB", "0.001")
    res = invoke("fit", "--data", fitted["csv"], *MAPPING, *SMALL_NET, "--out", tmp_path / "m")
    assert_refused(res, r"more than the limit of 0\.001 GiB \(MPEN_MEMORY_LIMIT_GB\)", tmp_path / "m")


def test_a_diverging_training_writes_no_nan_model(fitted, tmp_path):
    res = invoke(
        "fit",
        "--data",
        fitted["csv"],
        *MAPPING,
        *SMALL_NET,
        "--learning-rate",
        "1e30",
        "--out",
        tmp_path / "m",
    )
    assert_refused(
        res, r"training diverged .*; use a smaller --learning-rate", tmp_path / "m", after_work=True
    )


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--bins", "0"], r"--bins must be at least 2, got 0"),
        (["--bins", "1"], r"--bins must be at least 2, got 1"),
        (["--min-count", "0"], r"--min-count must be at least 1"),
        (["--failure-prior", "-1"], r"--failure-prior must be finite and >= 0"),
        (["--gamma", "1.5"], r"--gamma must be in \[0, 1\) for --method fixed"),
        (["--method", "nfq", "--iterations", "0"], r"--iterations must be at least 1, got 0"),
        (["--method", "nfq", "--steps", "0"], r"--steps must be at least 1, got 0"),
        (["--method", "rcnn", "--horizon", "0"], r"--horizon must be at least 1, got 0"),
        (["--method", "rcnn", "--horizon", "100000"], r"--horizon must be at most 1,000"),
        (["--method", "rcnn", "--gamma", "0"], r"--gamma must be in \(0, 1\] for --method rcnn"),
        (["--method", "pi"], r"Invalid value for '--method'.*'pi' is not one of 'auto', 'fixed'"),
    ],
)
def test_plan_refuses_zero_and_out_of_range_settings(fitted, tmp_path, extra, match):
    res = invoke("plan", "--data", fitted["csv"], "--model", fitted["model"], *extra, "--out", tmp_path / "p")
    assert_refused(res, match, tmp_path / "p")


def test_evaluate_bounds_the_ridge_reference(fitted, tmp_path):
    res = invoke(
        "evaluate", "--data", fitted["csv"], "--model", fitted["model"], "--ridge-lags", "1000000000"
    )
    assert_refused(res, r"ridge_lags must be in \[1, 1,001\]")
    res = invoke("evaluate", "--data", fitted["csv"], "--model", fitted["model"], "--ridge-lags", "1000")
    assert_refused(res, r"the ridge reference would have 7,015 inputs \(limit 4,096\)")
