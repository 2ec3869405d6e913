"""The settings of a plan as one dataclass, free of JAX: :class:`PlanConfig` (`mpen plan` builds its typed
options from its fields and the planners', and ``--set KEY=VALUE`` names the same keys)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from mpen import dotted, planners
from mpen.deploy.limits import MAX_LAGS
from mpen.dotted import at_least, documented
from mpen.stages.presets import STAGE_PRESETS, presets_help, stage_preset

OWN_KEYS = ("preset", "method", "seed", "with_observation")  # PlanConfig's own options
AUTO_METHOD = "auto"  # mpen plan's default: the method the model calls for (auto_method)


AUTO_SETTINGS = {"lqr": {"regulate": "auto"}, "mpc": {"members": True}}  # what auto sets, where not given


def auto_method(model_preset: Any, discrete: bool, numeric_labels: bool) -> tuple[str, str]:
    """The planner `mpen plan --method auto` takes, and why: lqr (with ``--regulate auto``) for a model of
    mpen fit's regulator preset whose actions are discrete with numbers for labels (their input values),
    mpc (with ``--members``) for a model of the plant preset with continuous actions (the methods measured
    best from such logs: the offline study's cart-pole logs and the Industrial Benchmark's), else fixed
    (the table on a grid)."""
    if model_preset == "plant" and not discrete:
        return "mpc", "the model was fit with the plant preset on continuous actions: --members"
    if model_preset == "regulator" and not discrete:
        return "fixed", "the regulator plans discrete actions only; this model's are continuous"
    if model_preset == "regulator":
        if numeric_labels:
            return "lqr", "the model was fit with the regulator preset: --regulate auto"
        return "fixed", (
            "the model was fit with the regulator preset, but its action labels are not numbers: "
            "--method lqr --action-values LABEL=VALUE,... for the regulator"
        )
    return "fixed", "the model was not fit with the regulator preset"


@dataclass(frozen=True)
class PlanConfig:
    """What a plan runs with beside the model and the data: the planner (``method``, a name or variant of
    :data:`mpen.planners.PLANNERS`), a named set of the planners' settings (``preset``), the settings given
    over it (``settings``: fields of the planner's Settings, by name), later ``KEY=VALUE`` pairs
    (``sets``), and the seed of the nfq and rcnn networks."""

    method: str = documented(
        "policy iteration on a grid whose edges are fixed (= the robust uniform range of the states), "
        "uniform, sigma or quantile; or nfq (fitted Q iteration on the continuous state), rcnn (a policy "
        "trained through the MPEN), mpc (plans scored through the MPEN at every step) or lqr (a linear "
        "regulator on the state that keeps chosen observables at a set-point); auto (the default): lqr "
        "with --regulate auto for a model of mpen fit's regulator preset with numeric action labels, mpc "
        "with --members for a model of its plant preset on continuous actions, else fixed, said in one "
        "line",
        choices=(AUTO_METHOD, *planners.cli_methods()),
        default=AUTO_METHOD,
    )
    preset: str = documented(
        "named settings of the methods, which the options below override (measured in mpen reproduce's "
        f"closed loop, as its --preset of the same name, not on fixed logs): {presets_help()} (default "
        "paper)",
        choices=tuple(STAGE_PRESETS),
        default="paper",
    )
    with_observation: bool = documented(
        "nfq: the Q network sees the current observation beside the recalled state", default=False
    )
    seed: int = documented(
        "random seed of the nfq / rcnn network (same seed, same policy; default 0)", default=0
    )
    settings: Mapping[str, Any] = field(default_factory=dict)  # the planner's fields, over the preset's
    sets: tuple[tuple[str, str], ...] = ()  # KEY or METHOD.KEY text pairs, applied last, in order

    def __post_init__(self) -> None:
        object.__setattr__(self, "settings", MappingProxyType(dict(self.settings)))
        object.__setattr__(self, "sets", tuple((str(k), str(v)) for k, v in self.sets))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if self.method == AUTO_METHOD:  # the planner's checks run once the model chooses it (resolved)
            if self.preset not in STAGE_PRESETS:
                stage_preset(self.preset, "table")  # names the known ones
            return
        planner, _ = planners.resolve(self.method)
        stage_preset(self.preset, planner.name)  # an unknown preset names the known ones
        if not isinstance(self.with_observation, bool):
            raise ValueError(f"with_observation must be true or false, got {self.with_observation!r}")
        if self.with_observation and planner.name != "nfq":
            raise ValueError(f"--with-observation: not an option of --method {self.method} (nfq takes it)")
        _check_given(planner, self.method, self.settings)

    @property
    def planner(self) -> planners.Planner:
        if self.method == AUTO_METHOD:
            raise ValueError("--method auto is resolved against the model first (PlanConfig.resolved)")
        return planners.resolve(self.method)[0]

    def resolved(self, model_preset: Any, discrete: bool, numeric_labels: bool) -> tuple[PlanConfig, str]:
        """With ``--method auto``: the config with the method the model calls for, and the line that says
        which and why (:func:`auto_method`); otherwise itself and an empty line. ``model_preset``: the
        fit's preset as its model records it (untrusted: anything)."""
        if self.method != AUTO_METHOD:
            return self, ""
        method, why = auto_method(model_preset, discrete, numeric_labels)
        settings = dict(self.settings)
        foreign = [k for k in settings if k not in planners.resolve(method)[0].options]
        if method != "fixed" and foreign:
            why = f"--{foreign[0].replace('_', '-')} is not an option of --method {method}"
            method = "fixed"
        settings = {**AUTO_SETTINGS.get(method, {}), **settings}
        try:
            cfg = dataclasses.replace(self, method=method, settings=settings)
        except ValueError as e:
            raise ValueError(f"{e} (--method auto chose {method}: {why})") from None
        return cfg, f"method {method} ({why}; --method NAME for another)"

    def with_sets(self, pairs: Iterable[tuple[str, str]]) -> PlanConfig:
        """A copy with ``KEY=VALUE`` pairs added: one of the plan's own fields (``method``, ``preset``,
        ``seed``, ``with_observation``), set now, or a field of the planner's settings (``KEY`` or
        ``METHOD.KEY``), applied after every other setting (:meth:`planner_settings`)."""
        cfg = self
        for key, value in pairs:
            if key in OWN_KEYS:
                parsed = dotted.parse_setting(key, value, dotted.declared_like(PlanConfig, key))
                cfg = dataclasses.replace(cfg, **{key: parsed})
            else:
                cfg = dataclasses.replace(cfg, sets=(*cfg.sets, (key, value)))
        return cfg

    def preset_settings(self) -> dict[str, str]:
        """The preset's settings of this planner, ``FIELD: VALUE`` text (empty for none)."""
        return stage_preset(self.preset, self.planner.name)

    def planner_settings(self) -> Any:
        """The planner's Settings: its table defaults and the variant's field, then the preset's, the given
        ``settings`` and ``sets``, in that order (ValueError for an unknown key or a bad value)."""
        planner, fixed = planners.resolve(self.method)
        cfg = planner.settings(**fixed)
        for key, value in self.preset_settings().items():
            cfg = dotted.override(cfg, key, value, f"{planner.name}.")
        cfg = dataclasses.replace(cfg, **self.settings)
        return dotted.override_group(cfg, self.sets, planner.name)


def _check_given(planner: planners.Planner, method: str, given: Mapping[str, Any]) -> None:
    """The options' own checks of the given settings (named as options): the method takes them, and each
    is in its range."""
    wrong = [k for k in given if k not in planner.options]
    if wrong:
        options = ", ".join(f"--{k.replace('_', '-')}" for k in wrong)
        takes = ", ".join(f"--{k.replace('_', '-')}" for k in planner.options)
        raise ValueError(f"{options}: not an option of --method {method} (it takes {takes})")
    for name, low in (("bins", 2), ("min_count", 1), ("iterations", 1), ("horizon", 1), ("steps", 1)):
        at_least(f"--{name.replace('_', '-')}", given.get(name), low)
    at_least("--ensemble", given.get("ensemble"), 1)
    pessimism, horizon = given.get("pessimism"), given.get("horizon")
    at_least("--pessimism", pessimism, 0.0)
    if pessimism is not None and not math.isfinite(pessimism):
        raise ValueError(f"--pessimism must be finite, got {pessimism}")
    if horizon is not None and horizon > MAX_LAGS:
        raise ValueError(f"--horizon must be at most {MAX_LAGS:,}, got {horizon:,}")
    prior = given.get("failure_prior")
    if prior is not None and not 0 <= prior < float("inf"):
        raise ValueError(f"--failure-prior must be finite and >= 0, got {prior}")
    gamma = given.get("gamma")
    undiscounted = planner.name in ("rcnn", "mpc")  # a sum of predicted rewards over a finite horizon
    if gamma is not None and not (0 < gamma <= 1 if undiscounted else 0 <= gamma < 1):
        allowed = "(0, 1]" if undiscounted else "[0, 1)"
        raise ValueError(f"--gamma must be in {allowed} for --method {method}, got {gamma}")
