"""The direction of imports inside mpen (docs/architecture.md), read from the source with ast: the user's
path never imports the paper experiment, rl knows neither networks nor the plant, models knows no plant,
envs knows nothing else of mpen, and no two modules import each other (directly or around a circle)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
MODULES = {
    ".".join(p.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__"): p
    for p in (SRC / "mpen").rglob("*.py")
}


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imports(name: str) -> set[str]:
    """The mpen modules ``name`` imports at run time (module level and inside functions; imports only for
    type checkers left out). ``from a import b`` counts as ``a.b`` when that is a module, else ``a``."""
    path = MODULES[name]
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            for a in node.names:
                out.add(f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in out if m == "mpen" or m.startswith("mpen.")}


GRAPH = {name: imports(name) for name in MODULES}


def _under(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _offenders(sources: tuple[str, ...], forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    return {
        m: sorted(d for d in deps if _under(d, forbidden))
        for m, deps in GRAPH.items()
        if _under(m, sources) and any(_under(d, forbidden) for d in deps)
    }


def test_the_graph_was_read():
    assert "mpen.experiments.conditions.base" in GRAPH["mpen.experiments.conditions.raw"]
    assert "mpen.rl.table" in GRAPH["mpen.stages.table"]
    assert "mpen.stages" in GRAPH["mpen.experiments.agent"]
    assert "mpen.models.checkpoint" in GRAPH["mpen.models.recall"]
    assert "mpen.experiments.config" not in GRAPH["mpen.experiments.conditions.raw"]  # type checking only


USER_PATH = ("mpen.pipeline", "mpen.planners", "mpen.stages", "mpen.deploy", "mpen.wrappers")
USER_PATH += ("mpen.fit_config", "mpen.plan_config")
BELOW = ("mpen.rl", "mpen.models", "mpen.data", "mpen.envs", "mpen.registration")


@pytest.mark.parametrize(
    ("sources", "forbidden"),
    [
        (USER_PATH + BELOW, ("mpen.experiments", "mpen.cli")),
        (
            ("mpen.rl",),
            ("mpen.models", "mpen.envs", "mpen.data", "mpen.pipeline", "mpen.planners", "mpen.stages"),
        ),
        (
            ("mpen.models",),
            ("mpen.envs", "mpen.pipeline", "mpen.planners", "mpen.stages", "mpen.deploy.policy"),
        ),
        (
            ("mpen.data",),
            ("mpen.models", "mpen.pipeline", "mpen.planners", "mpen.stages", "mpen.deploy.policy"),
        ),
        (
            ("mpen.deploy",),
            ("mpen.models", "mpen.data", "mpen.envs", "mpen.pipeline", "mpen.planners", "mpen.stages"),
        ),
    ],
    ids=["user-path-not-experiments", "rl", "models", "data", "deployable-policy"],
)
def test_imports_point_one_way(sources, forbidden):
    assert _offenders(sources, forbidden) == {}


def test_envs_know_nothing_else_of_mpen():
    outside = {
        m: sorted(d for d in deps if not _under(d, ("mpen.envs", "mpen.registration")))
        for m, deps in GRAPH.items()
        if _under(m, ("mpen.envs",))
    }
    assert {m: d for m, d in outside.items() if d} == {}


def test_no_import_circle():
    """Depth-first search for a cycle in the module graph (the package __init__ a submodule implies does
    not count: it is not an import of the submodule's own)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH.get(m, ())):
            if d not in GRAPH:
                continue
            if state.get(d) == 1:
                return [*stack[stack.index(d) :], d]
            if d not in state and (cycle := dfs(d)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(GRAPH):
        if m not in state:
            cycle = dfs(m)
            assert cycle is None, " -> ".join(cycle)


SETTINGS = (
    "mpen.experiments.config",
    "mpen.experiments.settings",
    "mpen.models.settings",
    "mpen.fit_config",
    "mpen.rl.settings",
    "mpen.stages",
    "mpen.stages.settings",
    "mpen.planners",
    "mpen.cli",
)


def test_the_settings_layer_loads_no_jax():
    """Every setting of a run, its validation and its dotted keys, without JAX: importing the settings
    modules, building the default configuration and overriding a key load neither JAX nor a network."""
    code = (
        "import sys\n"
        f"for m in {SETTINGS!r}: __import__(m)\n"
        "from mpen.experiments.config import ExperimentConfig, override\n"
        "cfg = override(ExperimentConfig(), 'mpen.network.hidden_dim', '24')\n"
        "cfg.to_dict()\n"
        "from mpen.fit_config import FitConfig\n"
        "fit = FitConfig(preset='plant', restarts=2)\n"
        "fit.with_sets([('training.max_epochs', '5'), ('network.past', '4')])\n"
        "from mpen.plan_config import PlanConfig\n"
        "PlanConfig(method='nfq', preset='recommended').planner_settings()\n"
        "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'optax'))))\n"
    )
    run = [sys.executable, "-c", code]
    out = subprocess.run(run, capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
