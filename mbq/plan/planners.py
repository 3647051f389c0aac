"""The Planner protocol: what the one MPC loop (mbq.plan.mpc) calls once per iteration.

A budget names its planner (`Budget.planner`); `get_planner` returns the function. Every planner is a
pure function over the WorldModel protocol with the same call and result, so the loop, the registry,
the statistics and the reports are the same for all of them:

- `cem` (mbq.plan.cem): DINO-WM's cross-entropy method;
- `gd` (mbq.plan.gd): DINO-WM's gradient planner (SGD on the actions through the world model);
- `mppi` (mbq.plan.mppi): MPPI as TD-MPC2 writes it (exponentially weighted elites, momentum on the mean).

All three minimise the same objective (`mbq.plan.cem.last_frame_cost`), draw their randomness only from
each episode's own torch.Generator (so an episode's plan never depends on the other episodes of its
call, except through the batch oracle), and consult the oracle (the true environment) only when the
caller passes one, in the way the budget's `oracle_stop` says: per group of episodes ("batch", the
original's rule) or per episode.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np
import torch

from mbq.errors import UnknownNameError
from mbq.plan.budgets import PLANNERS, Budget
from mbq.plan.cem import CEMResult, Oracle, cem_plan
from mbq.plan.protocol import Latent, WorldModel

# Every planner returns the same record: (E, H, A) plans, steps run, oracle stops, final costs.
PlanResult = CEMResult


class Planner(Protocol):
    """One planning call for E episodes (see `mbq.plan.cem.cem_plan` for the arguments' shapes).

    z0, z_goal: Latents of batch E; generators: E CPU torch.Generators, advanced in place;
    action_dim: A, the normalised model action width; oracle, groups: the oracle early stop (None: the
    true environment is never consulted); zero_action: (A,) the normalised zero env action.
    Returns a PlanResult whose `actions` are (E, budget.goal_H, A) in the normalised action space.
    """

    def __call__(
        self,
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
    ) -> PlanResult: ...


def get_planner(name: str) -> Planner:
    """The planner function registered under `name` (one of mbq.plan.budgets.PLANNERS)."""
    from mbq.plan.gd import gd_plan  # noqa: PLC0415  (gd and mppi import this module's siblings)
    from mbq.plan.mppi import mppi_plan  # noqa: PLC0415

    table: dict[str, Planner] = {"cem": cem_plan, "gd": gd_plan, "mppi": mppi_plan}
    if name not in table:
        raise UnknownNameError("planner", name, list(PLANNERS))
    return table[name]


