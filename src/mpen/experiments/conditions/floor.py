"""The model-based floor: a linear model of the plant fitted to every transition so far and the LQR through
it (:mod:`mpen.rl.lqr`), on the same online protocol and counting as every other condition.

- ``full-lqr``: on the true 4-D state;
- ``observed-lqr``: on the partial observation, the pole's angular velocity taken as the difference of the
  last two observed angles over the time step (task knowledge: the plant's time step; at an episode's
  first step as if the angle before had been 0), and the force of the action before, which that
  difference lags behind (unpenalized by the regulator: weight 0 beside ``lqr.state_weights``).

Both ignore ``protocol.distractors`` (the regulator acts on the four cart-pole features); under
``protocol.prior=random`` both fit their first model on the shared random transitions (:mod:`.prior`).
The regulator is the lqr stage's (:mod:`mpen.stages.lqr`); on the MPEN's state (``mpen-lqr``,
:mod:`.mpen_state`) it runs on a latent state.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.conditions import prior as prior_
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.protocol import TrialResult, raw_agents
from mpen.stages import lqr as lqr_stage

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig

FORCES = cartpole.DEFAULT_PARAMS.force_mag * (np.arange(cartpole.N_ACTIONS) - 1.0)  # left, none, right


def velocity_projection() -> tuple[np.ndarray, np.ndarray]:
    """The stacked features' mean and projection that turn the last two observations (x, x_dot, angle) and
    the actions before them into (x, x_dot, angle, (angle - previous angle) / tau, previous force)."""
    z, a = len(cartpole.PARTIAL_INDICES), cartpole.N_ACTIONS
    tau = cartpole.DEFAULT_PARAMS.tau
    proj = np.zeros((2 * z + 2 * a, 5))  # rows: old obs, new obs, old action (one-hot), new action
    proj[z + 0, 0] = proj[z + 1, 1] = proj[z + 2, 2] = 1.0
    proj[z + 2, 3], proj[2, 3] = 1.0 / tau, -1.0 / tau
    proj[2 * z + a :, 4] = FORCES  # the one-hot of the action that led to the newest observation
    return np.zeros(2 * z + 2 * a), proj


def run_lqr(view: str, seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """The linear model and the LQR of the true state or the partial view, refitted at every re-plan."""
    regulator = cfg.lqr
    stack = 2 if view == "partial" else 0
    if stack:  # the previous force is a feature of its own, not a cost
        regulator = dataclasses.replace(regulator, state_weights=(*regulator.state_weights, 0.0))
    spec = ag.AgentSpec(view, stack - 1 if stack else 0, False, controller="linear", stack=stack)
    agents = raw_agents(spec.obs_dim, len(seeds))
    if stack:
        for agent in agents:
            agent["stack_mean"], agent["stack_proj"] = velocity_projection()
    stage = lqr_stage.online(regulator, FORCES)
    return prior_.run_online_shared(spec, agents, seeds, cfg, ctx, stage)


def run_full_lqr(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_lqr("full", seeds, cfg, ctx)


def run_observed_lqr(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_lqr("partial", seeds, cfg, ctx)
