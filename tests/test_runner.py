"""Tests for the runner (mpen.experiments.runner): same results under every executor, worker count and
resumption; refusal of a changed configuration; a run killed with SIGKILL; sweeps."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script
from typer.testing import CliRunner

from mpen.cli import app
from mpen.experiments import runner
from mpen.experiments.config import ExperimentConfig, override

TINY = ["--budget", "2000", "--eval-runs", "2", "--set", "protocol.eval_cap=300"]
REF = ["reproduce", "--conditions", "full,observed", "--trials", "3", "--chunk", "2", *TINY]
REF_FULL = ["reproduce", "--conditions", "full", "--trials", "3", "--chunk", "2", *TINY]  # 2 tasks


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def ok(res):
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return res


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def without_wall_clock(doc):
    if isinstance(doc, dict):
        return {k: without_wall_clock(v) for k, v in doc.items() if k != "wall_seconds"}
    if isinstance(doc, list):
        return [without_wall_clock(v) for v in doc]
    return doc


def trials_by_seed(doc: dict, condition: str) -> dict[int, dict]:
    return {t["seed"]: t for t in doc["conditions"][condition]["trials"]}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """full + observed, 3 trials in chunks of 2 ((0, 1) and (2,)), in this process."""
    out = tmp_path_factory.mktemp("runner") / "ref"
    ok(invoke(*REF, "--workers", "1", "--out", out))
    return out


@pytest.fixture
def ref_copy(reference, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    return out


# -------------------------------------------------------------------------------------------------------
# tasks and files


def test_chunks_are_consecutive_seeds_and_fixed():
    assert runner.chunk_seeds([5, 6, 7, 8, 9], 2) == [(5, 6), (7, 8), (9,)]
    assert runner.chunk_seeds([5, 6], 5) == [(5, 6)]
    with pytest.raises(ValueError, match="chunk"):
        runner.chunk_seeds([1], 0)
    cfg = override(override(ExperimentConfig(), "trials", "3"), "conditions", "full,mpen")
    d = runner.RunDir(Path("x"), cfg, chunk=2)
    assert [(t.condition, t.seeds, t.name) for t in d.tasks] == [
        ("full", (0, 1), "seeds-0-1"),
        ("full", (2,), "seeds-2-2"),
        ("mpen", (0, 1), "seeds-0-1"),
        ("mpen", (2,), "seeds-2-2"),
    ]


def test_settings_digest_ignores_the_trial_selection_only():
    base = ExperimentConfig()
    more = override(override(override(base, "trials", "7"), "seed", "3"), "conditions", "full")
    assert runner.settings_digest(base, 5) == runner.settings_digest(more, 5)
    assert runner.settings_digest(base, 5) != runner.settings_digest(base, 4)
    assert runner.settings_digest(base, 5) != runner.settings_digest(override(base, "table.gamma", "0.99"), 5)
    # a setting added later is left out of the identity at its default, and only there
    from mpen.experiments.runner.rundir import LATER_DEFAULTS, trial_settings

    assert LATER_DEFAULTS["mpc"] == base.to_dict()["mpc"] and "mpc" not in trial_settings(base)
    assert trial_settings(override(base, "mpc.rounds", "2"))["mpc"]["rounds"] == 2


def test_run_dir_layout_and_trial_files(reference):
    doc = results(reference)
    assert doc["chunk"] == 2
    run = json.loads((reference / "run.json").read_text())
    assert run["format"] == "mpen-run" and run["config"] == doc["config"] and run["chunk"] == 2
    for cond in ("full", "observed"):
        names = sorted(p.name for p in (reference / "trials" / cond).iterdir())
        assert names == ["seeds-0-1.json", "seeds-2-2.json"]
        part = json.loads((reference / "trials" / cond / "seeds-0-1.json").read_text())
        assert part["seeds"] == [0, 1] and part["condition"] == cond
        assert part["trials"] == doc["conditions"][cond]["trials"][:2]
        assert part["seconds"] > 0
    assert set(doc["wall_seconds"]) == {"full", "observed"}


# -------------------------------------------------------------------------------------------------------
# same results whatever runs the tasks


@pytest.mark.slow
def test_worker_processes_give_the_same_results(reference, tmp_path):
    out = tmp_path / "w2"
    res = ok(invoke(*REF_FULL, "--workers", "2", "--out", out))
    assert "on local, 2 workers" in " ".join(res.stderr.split())
    doc, ref = results(out), results(reference)
    assert doc["conditions"]["full"] == ref["conditions"]["full"]
    assert {k: v for k, v in doc["config"].items() if k != "conditions"} == {
        k: v for k, v in ref["config"].items() if k != "conditions"
    }


@pytest.mark.heavy
def test_ray_gives_the_same_results(reference, tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    out = tmp_path / "ray"
    res = ok(invoke(*REF_FULL, "--executor", "ray", "--workers", "2", "--out", out))
    assert "on ray, 2 workers" in " ".join(res.stderr.split())
    assert results(out)["conditions"]["full"] == results(reference)["conditions"]["full"]


def test_table_conditions_do_not_depend_on_chunking(reference, tmp_path):
    """The table conditions are exactly independent of their batch partners, so any chunk gives the same
    trials (only the recorded chunk differs)."""
    out = tmp_path / "c1"
    args = ["reproduce", "--conditions", "full,observed", "--trials", "3", "--chunk", "1", *TINY]
    ok(invoke(*args, "--workers", "1", "--out", out))
    a, b = results(out), results(reference)
    assert a["chunk"] == 1 and b["chunk"] == 2
    assert a["conditions"] == b["conditions"]


@pytest.mark.heavy
def test_mpen_trials_independent_of_partners_to_rounding_and_exact_across_processes():
    """The MPEN condition: a trial's curve does not depend on its batch partners, its training agrees to
    float rounding only (why the runner fixes the chunks); the same chunk in a worker process (spawned, as
    the local executor runs it) gives bitwise the same result as in this process."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    cfg = ExperimentConfig()
    for key, value in {
        "protocol.budget": "1000",
        "protocol.eval_runs": "2",
        "protocol.eval_cap": "200",
        "mpen.transitions": "1500",
        "mpen.training.max_epochs": "3",
    }.items():
        cfg = override(cfg, key, value)
    both = runner.run_task(cfg, "mpen", (0, 1), None)["trials"]
    alone = runner.run_task(cfg, "mpen", (0,), None)["trials"]
    a, b = both[0], alone[0]
    assert a["seed"] == b["seed"] == 0
    assert a["curve"] == b["curve"]
    assert a["mpen"]["best_epoch"] == b["mpen"]["best_epoch"]
    np.testing.assert_allclose(a["mpen"]["val_loss"], b["mpen"]["val_loss"], rtol=1e-6)
    assert both[0]["mpen"]["val_loss"] != both[1]["mpen"]["val_loss"]  # two different networks
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        there = pool.submit(runner.run_task, cfg, "mpen", (0,), None).result()["trials"]
    assert there == alone


