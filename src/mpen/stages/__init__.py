"""The RL stages: one module per method that turns states into actions, each holding all of it in one place.

A stage module (``mpen.stages.<name>``) defines:

- ``Settings``: its settings dataclass (from the settings layer, which loads no JAX);
- ``plan(model, data, settings, seed, progress)``: offline, a deployable :class:`mpen.deploy.policy.Policy`
  from a trained MPEN and a file of transitions (with ``memory`` and ``MEMORY_HINT`` for the size check);
- ``act(agent, x)``: online, under JAX, the greedy action of the agent's controller arrays for features x;
- ``Online``: online, the re-planning of the protocol's loop (:mod:`mpen.stages.online`), built by ``online``.

:data:`STAGES` is the registry: a stage's name, its module and the name of its controller in the online
agent (``AgentSpec.controller``). The planner table (:mod:`mpen.planners`) and the conditions
(:mod:`mpen.experiments.conditions`) name a stage of it. This module imports no stage (and so no JAX)
until one is used.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from importlib import import_module
from types import ModuleType


@dataclass(frozen=True)
class Stage:
    """One RL stage: its name (its module, ``mpen.stages.<name>``) and its online controller's name."""

    name: str
    controller: str  # AgentSpec.controller: the online agent acts by this stage's act()
    description: str

    def load(self) -> ModuleType:
        return import_module(f"mpen.stages.{self.name}")


def index(stages: Iterable[Stage]) -> dict[str, Stage]:
    """Stages by name; names and controller names must be unique."""
    out: dict[str, Stage] = {}
    for s in stages:
        if s.name in out or any(s.controller == t.controller for t in out.values()):
            raise ValueError(f"two stages are called {s.name!r} or act as {s.controller!r}")
        out[s.name] = s
    return out


# fmt: off
STAGES: dict[str, Stage] = index([
    Stage("table", "table", "a grid of the state, a counted model, policy iteration (the paper's)"),
    Stage("nfq", "q", "neural fitted Q iteration on the continuous state"),
    Stage("rcnn", "network", "a policy network trained through the MPEN (recurrent control)"),
    Stage("mpc", "mpc", "model-predictive control: candidate plans scored by the MPEN at every step"),
    Stage("lqr", "linear", "an affine model of the state and the linear regulator through it"),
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
