"""What a condition gets before the online protocol (``protocol.prior``), and its record in results.json.

Under ``protocol.prior=random`` every condition begins with the same ``mpen.transitions`` random-action
transitions per trial: the network conditions train on them (as always), the others seed their table, Q
networks or model with the same rows (:func:`shared`). Every trial's results carry a ``prior`` entry: its
kind, how many transitions, whether the planner saw them, and a digest of the rows (equal digests, equal
rows).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

from mpen.experiments import agent as ag
from mpen.experiments.protocol import Hooks, Inputs, TrialResult, prior_digest, run_online, shared_prior

if TYPE_CHECKING:
    from mpen.experiments.conditions.base import RunContext
    from mpen.experiments.config import ExperimentConfig
    from mpen.stages.online import Builder


class Prior(NamedTuple):
    """The records that seed the planner (None: nothing before the online protocol), how many plant
    transitions they are (``offline`` of :func:`mpen.experiments.protocol.run_online`), and per trial the
    ``prior`` entry of its results."""

    records: list[dict] | None
    offline: int
    entries: list[dict]


def shared(spec: ag.AgentSpec, agents: list[dict], seeds: list[int], cfg: ExperimentConfig) -> Prior:
    """A condition without a network: the shared random transitions as its records under
    ``protocol.prior=random`` (:func:`mpen.experiments.protocol.shared_prior`), else nothing."""
    protocol = cfg.protocol
    if protocol.prior != "random":
        return Prior(None, 0, [{"kind": "none", "transitions": 0} for _ in seeds])
    n = cfg.mpen.transitions
    records = shared_prior(spec, agents, seeds, n, protocol.distractors, protocol.start_spread)
    return Prior(records, n, [entry("random", r, planner=True) for r in records])


# size: the condition's agent and stage beside what every condition passes (seeds, cfg, ctx)
def run_online_shared(
    spec: ag.AgentSpec,
    agents: list[dict],
    seeds: list[int],
    cfg: ExperimentConfig,
    ctx: RunContext,
    stage: Builder,
) -> list[TrialResult]:
    """The online protocol of a condition without a network (:func:`run_online` with its ``stage``), its
    records beginning with the shared random rows under ``protocol.prior=random`` (:func:`shared`), and
    every trial's ``prior`` entry."""
    prior = shared(spec, agents, seeds, cfg)
    results = run_online(
        spec,
        agents,
        seeds,
        cfg.protocol,
        stage,
        Inputs(prior_data=prior.records, fqe=cfg.fqe, offline=prior.offline),
        Hooks(progress=ctx.point_cb),
    )
    return annotate(results, prior.entries)


def entry(kind: str, records: dict, planner: bool) -> dict:
    """The ``prior`` entry of a trial whose prior ``records`` (keys state, action, reward, terminal) are of
    ``kind`` ("random" or "network": a network's own first data, ``mpen.initial``)."""
    digest = prior_digest(records["state"], records["action"], records["reward"], records["terminal"])
    return {"kind": kind, "transitions": len(records["action"]), "planner": planner, "digest": digest}


def network_kind(cfg: ExperimentConfig) -> str:
    """The kind of a network condition's first data: "random" under ``protocol.prior=random``."""
    return "random" if cfg.protocol.prior == "random" else "network"


def annotate(results: list[TrialResult], entries: list[dict]) -> list[TrialResult]:
    """``results`` with every trial's ``prior`` entry."""
    for res, e in zip(results, entries, strict=True):
        res.extra["prior"] = e
    return results