# -------------------------------------------------------------------------------------------------------
# resuming, refusing


def test_rerun_skips_finished_tasks(ref_copy, reference):
    (ref_copy / "trials" / "observed" / "seeds-2-2.json").unlink()
    (ref_copy / "results.json").unlink()
    res = ok(invoke(*REF, "--workers", "1", "--out", ref_copy))
    assert "3 of 4 tasks already finished; running 1" in " ".join(res.stderr.split())
    assert without_wall_clock(results(ref_copy)) == without_wall_clock(results(reference))
    again = ok(invoke(*REF, "--workers", "1", "--out", ref_copy))
    assert "4 of 4 tasks already finished; running 0" in " ".join(again.stderr.split())
    assert without_wall_clock(results(ref_copy)) == without_wall_clock(results(reference))


def test_torn_or_foreign_trial_files_are_recomputed(ref_copy, reference):
    path = ref_copy / "trials" / "full" / "seeds-0-1.json"
    path.write_text(path.read_text()[:100])  # as if written without the atomic rename
    (ref_copy / "trials" / "full" / ".seeds-0-1.json.tmp123").write_text("{")  # a killed write's temporary
    res = ok(invoke(*REF, "--workers", "1", "--out", ref_copy))
    assert "3 of 4 tasks already finished" in " ".join(res.stderr.split())
    assert not list((ref_copy / "trials" / "full").glob(".seeds-*"))
    assert without_wall_clock(results(ref_copy)) == without_wall_clock(results(reference))


