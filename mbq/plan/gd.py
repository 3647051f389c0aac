"""DINO-WM's gradient planner (`planner = "gd"`), batched over episodes.

The algorithm is the original's `GDPlanner.plan` (planning/gd.py, conf/planner/mpc_gd.yaml), in the
world model's normalised action space:
- initial actions per `sample_type`: "randn" draws N(0, 1) for every entry; "zero" takes the
  normalised zero env action (the original's `normalize_actions(0)`) for every model step;
- `opt_steps` steps; each rolls the current actions out through the model, takes the objective of
  every episode (the same last-frame objective as CEM: `mbq.plan.cem.last_frame_cost`), sums it over
  the episodes (the original's `loss.mean() * n_evals`: episodes do not interact, so each one's gradient
  is its own), and updates actions <- actions - lr * grad + action_noise * N(0, 1), as the original
  does by hand after `backward()` (plain SGD, no momentum);
- the oracle (`oracle_stop` other than "none") is consulted after steps 0, eval_every, 2 * eval_every,
  ... with the updated actions, as the original's evaluator is (`i % eval_every == 0`); "batch" stops the
  episodes of a group once all of them succeed (the original's `np.all(successes)`), "episode" each one
  on its own;
- the plan is the actions after the last step run.

Differences from the original, deliberate:
- every random number comes from the episode's own CPU torch.Generator (the initial actions first,
  then one (H, A) noise draw per step), so an episode's plan does not depend on the other episodes
  (the original draws one batch-shaped tensor from the global generator);
- the oracle is not consulted after the last step: whatever it says, the plan is the same;
- calls with fewer than `MIN_BATCH` sequences are padded with detached copies of the last row (as CEM's
  rollouts are), so a row's forward and backward results never depend on how many episodes share it;
  on the CPU a step runs on one intra-op thread, so they never depend on the process's thread count.

Gradients through a quantized model: weight-only variants hold dequantized float weights, so the
gradient is the one of the quantized function; `w8a8` rounds activations, whose true gradient is zero
almost everywhere, so its layers pass the gradient straight through the rounding (mbq.quant.w8a8).
"""

from __future__ import annotations

import contextlib
from typing import Sequence

import numpy as np
import torch

from mbq.plan.budgets import Budget
from mbq.plan.cem import MIN_BATCH, CEMResult, Oracle, last_frame_cost, oracle_stops
from mbq.plan.protocol import Latent, WorldModel


def initial_actions(
    generators: Sequence[torch.Generator], budget: Budget, action_dim: int, zero_action: torch.Tensor | None,
    device: torch.device, dtype: torch.dtype,
) -> torch.Tensor:
    """(E, goal_H, A) starting actions per `budget.sample_type`, one draw per episode from its own generator."""
    e, h = len(generators), budget.goal_H
    if budget.sample_type == "zero":
        if zero_action is None:
            raise ValueError("gd_plan: sample_type 'zero' needs the normalised zero action")
        return zero_action.to(device=device, dtype=dtype).reshape(1, 1, action_dim).expand(e, h, action_dim).clone()
    draws = [torch.randn((h, action_dim), generator=g, dtype=torch.float32, device="cpu") for g in generators]
    return torch.stack(draws).to(device=device, dtype=dtype)


def _rollout_padded(model: WorldModel, z0: Latent, actions: torch.Tensor) -> Latent:
    """model.rollout with autograd, small batches padded to MIN_BATCH with detached copies of the last row."""
    n = actions.shape[0]
    if n >= MIN_BATCH:
        return model.rollout(z0, actions)
    pad = MIN_BATCH - n

    def grow(t: torch.Tensor) -> torch.Tensor:
        return torch.cat([t, t[-1:].detach().expand(pad, *t.shape[1:])])

    out = model.rollout(Latent(grow(z0.visual), grow(z0.proprio)), grow(actions))
    return Latent(out.visual[:n], out.proprio[:n])


