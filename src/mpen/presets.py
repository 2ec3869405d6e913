"""Named sets of network and training settings for `mpen fit --preset NAME` (and ``pipeline.fit(preset=)``).

``default`` is the paper's network and training (the MPENConfig and TrainConfig defaults), measured on the
cart-pole. ``plant`` is for data like an industrial plant's: many observables, continuous actions, effects
that arrive several steps late, rewards in the hundreds with long tails. It was chosen on development logs
of the Industrial Benchmark; what each of its settings does, and what it was measured against, is in
studies/industrial_benchmark/README.md. In short:

- a wider network with a bottleneck (``hidden_dim`` 32, ``state_dim`` 8) and a linear path beside every
  tanh layer (``linear_skip``), for delayed, large, nearly linear effects;
- the near horizons weighted most in the loss (``horizon_decay`` 0.7);
- every episode trained on (``val_fraction`` 0) with a cosine learning-rate schedule over 300 epochs: the
  model has no validation episodes, so score it on episodes it did not train on (``mpen evaluate --data
  test.csv``), or give ``--val-fraction 0.2 --noise-window 0`` for a validated fit;
- every reward target weighted by the inverse of its noise variance (``noise_window`` 25);
- four restarts trained as one program (``restarts`` 4), the lowest loss kept for the state and the mean of
  their forecasts as the reward forecast (``forecast`` "mean");
- a second head that also forecasts the observations (``observation_weight`` 1) and 30 past lags
  (``past`` 30), which a planner of held actions needs (``mpen plan --method mpc``); episodes shorter than
  the window's 31 rows are skipped (``--past 10`` beside the preset for short ones).

Options given explicitly (on the command line, or in ``network`` / ``training``) override a preset's values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpen.deploy.limits import MAX_MEMBERS

FORECASTS = ("kept", "mean")  # mpen fit --forecast

if TYPE_CHECKING:  # this module stays light: the CLI builds its help text from it without JAX
    from mpen.models.settings import TrainConfig


@dataclass(frozen=True)
class Preset:
    """A named set of MPENConfig fields (``network``), TrainConfig fields (``training``) and how many
    networks the fit trains (``restarts``, the best validation loss kept)."""

    summary: str
    network: Mapping[str, Any] = field(default_factory=dict)
    training: Mapping[str, Any] = field(default_factory=dict)
    restarts: int = 1
    forecast: str = "kept"  # the reward forecast: the kept restart's, or the "mean" of all restarts'
    # the observation head's columns where --observation-columns is not given: None (every column) or
    # "auto" (those the log's actions move, mpen.data.regulation.responding_columns)
    observation_columns: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "network", MappingProxyType(dict(self.network)))
        object.__setattr__(self, "training", MappingProxyType(dict(self.training)))

    def check(self) -> None:
        """ValueError unless every setting is an MPENConfig field (not obs_dim/action_dim) or a TrainConfig
        field."""
        from mpen.models.settings import MPENConfig, TrainConfig

        nets, trains = set(MPENConfig.__dataclass_fields__), set(TrainConfig.__dataclass_fields__)
        bad = (set(self.network) - nets) | ({"obs_dim", "action_dim"} & set(self.network))
        bad |= set(self.training) - trains
        if bad:
            raise ValueError(f"a preset cannot set {sorted(bad)}")
        if self.observation_columns not in (None, AUTO):
            raise ValueError(f"a preset's observation_columns must be None or {AUTO!r}")
        try:
            check_restarts(self.restarts)
            check_forecast(self.forecast)
        except ValueError as e:
            raise ValueError(f"a preset's {e}") from None

    def train_config(self, **given: Any) -> TrainConfig:
        """The preset's TrainConfig with the given fields (None = not given) replaced."""
        from mpen.models.settings import TrainConfig

        return dataclasses.replace(
            TrainConfig(**self.training), **{k: v for k, v in given.items() if v is not None}
        )

    def network_settings(self, **given: Any) -> dict[str, Any]:
        """The preset's network fields with the given ones (None = not given) replaced."""
        return {**self.network, **{k: v for k, v in given.items() if v is not None}}

    def restarts_given(self, given: int | None) -> int:
        """The preset's restarts unless ``given`` (None = not given)."""
        return self.restarts if given is None else given

    def forecast_given(self, given: str | None) -> str:
        """The preset's forecast unless ``given`` (None = not given)."""
        return self.forecast if given is None else given

    def set_pairs(self) -> list[tuple[str, str]]:
        """The preset as `mpen fit --set` pairs (``network.KEY``, ``training.KEY``, ``restarts``,
        ``forecast``), the dotted keys that :class:`mpen.fit_config.FitConfig` and `mpen reproduce` name."""
        from mpen.dotted import show_value

        out = [(f"network.{k}", show_value(v)) for k, v in self.network.items()]
        out += [(f"training.{k}", show_value(v)) for k, v in self.training.items()]
        return [*out, ("restarts", str(self.restarts)), ("forecast", self.forecast)]

    def options(self) -> str:
        """The preset as `mpen fit` options, e.g. ``--state-dim 8 --linear-skip`` (empty for the defaults)."""
        out = []
        for k, v in [*self.network.items(), *self.training.items()]:
            flag = "--" + k.replace("_", "-")
            out.append((flag if v else f"--no-{flag[2:]}") if isinstance(v, bool) else f"{flag} {v}")
        if self.restarts != 1:
            out.append(f"--restarts {self.restarts}")
        if self.forecast != "kept":
            out.append(f"--forecast {self.forecast}")
        if self.observation_columns is not None:
            out.append(f"--observation-columns {self.observation_columns}")
        return " ".join(out)