def test_more_trials_reuse_the_finished_chunks(ref_copy, reference):
    res = ok(invoke(*REF, "--trials", "4", "--workers", "1", "--out", ref_copy))
    # chunks (0, 1) are reused; (2, 3) replace (2,): a chunk is a vmapped batch, part of a trial's identity
    assert "2 of 4 tasks already finished; running 2" in " ".join(res.stderr.split())
    doc, ref = results(ref_copy), results(reference)
    assert doc["config"]["trials"] == 4
    for cond in ("full", "observed"):
        assert [t["seed"] for t in doc["conditions"][cond]["trials"]] == [0, 1, 2, 3]
        for seed in (0, 1, 2):  # and the table conditions are partner-independent anyway
            assert trials_by_seed(doc, cond)[seed] == trials_by_seed(ref, cond)[seed]


def test_changed_settings_refused_unless_overwrite(ref_copy):
    before = {p: p.read_bytes() for p in ref_copy.rglob("*") if p.is_file()}
    res = invoke(*REF, "--workers", "1", "--set", "table.gamma=0.99", "--out", ref_copy)
    assert res.exit_code == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpen: error: ")
    assert "table.gamma" in lines[0] and "--overwrite" in lines[0]
    assert {p: p.read_bytes() for p in ref_copy.rglob("*") if p.is_file()} == before
    ok(invoke(*REF, "--workers", "1", "--set", "table.gamma=0.99", "--overwrite", "--out", ref_copy))
    doc = results(ref_copy)
    assert doc["config"]["table"]["gamma"] == 0.99
    assert json.loads((ref_copy / "run.json").read_text())["config"]["table"]["gamma"] == 0.99


def test_settings_for_one_condition_change_that_condition_only(ref_copy, reference, tmp_path):
    """``--set observed:KEY=V``: observed's trials are those of a run with ``--set KEY=V``, full's are the
    reference's, results.json names what observed ran with, and a directory without it is not resumed."""
    one = ["reproduce", "--conditions", "full,observed", "--trials", "1", *TINY, "--workers", "1"]
    scoped = ok(invoke(*one, "--set", "observed:table.gamma=0.5", "--out", tmp_path / "scoped"))
    assert scoped.exit_code == 0
    ok(invoke(*one, "--set", "table.gamma=0.5", "--out", tmp_path / "global"))
    doc, glob, ref = results(tmp_path / "scoped"), results(tmp_path / "global"), results(reference)
    assert doc["conditions"]["observed"]["trials"] == glob["conditions"]["observed"]["trials"]
    assert trials_by_seed(doc, "observed")[0] != trials_by_seed(ref, "observed")[0]
    assert trials_by_seed(doc, "full")[0] == trials_by_seed(ref, "full")[0]
    assert doc["conditions"]["observed"]["settings"] == {"table.gamma": "0.5"}
    assert "settings" not in doc["conditions"]["full"]
    assert doc["config"]["condition_sets"] == [["observed", "table.gamma", "0.5"]]
    res = invoke(*REF, "--workers", "1", "--set", "observed:table.gamma=0.5", "--out", ref_copy)
    assert res.exit_code == 2 and "condition_sets" in res.stderr
    run = json.loads((ref_copy / "run.json").read_text())
    del run["config"]["condition_sets"]  # a run directory from before the setting existed is resumed
    for later in ("vote", "explore_cap", "q_snapshots"):  # likewise later settings at their defaults
        del run["config"]["protocol"][later]
    del run["config"]["mpc"]  # a whole section added later
    (ref_copy / "run.json").write_text(json.dumps(run))
    again = ok(invoke(*REF, "--workers", "1", "--out", ref_copy))
    assert "4 of 4 tasks already finished" in " ".join(again.stderr.split())


