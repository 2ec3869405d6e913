"""studies/tools/compare.py: one table across runs, with the commit of each run beside it."""

from __future__ import annotations

import sys

from conftest import ROOT, load_script

compare = load_script("studies/tools/compare.py")
RUN = ROOT / "claims" / "results" / "efficient-solves" / "run"


def test_the_table_names_each_runs_commit_from_its_run_json(tmp_path, monkeypatch):
    out = tmp_path / "cmp"
    args = [f"regulator={RUN / 'results.json'}:mpen-lqr", f"true state={RUN / 'results.json'}:full-lqr"]
    monkeypatch.setattr(sys, "argv", ["compare.py", "--out", str(out), *args])
    compare.main()
    lines = out.with_suffix(".md").read_text().splitlines()
    assert lines[2].startswith("| regulator | 25 of 25 |") and lines[3].startswith(
        "| true state | 25 of 25 |"
    )
    assert lines[-1].endswith("runs at commit 71571f5e82 (regulator, true state).")
    assert out.with_suffix(".csv").exists() and out.with_suffix(".png").stat().st_size > 0


def test_a_run_without_run_json_says_its_commit_is_not_recorded(tmp_path):
    (tmp_path / "results.json").write_text("{}")
    assert compare.run_commit(str(tmp_path / "results.json")) == "not recorded"
