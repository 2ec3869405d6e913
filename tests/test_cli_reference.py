"""docs/cli.md is what the commands say: regenerated from them, it equals the committed page."""

from __future__ import annotations

from pathlib import Path

from mpen.cli.reference import reference

PAGE = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def test_the_command_reference_is_current():
    text = reference()
    for command in ("mpen fit", "mpen plan", "mpen reproduce", "mpen claims run"):
        assert f"## `{command}`" in text
    assert "| `--controller <str>` |" in text  # an option with its help
    assert PAGE.read_text() == text, "regenerate it: python -m mpen.cli.reference > docs/cli.md"
