"""The settings of the RL algorithms, free of JAX: the table (:class:`TableConfig`), fitted Q iteration
(:class:`NFQConfig`) and fitted Q evaluation (:class:`FQEConfig`). Each validates its own fields."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from mpen.dotted import documented

GRID_METHODS = ("fixed", "uniform", "sigma", "quantile")
ROTATIONS = ("none", "pca", "whiten")


@dataclass(frozen=True)
class TableConfig:
    """Discretization, tabular model and policy iteration."""

    gamma: float = documented("discount", default=0.9)  # the paper's
    bins: int = documented(  # 0 = per use (8 for 4-D states, 16 for the 3-D observation online)
        "bins per state dimension, at least 2 (0: 8)", default=0
    )
    method: str = "fixed"  # "fixed" ranges, "uniform" (robust range), "sigma" (mean +- k sd), "quantile"
    clip: float = 0.01  # robust range for "uniform": [quantile(clip), quantile(1 - clip)]
    sigma: float = 4.0  # half-width in standard deviations for "sigma"
    rotate: str = "none"  # "none", "pca" or "whiten" before binning
    refit: bool = True  # refit fitted edges on all transitions at every re-plan (else on the first data)
    min_count: int = documented("pairs tried fewer times count as failure", default=5)
    failure_prior: float = documented("failure pseudo-counts per tried pair", default=0.02)
    components: int = 0  # > 0: the grid on this many leading principal axes only (PCA unless "whiten"); last,
    # so that the field order of older results files stays

    def __post_init__(self) -> None:
        checks = [
            (0.0 <= self.gamma < 1.0, f"gamma must be in [0, 1), got {self.gamma}"),
            (
                _is_int(self.bins) and (self.bins == 0 or self.bins >= 2),
                f"bins must be 0 or >= 2, got {self.bins}",
            ),
            (
                self.method in GRID_METHODS,
                f"method must be one of {', '.join(GRID_METHODS)}, got {self.method!r}",
            ),
            (0.0 <= self.clip < 0.5, f"clip must be in [0, 0.5), got {self.clip}"),
            (self.sigma > 0 and math.isfinite(self.sigma), f"sigma must be positive, got {self.sigma}"),
            (self.rotate in ROTATIONS, f"rotate must be one of {', '.join(ROTATIONS)}, got {self.rotate!r}"),
            (
                _is_int(self.components) and self.components >= 0,
                f"components must be an integer >= 0, got {self.components}",
            ),
            (
                _is_int(self.min_count) and self.min_count >= 1,
                f"min_count must be >= 1, got {self.min_count}",
            ),
            (
                math.isfinite(self.failure_prior) and self.failure_prior >= 0,
                f"failure_prior must be finite and >= 0, got {self.failure_prior}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"table.{message}")

    def to_dict(self) -> dict:
        return asdict(self)


def _is_int(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


OPTIMIZERS = ("adam", "rprop")


SCALINGS = ("refit", "fixed", "whiten", "whiten-refit")


@dataclass(frozen=True)
class NFQConfig:
    """Fitted Q iteration: network, iterations and optimizer."""

    gamma: float = documented("discount", default=0.9)  # the paper's table discount
    hidden: tuple[int, ...] = (32, 32)  # tanh hidden layers of the Q network
    iterations: int = documented("fitted Q iterations", default=20)  # per re-fit (each builds new targets)
    steps: int = documented("optimizer steps per iteration", default=100)
    batch_size: int = 512  # transitions per step ("adam"); "rprop" uses all transitions (full batch)
    optimizer: str = "adam"  # "adam" (minibatch) or "rprop" (full batch, the original NFQ)
    learning_rate: float = 1e-3  # Adam step size (Rprop adapts its own)
    warm_start: bool = True  # continue from the previous network (else every iteration starts afresh)
    average: float = 0.0  # > 0: targets and actions use a running average of the weights (Polyak, this rate)
    scaling: str = "refit"  # input scaling: "refit" (standardize on every fit's data), "fixed" (the first
    # fit's standardization, kept), "whiten" (PCA whitening of the first fit's data, kept), "whiten-refit"
    terminal_fraction: float = 0.0  # share of every minibatch drawn from the failing transitions ("adam")
    # Q networks fitted side by side (own init and minibatches); targets and actions use their mean Q, less
    # ``pessimism`` times their standard deviation
    ensemble: int = documented("Q networks fitted side by side", default=1)
    pessimism: float = documented(  # act and bootstrap on mean - pessimism * sd over the members
        "with an ensemble: act on the members' mean Q less this many standard deviations", default=0.0
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"nfq.optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"nfq.gamma must be in [0, 1), got {self.gamma}")
        for name in ("iterations", "steps", "batch_size", "ensemble"):
            if getattr(self, name) < 1:
                raise ValueError(f"nfq.{name} must be at least 1, got {getattr(self, name)}")
        if self.scaling not in SCALINGS:
            raise ValueError(f"nfq.scaling must be one of {', '.join(SCALINGS)}, got {self.scaling!r}")
        if not 0.0 <= self.terminal_fraction <= 1.0:
            raise ValueError(f"nfq.terminal_fraction must be in [0, 1], got {self.terminal_fraction}")
        if not self.pessimism >= 0.0:
            raise ValueError(f"nfq.pessimism must be at least 0, got {self.pessimism}")
        if self.pessimism > 0 and self.ensemble < 2:
            raise ValueError("nfq.pessimism needs an ensemble (nfq.ensemble >= 2): it is the members' spread")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"nfq.hidden must be positive layer widths, got {self.hidden}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FQEConfig:
    """Fitted Q evaluation: the Q network, its iterations, and the bootstrap interval."""

    gamma: float = 0.99  # discount of the value that is estimated
    hidden: tuple[int, ...] = (32, 32)  # tanh hidden layers
    iterations: int = 0  # fitted iterations (a frozen target each); 0 = horizons / (1 - gamma)
    horizons: float = 5.0  # iterations = 0: this many effective horizons 1 / (1 - gamma) (gamma^K = e^-5)
    steps: int = 20  # Adam steps per iteration (one Adam state throughout)
    batch_size: int = 256
    learning_rate: float = 1e-3
    decay: float = 0.2  # share of the iterations at the end over which the step size falls to 1/10
    target_margin: float = 1.0  # targets clipped to the feasible range widened by this many widths
    bootstrap: int = 0  # replicates over episodes for the interval (0 = point estimate only)
    level: float = 0.9  # central mass of the percentile interval

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"fqe.gamma must be in [0, 1), got {self.gamma}")
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"fqe.{name} must be at least 1, got {getattr(self, name)}")
        if self.iterations < 0:
            raise ValueError(f"fqe.iterations must be at least 0 (0: automatic), got {self.iterations}")
        if not 0 < self.horizons < 1e3:
            raise ValueError(f"fqe.horizons must be in (0, 1000), got {self.horizons}")
        if self.bootstrap < 0:
            raise ValueError(f"fqe.bootstrap must be at least 0, got {self.bootstrap}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"fqe.level must be in (0, 1), got {self.level}")
        if not 0 < self.learning_rate < math.inf:
            raise ValueError(f"fqe.learning_rate must be positive, got {self.learning_rate}")
        if not 0.0 <= self.decay <= 1.0:
            raise ValueError(f"fqe.decay must be in [0, 1], got {self.decay}")
        if not 0.0 <= self.target_margin < math.inf:
            raise ValueError(f"fqe.target_margin must be at least 0, got {self.target_margin}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"fqe.hidden must be positive layer widths, got {self.hidden}")

    @property
    def n_iterations(self) -> int:
        """The iterations that run: ``iterations``, or ``horizons / (1 - gamma)`` (at least 1)."""
        if self.iterations:
            return self.iterations
        return max(1, math.ceil(self.horizons / (1.0 - self.gamma)))

    def to_dict(self) -> dict:
        return asdict(self) | {"n_iterations": self.n_iterations}
