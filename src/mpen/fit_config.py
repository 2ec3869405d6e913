"""The settings of a fit as one dataclass, free of JAX: :class:`FitConfig` (`mpen fit` builds its typed
options from its fields, and ``--set KEY=VALUE`` names the same keys)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpen import dotted
from mpen.deploy.limits import MAX_MEMBERS
from mpen.dotted import documented
from mpen.presets import (
    AUTO,
    FIXED_BY_DATA,
    FORECASTS,
    PRESETS,
    check_forecast,
    check_restarts,
    get_preset,
    preset_for,
    presets_help,
)

if TYPE_CHECKING:
    from mpen.data.io import Dataset
    from mpen.pipeline import FitSetup

OWN_KEYS = ("preset", "min_episode_length", "seed", "restarts", "forecast")  # FitConfig's own options


@dataclass(frozen=True)
class FitConfig:
    """What a fit trains with beside the data: a named set of settings (``preset``), the network and training
    fields given over it (``network``: MPENConfig fields, ``training``: TrainConfig fields), the restarts,
    the reward forecast and the seed. Each field is checked here; None means the preset's."""

    preset: str = documented(
        f"named settings, which the options below override. {presets_help()}",
        choices=(AUTO, *PRESETS),
        default=AUTO,
    )
    min_episode_length: int | None = documented(
        "skip shorter episodes (default: the past window, P+1 rows)", default=None
    )
    seed: int = documented("initialization, split and minibatch seed (default 0)", default=0)
    restarts: int | None = documented(
        "train this many networks from different initializations (one program, the same validation "
        f"episodes) and keep the one of lowest validation loss; 1 to {MAX_MEMBERS} (default: the preset's; "
        "plant 4, else 1)",
        default=None,
    )
    forecast: str | None = documented(
        "the reward forecast of a fit with restarts: 'kept' (the kept restart's) or 'mean' (the mean of "
        "every restart's; all networks are stored, the state stays the kept one's) (default: the preset's; "
        "plant mean, else kept)",
        choices=FORECASTS,
        default=None,
    )
    # the observation columns whose forecast error counts (names, resolved against the data's columns)
    observation_columns: tuple[str, ...] | None = None
    network: Mapping[str, Any] = field(default_factory=dict)  # MPENConfig fields given over the preset's
    training: Mapping[str, Any] = field(default_factory=dict)  # TrainConfig fields given over the preset's

    def __post_init__(self) -> None:
        object.__setattr__(self, "network", MappingProxyType(dict(self.network)))
        object.__setattr__(self, "training", MappingProxyType(dict(self.training)))
        if self.preset != AUTO:
            get_preset(self.preset)  # names the known ones
        if not _an_int(self.seed):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if self.restarts is not None:
            check_restarts(self.restarts)
        if self.forecast is not None:
            check_forecast(self.forecast)
        if self.min_episode_length is not None and not (
            _an_int(self.min_episode_length) and self.min_episode_length >= 1
        ):
            raise ValueError(
                f"min_episode_length must be a positive integer, got {self.min_episode_length!r}"
            )
        if self.observation_columns is not None and not self.observation_columns:
            raise ValueError("observation_columns names no column")
        _check_keys("network", self.network, _network_fields())
        _check_keys("training", self.training, _training_fields())

    def with_sets(self, pairs: Iterable[tuple[str, str]]) -> FitConfig:
        """A copy with ``KEY=VALUE`` pairs applied in order: ``network.KEY`` (an MPENConfig field),
        ``training.KEY`` (a TrainConfig field; ``mpen.network.KEY`` and ``mpen.training.KEY``, as ``mpen
        reproduce`` names them, are the same keys) or one of the fit's own fields (``seed``, ``restarts``,
        ...). ValueError for an unknown key or a value of the wrong type."""
        cfg = self
        for key, value in pairs:
            group, _, name = key.removeprefix("mpen.").partition(".")
            if group == "network" and name:
                cfg = dataclasses.replace(
                    cfg, network={**cfg.network, name: _network_value(cfg, name, value)}
                )
            elif group == "training" and name:
                cfg = dataclasses.replace(cfg, training={**cfg.training, name: _training_value(name, value)})
            elif key in OWN_KEYS:
                parsed = dotted.parse_setting(key, value, dotted.declared_like(FitConfig, key))
                cfg = dataclasses.replace(cfg, **{key: parsed})
            else:
                raise ValueError(
                    f"unknown setting {key!r}; mpen fit takes network.KEY, training.KEY and "
                    + ", ".join(OWN_KEYS)
                )
        return cfg

    def preset_name(self, continuous: bool, failures: bool = False) -> tuple[str, str]:
        """The preset's name, and for ``auto`` the line that says which it chose and why (empty when
        named)."""
        if self.preset != AUTO:
            return self.preset, ""
        name, why = preset_for(continuous, failures)
        others = " or ".join(f"--preset {n}" for n in ("default", "regulator", "plant") if n != name)
        return name, f"preset {name} ({why}; {others} for other settings)"

    def prepare(self, data: Dataset, warn: Callable[[str], None] | None = None) -> tuple[FitSetup, str]:
        """The checked fit of ``data`` (:func:`mpen.pipeline.prepare_fit`, short episodes skipped with a
        warning), and the line that says which preset ``auto`` chose (empty when named); a ValueError says
        which preset its settings were taken with."""
        from mpen.pipeline import prepare_fit

        name, chosen = self.preset_name(data.continuous, bool(data.transitions.terminal.any()))
        named = get_preset(name)
        network = {**named.network_settings(), **self.network}
        # the preset's head columns only where its head is on (an --observation-weight 0 turns it off)
        weighted = (network.get("observation_weight") or 0) > 0
        heads, why = self._head_columns(data, named.observation_columns if weighted else None)
        chosen = "; ".join(x for x in (chosen, why) if x)
        if heads is not None and "observation_columns" not in self.network:
            network["observation_columns"] = heads
        try:
            setup = prepare_fit(
                data,
                network,
                named.train_config(**self.training),
                self.min_episode_length,
                warn=warn,
                restarts=named.restarts_given(self.restarts),
                forecast=named.forecast_given(self.forecast),
            )
        except ValueError as e:
            raise ValueError(f"{e} (with the {chosen})" if chosen else str(e)) from None
        return dataclasses.replace(setup, preset=None if name == "default" else name), chosen

    def _head_columns(
        self, data: Dataset, preset_columns: str | None = None
    ) -> tuple[tuple[int, ...] | None, str]:
        """``observation_columns`` (or, not given, the preset's) as indices into the observation columns
        (None: every column), and for ``auto`` the line that says which columns it took: those the log's
        actions move (:func:`mpen.data.regulation.responding_columns`)."""
        obs = data.columns.obs
        given = self.observation_columns
        if given is None:
            given = None if preset_columns is None else (preset_columns,)
        if given is None:
            return None, ""
        if given == (AUTO,) and AUTO not in obs:
            from mpen.data.regulation import responding_columns

            n_actions = None if data.continuous else len(data.action_labels)
            idx, why = responding_columns(data.transitions, obs, n_actions)
            return idx, f"observation columns {why}"
        unknown = [n for n in given if n not in obs]
        if unknown:
            raise ValueError(
                f"--observation-columns: {unknown[0]!r} is not an --obs column ({', '.join(obs)})"
            )
        return tuple(obs.index(n) for n in given), ""