def gd_step(
    model: WorldModel, z0: Latent, z_goal: Latent, actions: torch.Tensor, noise: torch.Tensor, budget: Budget
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of DINO-WM's update for a batch of episodes.

    z0, z_goal: Latents of batch E (may be inference tensors: they are then copied); actions: (E, H, A); noise: (E, H, A)
    standard normal draws. Returns (new actions (E, H, A), the objective before the step (E,)).
    """
    with torch.inference_mode(False), torch.enable_grad(), _threads_for(z0, actions):
        z0, z_goal = _ordinary(z0), _ordinary(z_goal)
        a = actions.detach().clone().requires_grad_(True)
        cost = last_frame_cost(_rollout_padded(model, z0, a), z_goal, budget.alpha, 1)[:, 0]  # (E,)
        (grad,) = torch.autograd.grad(cost.sum(), a)
        with torch.no_grad():
            new = a.detach() - budget.lr * grad
            new += noise.to(new) * budget.action_noise
    return new, cost.detach()


def _threads_for(z0: Latent, actions: torch.Tensor):
    """One intra-op thread for a gradient step on the CPU, as the world model computes each of its row
    blocks without autograd (mbq.model.rowblocks): a row's result then never depends on the thread count
    of the process (a study's workers run 1, `mbq plan` torch's default), and on a busy machine the step
    is faster (a default-model step of 32 sequences took 1-3 s with 2 threads, 0.3 s with 1, at a load of
    7 on 2 cores). Other devices keep their own scheduling."""
    from mbq.model.rowblocks import single_threaded  # noqa: PLC0415  (mbq.model imports mbq.plan)

    return single_threaded() if actions.device.type == "cpu" else contextlib.nullcontext()


def _ordinary(z: Latent) -> Latent:
    """z itself, or a clone made outside inference mode (inference tensors cannot take part in autograd)."""
    if z.visual.is_inference() or z.proprio.is_inference():
        return Latent(z.visual.clone(), z.proprio.clone())
    return z


def gd_plan(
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
    init_actions: torch.Tensor | None = None,
) -> CEMResult:
    """Optimise goal_H-step plans for E episodes together by DINO-WM's gradient descent.

    Arguments as `mbq.plan.cem.cem_plan` (the Planner protocol); zero_action: (A,) the normalised zero
    env action (needed for sample_type "zero"); init_actions: optional (E, H, A) starting actions
    (default: per sample_type; no draw is then made for them).
    Returns a PlanResult (CEMResult): actions (E, goal_H, A), steps_run, oracle_stopped, and final_cost
    the objective of each episode's last step (before its update).
    """
    e = z_goal.visual.shape[0]
    if len(generators) != e or z0.visual.shape[0] != e:
        raise ValueError(f"gd_plan: {e} goals, {z0.visual.shape[0]} observations, {len(generators)} generators")
    h = budget.goal_H
    dev, dt = z_goal.visual.device, z_goal.visual.dtype
    grp = None if groups is None else np.asarray(groups)
    if grp is not None and grp.shape != (e,):
        raise ValueError(f"gd_plan: {e} episodes but {grp.shape} group labels")
    steps_run = np.zeros(e, dtype=np.int64)
    stopped = np.zeros(e, dtype=bool)
    final_cost = np.full(e, np.nan)
    active = np.ones(e, dtype=bool)
    # The caller may plan under inference mode; autograd needs ordinary tensors (clones made outside it).
    with torch.inference_mode(False):
        actions = (initial_actions(generators, budget, action_dim, zero_action, dev, dt) if init_actions is None
                   else init_actions.clone())
        z0, z_goal = _ordinary(z0), _ordinary(z_goal)
        for step in range(budget.opt_steps):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            it = torch.from_numpy(idx).to(dev)
            noise = torch.stack([torch.randn((h, action_dim), generator=generators[i], dtype=torch.float32, device="cpu")
                                 for i in idx]).to(device=dev, dtype=dt)
            new, cost = gd_step(model, Latent(z0.visual[it], z0.proprio[it]),
                                Latent(z_goal.visual[it], z_goal.proprio[it]), actions[it], noise, budget)
            actions[it] = new
            steps_run[idx] += 1
            final_cost[idx] = cost.double().cpu().numpy()
            if oracle is not None and step % budget.eval_every == 0 and step < budget.opt_steps - 1:
                ok = oracle_stops(np.asarray(oracle(actions[it], idx), dtype=bool), idx, grp)
                stopped[idx[ok]] = True
                active[idx[ok]] = False
        actions = actions.detach()
    return CEMResult(actions=actions, steps_run=steps_run, oracle_stopped=stopped, final_cost=final_cost)
