"""docs/deployment.md stays honest: every ```python block parses, every mpen name it uses exists and every
call of an mpen callable binds to its signature (the checks of test_docs_library.py, on this page), and
every option of an `mpen` command in its ```bash blocks is one that command has (docs/cli.md, which is
generated from the commands). Nothing is run."""

from __future__ import annotations

import ast
import re
import shlex
from pathlib import Path

import pytest
import test_docs_library as library

DOCS = Path(__file__).parents[1] / "docs"
PAGE = DOCS / "deployment.md"
BASH = re.compile(r"^```bash\n(.*?)^```", flags=re.S | re.M)


def blocks() -> list[str]:
    return library.blocks(PAGE)


def session(n: int) -> tuple[ast.Module, dict[str, str], set[str]]:
    return library.session(n, PAGE)


def test_the_page_has_python_and_bash_blocks():
    assert len(blocks()) >= 1
    assert len(BASH.findall(PAGE.read_text())) >= 1


@pytest.mark.parametrize("n", range(len(blocks())))
def test_block_mpen_names_exist_and_calls_bind(n):
    tree, bound, used = session(n)
    missing = library.missing_names(used)
    assert not missing, f"block {n} uses names that do not exist: {missing}"
    bad = library.unfit_calls(tree, bound)
    assert not bad, f"block {n}: calls that do not fit: {bad}"


def cli_options() -> dict[str, set[str]]:
    """Every command of docs/cli.md ("plan", "evaluate-policy", ...) and its options (both names of flags)."""
    out: dict[str, set[str]] = {}
    for section in re.split(r"^## ", (DOCS / "cli.md").read_text(), flags=re.M)[1:]:
        head = re.match(r"`mpen ([\w -]+)`", section)
        if head:
            cells = re.findall(r"^\| `(.*?)`", section, flags=re.M)  # the option column of its table
            out[head.group(1)] = set(re.findall(r"--[\w-]+", " ".join(cells)))
    return out


def test_bash_commands_use_options_their_command_has():
    known = cli_options()
    assert "--incumbent" in known["plan"]  # the table was read
    bad = []
    for block in BASH.findall(PAGE.read_text()):
        for line in block.splitlines():
            words = shlex.split(line, comments=True)
            if len(words) < 2 or words[0] != "mpen":
                continue
            options = {w.split("=")[0] for w in words[2:] if w.startswith("--")}
            bad += [f"mpen {words[1]} {o}" for o in sorted(options - known.get(words[1], set()))]
    assert not bad, f"options the commands do not have: {bad}"
