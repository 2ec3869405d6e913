"""The settings of a network and its training, free of JAX: the MPEN's architecture (:class:`MPENConfig`),
its optimization (:class:`TrainConfig`) and recurrent control's policy training (:class:`ControlConfig`).
Each validates its own fields; model files store them (``to_dict`` / ``from_dict``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

from mpen.deploy.limits import MAX_LAGS, MAX_PARAMETERS
from mpen.dotted import added, added_fields, documented, without_added_defaults
from mpen.models.noise_weights import check_noise_window

LR_SCHEDULES = ("constant", "cosine")  # TrainConfig.lr_schedule
VAL_SPLITS = ("shared", "folds")  # TrainConfig.val_split


def fields_without_later_defaults(config) -> dict:
    """``asdict(config)`` less the fields added later (marked ``added("model")``) that are at their default,
    so the settings recorded in model files and the cache keys of earlier trainings stay as they were."""
    return without_added_defaults(config, "model")


@dataclass(frozen=True)
class MPENConfig:
    """Architecture of one MPEN (every field is stored in the model's config.json)."""

    obs_dim: int
    action_dim: int  # one-hot width for discrete actions, number of columns for continuous ones
    # past lags: observations z_{-P}..z_0 feed the past network
    past: int = documented("past lags P (default 10, at most 1,000)", default=10)
    # future lags: rewards r_0..r_F are the targets
    future: int = documented("future reward steps F (default 25, at most 1,000)", default=25)
    state_dim: int = documented("size of the extracted state (default 4)", default=4)  # s_0
    # width of the past and future networks; 0 = state_dim (clusters merged)
    hidden_dim: int = documented("width of past/future networks; 0 = state_dim (default 0)", default=0)
    # transition connectors: matrix + tanh, or small MLP
    connector: Literal["linear", "mlp"] = documented(
        "transition connectors (default linear)", ("linear", "mlp"), default="linear"
    )
    mlp_hidden: int = 16  # hidden width of "mlp" connectors
    # hidden width of the reward output g(s, a)
    reward_hidden: int = documented("hidden width of the reward output (default 16)", default=16)
    # "reward": the MPEN (eq. 5-6); "observation": the observation-predicting baseline of eq. 3 (the
    # dynamically consistent RNN of the paper's refs [2, 4]): same past/future structure, but the output
    # g(u_k, a_k) predicts the normalized observation z_{t+k} (all obs_dim of them) at k = 0..F
    target: Literal["reward", "observation"] = added("model", default="reward")
    # a bias-free linear map of its input added to every connector and the output
    linear_skip: bool = added(
        "model", help="a linear path beside every tanh layer of the network (default off)", default=False
    )
    # > 0: the normalized observations entering the past network are clipped at +-input_clip (in sd of the
    # training data), the same in training and in every recall (JAX, NumPy, policy files); 0 = off
    input_clip: float = added("model", default=0.0)
    # > 0 (with target="reward"): a second output head predicts the normalized observations z_{t+k} at
    # k = 0..F from the same states, and its mean squared error, times this weight, joins the reward loss:
    # an auxiliary task that makes the state keep what the observations show even where rewards are rare
    # (it also pulls irrelevant observables into the state); 0 = the paper's reward-only MPEN
    observation_weight: float = added(
        "model",
        help="> 0: a second head also predicts the observations, its error times this weight added to the "
        "reward loss (keeps more of them in the state, irrelevant ones too; default 0 = off)",
        default=0.0,
    )
    # with observation_weight: the observables (indices into the observation columns) whose error counts in
    # the auxiliary loss, so that the state keeps those (e.g. the ones a regulator keeps at a set-point)
    # and not every irrelevant observable beside them; () = all of them
    observation_columns: tuple[int, ...] = added("model", default=())

    def __post_init__(self) -> None:
        for name in (
            "obs_dim",
            "action_dim",
            "past",
            "future",
            "state_dim",
            "hidden_dim",
            "mlp_hidden",
            "reward_hidden",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"MPEN setting {name} must be a non-negative integer, got {v!r}")
        for name in ("obs_dim", "action_dim", "state_dim", "reward_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"MPEN setting {name} must be at least 1")
        if not isinstance(self.linear_skip, bool):
            raise ValueError(f"MPEN setting linear_skip must be true or false, got {self.linear_skip!r}")
        if self.connector not in ("linear", "mlp"):
            raise ValueError(f"unknown connector {self.connector!r}: use 'linear' or 'mlp'")
        if self.target not in ("reward", "observation"):
            raise ValueError(f"unknown target {self.target!r}: use 'reward' or 'observation'")
        clip = self.input_clip
        if isinstance(clip, bool) or not isinstance(clip, int | float) or not 0 <= clip < float("inf"):
            raise ValueError(f"MPEN setting input_clip must be a finite number >= 0, got {clip!r}")
        ow = self.observation_weight
        if isinstance(ow, bool) or not isinstance(ow, int | float) or not 0 <= ow < float("inf"):
            raise ValueError(f"MPEN setting observation_weight must be a finite number >= 0, got {ow!r}")
        if ow and self.target != "reward":
            raise ValueError("MPEN setting observation_weight is for target='reward' (an auxiliary head)")
        cols = self.observation_columns
        if isinstance(cols, list | tuple):  # a list as config.json has it, strings as --set gives them
            cols = tuple(int(c) if isinstance(c, str) and c.strip().isdigit() else c for c in cols)
            object.__setattr__(self, "observation_columns", cols)
        if not isinstance(cols, tuple) or not all(
            isinstance(c, int) and not isinstance(c, bool) and 0 <= c < self.obs_dim for c in cols
        ):
            raise ValueError(
                f"MPEN setting observation_columns must be indices of observables (0 to obs_dim - 1), "
                f"got {cols!r}"
            )
        if len(set(cols)) != len(cols):
            raise ValueError(f"MPEN setting observation_columns names an observable twice: {list(cols)}")
        if cols and not ow:
            raise ValueError("MPEN setting observation_columns needs observation_weight > 0")
        for name in ("past", "future"):
            if getattr(self, name) > MAX_LAGS:
                raise ValueError(
                    f"MPEN setting {name} must be at most {MAX_LAGS:,}, got {getattr(self, name):,}"
                )
        if self.n_params > MAX_PARAMETERS:
            raise ValueError(
                f"this MPEN would have {self.n_params:,} weights; the limit is {MAX_PARAMETERS:,} "
                "(use a smaller hidden_dim, state_dim or mlp_hidden)"
            )

    @property
    def n_params(self) -> int:
        """Number of weights (the sizes of :func:`init_params`, computed without building them)."""
        h, s, z, a = self.width, self.state_dim, self.obs_dim, self.action_dim

        skip = self.linear_skip

        def conn(n_in: int, n_out: int) -> int:
            lin = n_in * n_out if skip else 0
            if self.connector == "mlp":
                m = self.mlp_hidden
                return n_in * m + m + m * n_out + n_out + lin
            return n_in * n_out + n_out + lin

        rh = self.reward_hidden

        def head(out: int) -> int:
            return (h + a) * rh + rh + rh * out + out + ((h + a) * out if skip else 0)

        heads = head(1 if self.target == "reward" else z) + (head(z) if self.observation_weight else 0)
        total = conn(h + z + a + 1, h) + 2 * conn(h + a, h) + heads
        return total + (conn(h, s) + conn(s, h) if h != s else 0)

    @property
    def width(self) -> int:
        """Width of the past and future recurrent clusters."""
        return self.hidden_dim or self.state_dim

    def to_dict(self) -> dict:
        """Every field; those added later (``added("model")``) only when they are not at their default."""
        return fields_without_later_defaults(self)

    @classmethod
    def from_dict(cls, d: dict) -> MPENConfig:
        fields = cls.__dataclass_fields__
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"unknown MPEN config fields: {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (stored with the model)."""

    learning_rate: float = documented("Adam step size (default 3e-3)", default=3e-3)
    batch_size: int = documented("minibatch size (default 128)", default=128)  # windows
    # hard cap on passes over the training windows
    max_epochs: int = documented("epoch cap (default 300)", default=300)
    # stop after this many epochs without a better validation loss
    patience: int = documented("early-stopping patience in epochs (default 20)", default=20)
    grad_clip: float = 1.0  # global gradient-norm clip
    # share of episodes held out for early stopping
    val_fraction: float = documented("share of episodes held out (default 0.2)", default=0.2)
    optimizer: str = "adam"  # "adam" or "sgd"
    # "constant", or "cosine": the step size decays along a half cosine from learning_rate to
    # learning_rate * final_lr over max_epochs (early stopping may end training before)
    lr_schedule: str = added(
        "model",
        help="constant, or cosine: decay to 1 % of --learning-rate over --max-epochs (default constant)",
        choices=LR_SCHEDULES,
        default="constant",
    )
    # with lr_schedule="cosine": the last step size as a share of learning_rate
    final_lr: float = added("model", default=0.01)
    # weight of the error at horizon k (k = 0..F) in the loss: horizon_decay ** k (1: all horizons alike,
    # as in the paper; below 1 puts the present and the near future first). Training and validation loss.
    horizon_decay: float = added(
        "model",
        help="loss weight of horizon k is this ** k, in (0, 1]; 1 = all horizons alike (default 1)",
        default=1.0,
    )
    # decoupled weight decay per step (AdamW; with sgd added to the gradient)
    weight_decay: float = added(
        "model", help="decoupled weight decay per step (AdamW), >= 0 (default 0)", default=0.0
    )
    # sd of Gaussian noise added to the normalized past observations (training only)
    input_noise: float = added(
        "model",
        help="sd of Gaussian noise added to the standardized past observations in training, >= 0 "
        "(a regularizer; default 0)",
        default=0.0,
    )
    # the validation episodes of a fit with restarts: "shared" (every restart holds out the same ones, so
    # their validation losses compare) or "folds" (restart k holds out the k-th block of episodes, so the
    # restarts together train on every episode; see mpen.pipeline.fit)
    val_split: str = added(
        "model",
        help="validation episodes of the restarts: shared (the same for all, the lowest validation loss "
        "kept) or folds (restart k holds out the k-th block of episodes, so together they train on all; "
        "the first restart is kept for the state) (default: the preset's; shared)",
        choices=VAL_SPLITS,
        default="shared",
    )
    # > 0: validate (and keep) an exponential moving average of the weights over the minibatch updates,
    # this decay per update (0.999: about the last 1,000 updates); training goes on from the raw weights
    weight_average: float = added(
        "model",
        help="in [0, 1): > 0 validates and keeps a moving average of the weights over the updates, "
        "this decay per update (e.g. 0.999; default 0 = the weights themselves)",
        default=0.0,
    )
    # > 0: weigh each reward target by the inverse of its noise variance, estimated from a horizon-0 ridge
    # regression's squared residuals over this many rows around it (mpen.models.noise_weights); 0: alike
    noise_window: int = added(
        "model",
        help="> 0: weigh each reward target by 1 / its noise variance, estimated from a linear "
        "regression's squared errors over this many rows around it (noisy rows count less; default 0 "
        "= all alike)",
        default=0,
    )

    def __post_init__(self) -> None:
        for ok, msg in self._checks():
            if not ok:
                raise ValueError(msg)
        check_noise_window(self.noise_window)
        noise = self.input_noise
        if isinstance(noise, bool) or not isinstance(noise, int | float) or not 0 <= noise < float("inf"):
            raise ValueError(f"training setting input_noise must be a finite number >= 0, got {noise!r}")
        avg = self.weight_average
        if isinstance(avg, bool) or not isinstance(avg, int | float) or not 0 <= avg < 1:
            raise ValueError(f"training setting weight_average must be in [0, 1), got {avg!r}")

    def _checks(self) -> list[tuple[bool, str]]:
        """(holds, message) for each field's range."""
        inf = float("inf")
        return [
            (self.max_epochs >= 1, "max_epochs must be at least 1"),
            (self.batch_size >= 1, "batch_size must be at least 1"),
            (self.patience >= 1, "patience must be at least 1"),
            (
                0 < self.learning_rate < inf,
                f"learning_rate must be positive and finite, got {self.learning_rate}",
            ),
            (0.0 <= self.val_fraction < 1.0, "val_fraction must be in [0, 1)"),
            (self.grad_clip > 0, "grad_clip must be positive"),
            (
                self.lr_schedule in LR_SCHEDULES,
                f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}",
            ),
            (0.0 <= self.final_lr <= 1.0, f"final_lr must be in [0, 1], got {self.final_lr}"),
            (0.0 < self.horizon_decay <= 1.0, f"horizon_decay must be in (0, 1], got {self.horizon_decay}"),
            (
                0.0 <= self.weight_decay < inf,
                f"weight_decay must be >= 0 and finite, got {self.weight_decay}",
            ),
            (
                self.val_split in VAL_SPLITS,
                f"val_split must be one of {', '.join(VAL_SPLITS)}, got {self.val_split!r}",
            ),
            (
                self.val_split != "folds" or self.val_fraction > 0,
                "val_split folds needs val_fraction > 0 (with 0 no episode is held out, so there are no "
                "folds)",
            ),
        ]

    def to_dict(self) -> dict:
        """Every field; those added later (``added("model")``) only when not at their default."""
        return fields_without_later_defaults(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown training settings: {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class ControlConfig:
    """Policy network and its training through the frozen MPEN."""

    hidden: int = 32  # policy MLP hidden width (tanh)
    horizon: int = documented(f"steps through the future network (0: F+1; at most {MAX_LAGS:,})", default=0)
    gamma: float = documented("discount of the predicted rewards", default=1.0)
    steps: int = documented("policy training steps", default=1_500)
    batch_size: int = 256  # start states per step
    learning_rate: float = 3e-3
    entropy: float = 0.01  # entropy bonus at the start, fading linearly to 0 at the end
    # train through every network of a model fitted with restarts (``mpen fit --forecast mean``): the policy
    # reads the kept network's state, every network predicts the rewards of its actions, and the objective is
    # their mean less ``pessimism`` times their standard deviation per step
    members: bool = documented(
        "train through every network of a model fitted with restarts and --forecast mean (--preset plant), "
        "acting on the kept one's state",
        default=False,
    )
    pessimism: float = documented(
        "with --members: maximize the networks' mean predicted reward less this many deviations", default=0.0
    )

    def __post_init__(self) -> None:
        for name in ("hidden", "steps", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"control setting {name} must be an integer >= 1, got {value!r}")
        h = self.horizon
        if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h <= MAX_LAGS + 1:
            raise ValueError(f"control setting horizon must be in [0, {MAX_LAGS + 1:,}] (0: F+1), got {h!r}")
        checks = (
            ("gamma", 0 < self.gamma <= 1, "in (0, 1]"),
            ("learning_rate", 0 < self.learning_rate < float("inf"), "finite and > 0"),
            ("entropy", 0 <= self.entropy < float("inf"), "finite and >= 0"),
            ("pessimism", 0 <= self.pessimism < float("inf"), "finite and >= 0"),
        )
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"control setting {name} must be {rule}, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# the fields added after the first model files (by their ``added("model")`` mark): name -> default
MPEN_LATER_FIELDS = added_fields(MPENConfig, "model")
TRAIN_LATER_FIELDS = added_fields(TrainConfig, "model")
