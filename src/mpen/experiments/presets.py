"""Named settings for `mpen reproduce --preset NAME`: each preset is a table of ``--set`` overrides.

"paper" (the default) changes nothing: the paper's settings. "recommended" collects the best settings
measured on the development seeds (1000 on), and only measured ones. "efficient" is the data-efficient
pipeline (``mpen-lqr``) beside what it is compared with, on the axis of every plant transition; it names
its conditions. A preset is applied first;
``--quick``, the options and ``--set`` then change what they name. The preset's name is written into
results.json's config ("preset"). A key ``CONDITION:KEY`` applies to that condition only (as ``--set``
takes it; it wins over ``KEY`` for that condition).
"""

from __future__ import annotations

import dataclasses

from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.config import quick as reduced

PRESETS: dict[str, dict[str, str]] = {
    "paper": {},
    "recommended": {
        # the RL stage (rl/nfq.py), measured on dev seeds 1000-1009 (docs/stable-control.md)
        "nfq.gamma": "0.99",
        "nfq.scaling": "whiten",
        "nfq.ensemble": "5",
        "nfq.pessimism": "1",
        "protocol.deploy": "trial",
        "mpen.stack": "2",
        "mpen.network.hidden_dim": "24",
        "mpen.training.max_epochs": "150",
        "mpen.features": "state+obs",
        # the table stage on the true state, dev seeds 1000-1009 (docs/studies.md): a longer horizon and a
        # moderate failure prior for rarely tried pairs (late median 4,387 against 3,855)
        "table.gamma": "0.99",
        "table.failure_prior": "0.2",
        # the table on the MPEN state, dev seeds 1000-1009 with the settings above (docs/closed-loop.md): the
        # network's 25,000 random transitions also in the table (late median 14,187 against full's 4,414);
        # the table stage only (the Q stage's own option, mpen.q_seed, stays off)
        "mpen.table_seed": "true",
        # NFQ on the MPEN state only, dev seeds 1000-1009, 20,000 online (docs/closed-loop.md): a head that
        # also predicts the observations, weight 0.1 (solved at the end 10 of 10 against 6 of 10, kept 98 %
        # against 94 %; the state then knows x and theta_dot on the agent's data); not for the table, where
        # the same head cost 20x (late median 674 against 14,187)
        "mpen-nfq:mpen.network.observation_weight": "0.1",
        # NFQ on the true state only, dev seeds 1010-1029, 20,000 online (docs/stable-control.md): more
        # random actions in the candidates' exploration blocks (solved at the end 19 of 20 either way, kept
        # 93 % against 87 %; reported seeds: 24 of 25 and 95 %); not measured on the other conditions
        "full-nfq:protocol.epsilon": "0.3",
        # the table on the MPEN state only, dev seeds 1000-1009, 50,000 online (docs/closed-loop.md): the
        # closed loop, the network retrained on all data so far at 2,000, 4,000, ..., 32,000 online
        # transitions (late median 37,492 against 6,801; 9 of 10 trials above 1,000 late steps against 6);
        # not for mpen-nfq, where it cost on 5 dev seeds (1 of 5 solved against 3 of 5)
        "mpen:mpen.retrain_every": "-2",
        "mpen:mpen.retrain_start": "2000",
        # model-predictive control on the MPEN state (mpen-mpc only), dev seeds 1000-1004 (docs/rl-stages.md):
        # eight closed-loop rounds of 2,500 transitions, the network retrained on the controller's own data
        # (median over trials of the runs' median 1,015 steps after the eighth round against 744 on the random
        # data alone, the first round of the same trials; the runs' shortest 323-777 against 342-455)
        "mpc.rounds": "8",
    },
}


PRESETS["efficient"] = {
    **PRESETS["recommended"],  # the comparison conditions (full-nfq, stack-nfq) at their best measured
    "conditions": "mpen-lqr,full-lqr,observed-lqr,full-nfq,stack-nfq",
    "axis": "transitions_total",
    # equal data: every condition begins with the same 2,000 random transitions per trial, plans first on
    # them (no online random steps) and runs 48,000 online, 50,000 plant transitions in all
    "protocol.prior": "random",
    "mpen.transitions": "2000",
    "protocol.random_steps": "0",
    "protocol.budget": "48000",
    # the MPEN into the regulator, dev seeds 1000-1004 (docs/data-efficiency.md): the 2,000 random
    # transitions train the network (the observation head, weight 0.1, anchors the read-out of the
    # observables), and the state's model is fitted to predict the observables 10 steps ahead
    "mpen-lqr:mpen.network.observation_weight": "0.1",
    "mpen-lqr:protocol.deploy": "latest",  # the trial rule delays the first solves (same dev seeds)
    # the closed loop: the network retrained on all data at 1,000, 2,000, 4,000, ... online transitions (dev
    # seeds 1000-1009); the regulator refits at every re-plan, so a new state meaning costs it nothing
    "mpen-lqr:mpen.retrain_every": "-2",
    "mpen-lqr:mpen.retrain_start": "1000",
    "lqr.fit_horizon": "10",  # acts on a learned state only (mpen-lqr)
}


# --quick of a preset that has its own reduced run: the data-efficient pipeline's in about two minutes on a
# 2-core machine (docs/data-efficiency.md), the MPEN state beside the true state's regulator and the raw
# observation's table, every condition from the same 2,000 random transitions, 3,000 in all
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
    :func:`mpen.experiments.config.quick`."""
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
