"""The settings of the planners whose settings are their own (mpc, lqr), free of JAX, so that `mpen plan`
lists its options without loading a stage (the others' are in :mod:`mpen.rl.settings` and
:mod:`mpen.models.settings`), and the mpc group that the online condition shares (:class:`MPCPlans`). Each
validates its own fields."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

from mpen.deploy.limits import MAX_FIT_HORIZON, MAX_LAGS
from mpen.deploy.mpc import check_candidates
from mpen.dotted import documented

Pairs = str | Mapping[str, Any] | None  # "NAME=VALUE,..." or {name: value}


@dataclass(frozen=True)
class LQRPlanSettings:
    """What the regulator keeps at its set-point, how much force costs, and the model fit."""

    regulate: Pairs = documented(  # observation column -> weight
        "the observation columns to keep at their set-point and the cost weight of each, "
        "COLUMN=WEIGHT,... (weights per squared unit of the column; default: every column, weight 1), or "
        "auto: the columns the log's actions move, each at the log's median with weight one over the "
        "square of its spread (said in one line)",
        default=None,
    )
    setpoint: Pairs = documented(  # observation column -> target value
        "target values of regulated columns, COLUMN=VALUE,... (default 0)", default=None
    )
    action_values: Pairs = documented(  # action label -> input value
        "each action label's input value, LABEL=VALUE,... with 0 the action without force, e.g. "
        "left=-10,none=0,right=10 (default: numeric labels centred on their range, 0,1,2 -> -1,0,1)",
        default=None,
    )
    action_weight: float = documented(  # r
        "cost of a force of one gap between action values, beside the weights", default=1.0
    )
    deadband: float | None = documented(  # gaps; None: DEFAULT_DEADBAND where an action has value 0, else 0
        "the action of value 0 where the regulator's force is below this many gaps between action values "
        "(default 0.05; 0 without an action of value 0)",
        default=None,
    )
    ridge: float = documented(  # Tikhonov term (relative to the data's scale)
        "ridge term of the least-squares fits, relative", default=1e-6
    )
    fit_horizon: int = documented(  # steps ahead the model and read-out are refined to predict
        "steps ahead the state's model is refined to predict the regulated observables (at most "
        f"{MAX_FIT_HORIZON}; 1: one-step fits)",
        default=10,
    )

    def __post_init__(self) -> None:
        for name in ("action_weight", "ridge"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ValueError(
                    f"lqr {name} (--{name.replace('_', '-')}) must be a positive number, got {value}"
                )
        if self.deadband is not None and not 0 <= self.deadband < math.inf:
            raise ValueError(f"lqr deadband (--deadband) must be a number >= 0, got {self.deadband}")
        if isinstance(self.fit_horizon, bool) or not isinstance(self.fit_horizon, int):
            raise ValueError(f"lqr fit_horizon (--fit-horizon) must be an integer, got {self.fit_horizon!r}")
        if not 1 <= self.fit_horizon <= MAX_FIT_HORIZON:
            raise ValueError(
                f"lqr fit_horizon (--fit-horizon) must be in [1, {MAX_FIT_HORIZON}], got {self.fit_horizon:,}"
            )

    def to_dict(self) -> dict:
        out = asdict(self)
        for k in ("regulate", "setpoint", "action_values"):
            if isinstance(out[k], Mapping):
                out[k] = {str(n): v for n, v in out[k].items()}
        return out


@dataclass(frozen=True)
class MPCPlans:
    """The candidate plans of model-predictive control and how a plan is scored: the group that `mpen plan
    --method mpc` (:class:`MPCPlanSettings`) and the online condition ``mpen-mpc``
    (:class:`mpen.experiments.settings.MPCSettings`) share. Each extends it by its own rest action."""

    prefix: ClassVar[str] = "mpc"  # the settings group's key, for messages

    candidates: str = documented(
        "the plans scored at every step: nudge (each action once, then the rest action), held (each action "
        "throughout) or both",
        default="nudge",
    )
    horizon: int = documented(f"steps of a plan (0: F+1; at most {MAX_LAGS:,})", default=0)  # F: future lags
    gamma: float = documented("weight gamma^h of the forecast reward h steps ahead", default=1.0)

    def __post_init__(self) -> None:
        parent = getattr(super(), "__post_init__", None)  # a group beside this one (Rounds) checks its own
        if parent is not None:
            parent()
        p = self.prefix
        check_candidates(self.candidates)
        h = self.horizon
        if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h <= MAX_LAGS:
            raise ValueError(f"{p}.horizon must be in [1, {MAX_LAGS:,}] (0: F+1), got {h!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"{p}.gamma must be in (0, 1], got {self.gamma}")


@dataclass(frozen=True)
class MPCPlanSettings(MPCPlans):
    """What the mpc controller of `mpen plan` plans over and how it scores a plan."""

    members: bool = documented(  # their mean less pessimism standard deviations of their sums
        "score plans by every network of a model fitted with restarts and --forecast mean", default=False
    )
    pessimism: float = documented(
        "with --members: maximize the networks' mean predicted reward less this many deviations", default=0.0
    )
    rest_action: str | None = documented(
        "nudge: the action after the first step, a label or comma-separated numbers (default: the zero "
        "action of a continuous action set, or the numeric label in the middle of the labels' range, 1 of "
        "0,1,2)",
        default=None,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.pessimism < math.inf:
            raise ValueError(f"mpc.pessimism must be finite and >= 0, got {self.pessimism}")
        if self.pessimism and not self.members:
            raise ValueError("mpc.pessimism needs members (through every network of the model)")
        if self.rest_action is not None and not isinstance(self.rest_action, str):
            raise ValueError(
                f"mpc.rest_action must be a label or comma-separated numbers, got {self.rest_action!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)
