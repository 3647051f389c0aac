"""Planning: CEM and MPC as pure functions over a world-model Protocol."""

from mbq.plan.budgets import BUILTIN_BUDGETS, Budget, budget_names, budgets_from_tables, get_budget, load_budgets, parse_budgets
from mbq.plan.protocol import Latent, WorldModel

__all__ = [
    "BUILTIN_BUDGETS",
    "Budget",
    "Latent",
    "WorldModel",
    "budget_names",
    "budgets_from_tables",
    "get_budget",
    "load_budgets",
    "parse_budgets",
]
