"""The full configuration of an experiment: one dataclass tree, every field overridable by a dotted key."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from typing import Any

from mpen import dotted
from mpen.dotted import added
from mpen.experiments.conditions import PAPER_CONDITIONS
from mpen.experiments.settings import MPCSettings, MPENSettings, ProtocolConfig, RCNNSettings
from mpen.rl.lqr import LQRConfig
from mpen.rl.settings import FQEConfig, NFQConfig
from mpen.rl.table import TableConfig

AXES = ("transitions", "transitions_total")
SCOPE = ":"  # --set CONDITION:KEY=VALUE sets KEY for that condition only
WHOLE_RUN = (
    "conditions",
    "trials",
    "seed",
    "axis",
    "protocol.eval_cap",
    "protocol.prior",
)  # never for one condition only


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything `mpen reproduce` runs with (written to results.json)."""

    conditions: tuple[str, ...] = PAPER_CONDITIONS
    trials: int = 25  # the paper averages 25 trials
    seed: int = 0  # trial i uses seed + i
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    table: TableConfig = field(default_factory=TableConfig)
    mpen: MPENSettings = field(default_factory=MPENSettings)
    nfq: NFQConfig = field(default_factory=NFQConfig)  # the RL stage of the *-nfq conditions
    rcnn: RCNNSettings = field(default_factory=RCNNSettings)  # policy training and data rounds of mpen-rcnn
    # candidate plans and data rounds of mpen-mpc
    mpc: MPCSettings = added("run", default_factory=MPCSettings)
    lqr: LQRConfig = added("run", default_factory=LQRConfig)  # the regulator of full-lqr and observed-lqr
    fqe: FQEConfig = field(default_factory=FQEConfig)  # off-policy evaluation for protocol.deploy=fqe
    preset: str = "paper"  # the named settings this configuration started from (mpen reproduce --preset)
    axis: str = "transitions"  # the summary's and figure's count: "transitions" (online, the paper's) or
    # "transitions_total" (every plant transition, the networks' own training data included)
    # (condition, key, value): settings of one
    condition_sets: tuple[tuple[str, str, str], ...] = added("run", default=())
    # condition only (--set CONDITION:KEY=VALUE), applied over the others when that condition runs

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ValueError(f"axis must be one of {', '.join(AXES)}, got {self.axis!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def for_condition(self, name: str) -> ExperimentConfig:
        """The configuration condition ``name`` runs with (:func:`for_condition`)."""
        return for_condition(self, name)

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.trials)]


def reduced(cfg: ExperimentConfig) -> ExperimentConfig:
    """A reduced but honest run (``--quick`` of a preset without its own, :mod:`mpen.experiments.presets`):
    fewer trials, a shorter budget, fewer evaluation runs, shorter training."""
    protocol = dataclasses.replace(cfg.protocol, budget=10_000, eval_runs=10)
    training = dataclasses.replace(cfg.mpen.training, max_epochs=60)
    return dataclasses.replace(
        cfg, trials=5, protocol=protocol, mpen=dataclasses.replace(cfg.mpen, training=training)
    )


def setting_keys(cfg: Any, _prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted key, type, default as --set takes it) for every leaf setting of a config dataclass tree (not
    the preset's name: --preset chooses it)."""
    return dotted.setting_keys(cfg, _prefix, RESERVED)


RESERVED = {
    "preset": "the preset is chosen with --preset NAME (mpen reproduce), not --set",
    "condition_sets": "settings of one condition are given as --set CONDITION:KEY=VALUE",
}


def override(cfg: Any, key: str, value: str, _prefix: str = "") -> Any:
    """A copy of ``cfg`` with the dotted field ``key`` (e.g. ``table.gamma``) set from the string; an
    unknown key names the closest known one. ``CONDITION:KEY`` (e.g. ``mpen-nfq:nfq.gamma``) records the
    setting for that condition only (:func:`for_condition` applies it); the later of ``KEY`` and
    ``CONDITION:KEY`` wins, so ``KEY`` also replaces what a preset set for one condition."""
    if not _prefix and isinstance(cfg, ExperimentConfig):
        if SCOPE in key:
            return _override_for_condition(cfg, key, value)
        if cfg.condition_sets:  # the later setting wins, for every condition
            kept = tuple(s for s in cfg.condition_sets if s[1] != key)
            cfg = dataclasses.replace(cfg, condition_sets=kept)
    return dotted.override(cfg, key, value, _prefix, RESERVED, " (`mpen config` lists every key)")


def _override_for_condition(cfg: ExperimentConfig, key: str, value: str) -> ExperimentConfig:
    """``cfg`` with ``CONDITION:KEY=value`` recorded (checked now against that condition's configuration; a
    later one for the same condition and key replaces it)."""
    from mpen.experiments.conditions import get

    name, _, inner = (part.strip() for part in key.partition(SCOPE))
    get(name)  # an unknown condition names the choices
    if inner in WHOLE_RUN or inner == "preset" or SCOPE in inner:
        raise ValueError(f"{inner!r} belongs to the whole run; it cannot be set for {name!r} alone")
    override(for_condition(cfg, name), inner, value)  # the key and the value must be valid there
    kept = tuple(s for s in cfg.condition_sets if (s[0], s[1]) != (name, inner))
    return dataclasses.replace(cfg, condition_sets=(*kept, (name, inner, value)))


def condition_settings(cfg: ExperimentConfig, name: str) -> dict[str, str]:
    """The settings given for condition ``name`` alone (key -> value as --set takes it), in order."""
    return {key: value for cond, key, value in cfg.condition_sets if cond == name}


def for_condition(cfg: ExperimentConfig, name: str) -> ExperimentConfig:
    """The configuration condition ``name`` runs with: ``cfg`` with that condition's own settings applied
    over the run's, and no per-condition ones left."""
    out = dataclasses.replace(cfg, condition_sets=())
    for key, value in condition_settings(cfg, name).items():
        out = override(out, key, value)
    return out


def dumps(cfg: ExperimentConfig) -> str:
    return json.dumps(cfg.to_dict(), sort_keys=True)
