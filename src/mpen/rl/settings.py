"""The settings of the Q-network stages, free of JAX: fitted Q iteration (:class:`NFQConfig`) and fitted Q
evaluation (:class:`FQEConfig`). Each validates its own fields."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

OPTIMIZERS = ("adam", "rprop")


SCALINGS = ("refit", "fixed", "whiten", "whiten-refit")


@dataclass(frozen=True)
class NFQConfig:
    """Fitted Q iteration: network, iterations and optimizer."""

    gamma: float = 0.9  # discount (the paper's table discount; higher values are an option)
    hidden: tuple[int, ...] = (32, 32)  # tanh hidden layers of the Q network
    iterations: int = 20  # fitted-Q iterations per re-fit (each builds new targets)
    steps: int = 100  # optimizer steps per iteration
    batch_size: int = 512  # transitions per step ("adam"); "rprop" uses all transitions (full batch)
    optimizer: str = "adam"  # "adam" (minibatch) or "rprop" (full batch, the original NFQ)
    learning_rate: float = 1e-3  # Adam step size (Rprop adapts its own)
    warm_start: bool = True  # continue from the previous network (else every iteration starts afresh)
    average: float = 0.0  # > 0: targets and actions use a running average of the weights (Polyak, this rate)
    scaling: str = "refit"  # input scaling: "refit" (standardize on every fit's data), "fixed" (the first
    # fit's standardization, kept), "whiten" (PCA whitening of the first fit's data, kept), "whiten-refit"
    terminal_fraction: float = 0.0  # share of every minibatch drawn from the failing transitions ("adam")
    ensemble: int = 1  # Q networks fitted side by side (own init and minibatches); targets and actions use
    # their mean Q, less ``pessimism`` times their standard deviation
    pessimism: float = 0.0  # ensembles: act and bootstrap on mean - pessimism * sd over the members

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
