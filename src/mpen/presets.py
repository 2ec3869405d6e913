"""Named sets of network and training settings for `mpen fit --preset NAME` (and ``pipeline.fit(preset=)``).

``default`` is the paper's network and training (the MPENConfig and TrainConfig defaults), measured on the
cart-pole. ``plant`` is for data like an industrial plant's: many observables, continuous actions, effects
that arrive several steps late, rewards in the hundreds with long tails. It was chosen on development logs of
the Industrial Benchmark and is reported on held-out episodes in studies/industrial_benchmark/README.md:

- a wider network with a bottleneck (``hidden_dim`` 32, ``state_dim`` 8): the delayed effects and the hidden
  states need more than four tanh units;
- ``linear_skip``: a linear path beside every tanh layer, so that large, nearly linear effects are carried
  without saturating;
- ``horizon_decay`` 0.7: the near horizons count most in the loss (otherwise the large errors of the far
  horizons decide the fit and the present reward is forecast worse than by a linear regression);
- a cosine learning-rate schedule on every episode (``val_fraction`` 0): nothing is held out (against the
  validated fit it replaced, 5 of 21 episodes held out: a third more data, horizon 0 lower on all four logs
  measured by 2-6 %). The model then has no validation episodes: score it on episodes it did not train on
  (``mpen evaluate --data test.csv``), or give ``--val-fraction 0.2 --noise-window 0`` for the validated fit;
- every reward target weighed by 1 / its noise variance (``noise_window`` 25: estimated over the 25 rows
  around it from a ridge regression's residuals), over 300 epochs (``max_epochs`` and ``patience`` 300):
  unweighted, the network learns the noise of its noisy training rows, and 300 epochs made that worse (200
  was the preset's before); weighted, it stops learning that noise, and 300 epochs lower horizon 0 in the
  median of three fit seeds on logs 2 and 0 (234 against 242, 512 against 523), at 1.5-1.8x the fit time.
  ``--noise-window 0 --max-epochs 200 --patience 200`` gives the unweighted fit of before;
- four restarts (``restarts`` 4): four initializations as one program, the lowest loss kept for the state
  (on every log the far horizons 11-14 % better; the fit costs nearly four times one);
- the mean of the four restarts' forecasts (``forecast`` "mean"; the state stays the kept restart's): below
  the in-sample ridge at every horizon on every log, where the kept restart alone was not at horizon 0.
- a second head that also forecasts the observations (``observation_weight`` 1) and 30 past lags
  (``past`` 30): lower at horizons 5-25 on all four logs measured (horizon 25 by 37-69 %), at horizon 0
  on three (by 5-11 %; the fourth +0.7 %), and a model whose forecasts of held actions rank them right,
  which a planner needs (``mpen plan --method mpc``); the fit takes 879-1,339 s a log on 2 cores, and
  episodes shorter than the window's 31 rows are skipped (``--past 10`` beside the preset for short ones).

Options given explicitly (on the command line, or in ``network`` / ``training``) override a preset's values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

FORECASTS = ("kept", "mean")  # mpen fit --forecast

if TYPE_CHECKING:  # this module stays light: the CLI builds its help text from it without JAX
    from mpen.models.training import TrainConfig


@dataclass(frozen=True)
class Preset:
    """A named set of MPENConfig fields (``network``), TrainConfig fields (``training``) and how many
    networks the fit trains (``restarts``, the best validation loss kept)."""

    summary: str
    network: Mapping[str, Any] = field(default_factory=dict)
    training: Mapping[str, Any] = field(default_factory=dict)
    restarts: int = 1
    forecast: str = "kept"  # the reward forecast: the kept restart's, or the "mean" of all restarts'

    def __post_init__(self) -> None:
        object.__setattr__(self, "network", MappingProxyType(dict(self.network)))
        object.__setattr__(self, "training", MappingProxyType(dict(self.training)))

    def check(self) -> None:
        """ValueError unless every setting is an MPENConfig field (not obs_dim/action_dim) or a TrainConfig
        field."""
        from mpen.models.mpen import MPENConfig
        from mpen.models.training import TrainConfig

        nets, trains = set(MPENConfig.__dataclass_fields__), set(TrainConfig.__dataclass_fields__)
        bad = (set(self.network) - nets) | ({"obs_dim", "action_dim"} & set(self.network))
        bad |= set(self.training) - trains
        if bad:
            raise ValueError(f"a preset cannot set {sorted(bad)}")
        if not isinstance(self.restarts, int) or self.restarts < 1:
            raise ValueError(f"a preset's restarts must be a positive integer, got {self.restarts!r}")
        if self.forecast not in FORECASTS:
            raise ValueError(
                f"a preset's forecast must be one of {', '.join(FORECASTS)}, got {self.forecast!r}"
            )

    def train_config(self, **given: Any) -> TrainConfig:
        """The preset's TrainConfig with the given fields (None = not given) replaced."""
        from mpen.models.training import TrainConfig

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
    }
)


def get_preset(name: str) -> Preset:
    """The preset of that name (checked); ValueError naming the known ones otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    PRESETS[name].check()
    return PRESETS[name]


def presets_help() -> str:
    """The table of presets as one paragraph for `mpen fit --help`."""
    return "; ".join(f"{n}: {p.summary} ({p.options() or 'no options'})" for n, p in PRESETS.items())
