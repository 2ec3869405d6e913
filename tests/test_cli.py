"""Tests for `mpen reproduce`: output files and their schema, determinism, and refusal of bad input."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mpen.cli import app

CONDITIONS = ["full", "observed"]
TRIALS, BUDGET, EVAL_RUNS, CAP, RANDOM_STEPS = 2, 2000, 2, 300, 1000
ARGS = [
    "reproduce",
    "--conditions",
    ",".join(CONDITIONS),
    "--trials",
    str(TRIALS),
    "--budget",
    str(BUDGET),
    "--eval-runs",
    str(EVAL_RUNS),
    "--set",
    f"protocol.eval_cap={CAP}",
    "--set",
    f" protocol.random_steps = {RANDOM_STEPS} ",
    "--workers",
    "1",  # in this process (worker processes: tests/test_runner.py)
]
POINT_KEYS = {"transitions", "balanced_mean", "balanced_min", "balanced_median", "solved_runs"}


def invoke(*args):
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("reproduce")
    out = []
    for name in ("a", "b"):
        res = invoke(*ARGS, "--out", str(base / name))
        assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
        out.append((base / name, res))
    return out


def without_wall_clock(doc):
    if isinstance(doc, dict):
        return {k: without_wall_clock(v) for k, v in doc.items() if k != "wall_seconds"}
    if isinstance(doc, list):
        return [without_wall_clock(v) for v in doc]
    return doc


@pytest.mark.slow
def test_writes_all_files(runs):
    out, _ = runs[0]
    assert sorted(p.name for p in out.iterdir()) == [
        "curves.csv",
        "figure.png",
        "results.json",
        "run.json",  # the run's identity and its finished trials (mpen.experiments.runner)
        "summary.json",
        "trials",
    ]


def test_results_json_schema(runs):
    out, _ = runs[0]
    doc = json.loads((out / "results.json").read_text())
    assert {"config", "conditions"} <= set(doc)
    cfg = doc["config"]
    assert cfg["conditions"] == CONDITIONS
    assert cfg["trials"] == TRIALS and cfg["seed"] == 0
    assert cfg["protocol"]["budget"] == BUDGET
    assert cfg["protocol"]["eval_runs"] == EVAL_RUNS
    assert cfg["protocol"]["eval_cap"] == CAP
    assert cfg["protocol"]["random_steps"] == RANDOM_STEPS
    assert {"table", "mpen"} <= set(cfg)
    assert list(doc["conditions"]) == CONDITIONS
    replan = cfg["protocol"]["replan_every"]
    want_points = list(range(RANDOM_STEPS, BUDGET + 1, replan))
    assert want_points[-1] == BUDGET
    for name in CONDITIONS:
        trials = doc["conditions"][name]["trials"]
        assert [t["seed"] for t in trials] == [0, 1]
        for t in trials:
            assert {"seed", "curve", "solved_at"} <= set(t)
            assert [p["transitions"] for p in t["curve"]] == want_points
            for p in t["curve"]:
                assert set(p) >= POINT_KEYS
                assert 0 <= p["balanced_min"] <= p["balanced_mean"] <= CAP
            first = next((p["transitions"] for p in t["curve"] if p["balanced_min"] >= CAP), None)
            assert t["solved_at"] == first
    assert set(doc["wall_seconds"]) == set(CONDITIONS)


def test_curves_csv_one_row_per_point(runs):
    out, _ = runs[0]
    doc = json.loads((out / "results.json").read_text())
    rows = list(csv.DictReader(io.StringIO((out / "curves.csv").read_text())))
    n_points = len(doc["conditions"]["full"]["trials"][0]["curve"])
    assert len(rows) == len(CONDITIONS) * TRIALS * n_points
    assert set(rows[0]) == {"condition", "trial", "seed", "transitions_total"} | POINT_KEYS
    i = 0
    for name in CONDITIONS:
        for k, t in enumerate(doc["conditions"][name]["trials"]):
            for p in t["curve"]:
                r = rows[i]
                assert (r["condition"], int(r["trial"]), int(r["seed"])) == (name, k, t["seed"])
                assert int(r["transitions"]) == p["transitions"]
                assert int(r["transitions_total"]) == p["transitions_total"]
                assert float(r["balanced_mean"]) == pytest.approx(p["balanced_mean"])
                assert int(r["balanced_min"]) == p["balanced_min"]
                i += 1


def test_figure_is_a_png(runs):
    import matplotlib.image

    out, _ = runs[0]
    data = (out / "figure.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(out / "figure.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert np.ptp(img) > 0  # not a blank image


def test_summary_on_stdout_and_in_summary_json(runs):
    out, res = runs[0]
    assert "Summary" in res.stdout
    for name in CONDITIONS:
        assert name in res.stdout
    assert f"results in {out}" in res.stderr
    rows = json.loads((out / "summary.json").read_text())
    assert [r["condition"] for r in rows] == CONDITIONS
    doc = json.loads((out / "results.json").read_text())
    for r in rows:
        trials = doc["conditions"][r["condition"]]["trials"]
        assert r["trials"] == TRIALS and r["cap"] == CAP
        final = [t["curve"][-1]["balanced_mean"] for t in trials]
        assert r["final_balanced_mean"] == pytest.approx(np.mean(final))
        assert r["solved_fraction"] == pytest.approx(np.mean([t["solved_at"] is not None for t in trials]))


def test_same_seed_identical_results(runs):
    (a, _), (b, _) = runs
    doc_a = json.loads((a / "results.json").read_text())
    doc_b = json.loads((b / "results.json").read_text())
    assert without_wall_clock(doc_a) == without_wall_clock(doc_b)
    assert (a / "curves.csv").read_text() == (b / "curves.csv").read_text()
    assert (a / "summary.json").read_text() == (b / "summary.json").read_text()


# --------------------------------------------------------------------------------------------------------
# bad input


@pytest.fixture
def no_run(monkeypatch):
    """Make sure rejected input never reaches the experiment (and that nothing can hang)."""
    from mpen.experiments.runner import driver

    def refuse(*args, **kwargs):
        raise AssertionError("the experiment must not start for invalid input")

    monkeypatch.setattr(driver, "run_many", refuse)


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        (["--conditions", "full,bogus"], "bogus"),
        (["--conditions", ""], "condition"),
        (["--set", "protocol.nope=1"], "nope"),
        (["--set", "nosuch=1"], "nosuch"),
        (["--set", "protocol.budget"], "KEY=VALUE"),
        (["--set", "protocol=3"], "group"),
        (["--set", "protocol.budget=abc"], "abc"),
        (["--set", "table.refit=maybe"], "true or false"),
        (["--trials", "0"], "--trials"),
        (["--trials", "-3"], "--trials"),
        (["--conditions", "full,full-nfq", "--set", "protocol.vote=3"], "full:protocol.vote=K"),
        (["--conditions", "mpen-rcnn", "--set", "mpen-rcnn:protocol.vote=2"], "'mpen-rcnn' plans without"),
    ],
)
def test_bad_input_exit_2_one_line(tmp_path, no_run, extra, expect):
    out = tmp_path / "out"
    res = invoke("reproduce", "--out", str(out), *extra)
    assert res.exit_code == 2, (res.stdout, res.stderr, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("mpen: error: ")
    assert expect in lines[0]
    assert res.stdout == ""
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "extra", [["--eval-runs", "0"], ["--set", "protocol.replan_every=0"]], ids=["eval-runs", "replan-every"]
)
def test_unrunnable_settings_exit_2(tmp_path, no_run, extra):
    res = invoke("reproduce", "--out", str(tmp_path / "out"), "--conditions", "full", *extra)
    assert res.exit_code == 2
    assert res.stderr.startswith("mpen: error: ")


def test_help_lists_reproduce():
    res = invoke("--help")
    assert res.exit_code == 0
    assert "reproduce" in res.stdout


def test_module_entry_point_runs_the_command_only_as_main(monkeypatch):
    """`python -m mpen`: a worker process that imports the main module (as `__mp_main__`, as the spawn and
    forkserver start methods do) must not run the command again."""
    import runpy

    import mpen.cli

    calls = []
    monkeypatch.setattr(mpen.cli, "app", lambda **kw: calls.append(kw))
    runpy.run_module("mpen.__main__", run_name="__mp_main__")
    assert calls == []
    runpy.run_module("mpen.__main__", run_name="__main__")
    assert calls == [{"prog_name": "mpen"}]
