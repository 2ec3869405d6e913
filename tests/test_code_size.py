"""The size rule of docs/architecture.md: no function in src/ over 80 lines or over 8 parameters, unless a
``# size:`` comment in the comment block right above its ``def`` (or its decorators) says why."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "mpen"
MAX_LINES = 80
MAX_PARAMS = 8
MARK = "# size:"


def oversized(path: Path, root: Path = SRC.parent) -> list[str]:
    """'file:line name (lines, parameters)' for every unmarked function of ``path`` beyond the limits."""
    text = path.read_text()
    lines = text.splitlines()
    out = []
    for node in ast.walk(ast.parse(text)):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        a = node.args
        params = [*a.posonlyargs, *a.args, *a.kwonlyargs, *filter(None, (a.vararg, a.kwarg))]
        if params and params[0].arg in ("self", "cls"):
            params = params[1:]
        length = node.end_lineno - node.lineno + 1
        if length <= MAX_LINES and len(params) <= MAX_PARAMS:
            continue
        above = min([node.lineno, *(d.lineno for d in node.decorator_list)]) - 2  # the line above, 0-based
        comments = []
        while above >= 0 and lines[above].strip().startswith("#"):  # the comment block right above
            comments.append(lines[above].strip())
            above -= 1
        if any(c.startswith(MARK) for c in comments):
            continue
        rel = path.relative_to(root)
        out.append(f"{rel}:{node.lineno} {node.name} ({length} lines, {len(params)} parameters)")
    return out


def test_functions_are_small_or_say_why():
    found = [f for path in sorted(SRC.rglob("*.py")) for f in oversized(path)]
    assert not found, "split these, or say why above the def with '# size: ...':\n" + "\n".join(found)


def test_the_rule_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    wide = ", ".join(f"a{i}" for i in range(MAX_PARAMS + 1))
    marked = f"{MARK} a reason\ndef ok({wide}):\n    pass\n"
    (tmp_path / "m.py").write_text(f"def long():\n{body}\n\n\ndef wide({wide}):\n    pass\n\n\n{marked}")
    assert [f.split()[1] for f in oversized(tmp_path / "m.py", tmp_path)] == ["long", "wide"]
