"""Conditions on the plant's own outputs, without a state estimator: the true 4-D state or the raw partial
observation (x, x_dot, angle), into the table (the paper's references, Fig. 2) or into fitted Q iteration.

``full`` and ``observed`` ignore ``protocol.distractors`` (a table on 3 + D raw observables is not
possible); ``full-nfq`` and ``observed-nfq`` see them. Under ``protocol.prior=random`` each begins with the
shared random transitions (:mod:`.prior`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpen.experiments import agent as ag
from mpen.experiments.conditions import prior as prior_
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.protocol import TrialResult, raw_agents
from mpen.stages import nfq as nfq_stage
from mpen.stages import table as table_stage

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig


def run_table(view: str, seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """The raw view into the grid and policy iteration (16 bins per dimension for the 3-D observation)."""
    spec = ag.AgentSpec(view, 0, False)
    agents = raw_agents(spec.obs_dim, len(seeds))
    stage = table_stage.online(cfg.table, cfg.protocol.vote)
    return prior_.run_online_shared(spec, agents, seeds, cfg, ctx, stage)


def run_nfq(view: str, seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """The raw view (and any distractors) into fitted Q iteration."""
    spec = ag.AgentSpec(view, 0, False, controller="q", distractors=cfg.protocol.distractors)
    agents = raw_agents(spec.obs_dim, len(seeds))
    stage = nfq_stage.online(cfg.nfq, cfg.protocol.q_snapshots)
    return prior_.run_online_shared(spec, agents, seeds, cfg, ctx, stage)


def run_full(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_table("full", seeds, cfg, ctx)


def run_observed(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_table("partial", seeds, cfg, ctx)


def run_full_nfq(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_nfq("full", seeds, cfg, ctx)


def run_observed_nfq(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_nfq("partial", seeds, cfg, ctx)
