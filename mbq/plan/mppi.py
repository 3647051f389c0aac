"""MPPI (`planner = "mppi"`) in the world model's normalised action space, batched over episodes.

The form TD-MPC2 uses (and stable-worldmodel's port of it), with TD-MPC's momentum on the mean:
- mean = 0, std = var_scale per episode and action entry;
- each of `opt_steps` steps draws `samples` candidates per episode (candidate 0 the mean itself, the
  others mean + std * N(0, 1), from the episode's own generator, as CEM's), scores them with the same
  last-frame objective as CEM, and keeps the `topk` cheapest as elites;
- the elites are weighted exponentially as TD-MPC2 weights them, exp(temperature * (value - max value))
  with value = -cost: w ∝ exp(-mppi_temperature * (cost - best elite cost)). The budget key is TD-MPC2's
  `temperature` (a multiplier, i.e. an inverse temperature: larger = greedier; 0 = CEM's equal weights);
- the new mean is the weighted mean of the elites blended with the old one,
  mean <- momentum * mean + (1 - momentum) * weighted mean; the new std is the weighted std of the
  elites about the weighted mean, clamped to [min_std, max_std];
- the plan is the final mean (TD-MPC2 samples one elite by its weight when acting; mbq keeps the mean
  so that a plan is a deterministic function of the episode's draws, like CEM's).
The oracle early stop works as CEM's: after every step but the last, on the current means.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from mbq.plan.budgets import Budget
from mbq.plan.cem import CEMResult, Oracle, sampling_plan
from mbq.plan.protocol import Latent, WorldModel


def mppi_update(
    mean: torch.Tensor, elites: torch.Tensor, elite_cost: torch.Tensor, budget: Budget
) -> tuple[torch.Tensor, torch.Tensor]:
    """One MPPI update of (mean, std) from the elites.

    mean: (E, H, A) the current mean; elites: (E, K, H, A); elite_cost: (E, K).
    Returns (new mean (E, H, A), new std (E, H, A)).
    """
    c = elite_cost.to(elites.dtype)
    w = torch.exp(-budget.mppi_temperature * (c - c.min(dim=1, keepdim=True).values))
    w = (w / w.sum(dim=1, keepdim=True))[:, :, None, None]  # (E, K, 1, 1)
    wmean = (w * elites).sum(dim=1)
    std = ((w * (elites - wmean.unsqueeze(1)).square()).sum(dim=1)).sqrt()
    std = std.clamp(budget.min_std, budget.max_std)
    return budget.momentum * mean + (1.0 - budget.momentum) * wmean, std


def mppi_plan(
    model: WorldModel,
    z0: Latent,
    z_goal: Latent,
    generators: Sequence[torch.Generator],
    budget: Budget,
    *,
    action_dim: int,
    oracle: Oracle | None = None,
    groups: Sequence[int] | np.ndarray | None = None,
    zero_action: torch.Tensor | None = None,
) -> CEMResult:
    """Optimise goal_H-step plans for E episodes together by MPPI (arguments as `mbq.plan.cem.cem_plan`).

    zero_action is part of the Planner protocol and unused (the mean starts at 0, as CEM's).
    Returns a PlanResult (CEMResult) with actions (E, goal_H, A), the final means.
    """
    return sampling_plan(model, z0, z_goal, generators, budget, action_dim=action_dim,
                         update=lambda mean, elites, values: mppi_update(mean, elites, values, budget),
                         oracle=oracle, groups=groups, name="mppi_plan")
