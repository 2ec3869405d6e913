"""Planners: from a trained MPEN and a file of transitions to a deployable :class:`mpen.deploy.policy.Policy`.

    policy = plan(model, data)                           # grid + counted model + policy iteration
    policy = plan(model, data, "quantile")               # the same on an equal-frequency grid
    policy = plan(model, data, "nfq", NFQConfig(gamma=0.99), seed=0)   # fitted Q iteration
    policy = plan(model, data, "rcnn")                   # a policy trained through the MPEN
    policy = plan(model, data, "mpc")                    # plans scored through the MPEN at every step
    policy = plan(model, data, "lqr")                    # a linear regulator on the recalled state

:data:`PLANNERS` is the table `mpen plan --method` reads: one :class:`Planner` line per planner, each
pointing at its RL stage's module (:mod:`mpen.stages`), which defines ``Settings`` (a dataclass) and
``plan(model, data, settings, seed)``. The table imports no stage module (and so no JAX) until one plans.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import import_module
from types import ModuleType
from typing import TYPE_CHECKING, Any

from mpen.deploy.limits import check_memory

if TYPE_CHECKING:
    from mpen.data.io import Dataset
    from mpen.deploy.policy import Policy
    from mpen.models.checkpoint import MPENModel


@dataclass(frozen=True)
class Planner:
    """One planner: its name for ``--method``, its module, and the settings `mpen plan` may set."""

    name: str
    module: str  # its stage (mpen.stages.<module>): Settings and plan(model, data, settings, seed, progress[,
    # action_set])
    description: str
    options: tuple[str, ...]  # Settings fields that `mpen plan` takes as options (--gamma, --bins, ...)
    defaults: Mapping[str, Any] = field(default_factory=dict)  # Settings fields set unless given
    variants: tuple[str, ...] = ()  # other --method names that select it, each setting Settings.method
    work: tuple[str, str] | None = None  # (Settings field, unit) that progress(done, total) counts
    # it learns from the rewards of the log's transitions, so a log whose planning rows carry one reward and
    # no failure is refused before it plans (mpen.data.failures.check_reward_signal)
    needs_rewards: bool = False

    def load(self) -> ModuleType:
        return import_module(f"mpen.stages.{self.module}")

    def settings(self, **given: Any) -> Any:
        """Its Settings: the defaults of this table, then ``given``."""
        return self.load().Settings(**{**self.defaults, **given})


def index(planners: Iterable[Planner]) -> dict[str, Planner]:
    """Planners by name; names and variants must be unique."""
    out: dict[str, Planner] = {}
    for p in planners:
        for name in (p.name, *p.variants):
            if name in out or any(name in q.variants for q in out.values()):
                raise ValueError(f"two planners are called {name!r}")
        out[p.name] = p
    return out


# fmt: off
PLANNERS: dict[str, Planner] = index([
    Planner("table", "table", "grid on the recalled states, counted model, policy iteration",
            ("gamma", "bins", "min_count", "failure_prior"),
            variants=("fixed", "uniform", "sigma", "quantile"),  # the grid's rule (TableConfig.method)
            needs_rewards=True),
    Planner("nfq", "nfq", "neural fitted Q iteration on the continuous recalled states",
            ("gamma", "iterations", "steps", "ensemble", "pessimism"), {"iterations": 100},
            work=("iterations", "iteration"), needs_rewards=True),
    Planner("rcnn", "rcnn", "a policy network trained through the MPEN's future network (recurrent control)",
            ("gamma", "horizon", "steps", "pessimism", "members"), work=("steps", "step")),
    Planner("mpc", "mpc", "model-predictive control: candidate plans scored by the MPEN at every step",
            ("gamma", "horizon", "pessimism", "members", "candidates", "rest_action")),
    Planner("lqr", "lqr", "a linear regulator: affine model of the recalled state, LQR on chosen observables",
            ("regulate", "setpoint", "action_values", "action_weight", "deadband", "ridge", "fit_horizon")),
])
# fmt: on


def methods() -> tuple[str, ...]:
    """Every name :func:`plan` takes: planner names and their variants."""
    return tuple(m for p in PLANNERS.values() for m in (p.name, *p.variants))


def cli_methods() -> tuple[str, ...]:
    """The ``mpen plan --method`` choices: a planner's variants where it has them, else its name."""
    return tuple(m for p in PLANNERS.values() for m in (p.variants or (p.name,)))


def resolve(method: str | None) -> tuple[Planner, dict[str, Any]]:
    """The planner a ``--method`` value selects, and the Settings field the value sets (a variant)."""
    method = method or "table"
    if method in PLANNERS:
        return PLANNERS[method], {}
    for p in PLANNERS.values():
        if method in p.variants:
            return p, {"method": method}
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(methods())}")


def plan(
    model: MPENModel,
    data: Dataset,
    method: str = "table",
    settings: Any = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    action_set: Any = None,
    observation: bool = False,
) -> Policy:
    """A deployable policy from ``model`` and ``data`` by planner ``method`` (a name or variant of
    :data:`PLANNERS`) with its ``settings`` (default: the planner's table defaults); ``seed`` fixes the
    networks of nfq and rcnn (same seed, same policy); ``progress(done, total)`` follows their work.
    ``action_set`` (K, A): for a model trained on continuous actions, the actions to choose among (default
    {-1, 0, 1}^A); every planner takes it. ``observation`` (nfq only): the Q network sees the
    current observation beside the recalled state."""
    planner, fixed = resolve(method)
    module = planner.load()
    if settings is None:
        settings = planner.settings(**fixed)
    elif not isinstance(settings, module.Settings):
        raise TypeError(f"method {method!r} takes {module.Settings.__name__}, got {type(settings).__name__}")
    elif any(getattr(settings, k) != v for k, v in fixed.items()):
        raise ValueError(f"method {method!r} contradicts the settings given ({settings})")
    check_memory(
        module.memory(model, data.transitions.n, settings, _count_actions(model, action_set), observation),
        f"planning by {planner.name} on {data.transitions.n:,} rows",
        module.MEMORY_HINT,
    )
    extra: dict[str, Any] = {} if action_set is None else {"action_set": action_set}
    if observation:
        if planner.name != "nfq":
            raise ValueError(f"--method {method} cannot give its controller the observation (nfq can)")
        extra["observation"] = True
    return module.plan(model, data, settings, seed, progress, **extra)


def _count_actions(model: MPENModel, action_set: Any) -> int:
    """The controller's number of actions: the model's labels, the action set's size, or the default set's
    (3 levels per action dimension)."""
    if action_set is not None:
        return len(action_set)
    if model.discrete:
        return len(model.action_labels)
    return 3**model.config.action_dim


__all__ = ["PLANNERS", "Planner", "cli_methods", "index", "methods", "plan", "resolve"]
