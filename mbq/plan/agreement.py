"""Does a world model rank the planner's candidate plans as a reference model does?

A planner never asks a world model to replay the data's own actions: CEM asks it to *rank* hundreds
of sampled action sequences by their last-frame cost. Held-out rollout error on the data's actions
measures something else, and on PushT a model with a clearly lower held-out error did not plan
better (issue 21). `rank_agreement` measures the planner's question directly: the model and a
reference (for PushT, the true futures seen through the same encoder, so both costs live in one
latent space; `candidate_costs` costs them under any WorldModel) each cost the same candidates, and
per episode it reports the Spearman rank correlation of the two costs and the share of the
reference's top-k that the model's top-k holds (CEM keeps the top k as its elites).

Pure: the caller draws the candidates (explicit randomness) and encodes the observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import stats

from mbq.errors import InputError
from mbq.plan.cem import last_frame_cost_parts
from mbq.plan.protocol import Latent, WorldModel


@dataclass(frozen=True)
class Agreement:
    """Per-episode agreement of a model's costs with a reference's over the same candidates.

    model_cost, ref_cost: (E, S) last-frame costs; rho: (E,) Spearman correlation of the two rows
    (nan where either row is constant); topk_overlap: (E,) |top-k(model) & top-k(reference)| / k;
    model_topk, ref_topk: (E, k) candidate indices, lowest cost first.
    """

    model_cost: np.ndarray
    ref_cost: np.ndarray
    rho: np.ndarray
    topk_overlap: np.ndarray
    model_topk: np.ndarray
    ref_topk: np.ndarray


def candidate_costs(
    model: WorldModel, z0: Latent, zg: Latent, candidates: torch.Tensor,
) -> tuple[np.ndarray, np.ndarray]:
    """The visual and the (unweighted) proprio term of the last-frame cost, each (E, S), of
    `candidates` (E, S, H, A), normalised model actions, rolled out by `model` from z0 towards zg
    (Latents of E episodes, T = 1), as CEM costs its samples: CEM's cost is visual + alpha x proprio."""
    if candidates.ndim != 4:
        raise InputError(f"candidates must be (episodes, samples, horizon, action), got {tuple(candidates.shape)}")
    e, s = candidates.shape[:2]
    for name, z in (("z0", z0), ("zg", zg)):
        if z.visual.shape[0] != e:
            raise InputError(f"{name} holds {z.visual.shape[0]} episodes, the candidates {e}")
    with torch.no_grad():
        pred = model.rollout(z0.expand_batch(s), candidates.reshape(e * s, *candidates.shape[2:]))
        cost_v, cost_p = last_frame_cost_parts(pred, zg, s)
    return cost_v.double().cpu().numpy(), cost_p.double().cpu().numpy()


def rank_agreement(model_cost: np.ndarray, ref_cost: np.ndarray, topk: int) -> Agreement:
    """Compare two (E, S) cost tables over the same candidates (`candidate_costs` of the model and
    of the reference); topk: the elite count (1 <= topk <= S)."""
    mc, rc = np.asarray(model_cost, np.float64), np.asarray(ref_cost, np.float64)
    if mc.ndim != 2 or mc.shape != rc.shape:
        raise InputError(f"cost tables must be (episodes, samples) of one shape, got {mc.shape} and {rc.shape}")
    e, s = mc.shape
    if not 1 <= topk <= s:
        raise InputError(f"topk must be in [1, {s}], got {topk}")
    rho = np.full(e, np.nan)
    for i in range(e):
        if np.ptp(mc[i]) > 0 and np.ptp(rc[i]) > 0:
            rho[i] = stats.spearmanr(mc[i], rc[i]).statistic
    mt = np.argsort(mc, axis=1, kind="stable")[:, :topk]
    rt = np.argsort(rc, axis=1, kind="stable")[:, :topk]
    overlap = np.array([len(np.intersect1d(a, b)) / topk for a, b in zip(mt, rt)])
    return Agreement(mc, rc, rho, overlap, mt, rt)


__all__ = ["Agreement", "candidate_costs", "rank_agreement"]
