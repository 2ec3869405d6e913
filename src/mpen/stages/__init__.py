"""The RL stages: one module per method that turns states into actions, each holding all of it in one place.

A stage module (``mpen.stages.<name>``) defines:

- ``Settings``: its settings dataclass (from the settings layer, which loads no JAX: ``Stage.settings_type``
  names it, so that `mpen plan` lists its options without loading the stage);
- ``plan(model, data, settings, seed, progress)``: offline, a deployable :class:`mpen.deploy.policy.Policy`
  from a trained MPEN and a file of transitions (with ``memory`` and ``MEMORY_HINT`` for the size check);
- ``act(agent, x)``: online, under JAX, the greedy action of the agent's controller arrays for features x;
- ``online(settings...)``: online, the re-planning of the protocol's loop (its ``Online``, on the interface of
  :mod:`mpen.stages.online`); the rounds stages (rcnn, mpc) are re-planned by the condition's networks
  (:class:`mpen.stages.online.RoundsStage`) instead.

:data:`STAGES` is the registry, one :class:`Stage` line per stage: its name (``mpen plan --method``), the
name of its controller in the online agent (``AgentSpec.controller``), its settings class and the fields
`mpen plan` offers as options. ``mpen plan`` (:mod:`mpen.planners`, whose ``PLANNERS`` it is) and the
conditions of ``mpen reproduce`` (:mod:`mpen.experiments.conditions`, each naming its stage) read it. This
module imports no stage (and so no JAX) until one is used.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import import_module
from types import ModuleType
from typing import Any


@dataclass(frozen=True)
class Stage:
    """One RL stage: its name (its module ``mpen.stages.<name>`` and its ``--method``), its online
    controller's name, its settings, and what `mpen plan` offers of them."""

    name: str
    controller: str  # AgentSpec.controller: the online agent acts by this stage's act()
    settings_type: str  # "module:Class" of its Settings, in the settings layer (importable without JAX)
    description: str
    options: tuple[str, ...]  # Settings fields that `mpen plan` takes as options (--gamma, --bins, ...)
    defaults: Mapping[str, Any] = field(default_factory=dict)  # Settings fields `mpen plan` sets unless given
    variants: tuple[str, ...] = ()  # other --method names that select it, each setting Settings.method
    work: tuple[str, str] | None = None  # (Settings field, unit) that progress(done, total) counts
    # it learns from the rewards of the log's transitions, so a log whose planning rows carry one reward and
    # no failure is refused before it plans (mpen.data.failures.check_reward_signal)
    needs_rewards: bool = False

    def load(self) -> ModuleType:
        return import_module(f"mpen.stages.{self.name}")

    def settings_class(self) -> type:
        """Its Settings class, without loading the stage (and JAX)."""
        module, _, name = self.settings_type.partition(":")
        return getattr(import_module(module), name)

    def settings(self, **given: Any) -> Any:
        """Its Settings: the defaults of this table, then ``given``."""
        return self.settings_class()(**{**self.defaults, **given})


def index(stages: Iterable[Stage]) -> dict[str, Stage]:
    """Stages by name; names, variants and controller names must be unique."""
    out: dict[str, Stage] = {}
    for s in stages:
        for name in (s.name, *s.variants):
            if name in out or any(name in t.variants for t in out.values()):
                raise ValueError(f"two stages are called {name!r}")
        if any(s.controller == t.controller for t in out.values()):
            raise ValueError(f"two stages act as {s.controller!r}")
        out[s.name] = s
    return out


# fmt: off
STAGES: dict[str, Stage] = index([
    Stage("table", "table", "mpen.rl.settings:TableConfig",
          "grid on the recalled states, counted model, policy iteration",
          ("gamma", "bins", "min_count", "failure_prior"),
          variants=("fixed", "uniform", "sigma", "quantile"),  # the grid's rule (TableConfig.method)
          needs_rewards=True),
    Stage("nfq", "q", "mpen.rl.settings:NFQConfig",
          "neural fitted Q iteration on the continuous recalled states",
          ("gamma", "iterations", "steps", "ensemble", "pessimism"), {"iterations": 100},
          work=("iterations", "iteration"), needs_rewards=True),
    Stage("rcnn", "network", "mpen.models.settings:ControlConfig",
          "a policy network trained through the MPEN's future network (recurrent control)",
          ("gamma", "horizon", "steps", "pessimism", "members"), work=("steps", "step")),
    Stage("mpc", "mpc", "mpen.stages.settings:MPCPlanSettings",
          "model-predictive control: candidate plans scored by the MPEN at every step",
          ("gamma", "horizon", "pessimism", "members", "candidates", "rest_action")),
    Stage("lqr", "linear", "mpen.stages.settings:LQRPlanSettings",
          "a linear regulator: affine model of the recalled state, LQR on chosen observables",
          ("regulate", "setpoint", "action_values", "action_weight", "deadband", "ridge", "fit_horizon")),
])
# fmt: on


def by_controller(controller: str) -> ModuleType:
    """The module of the stage whose online controller is called ``controller``."""
    for s in STAGES.values():
        if s.controller == controller:
            return s.load()
    known = ", ".join(s.controller for s in STAGES.values())
    raise ValueError(f"unknown controller {controller!r}; choose from {known}")


__all__ = ["STAGES", "Stage", "by_controller", "index"]