PRESETS: Mapping[str, Preset] = MappingProxyType(
    {
        "default": Preset("the paper's network and training (the defaults), measured on the cart-pole"),
        "plant": Preset(
            "plant data: many observables, continuous actions, delays, large rewards "
            "(measured on the Industrial Benchmark)",
            network={
                "state_dim": 8,
                "hidden_dim": 32,
                "linear_skip": True,
                "past": 30,
                "observation_weight": 1.0,
            },
            training={
                "horizon_decay": 0.7,
                "lr_schedule": "cosine",
                "max_epochs": 300,
                "patience": 300,
                "val_fraction": 0.0,
                "noise_window": 25,
            },
            restarts=4,
            forecast="mean",
        ),
        "regulator": Preset(
            "a log with failures and discrete actions, for mpen plan's regulator: a wider network whose "
            "state also forecasts the observables the actions move (measured on cart-pole logs)",
            network={"hidden_dim": 24, "observation_weight": 3.0},
            observation_columns="auto",
        ),
    }
)


def check_restarts(restarts: Any) -> None:
    """ValueError unless ``restarts`` (networks a fit trains) is an integer in 1..MAX_MEMBERS."""
    if not isinstance(restarts, int) or isinstance(restarts, bool) or not 1 <= restarts <= MAX_MEMBERS:
        raise ValueError(f"restarts must be an integer in 1..{MAX_MEMBERS}, got {restarts!r}")


def check_forecast(forecast: Any) -> None:
    """ValueError unless ``forecast`` is one of :data:`FORECASTS`."""
    if forecast not in FORECASTS:
        raise ValueError(f"forecast must be one of {', '.join(FORECASTS)}, got {forecast!r}")


AUTO = "auto"  # mpen fit's default: the preset chosen by the data (preset_for)


def preset_for(continuous: bool, failures: bool = False) -> tuple[str, str]:
    """The preset `mpen fit --preset auto` takes for a log, and why: ``plant`` for continuous actions (where
    it was measured better than the defaults: the Industrial Benchmark's logs), ``regulator`` for discrete
    actions in a log with failures (where the regulator it serves was measured to balance the cart-pole
    from logs on which the defaults' table fails), else ``default``. The number of observables does not
    choose: the plant settings were not measured better on many observables with discrete actions."""
    if continuous:
        return "plant", "the actions are continuous"
    if failures:
        return "regulator", "the actions are discrete labels and the log has failures"
    return "default", "the actions are discrete labels and the log has no failures"


def get_preset(name: str) -> Preset:
    """The preset of that name (checked); ValueError naming the known ones otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    PRESETS[name].check()
    return PRESETS[name]


def presets_help() -> str:
    """The table of presets as one paragraph for `mpen fit --help`."""
    auto = (
        f"{AUTO} (the default): plant for continuous actions, regulator for discrete actions in a log with "
        "failures, else default, said in one line"
    )
    named = [f"{n}: {p.summary} ({p.options() or 'no options'})" for n, p in PRESETS.items()]
    return "; ".join([auto, *named])


FIXED_BY_DATA = ("obs_dim", "action_dim")  # network fields the data decide
