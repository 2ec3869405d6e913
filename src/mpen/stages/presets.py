"""Named settings of the RL stages (``STAGE.FIELD`` keys): `mpen plan --preset NAME` applies those of the
planner it runs, and `mpen reproduce --preset NAME` (:mod:`mpen.experiments.presets`) applies them with the
online loop's and the network's keys. They were measured in `mpen reproduce`'s closed loop on the cart-pole;
the page of each is linked beside its keys."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

_RECOMMENDED = {
    # the NFQ stage at its best measured settings (studies/stable_control/README.md)
    "nfq.gamma": "0.99",
    "nfq.scaling": "whiten",
    "nfq.ensemble": "5",
    "nfq.pessimism": "1",
    # the table stage on the true state: a longer horizon and a moderate failure prior for rarely tried pairs
    # (studies/table_stage/README.md)
    "table.gamma": "0.99",
    "table.failure_prior": "0.2",
}

STAGE_PRESETS: Mapping[str, Mapping[str, str]] = MappingProxyType(
    {
        "paper": MappingProxyType({}),  # the paper's settings: every stage's defaults
        "recommended": MappingProxyType(_RECOMMENDED),
        # the data-efficient pipeline's: the regulator's state model refined 10 steps ahead (mpen-lqr;
        # studies/data_efficiency/README.md)
        "efficient": MappingProxyType({**_RECOMMENDED, "lqr.fit_horizon": "10"}),
    }
)


def stage_preset(name: str, stage: str) -> dict[str, str]:
    """The preset's settings of one stage, as ``FIELD: VALUE`` text (ValueError for an unknown preset)."""
    if name not in STAGE_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(STAGE_PRESETS)}")
    prefix = f"{stage}."
    return {k.removeprefix(prefix): v for k, v in STAGE_PRESETS[name].items() if k.startswith(prefix)}


def presets_help() -> str:
    """The table of stage presets as one paragraph for `mpen plan --help`."""
    parts = []
    for name, keys in STAGE_PRESETS.items():
        shown = ", ".join(f"{k} {v}" for k, v in keys.items()) or "every method's defaults"
        parts.append(f"{name}: {shown}")
    return "; ".join(parts)
