"""Named settings for `mpen reproduce --preset NAME`: each preset is a table of ``--set`` overrides.

"paper" (the default) changes nothing: the paper's settings. "recommended" collects the best settings
measured on the development seeds (1000 on), and only measured ones, on equal data for every condition.
"efficient" is the data-efficient pipeline (``mpen-lqr``) beside what it is compared with, on the axis of
every plant transition; it names its conditions. A preset is applied first; ``--quick``, the options and
``--set`` then change what they name. The preset's name is written into
results.json's config ("preset"). A key ``CONDITION:KEY`` applies to that condition only (as ``--set``
takes it; it wins over ``KEY`` for that condition).
"""

from __future__ import annotations

import dataclasses

from mpen.experiments.config import ExperimentConfig, override, reduced
from mpen.stages.presets import STAGE_PRESETS

# the recommended preset's keys beside the stages' own: the online loop's, the network's, per condition
_RECOMMENDED_LOOP: dict[str, str] = {
    "protocol.deploy": "trial",
    "mpen.stack": "2",
    "mpen.network.hidden_dim": "24",
    "mpen.training.max_epochs": "150",
    "mpen.features": "state+obs",
    # the table on the MPEN state also learns from the network's random transitions; the table stage
    # only, mpen.q_seed stays off (studies/closed_loop/README.md)
    "mpen.table_seed": "true",
    # NFQ on the MPEN state: a head that also predicts the observations; not for the table, where it
    # costs (studies/closed_loop/README.md)
    "mpen-nfq:mpen.network.observation_weight": "0.1",
    # NFQ on the true state: more random actions in the candidates' exploration blocks; not measured
    # on the other conditions (studies/stable_control/README.md)
    "full-nfq:protocol.epsilon": "0.3",
    # the table on the MPEN state: the closed loop, the network retrained on all data so far at 2,000,
    # 4,000, ... online transitions; not for mpen-nfq, where it cost (studies/closed_loop/README.md)
    "mpen:mpen.retrain_every": "-2",
    "mpen:mpen.retrain_start": "2000",
    # model-predictive control on the MPEN state (mpen-mpc only): closed-loop rounds, the network
    # retrained on the controller's own data (docs/rl-stages.md)
    "mpc.rounds": "8",
    # equal data: every condition starts from the network's random transitions (the tables and Q
    # networks of the other conditions are seeded with the same rows), counted on the x axis; the
    # pre-registered claims recommended-table and recommended-nfq measure this (docs/claims.md)
    "protocol.prior": "random",
    "axis": "transitions_total",
}

PRESETS: dict[str, dict[str, str]] = {
    "paper": {},
    # the stages' own (mpen.stages.presets: NFQ and the table at their best measured settings), then the rest
    "recommended": {**STAGE_PRESETS["recommended"], **_RECOMMENDED_LOOP},
}


PRESETS["efficient"] = {
    **_RECOMMENDED_LOOP,  # the comparison conditions (full-nfq, stack-nfq) at their best measured
    "conditions": "mpen-lqr,full-lqr,observed-lqr,full-nfq,stack-nfq",
    "axis": "transitions_total",
    # equal data: every condition begins with the same 2,000 random transitions per trial, plans first on
    # them (no online random steps) and runs 48,000 online, 50,000 plant transitions in all
    "protocol.prior": "random",
    "mpen.transitions": "2000",
    "protocol.random_steps": "0",
    "protocol.budget": "48000",
    # the MPEN into the regulator (studies/data_efficiency/README.md): the observation head anchors the
    # read-out of the observables, and the state's model is fitted to predict them 10 steps ahead
    "mpen-lqr:mpen.network.observation_weight": "0.1",
    "mpen-lqr:protocol.deploy": "latest",  # the trial rule delays the first solves
    # the closed loop: the network retrained on all data at 1,000, 2,000, 4,000, ... online transitions;
    # the regulator refits at every re-plan, so a new state meaning costs it nothing
    "mpen-lqr:mpen.retrain_every": "-2",
    "mpen-lqr:mpen.retrain_start": "1000",
    # the stages' own: the recommended ones and the regulator's (acts on a learned state only: mpen-lqr)
    **STAGE_PRESETS["efficient"],
}


# --quick of a preset that has its own reduced run: the data-efficient pipeline's in a few minutes on a
# 2-core machine (studies/data_efficiency/README.md): the MPEN state beside the true state's regulator and
# the raw observation's table, every condition from the same random transitions
QUICK: dict[str, dict[str, str]] = {
    "efficient": {
        "conditions": "mpen-lqr,full-lqr,observed",
        "trials": "3",
        "protocol.budget": "1000",
        "mpen.training.max_epochs": "60",
    },
}


def quick(cfg: ExperimentConfig) -> ExperimentConfig:
    """``--quick``: the preset's own reduced run (:data:`QUICK`), else
    :func:`mpen.experiments.config.reduced`."""
    if cfg.preset not in QUICK:
        return reduced(cfg)
    for key, value in QUICK[cfg.preset].items():
        cfg = override(cfg, key, value)
    return cfg


def apply_preset(cfg: ExperimentConfig, name: str) -> ExperimentConfig:
    """``cfg`` with the preset's overrides applied and its name recorded (ValueError for an unknown one)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    for key, value in PRESETS[name].items():
        cfg = override(cfg, key, value)
    return dataclasses.replace(cfg, preset=name)
