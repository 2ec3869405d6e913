"""Named settings for `mpen reproduce --preset NAME`: each preset is a table of ``--set`` overrides.

"paper" (the default) changes nothing: the paper's settings. "recommended" collects the best settings
measured on the development seeds (1000 on), and only measured ones. A preset is applied first;
``--quick``, the options and ``--set`` then change what they name. The preset's name is written into
results.json's config ("preset").
"""

from __future__ import annotations

import dataclasses

from mpen.experiments.config import ExperimentConfig, override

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
        # not here: the closed loop (mpen.retrain_*; measured on 5 dev seeds only, docs/closed-loop.md)
    },
}


def apply_preset(cfg: ExperimentConfig, name: str) -> ExperimentConfig:
    """``cfg`` with the preset's overrides applied and its name recorded (ValueError for an unknown one)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    for key, value in PRESETS[name].items():
        cfg = override(cfg, key, value)
    return dataclasses.replace(cfg, preset=name)


def preset_table() -> list[tuple[str, str, str]]:
    """(key, paper value, recommended value) of every key a preset sets, for the docs."""
    from mpen.experiments.config import setting_keys

    defaults = {k: v for k, _, v in setting_keys(ExperimentConfig())}
    keys = sorted({k for p in PRESETS.values() for k in p})
    return [(k, defaults.get(k, ""), PRESETS["recommended"].get(k, defaults.get(k, ""))) for k in keys]
