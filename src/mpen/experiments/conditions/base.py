"""The record of one condition of `mpen reproduce`, and what its run function is given besides the seeds and
the configuration."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import TYPE_CHECKING

from mpen.stages import STAGES

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig
    from mpen.experiments.protocol import TrialResult

CATEGORIES = ("paper", "baseline", "nfq", "control", "model")  # in the order the CLI help lists them
Progress = Callable[[str, dict], None]  # progress(stage, info): "epoch" of training, "point" of a curve


@dataclass(frozen=True)
class RunContext:
    """How a condition runs, not what it computes: progress reports, the network cache, parallel batches."""

    progress: Progress | None = None
    cache_dir: Path | None = None  # trained networks kept for reuse (same settings and seed, same network)
    workers: int = 1  # MPEN training in that many parallel batches (same results)

    @property
    def point_cb(self) -> Callable[..., None] | None:
        """``point_cb(transitions, summary=None)`` after every curve point (the protocol's ``progress``;
        ``summary``: what :func:`mpen.experiments.protocol.point_summary` says of the point)."""
        progress = self.progress
        if progress is None:
            return None
        return lambda done, summary=None: progress("point", {"transitions": done, **(summary or {})})

    @property
    def epoch_cb(self) -> Callable | None:
        """``epoch_cb(epoch, best, active)`` after every training epoch (``train_mpens``' ``progress``)."""
        progress = self.progress
        if progress is None:
            return None
        return lambda e, best, active: progress("epoch", {"epoch": e, "best": best, "active": active})


RunFn = Callable[[list[int], "ExperimentConfig", RunContext], list["TrialResult"]]


@dataclass(frozen=True)
class Condition:
    """One condition: its name on the command line, where it belongs, and the function that runs its trials.

    ``run`` is the function itself or, so that listing the conditions loads no JAX, its place as
    ``"module:function"`` in this package (e.g. ``"raw:run_full"``). ``run(seeds, cfg, ctx)`` returns one
    TrialResult per seed, all trials stepped together; everything it computes must follow from the seeds and
    ``cfg`` (an ExperimentConfig) alone, never from ``ctx``.
    """

    name: str
    family: str  # the module that holds it: raw, mpen_state, stacking, observation, control
    category: str  # paper (Fig. 2), baseline (what the paper argues against), nfq, control, model (the
    # model-based floor: a fitted model of the plant and a regulator through it)
    stage: str  # its RL stage, a name of mpen.stages.STAGES (the module that plans and acts)
    description: str  # one line for the CLI help and the docs
    trains_mpen: bool  # trains a network per trial (slow; shares the --cache of trained networks)
    run: str | RunFn

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"condition {self.name!r}: category must be one of {CATEGORIES}")
        if self.stage not in STAGES:
            raise ValueError(f"condition {self.name!r}: stage must be one of {tuple(STAGES)}")
        if isinstance(self.run, str) and self.run.count(":") != 1:
            raise ValueError(f"condition {self.name!r}: run must be a function or 'module:function'")

    def function(self) -> RunFn:
        """The run function (imported on first use when given by name)."""
        if not isinstance(self.run, str):
            return self.run
        module, _, attr = self.run.partition(":")
        return getattr(import_module(f"mpen.experiments.conditions.{module}"), attr)
