"""What the RL stages share online (:func:`mpen.experiments.protocol.run_online`): the interface of a stage's
``Online`` class, the per-trial grids every stage hands the agent, and the records a stage plans on.

Every stage's ``Online`` has one interface, so that the protocol's loop is the same for all of them:

- ``arrays(i)``: trial ``i``'s controller arrays for the agent (a grid and its policy table, and what the
  stage's controller reads beside them: its ``act(agent, x)`` reads them under JAX);
- ``batched()``: arrays that are stacked over trials already (the Q networks);
- ``replan(done, point, data)``: a new controller from every trial's records so far (``done`` transitions;
  ``point`` counts the re-plans);
- ``refreshed(done, grids)``: the features were retrained (their meaning changed); ``grids`` are the new
  per-trial grids of a condition whose grid is fixed (else None);
- ``gamma``: the discount its plans are made for (the default of the loop's off-policy rating), or None;
- ``controller``: the name of the agent's controller that acts on its arrays (``AgentSpec.controller``).

A stage module's ``online(settings...)`` returns a :data:`Builder`: ``run_online`` calls it with the
:class:`Setup` of the trials, so that a condition chooses its stage and its settings, and the loop supplies
the shapes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from mpen.rl.discretize import Discretizer
from mpen.rl.table import grid_arrays

if TYPE_CHECKING:
    import jax


@dataclass(frozen=True)
class Setup:
    """What the online loop tells a stage of the trials it runs (``run_online`` builds it)."""

    trials: int
    dims: int  # the width of the features the controller acts on
    n_actions: int
    keys: jax.Array  # (trials, 2): per trial the stage's own random stream (the Q networks')
    capacity: int  # the records a trial holds at most (prior and online)
    fixed_grids: list[Discretizer] | None  # per trial a grid the condition keeps fixed (else None)
    ranges: np.ndarray | None  # the task's fixed ranges of raw features (None: learned features)
    default_bins: int  # grid bins per dimension where the settings say 0 (16 on the raw 3-D view, else 8)

    def grid(self, bins: int | None = None, grid_k: int | None = None, n_states: int = 1) -> dict:
        """The keyword arguments of :class:`Grids`: a controller that reads no table has one cell."""
        return dict(
            trials=self.trials,
            fixed_grids=self.fixed_grids,
            bins=bins or self.default_bins,
            grid_k=self.dims if grid_k is None else grid_k,
            dims=self.dims,
            n_states=n_states,
        )


class OnlineStage(Protocol):
    """The interface of every stage's ``Online`` (the module docstring)."""

    gamma: float | None
    controller: str

    def arrays(self, i: int) -> dict: ...
    def batched(self) -> dict: ...
    def replan(self, done: int, point: int, data: list[dict]) -> None: ...
    def refreshed(self, done: int, grids: Any) -> None: ...


Builder = Callable[[Setup], OnlineStage]  # a stage with its settings, waiting for the trials' shapes


def joined_rows(records: dict[str, list]) -> dict:
    """A trial's records, kept as lists of blocks, joined into one array per key."""
    return {k: np.concatenate(v) for k, v in records.items()}


def planning_rows(records: dict) -> dict:
    """The records a planner learns from: all but the rows after which an exploration episode was cut off
    (``protocol.explore_cap``), whose next state is not known."""
    cut = records.get("truncated")
    if cut is None or not cut.any():
        return records
    keep = ~np.asarray(cut, bool)
    return {k: np.asarray(v)[keep] for k, v in records.items()}


class Grids:
    """What every stage hands the agent: per trial a grid (a placeholder until one is fitted; the table
    controller alone reads it) and a policy table of ``n_states`` cells (one cell where no table is used)."""

    gamma: float | None = None

    def __init__(self, trials: int, fixed_grids, bins: int, grid_k: int, dims: int, n_states: int):
        self.grids = list(fixed_grids) if fixed_grids is not None else [None] * trials
        self.placeholder = Discretizer(  # before the first plan (never used: the first steps are random)
            Discretizer.from_ranges(-np.ones(grid_k), np.ones(grid_k), bins).edges,
            rotation=np.eye(dims)[:, :grid_k],
        )
        self.policies = [np.zeros(n_states, np.int64) for _ in range(trials)]

    def arrays(self, i: int) -> dict:
        grid = self.grids[i] if self.grids[i] is not None else self.placeholder
        return {**grid_arrays(grid), "policy": self.policies[i].astype(np.int32)}

    def batched(self) -> dict:
        return {}

    def refreshed(self, done: int, grids) -> None:
        self.grids = list(grids)


class RoundsStage:
    """The stage of the rounds conditions (``mpen-rcnn``, ``mpen-mpc``): the arrays of ``controller``
    ("network" or "mpc"), batched over trials, rebuilt at every point by ``build(point)`` from the
    condition's current networks (nothing per trial beside them, no grid)."""

    gamma: float | None = None

    def __init__(self, build: Callable[[int], dict], controller: str):
        self.build, self.controller = build, controller
        self.current: dict = {}

    def arrays(self, i: int) -> dict:
        return {}

    def batched(self) -> dict:
        return self.current

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        self.current = self.build(point)

    def refreshed(self, done: int, grids) -> None:
        """Nothing to do: ``build`` reads the retrained networks."""
