"""The settings of the paper's experiment, free of JAX: the online protocol (:class:`ProtocolConfig`), how
the MPEN conditions build their state estimator (:class:`MPENSettings`, with :class:`InitialData`), and the
rounds of recurrent control and model-predictive control (:class:`RCNNSettings`, :class:`MPCSettings`).
Each validates its own fields; what needs the plant or the networks is imported when it runs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from mpen.deploy.mpc import candidate_plans
from mpen.dotted import added
from mpen.models.settings import ControlConfig, MPENConfig, TrainConfig
from mpen.stages.settings import MPCPlans

INITIAL_DATA = ("random", "persistent", "behaviour")  # what the MPEN first trains on (mpen.initial)


DEPLOY_RULES = ("latest", "trial", "fqe")


DEPLOY_TIES = ("newest", "deployed")  # protocol.deploy_ties: who wins a tie of the "trial" rule


PRIORS = ("none", "random")  # protocol.prior: the data every condition gets before the online protocol


@dataclass(frozen=True)
class ProtocolConfig:
    """Online exploration and evaluation (paper section 4 unless marked)."""

    budget: int = 50_000  # transitions per trial (the paper's curves level off well before)
    random_steps: int = 1_000  # initial random exploration
    replan_every: int = 1_000  # a new policy every this many transitions
    epsilon: float = 0.15  # random-action probability while exploring
    eval_runs: int = 10  # greedy runs from fresh starts per curve point
    eval_cap: int = 100_000  # a run that balances this long counts as solved
    distractors: int = 0  # irrelevant observables appended to the partial view (mpen.envs.distractors)
    deploy: str = "latest"  # which policy is deployed and evaluated: "latest" (the paper), "trial", "fqe"
    deploy_tolerance: float = 0.0  # "fqe": the candidate may be rated this much lower and still replace
    deploy_ties: str = "newest"  # "trial": an equal failure count deploys the "newest" policy or keeps the
    # "deployed" one
    start_spread: float = 0.0  # > 0: exploration and the networks' data start with the cart uniform in
    # +-start_spread (a change of the plant; evaluation runs start as in the task, +-0.05)
    # the table conditions: act on the majority action of the last this many plans on the same
    vote: int = added("run", default=1)
    # grid (ties: the newest); 1 = the newest plan alone (the paper)
    # the Q conditions: act on the ensemble members of the last this many fits together
    q_snapshots: int = added("run", default=1)
    # (their lower confidence bound with nfq.pessimism); 1 = the newest fit alone
    # > 0: an exploration episode that has run this many steps without failing is cut
    explore_cap: int = added("run", default=0)
    # off and a fresh one starts (more starts per block; the cut-off row is left out of planning); 0 =
    # episodes run until they fail (the paper)
    # "random": every condition begins with the same mpen.transitions random-action
    prior: str = added("run", default="none")
    # transitions per trial (the networks' training data; the conditions without a network seed their
    # table, Q networks or model with the same rows), counted in transitions_total; "none": only the
    # network conditions have them (the paper)

    def __post_init__(self) -> None:
        for name in (
            "budget",
            "replan_every",
            "eval_runs",
            "eval_cap",
            "vote",
            "q_snapshots",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"protocol.{name} must be at least 1, got {getattr(self, name)}")
        if self.distractors < 0:
            raise ValueError(f"protocol.distractors must be at least 0, got {self.distractors}")
        if (
            self.random_steps < 0
        ):  # 0: the first plan on a condition's own prior data (mpen-lqr's network data)
            raise ValueError(f"protocol.random_steps must be at least 0, got {self.random_steps}")
        if self.explore_cap < 0:
            raise ValueError(f"protocol.explore_cap must be at least 0 (0 = off), got {self.explore_cap}")
        if self.budget < self.random_steps:
            raise ValueError(
                f"protocol.budget ({self.budget}) must be at least random_steps ({self.random_steps})"
            )
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"protocol.epsilon must be in [0, 1], got {self.epsilon}")
        if self.deploy not in DEPLOY_RULES:
            raise ValueError(f"protocol.deploy must be one of {', '.join(DEPLOY_RULES)}, got {self.deploy!r}")
        if self.deploy_ties not in DEPLOY_TIES:
            raise ValueError(
                f"protocol.deploy_ties must be one of {', '.join(DEPLOY_TIES)}, got {self.deploy_ties!r}"
            )
        if not self.deploy_tolerance >= 0:
            raise ValueError(f"protocol.deploy_tolerance must be at least 0, got {self.deploy_tolerance}")
        if not 0.0 <= self.start_spread < 2.4:
            raise ValueError(f"protocol.start_spread must be in [0, 2.4), got {self.start_spread}")
        if self.prior not in PRIORS:
            raise ValueError(f"protocol.prior must be one of {', '.join(PRIORS)}, got {self.prior!r}")


@dataclass(frozen=True)
class InitialData:
    """What a network first trains on: "random" actions (the paper), "persistent" random actions (held for
    a geometric number of steps of mean ``persistence``) or "behaviour" (the operator's PD controller on the
    observed angle, epsilon-greedy with ``epsilon``); :func:`mpen.experiments.agent.operator_rollouts`."""

    mode: str = "random"
    persistence: float = 5.0
    epsilon: float = 0.3

    def __post_init__(self) -> None:
        if self.mode not in INITIAL_DATA:
            raise ValueError(f"mpen.initial must be one of {', '.join(INITIAL_DATA)}, got {self.mode!r}")
        if not 1.0 <= self.persistence < float("inf"):
            raise ValueError(f"mpen.persistence must be at least 1, got {self.persistence}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"mpen.behaviour_epsilon must be in [0, 1], got {self.epsilon}")


GRIDS = ("training", "visited")


RETRAIN_Q = ("reset", "keep")


@dataclass(frozen=True)
class MPENSettings:
    """How the MPEN condition builds its state estimator."""

    transitions: int = 25_000  # transitions per trial for training the network (before the online protocol)
    network: MPENConfig = field(default_factory=lambda: MPENConfig(obs_dim=3, action_dim=3))
    training: TrainConfig = field(default_factory=TrainConfig)
    table_seed: bool = False  # the table conditions: also put the network's training transitions into the
    # table (option)
    q_seed: bool = False  # the *-nfq conditions: also put them into the Q data (option)
    retrain_at: tuple[
        int, ...
    ] = ()  # online transition counts at which to retrain on all data so far (option)
    retrain_epochs: int = 60  # epoch cap of each warm-started retraining
    features: str = "state"  # what mpen-nfq's Q network reads: "state", or "state+obs" (also the current
    # raw observation: the MPEN adds the hidden variables, the observation keeps the cart position exact)
    stack: int = 4  # the stack baseline: the last this many observations and actions, PCA to state_dim
    stack_valid: bool = False  # stack-nfq: the stacked features also hold the slots' valid flags
    # the closed loop (studies/closed_loop/README.md): retrain also every retrain_every online
    # transitions (> 0), or geometrically (-g: at retrain_start, g retrain_start, g^2 retrain_start, ...);
    # 0 = only retrain_at
    retrain_every: int = 0
    retrain_start: int = 2_000  # the first retraining of a geometric schedule
    retrain_q: str = "reset"  # *-nfq after a retraining: "reset" the Q networks (scaling refitted) or "keep"
    grid: str = "training"  # the table's grid: "training" (fitted on the network's training states, refitted
    # after each retraining) or "visited" (fitted on the states in the table, refitted as table.refit says)
    initial: str = "random"  # the network's first data: "random", "persistent" or "behaviour" actions
    persistence: float = 5.0  # "persistent": mean number of steps a random action is held
    behaviour_epsilon: float = 0.3  # "behaviour": random-action probability around the PD controller
    diagnose_rows: int = 5_000  # state diagnostics on the last this many rows of the agent's data (0 = off)

    def __post_init__(self) -> None:
        if self.features not in ("state", "state+obs"):
            raise ValueError(f"mpen.features must be 'state' or 'state+obs', got {self.features!r}")
        try:
            at = tuple(sorted(int(v) for v in self.retrain_at))
        except (TypeError, ValueError):
            raise ValueError(f"mpen.retrain_at must be transition counts, got {self.retrain_at!r}") from None
        object.__setattr__(self, "retrain_at", at)
        if self.retrain_every == -1:
            raise ValueError("mpen.retrain_every must be > 0 (every N transitions), 0, or <= -2 (geometric)")
        if self.retrain_start < 1 or self.retrain_epochs < 1 or self.diagnose_rows < 0:
            raise ValueError("mpen.retrain_start and retrain_epochs must be at least 1, diagnose_rows >= 0")
        if self.retrain_q not in RETRAIN_Q:
            raise ValueError(f"mpen.retrain_q must be one of {', '.join(RETRAIN_Q)}, got {self.retrain_q!r}")
        if self.grid not in GRIDS:
            raise ValueError(f"mpen.grid must be one of {', '.join(GRIDS)}, got {self.grid!r}")
        InitialData(self.initial, self.persistence, self.behaviour_epsilon)  # validates those three

    def seeds_records(self, controller: str) -> bool:
        """Whether an agent with ``controller`` ("table", "q" or "linear") begins its records with the
        network's training transitions (``table_seed`` for the table, ``q_seed`` for a Q network; always for
        the regulator, whose model is refitted from all rows at every re-plan)."""
        if controller == "linear":
            return True
        return self.q_seed if controller == "q" else self.table_seed

    @property
    def initial_data(self) -> InitialData:
        return InitialData(self.initial, self.persistence, self.behaviour_epsilon)

    def schedule(self, protocol: ProtocolConfig) -> tuple[int, ...]:
        """The online transition counts of the retrainings (:func:`closed_loop.retrain_schedule`)."""
        from mpen.experiments.closed_loop import retrain_schedule

        return retrain_schedule(
            self.retrain_at,
            self.retrain_every,
            self.retrain_start,
            protocol.random_steps,
            protocol.replan_every,
            protocol.budget,
        )


@dataclass(frozen=True)
class Rounds:
    """The closed-loop rounds of a control condition (``mpen-rcnn``, ``mpen-mpc``): after the first
    controller, ``rounds`` rounds of ``round_transitions`` plant transitions collected with the current one
    (``epsilon``-greedy), the MPEN retrained on everything after each (0 rounds: the network of the random
    data only)."""

    prefix: ClassVar[str] = "rounds"  # the settings group's key, for messages

    rounds: int = 0  # closed-loop rounds after the first controller
    round_transitions: int = 2_500  # plant transitions collected with the current controller per round
    epsilon: float = 0.1  # random-action probability while collecting

    def __post_init__(self) -> None:
        p = self.prefix
        if self.rounds < 0 or self.round_transitions < 1:
            raise ValueError(f"{p}.rounds must be >= 0 and {p}.round_transitions >= 1")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"{p}.epsilon must be in [0, 1], got {self.epsilon}")


@dataclass(frozen=True)
class RCNNSettings(Rounds):
    """Recurrent control on the MPEN state: the policy's training and the closed-loop data rounds."""

    prefix: ClassVar[str] = "rcnn"

    control: ControlConfig = field(default_factory=ControlConfig)
    start_states: int = 8_192  # start states per trial for policy training (sampled from the recalled states)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.start_states < 1:
            raise ValueError("rcnn.start_states must be >= 1")
        if self.control.members or self.control.pessimism:
            raise ValueError(
                "rcnn.control.members and rcnn.control.pessimism are for a model fitted with restarts "
                "(mpen plan --method rcnn); mpen-rcnn trains one network per trial and would ignore them"
            )


