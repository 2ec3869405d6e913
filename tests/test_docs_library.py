"""docs/library.md stays honest: every ```python block parses, every mpen name it imports or uses exists,
every call of an mpen function or class it imports binds to that callable's signature, and its planner
table names each stage's settings class. Nothing is run (importing mpen modules only)."""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

from mpen.stages import STAGES

PAGE = Path(__file__).parents[1] / "docs" / "library.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", flags=re.S | re.M)


def blocks(page: Path = PAGE) -> list[str]:
    """The ```python blocks of a manual page."""
    return BLOCK.findall(page.read_text())


def resolve(dotted: str) -> object:
    """The object a dotted mpen name refers to: attributes, or submodules where there is no attribute."""
    parts = dotted.split(".")
    obj = importlib.import_module(parts[0])
    for i, part in enumerate(parts[1:], start=2):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            obj = importlib.import_module(".".join(parts[:i]))  # ModuleNotFoundError: not a name either
    return obj


def dotted_name(node: ast.expr) -> list[str] | None:
    """``a.b.c`` as ["a", "b", "c"]; None for anything but names and attributes."""
    if isinstance(node, ast.Name):
        return [node.id]
    if isinstance(node, ast.Attribute):
        inner = dotted_name(node.value)
        return None if inner is None else [*inner, node.attr]
    return None


def mpen_names(tree: ast.Module, before: dict[str, str] | None = None) -> tuple[dict[str, str], set[str]]:
    """The local names bound to mpen objects (local -> dotted; ``before``: those of the earlier blocks, as
    the page reads as one session), and every dotted mpen name the block uses."""
    bound: dict[str, str] = dict(before or {})
    used: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "mpen":
            for alias in node.names:
                bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
                used.add(f"{node.module}.{alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "mpen":
                    bound[alias.asname or alias.name.split(".")[0]] = (
                        alias.name if alias.asname else alias.name.split(".")[0]
                    )
                    used.add(alias.name)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            parts = dotted_name(node)
            if parts and parts[0] in bound:
                used.add(".".join([bound[parts[0]], *parts[1:]]))
    return bound, used


def session(n: int, page: Path = PAGE) -> tuple[ast.Module, dict[str, str], set[str]]:
    """Block ``n`` of ``page`` parsed, the mpen names bound up to and in it, and the mpen names it uses (the
    page reads as one session: names imported in a block stay bound in the later ones)."""
    before: dict[str, str] = {}
    for source in blocks(page)[:n]:
        before, _ = mpen_names(ast.parse(source), before)
    tree = ast.parse(blocks(page)[n])  # SyntaxError names the line
    bound, used = mpen_names(tree, before)
    return tree, bound, used


def test_the_page_has_python_blocks():
    assert len(blocks()) >= 8


def missing_names(used: set[str]) -> list[str]:
    """The mpen names of ``used`` that do not exist."""
    missing = []
    for name in sorted(used):
        try:
            resolve(name)
        except (AttributeError, ImportError):
            missing.append(name)
    return missing


def unfit_calls(tree: ast.Module, bound: dict[str, str]) -> list[str]:
    """The calls of mpen callables in ``tree`` whose arguments their signature does not take."""
    bad = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        parts = dotted_name(node.func)
        if not parts or parts[0] not in bound:
            continue
        if any(isinstance(a, ast.Starred) for a in node.args) or any(k.arg is None for k in node.keywords):
            continue
        try:
            target = resolve(".".join([bound[parts[0]], *parts[1:]]))
        except (AttributeError, ImportError):  # reported by missing_names
            continue
        if not callable(target) or inspect.ismodule(target):
            continue
        try:
            signature = inspect.signature(target)
        except (TypeError, ValueError):  # a builtin without a signature
            continue
        try:
            signature.bind(*node.args, **{k.arg: k.value for k in node.keywords})
        except TypeError as e:
            bad.append(f"line {node.lineno}: {ast.unparse(node)} ({e})")
    return bad


@pytest.mark.parametrize("n", range(len(blocks())))
def test_block_parses_and_its_mpen_names_exist(n):
    _, _, used = session(n)
    missing = missing_names(used)
    assert not missing, f"block {n} uses names that do not exist: {missing}"


@pytest.mark.parametrize("n", range(len(blocks())))
def test_block_calls_match_signatures(n):
    """A call of an mpen callable passes arguments its signature takes (no invented keywords)."""
    tree, bound, _ = session(n)
    bad = unfit_calls(tree, bound)
    assert not bad, f"block {n}: calls that do not fit: {bad}"


def test_planner_table_names_every_stage_and_its_settings():
    text = PAGE.read_text()
    for stage in STAGES.values():
        assert f"`{stage.name}`" in text, stage.name
        assert f"`{stage.settings_type}`" in text, stage.settings_type
        for variant in stage.variants:
            assert f"`{variant}`" in text, variant
