"""Table-based RL layer: state discretization, counted MDP models and exact policy iteration (no JAX)."""

from mpen.rl.discretize import Discretizer, bin_index
from mpen.rl.policy_iteration import PIResult, evaluate_policy, policy_iteration, q_values, value_iteration
from mpen.rl.tabular import TabularModel, estimate_model

__all__ = [
    "Discretizer",
    "PIResult",
    "TabularModel",
    "bin_index",
    "estimate_model",
    "evaluate_policy",
    "policy_iteration",
    "q_values",
    "value_iteration",
]
