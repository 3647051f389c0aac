"""Batched cross-entropy method (CEM) in the world model's normalised action space.

One call optimises the plans of E episodes at once. Every CEM step pushes all E x S candidate
action sequences through the world model together (one batched forward per rollout step, shape
(E*S, ...)), so the Python overhead does not grow with the number of episodes.

The algorithm is DINO-WM's (reference: dino-wm.md section 3):
- mean = 0 (or a given warm start), std = var_scale, per episode and per action entry;
- `samples` candidates per episode: candidate 0 is the mean itself, the others mean + std * N(0, 1);
- cost = MSE of the LAST predicted frame's visual patch features against the goal latent
  + alpha * MSE of its proprio embedding;
- the `topk` cheapest candidates are the elites; mean, std <- the elites' mean and (unbiased) std;
- `opt_steps` iterations; the final mean is the plan.

Oracle early stop (only when the caller passes an `oracle`; the budget's `oracle_stop` decides):
after every optimisation step but the last, the current mean plans are run in the real environment.
With `groups` (the original's rule, oracle_stop = "batch"), the episodes of a group stop together once
EVERY episode of the group that is being optimised has succeeded; without (oracle_stop = "episode"),
each episode stops as soon as ITS OWN mean plan succeeds. Under the group rule an episode's plan
depends on the other episodes of its group, so a caller must hand a group's episodes to one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from mbq.plan.budgets import Budget
from mbq.plan.protocol import Latent, WorldModel

MIN_BATCH = 32  # smallest batch handed to the model (see _rollout_min_batch)

# oracle(plans (Ea, H, A) normalised, episode indices (Ea,) into the batch) -> success (Ea,) bool
Oracle = Callable[[torch.Tensor, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class CEMResult:
    """What one batched CEM call returns.

    actions: (E, H, A) the optimised mean plans (normalised action space).
    steps_run: (E,) int, optimisation steps each episode ran (< opt_steps after an oracle stop).
    oracle_stopped: (E,) bool, True where the oracle stop ended optimisation early.
    final_cost: (E,) float, objective of the last step's best candidate.
    """

    actions: torch.Tensor
    steps_run: np.ndarray
    oracle_stopped: np.ndarray
    final_cost: np.ndarray


def last_frame_cost(pred: Latent, goal: Latent, alpha: float, samples: int) -> torch.Tensor:
    """DINO-WM's last-frame objective.

    pred: Latent with batch E*S (episode-major: S candidates of episode 0 first), T frames;
    goal: Latent with batch E and T = 1. Returns the cost, shape (E, S):
    mean over (P, Dv) of the squared visual error + alpha * mean over Dp of the squared proprio error.
    """
    cost_v, cost_p = last_frame_cost_parts(pred, goal, samples)
    return cost_v + alpha * cost_p


def last_frame_cost_parts(pred: Latent, goal: Latent, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The two terms of `last_frame_cost` (its visual and its unweighted proprio term), each (E, S)."""
    e = goal.visual.shape[0]
    # Reshape instead of expanding the goal, so no (E*S, P, Dv) copy of it is materialised.
    v = pred.visual[:, -1].reshape(e, samples, *pred.visual.shape[2:])
    p = pred.proprio[:, -1].reshape(e, samples, pred.proprio.shape[-1])
    gv = goal.visual[:, -1].unsqueeze(1)
    gp = goal.proprio[:, -1].unsqueeze(1)
    return (v - gv).square().flatten(2).mean(dim=2), (p - gp).square().mean(dim=2)


def draw_candidates(
    mean: torch.Tensor, std: torch.Tensor, generators: Sequence[torch.Generator], samples: int
) -> torch.Tensor:
    """Candidates for each episode: (E, S, H, A), candidate 0 equal to the mean.

    mean, std: (E, H, A). Each episode's noise comes from its own CPU generator, drawn in a fixed
    shape (S - 1, H, A), so an episode's candidates never depend on the other episodes.
    """
    e, h, a = mean.shape
    noise = torch.stack(
        [torch.randn((samples - 1, h, a), generator=g, dtype=torch.float32, device="cpu") for g in generators]
    )
    noise = noise.to(device=mean.device, dtype=mean.dtype)
    rest = mean.unsqueeze(1) + std.unsqueeze(1) * noise
    return torch.cat([mean.unsqueeze(1), rest], dim=1)


