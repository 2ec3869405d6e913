"""The conditions of `mpen reproduce`, as data: every condition is a :class:`Condition` record (name,
family, category, description, whether it trains a network, run function) in :data:`REGISTRY`.

One module per family holds the run functions: :mod:`.raw` (true state, raw observation),
:mod:`.mpen_state` (the MPEN), :mod:`.stacking` (stacked observations), :mod:`.observation` (the
observation-predicting network), :mod:`.control` (recurrent control). A new condition is a run function in
a module (a new one for a new family) and one ``Condition`` line in the list below; the CLI (names, help),
the runner (which conditions train networks) and the configuration's defaults read it from here. The
registry imports no family module (and so no JAX) until a condition runs.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from mpen.experiments.conditions.base import CATEGORIES, Condition, Progress, RunContext

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig
    from mpen.experiments.protocol import TrialResult


def index(conditions: Iterable[Condition]) -> dict[str, Condition]:
    """Conditions by name, in the given order; names must be unique."""
    out: dict[str, Condition] = {}
    for c in conditions:
        if c.name in out:
            raise ValueError(f"two conditions are named {c.name!r}")
        out[c.name] = c
    return out


# fmt: off
REGISTRY: dict[str, Condition] = index([
    # name, family (module), category, RL stage (mpen.stages), description, trains a network, run function
    Condition("full", "raw", "paper", "table", "the true 4-D state, 8 bins per dimension",
              False, "raw:run_full"),
    Condition("observed", "raw", "paper", "table", "the raw observation (x, x_dot, angle), 16 bins per "
              "dimension", False, "raw:run_observed"),
    Condition("mpen", "mpen_state", "paper", "table", "the 4-D MPEN state recalled from the partial "
              "observation, 8 bins per dimension", True, "mpen_state:run_mpen"),
    Condition("dcrnn", "observation", "baseline", "table", "a network predicting all observables instead of "
              "the rewards, its 4-D state into the table", True, "observation:run_dcrnn"),
    Condition("stack", "stacking", "baseline", "table", "the last mpen.stack observations and actions, PCA "
              "to the state size, into the table", False, "stacking:run_stack"),
    Condition("full-nfq", "raw", "nfq", "nfq", "the true state into fitted Q iteration",
              False, "raw:run_full_nfq"),
    Condition("observed-nfq", "raw", "nfq", "nfq", "the raw observation into fitted Q iteration",
              False, "raw:run_observed_nfq"),
    Condition("stack-nfq", "stacking", "nfq", "nfq", "the last mpen.stack observations and actions, "
              "unreduced, into fitted Q iteration", False, "stacking:run_stack_nfq"),
    Condition("mpen-nfq", "mpen_state", "nfq", "nfq", "the continuous MPEN state (mpen.features=state+obs: "
              "and the observation) into fitted Q iteration", True, "mpen_state:run_mpen_nfq"),
    Condition("dcrnn-nfq", "observation", "nfq", "nfq", "the observation-predicting network's state into "
              "fitted Q iteration", True, "observation:run_dcrnn_nfq"),
    Condition("mpen-rcnn", "control", "control", "rcnn", "a policy network trained through the frozen MPEN "
              "(recurrent control; rcnn.rounds: closed loop)", True, "control:run_mpen_rcnn"),
    Condition("mpen-mpc", "control", "control", "mpc", "model-predictive control: the first action of the "
              "plan whose rewards the MPEN forecasts best (mpc.rounds: closed loop)",
              True, "control:run_mpen_mpc"),
    Condition("full-lqr", "floor", "model", "lqr", "the model-based floor: a linear model of the true state, "
              "refitted at every re-plan, and its LQR", False, "floor:run_full_lqr"),
    Condition("observed-lqr", "floor", "model", "lqr", "the floor on the partial observation, the angle's "
              "velocity from its last two values", False, "floor:run_observed_lqr"),
    Condition("mpen-lqr", "mpen_state", "model", "lqr", "the MPEN state, an affine model of it refitted at "
              "every re-plan, and its LQR on the observables it reads out", True, "mpen_state:run_mpen_lqr"),
])
# fmt: on


def names(category: str | None = None, *, trains_mpen: bool | None = None) -> tuple[str, ...]:
    """Registered names in registry order, optionally of one category and/or by whether they train."""
    if category is not None and category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
    return tuple(
        c.name
        for c in REGISTRY.values()
        if (category is None or c.category == category)
        and (trains_mpen is None or c.trains_mpen == trains_mpen)
    )


CONDITIONS = names()
PAPER_CONDITIONS = names("paper")  # what `mpen reproduce` runs by default (Fig. 2)


def get(name: str) -> Condition:
    """The registered condition ``name`` (ValueError with the choices otherwise)."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown condition {name!r}; choose from {', '.join(CONDITIONS)}") from None