def test_directory_of_something_else_refused(tmp_path):
    out = tmp_path / "other"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    res = invoke(*REF, "--workers", "1", "--out", out)
    assert res.exit_code == 2
    assert "run.json" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        (["--executor", "spark"], "--executor"),
        (["--chunk", "0"], "--chunk"),
        (["--grid", "table.gamma"], "--grid"),
        (["--grid", "table.nope=1,2"], "nope"),
        (["--grid", "table.gamma=0.9,x"], "table.gamma"),
        (["--grid", "conditions=full,bogus"], "bogus"),
        (["--sweep", "missing.toml"], "not found"),
    ],
)
def test_bad_runner_options_exit_2(tmp_path, extra, expect, monkeypatch):
    monkeypatch.setattr(runner.driver, "run_many", lambda *a, **k: pytest.fail("must not run"))
    out = tmp_path / "out"
    res = invoke(*REF, "--out", out, *extra)
    assert res.exit_code == 2, (res.stdout, res.stderr, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpen: error: ") and expect in lines[0]
    assert not out.exists()


# -------------------------------------------------------------------------------------------------------
# a run killed with SIGKILL


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_sigkill_loses_only_the_tasks_in_flight(reference, tmp_path):
    out = tmp_path / "killed"
    args = ["reproduce", "--conditions", "full", "--trials", "6", "--chunk", "1", *TINY, "--out", str(out)]
    log = (tmp_path / "log.txt").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpen.cli", *args, "--workers", "2"], stdout=log, stderr=subprocess.STDOUT
    )
    workers: set[int] = set()
    deadline = time.monotonic() + 240
    while not list((out / "trials" / "full").glob("seeds-*.json")):
        assert proc.poll() is None, (tmp_path / "log.txt").read_text()
        assert time.monotonic() < deadline, "no trial finished in time"
        workers |= _children(proc.pid)
        time.sleep(0.02)
    workers |= _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted((out / "trials" / "full").glob("seeds-*.json"))
    assert 1 <= len(done) < 6
    assert not (out / "results.json").exists()
    for p in done:
        assert json.loads(p.read_text())["format"] == "mpen-trials"  # every file whole
    # the worker processes leave with their parent
    workers.discard(proc.pid)
    assert workers, "the run had no worker processes"
    deadline = time.monotonic() + 20
    while any(_running(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_running(w) for w in workers)
    # the same command again: only the missing trials run, and the result is that of an uninterrupted run
    n_done = len(list((out / "trials" / "full").glob("seeds-*.json")))
    res = ok(invoke(*args, "--workers", "1"))
    assert f"{n_done} of 6 tasks already finished; running {6 - n_done}" in " ".join(res.stderr.split())
    doc, ref = results(out), results(reference)
    assert [t["seed"] for t in doc["conditions"]["full"]["trials"]] == list(range(6))
    for seed in (0, 1, 2):
        assert trials_by_seed(doc, "full")[seed] == trials_by_seed(ref, "full")[seed]


# -------------------------------------------------------------------------------------------------------
# sweeps


def test_sweep_grid_one_table_across_runs(reference, tmp_path):
    out = tmp_path / "sweep"
    args = ["reproduce", "--conditions", "full", "--trials", "2", "--chunk", "2", *TINY, "--workers", "1"]
    res = ok(invoke(*args, "--grid", "table.gamma=0.9,0.99", "--out", out))
    names = ["table.gamma=0.9", "table.gamma=0.99"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == names
    import csv

    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert [(r["run"], r["table.gamma"], r["condition"], r["trials"]) for r in rows] == [
        (names[0], "0.9", "full", "2"),
        (names[1], "0.99", "full", "2"),
    ]
    md = (out / "sweep.md").read_text().splitlines()
    assert md[0].startswith("| table.gamma | condition |") and len(md) == 4
    assert "| 0.99 | full |" in md[3] and "| 0.99 | full |" in res.stdout
    for name, gamma in zip(names, (0.9, 0.99), strict=True):
        doc = results(out / name)
        assert doc["config"]["table"]["gamma"] == gamma
        late = [
            np.mean([p["balanced_mean"] for p in t["curve"][-10:]])
            for t in doc["conditions"]["full"]["trials"]
        ]
        assert float(rows[names.index(name)]["late_balanced_mean"]) == pytest.approx(np.mean(late))
    # the default point is the reference run's full condition (same settings and chunk)
    assert results(out / names[0])["conditions"]["full"] == {
        "trials": results(reference)["conditions"]["full"]["trials"][:2]
    }
    assert results(out / names[1])["conditions"] != results(out / names[0])["conditions"]
    # a sweep is resumable like a run: nothing left to do
    again = ok(invoke(*args, "--grid", "table.gamma=0.9,0.99", "--out", out))
    assert "2 of 2 tasks already finished; running 0" in " ".join(again.stderr.split())


def test_sweep_file_with_settings_and_grid(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(
        '[set]\n"protocol.eval_cap" = 250\n\n[grid]\n"table.min_count" = [2, 5]\n'
        '"conditions" = [["full"], ["observed"]]\n'
    )
    out = tmp_path / "sweep"
    ok(invoke("reproduce", "--trials", "1", *TINY, "--workers", "1", "--sweep", sweep, "--out", out))
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    got = [(r["table.min_count"], r["conditions"], r["condition"], r["cap"]) for r in rows]
    assert got == [
        ("2", "full", "full", 250),
        ("2", "observed", "observed", 250),
        ("5", "full", "full", 250),
        ("5", "observed", "observed", 250),
    ]
    assert (out / "table.min_count=5_conditions=observed" / "results.json").exists()


def test_grid_points_and_names():
    grid = runner.parse_grid(["a.b=1,2", "c=x"])
    assert runner.grid_points(grid) == [{"a.b": "1", "c": "x"}, {"a.b": "2", "c": "x"}]
    assert runner.point_name({"a.b": "1", "c": "x/y z"}) == "a.b=1_c=x-y-z"
    with pytest.raises(ValueError, match="twice"):
        runner.parse_grid(["a=1", "a=2"])


def test_named_points_need_not_form_a_grid(reference, tmp_path):
    """studies/tools/study.py's variants: points of overrides by name, one table with a column per key."""
    study = load_script("studies/tools/study.py")
    points = dict(map(study.parse_variant, ["default", "strict:table.min_count=9,table.gamma=0.95"]))
    assert points == {"default": {}, "strict": {"table.min_count": "9", "table.gamma": "0.95"}}
    base = ExperimentConfig()
    for item in ("conditions=full", "trials=2", "protocol.budget=2000", "protocol.eval_runs=2"):
        base = override(base, *item.split("="))
    base = override(base, "protocol.eval_cap", "300")
    rows = runner.run_points(base, points, tmp_path / "s", workers=1, chunk=2)
    assert [(r["run"], r["table.min_count"], r["table.gamma"]) for r in rows] == [
        ("default", "", ""),
        ("strict", "9", "0.95"),
    ]
    md = (tmp_path / "s" / "sweep.md").read_text().splitlines()
    assert md[0].startswith("| run | table.min_count | table.gamma | condition |")
    assert results(tmp_path / "s" / "default")["conditions"]["full"] == {
        "trials": results(reference)["conditions"]["full"]["trials"][:2]
    }
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["points"] == points
