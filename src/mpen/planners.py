"""Planners: from a trained MPEN and a file of transitions to a deployable :class:`mpen.deploy.policy.Policy`.

    policy = plan(model, data)                           # grid + counted model + policy iteration
    policy = plan(model, data, "quantile")               # the same on an equal-frequency grid
    policy = plan(model, data, "nfq", NFQConfig(gamma=0.99), seed=0)   # fitted Q iteration
    policy = plan(model, data, "rcnn")                   # a policy trained through the MPEN
    policy = plan(model, data, "mpc")                    # plans scored through the MPEN at every step
    policy = plan(model, data, "lqr")                    # a linear regulator on the recalled state

:data:`PLANNERS` is the table `mpen plan --method` reads: the registry of the RL stages
(:data:`mpen.stages.STAGES`), whose modules define ``Settings`` (a dataclass) and ``plan(model, data,
settings, seed)``. The table imports no stage module (and so no JAX) until one plans.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from mpen.deploy.limits import check_memory
from mpen.stages import STAGES, Stage, index

if TYPE_CHECKING:
    from mpen.data.io import Dataset
    from mpen.deploy.policy import Policy
    from mpen.models.checkpoint import MPENModel


Planner = Stage  # a stage as `mpen plan` sees it: its name, settings and options
PLANNERS: dict[str, Stage] = STAGES  # the stages of mpen.stages, one per --method (and its variants)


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
    {-1, 0, 1}^A); every planner but lqr (discrete actions only) takes it. ``observation`` (nfq only): the
    Q network sees the current observation beside the recalled state."""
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