# protocol settings that act on one RL stage only: (key, the stage of the conditions that use it, what it acts
# on, what a condition without it lacks)
PLANNER_SETTINGS = (
    ("vote", "table", "table policies", "a table"),
    ("q_snapshots", "nfq", "Q networks", "Q networks"),
)


SHARED_PRIOR_FAMILIES = ("raw", "floor", "stacking")  # seed their planner with protocol.prior=random's rows
# (the network conditions train on them)
PRIOR_SETTINGS = ("mpen.transitions", "mpen.initial", "protocol.distractors", "protocol.start_spread")


def plans_on_prior_data(name: str, cfg: ExperimentConfig) -> bool:
    """Whether condition ``name`` begins its records with data from before the online protocol (the shared
    random transitions of ``protocol.prior=random``, or the network's training data), and so can make its
    first plan before any online transition: ``protocol.random_steps=0``."""
    if name == "mpen-lqr":
        return True
    if cfg.protocol.prior == "random" and get(name).family in SHARED_PRIOR_FAMILIES:
        return True
    return (name == "mpen" and cfg.mpen.table_seed) or (name == "mpen-nfq" and cfg.mpen.q_seed)


def check_settings(cfg: ExperimentConfig) -> None:
    """Refuse (ValueError, one line) a protocol setting given to a condition on which it has no effect
    (``protocol.vote`` > 1 without a table, ``protocol.q_snapshots`` > 1 without Q networks) instead of
    running it silently without, ``protocol.q_snapshots`` > 1 without an ensemble to join, and
    ``protocol.random_steps=0`` for a condition with no data to plan on before its first step, and a
    ``protocol.prior=random`` whose rows would differ between conditions (:data:`PRIOR_SETTINGS` set for
    one condition alone) or would not be random (``mpen.initial``)."""
    _check_prior(cfg)
    for name in cfg.conditions:
        own = cfg.for_condition(name)
        protocol = own.protocol
        if protocol.random_steps == 0 and not plans_on_prior_data(name, own):
            raise ValueError(
                f"protocol.random_steps=0: {name!r} has no data to plan on before its first step; give it to "
                "the conditions that plan on their network's data first, e.g. --set "
                "mpen-lqr:protocol.random_steps=0"
            )
        for key, stage, what, lacks in PLANNER_SETTINGS:
            if getattr(protocol, key) > 1 and get(name).stage != stage:
                fits = next((c for c in cfg.conditions if get(c).stage == stage), None)
                fits = fits or next(c for c in CONDITIONS if get(c).stage == stage)
                raise ValueError(
                    f"protocol.{key} acts on {what} and {name!r} plans without {lacks}; give it to the "
                    f"conditions that use them alone, e.g. --set {fits}:protocol.{key}=K"
                )
        if protocol.q_snapshots > 1 and own.nfq.ensemble < 2:
            raise ValueError(f"protocol.q_snapshots > 1 acts on ensembles; {name!r} needs nfq.ensemble >= 2")


def _check_prior(cfg: ExperimentConfig) -> None:
    if cfg.protocol.prior != "random":
        return
    for cond, key, _ in cfg.condition_sets:
        if key in PRIOR_SETTINGS:
            raise ValueError(
                f"protocol.prior=random gives every condition the same random transitions; {key} is set for "
                f"{cond!r} alone: set it for the whole run (--set {key}=VALUE)"
            )
    if cfg.mpen.initial != "random":
        raise ValueError(
            f"protocol.prior=random: the networks' first data must be random too (mpen.initial=random, got "
            f"{cfg.mpen.initial!r})"
        )


def help_text() -> str:
    """The conditions by category, for the CLI help of ``--conditions``."""
    groups = [f"{cat}: {', '.join(names(cat))}" for cat in CATEGORIES if names(cat)]
    return "comma-separated; " + "; ".join(groups)


def run_condition(
    name: str,
    seeds: list[int],
    cfg: ExperimentConfig,
    progress: Progress | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
) -> list[TrialResult]:
    """All trials of one condition under the whole configuration ``cfg``, stepped together.

    ``progress(stage, info)`` reports training epochs ("epoch") and curve points ("point"); ``cache_dir``
    keeps trained networks for reuse (:func:`.mpen_state.train_condition_mpens`); ``workers`` trains them in
    that many parallel batches (same results). The condition runs with its own settings applied
    (``--set NAME:KEY=VALUE``, :meth:`ExperimentConfig.for_condition`).
    """
    ctx = RunContext(progress, None if cache_dir is None else Path(cache_dir), workers)
    return get(name).function()(list(seeds), cfg.for_condition(name), ctx)


__all__ = [
    "CATEGORIES",
    "CONDITIONS",
    "PAPER_CONDITIONS",
    "REGISTRY",
    "Condition",
    "RunContext",
    "check_settings",
    "get",
    "help_text",
    "index",
    "names",
    "run_condition",
]