def _rollout_min_batch(model: WorldModel, z0: Latent, actions: torch.Tensor) -> Latent:
    """model.rollout, with batches below MIN_BATCH padded (copies of the last row) and cut back.

    CPU kernels take other code paths, with other rounding, for a handful of rows; padding keeps an
    episode's result independent of how many episodes share its call even for tiny sample counts.
    """
    n = actions.shape[0]
    if n >= MIN_BATCH:
        return model.rollout(z0, actions)
    pad = MIN_BATCH - n

    def grow(t: torch.Tensor) -> torch.Tensor:
        return torch.cat([t, t[-1:].expand(pad, *t.shape[1:])])

    out = model.rollout(Latent(grow(z0.visual), grow(z0.proprio)), grow(actions))
    return Latent(out.visual[:n], out.proprio[:n])


def _episodes_per_call(model: WorldModel, horizon: int, samples: int) -> int | None:
    """Episodes whose candidates one rollout call may take within the device's memory (the model's
    optional `rows_per_call(horizon)`); None: no limit (the CPU without --max-memory)."""
    rows = getattr(model, "rows_per_call", None)
    limit = rows(horizon) if callable(rows) else None
    return None if limit is None else max(1, int(limit) // samples)


def candidate_costs(
    model: WorldModel, z0: Latent, z_goal: Latent, it: torch.Tensor, cand: torch.Tensor, alpha: float,
    episodes_per_call: int | None = None,
) -> torch.Tensor:
    """The objective of every candidate of the episodes `it`: (Ea, S).

    z0, z_goal: Latents of all E episodes (batch E); it: (Ea,) indices of the episodes planned;
    cand: (Ea, S, H, A) candidates. The episodes go through the model `episodes_per_call` at a time
    (None: all at once), and only the costs are kept, so the memory of the predicted frames is
    bounded by one call's; each row's rollout does not depend on the call it is in, so neither does
    any cost.
    """
    ea, s, h, a = cand.shape
    per = ea if episodes_per_call is None else max(1, min(ea, int(episodes_per_call)))
    parts = []
    for lo in range(0, ea, per):
        sub = it[lo : lo + per]
        n = sub.shape[0]
        z_start = Latent(z0.visual[sub], z0.proprio[sub]).expand_batch(s)
        pred = _rollout_min_batch(model, z_start, cand[lo : lo + n].reshape(n * s, h, a))
        parts.append(last_frame_cost(pred, Latent(z_goal.visual[sub], z_goal.proprio[sub]), alpha, s))
        del pred
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def cem_plan(
    model: WorldModel,
    z0: Latent,
    z_goal: Latent,
    generators: Sequence[torch.Generator],
    budget: Budget,
    *,
    action_dim: int,
    oracle: Oracle | None = None,
    groups: Sequence[int] | np.ndarray | None = None,
    init_mean: torch.Tensor | None = None,
    zero_action: torch.Tensor | None = None,
) -> CEMResult:
    """Optimise goal_H-step plans for E episodes together.

    z0: Latent of the current observations, batch E, T = 1 (or num_hist frames).
    z_goal: Latent of the goal observations, batch E, T = 1.
    generators: E torch.Generators (CPU), one per episode, advanced in place.
    action_dim: A, the normalised model action width (frameskip * raw action dim).
    oracle: called after every optimisation step but the last with the current mean plans of the
        episodes still optimising; episodes it reports as successful stop optimising (their mean is
        kept). Pass None for no early stop: the real environment is then never consulted.
    groups: optional (E,) group labels: an episode stops only once every still-optimising episode of
        its group is reported successful (the original's all-of-the-batch rule); None = per episode.
    init_mean: optional (E, H, A) warm start (default zeros).
    zero_action: (A,) the normalised zero env action; part of the Planner protocol, unused by CEM
        (its mean starts at 0 in the normalised space, as the original's does).
    Returns a CEMResult; actions has shape (E, goal_H, A).
    """
    return sampling_plan(model, z0, z_goal, generators, budget, action_dim=action_dim, update=_cem_update,
                         oracle=oracle, groups=groups, init_mean=init_mean, name="cem_plan")


def _cem_update(mean: torch.Tensor, elites: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """CEM's refit: the elites' mean and (unbiased) std."""
    return elites.mean(dim=1), elites.std(dim=1)


def oracle_stops(ok: np.ndarray, idx: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """Which of the episodes `idx` stop, given the oracle's verdicts `ok` on them.

    With group labels an episode stops only once every still-optimising episode of its group succeeded
    (the original's all-of-the-batch rule); without, each episode stops on its own success.
    """
    ok = np.asarray(ok, dtype=bool)
    if groups is None:
        return ok
    g = groups[idx]
    failed = set(g[~ok].tolist())
    return np.array([x not in failed for x in g.tolist()], dtype=bool)


# update(mean (Ea, H, A), elites (Ea, K, H, A), elite costs (Ea, K) ascending) -> (new mean, new std)
Update = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], "tuple[torch.Tensor, torch.Tensor]"]


def sampling_plan(
    model: WorldModel,
    z0: Latent,
    z_goal: Latent,
    generators: Sequence[torch.Generator],
    budget: Budget,
    *,
    action_dim: int,
    update: Update,
    oracle: Oracle | None = None,
    groups: Sequence[int] | np.ndarray | None = None,
    init_mean: torch.Tensor | None = None,
    name: str = "sampling_plan",
) -> CEMResult:
    """The sampling planners' one loop (CEM, MPPI): draw `samples` candidates around the mean, cost
    them through the model in memory-bounded calls (`candidate_costs`), keep the `topk` cheapest and
    refit the mean and std with `update`; the oracle early stop as `cem_plan` describes. Arguments and
    result as `cem_plan`; name: the caller's, for messages."""
    e = z_goal.visual.shape[0]
    if len(generators) != e or z0.visual.shape[0] != e:
        raise ValueError(f"{name}: {e} goals, {z0.visual.shape[0]} observations, {len(generators)} generators")
    s, k, h = budget.samples, budget.topk, budget.goal_H
    dev, dt = z_goal.visual.device, z_goal.visual.dtype
    mean = torch.zeros((e, h, action_dim), device=dev, dtype=dt) if init_mean is None else init_mean.clone()
    std = torch.full((e, h, action_dim), float(budget.var_scale), device=dev, dtype=dt)
    episodes_per_call = _episodes_per_call(model, h, s)
    active = np.ones(e, dtype=bool)
    steps_run = np.zeros(e, dtype=np.int64)
    stopped = np.zeros(e, dtype=bool)
    final_cost = np.full(e, np.nan)
    grp = None if groups is None else np.asarray(groups)
    if grp is not None and grp.shape != (e,):
        raise ValueError(f"{name}: {e} episodes but {grp.shape} group labels")
    for step in range(budget.opt_steps):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        it = torch.from_numpy(idx).to(dev)
        cand = draw_candidates(mean[it], std[it], [generators[i] for i in idx], s)  # (Ea, S, H, A)
        cost = candidate_costs(model, z0, z_goal, it, cand, budget.alpha, episodes_per_call)  # (Ea, S)
        best = torch.topk(cost, k, dim=1, largest=False, sorted=True)
        elites = torch.gather(cand, 1, best.indices[:, :, None, None].expand(-1, -1, h, action_dim))
        mean[it], std[it] = update(mean[it], elites, best.values)
        steps_run[idx] += 1
        final_cost[idx] = best.values[:, 0].double().cpu().numpy()
        if oracle is not None and step < budget.opt_steps - 1:
            ok = oracle_stops(np.asarray(oracle(mean[it], idx), dtype=bool), idx, grp)
            stopped[idx[ok]] = True
            active[idx[ok]] = False
    return CEMResult(actions=mean, steps_run=steps_run, oracle_stopped=stopped, final_cost=final_cost)