def _an_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _network_fields() -> dict[str, dataclasses.Field]:
    from mpen.models.settings import MPENConfig

    return {f.name: f for f in dataclasses.fields(MPENConfig) if f.name not in FIXED_BY_DATA}


def _training_fields() -> dict[str, dataclasses.Field]:
    from mpen.models.settings import TrainConfig

    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def _check_keys(group: str, given: Mapping[str, Any], fields: Mapping[str, Any]) -> None:
    for name in given:
        if name in FIXED_BY_DATA and group == "network":
            raise ValueError(f"setting 'network.{name}' is not set with --set: the data decide it")
        if name not in fields:
            raise ValueError(f"unknown setting '{group}.{name}'; fields here: {', '.join(sorted(fields))}")


def _network_value(cfg: FitConfig, name: str, value: str) -> Any:
    """``network.NAME=VALUE`` parsed as the field's type (its current value's, else its default's)."""
    fields = _network_fields()
    _check_keys("network", {name: None}, fields)
    f = fields[name]
    like = cfg.network.get(name, f.default if f.default is not dataclasses.MISSING else "")
    return dotted.parse_setting(f"network.{name}", value, like)


def _training_value(name: str, value: str) -> Any:
    """``training.NAME=VALUE`` parsed (and checked) as the TrainConfig field's type."""
    from mpen.models.settings import TrainConfig

    return getattr(dotted.override(TrainConfig(), name, value, "training."), name)
