"""Planning: CEM and MPC as pure functions over a world-model Protocol.

Public API: budgets (`Budget`, `BUILTIN_BUDGETS`, `get_budget`, `load_budgets`), episodes
(`EpisodeSpec`, `episode_noise_seed`), the batched planner (`plan_episodes` -> `EpisodeResult`),
`batch_visual_divergence` (the original's batch-norm definition), the batched CEM (`cem_plan`) and
the random-policy floor (`random_policy_episodes`).
"""

from mbq.plan.budgets import (
    BUILTIN_BUDGETS,
    Budget,
    budget_names,
    budgets_from_tables,
    get_budget,
    legacy_settings,
    load_budgets,
    parse_budgets,
    rules_of,
)
from mbq.plan.cem import CEMResult, cem_plan, last_frame_cost
from mbq.plan.mpc import (
    SUCCESS_RADIUS,
    EpisodeResult,
    EpisodeSpec,
    batch_visual_divergence,
    episode_noise_seed,
    plan_episodes,
    random_policy_episodes,
)
from mbq.plan.protocol import Latent, WorldModel

__all__ = [
    "BUILTIN_BUDGETS",
    "Budget",
    "CEMResult",
    "EpisodeResult",
    "EpisodeSpec",
    "Latent",
    "SUCCESS_RADIUS",
    "WorldModel",
    "batch_visual_divergence",
    "budget_names",
    "budgets_from_tables",
    "cem_plan",
    "episode_noise_seed",
    "get_budget",
    "last_frame_cost",
    "legacy_settings",
    "load_budgets",
    "parse_budgets",
    "plan_episodes",
    "random_policy_episodes",
    "rules_of",
]