@dataclass(frozen=True)
class MPCSettings(MPCPlans, Rounds):
    """Model-predictive control on the MPEN (``mpen-mpc``): the candidate plans of ``mpen plan --method mpc``
    (:class:`mpen.stages.settings.MPCPlans`: "nudge", each action once, then ``rest_action``; "held", each
    action throughout; or "both") and the closed-loop rounds."""

    prefix: ClassVar[str] = "mpc"

    rest_action: int = 1  # the action index of resting (the cart-pole's 1: no push)

    def plans(self, n_actions: int, future: int) -> np.ndarray:
        """The candidate plans (C, H) of action indices for an MPEN with ``future`` future lags."""
        if not 0 <= self.rest_action < n_actions:
            raise ValueError(
                f"mpc.rest_action must be an action index in [0, {n_actions}), got {self.rest_action}"
            )
        horizon = self.horizon or future + 1
        rest = None if self.candidates == "held" else self.rest_action
        return candidate_plans(self.candidates, n_actions, horizon, rest)

    def agent_arrays(self, future: int) -> dict:
        """One trial's entries of the agent dict for the "mpc" controller (:mod:`mpen.experiments.agent`): the
        cart-pole's plans, their one-hot action inputs and the weight gamma^h of each step."""
        from mpen.envs.cartpole import N_ACTIONS
        from mpen.models.planning import plan_inputs

        plans = self.plans(N_ACTIONS, future)
        return {
            "plans": plans.astype(np.int32),
            "plan_inputs": plan_inputs(plans, N_ACTIONS),
            "plan_weights": (self.gamma ** np.arange(plans.shape[1])).astype(np.float32),
        }
