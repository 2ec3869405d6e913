"""studies/tools/report.py: a result table with its command, seeds and commit from a tiny run's own files,
saved
as docs/results/NAME.json and refreshed into a page between markers."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from conftest import load_script
from typer.testing import CliRunner

from mpen.cli import app

report = load_script("studies/tools/report.py")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A tiny run as `mpen reproduce ...` makes it (in this process; sys.argv as the command line has it)."""
    out = tmp_path_factory.mktemp("report") / "tiny"
    # the shapes of test_provenance's run (compiled once per test session)
    args = ["reproduce", "--conditions", "full", "--trials", "1", "--budget", "2000", "--eval-runs", "2"]
    args += ["--set", "protocol.eval_cap=300", "--workers", "1", "--out", str(out)]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["/venv/bin/mpen", *args])
        res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.stderr
    return out


def test_table_from_the_runs_files(run_dir):
    doc = report.collect(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert doc["rows"] == summary and doc["command"].startswith("mpen reproduce --conditions full --trials 1")
    text = report.render(doc)
    lines = text.splitlines()
    assert lines[0].startswith(
        "| condition | trials solved | median transitions to solve | solved at the end | kept solved "
        "| final mean |"
    )
    full = next(line for line in lines if line.startswith("| full |"))
    row = summary[0]
    assert f"| {round(row['solved_fraction'])} of 1 |" in full
    assert f"| {row['late_balanced_mean']:,.0f} |" in full and f"{row['late_runs_at_cap']:.1%}" in full
    where = lines[-1]
    assert "`mpen reproduce --conditions full --trials 1" in where and "; seed 0;" in where
    git = json.loads((run_dir / "run.json").read_text())["provenance"]["git"]
    assert (git["commit"][:10] in where) if git else ("commit not recorded" in where)


def test_save_and_refresh_a_page(run_dir, tmp_path):
    results = tmp_path / "results"
    path = report.save(run_dir, "tiny", results)
    saved = json.loads(path.read_text())
    assert set(saved) >= {"rows", "config", "provenance", "command", "wall_seconds"}
    page = tmp_path / "page.md"
    before = "# Page\n\nText before.\n\n<!-- table: tiny -->\nold table\n<!-- /table -->\n\nbetween\n"
    other = "<!-- table: later -->\nhand-made\n<!-- /table -->\nafter\n"
    page.write_text(before + other)
    assert report.refresh(page, results) == ["later"]
    text = page.read_text()
    assert text.startswith("# Page\n\nText before.\n\n<!-- table: tiny -->\n| condition |")
    assert report.render(saved) + "<!-- /table -->\n\nbetween\n" + other in text
    assert "old table" not in text
    report.refresh(page)  # by default from the page's own results/ folder (here the same)
    assert page.read_text() == text  # idempotent
    with pytest.raises(report.ReportError, match="later"):
        report.refresh(page, results, strict=True)
    page.write_text("<!-- table: tiny -->\nno end\n")
    with pytest.raises(report.ReportError, match="needs its"):
        report.refresh(page, results)


def test_errors_are_one_line(tmp_path, capsys):
    assert report.main(["table", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("report: error: ") and "run.json not found" in err[0]
    with pytest.raises(report.ReportError, match="table name"):
        report.save(tmp_path, "a/b", tmp_path)
