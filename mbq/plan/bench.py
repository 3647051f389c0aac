"""Planner throughput measurements (figures only; nothing here asserts a speed).

- `bench_planner`: the batched planner against a per-episode loop (one `plan_episodes` call per
  episode) on the same model, budget and episodes, measured in one process, with a check that both
  give bit-identical outcomes (the determinism guarantee, at the benchmark's thread count).
- `rollout_flop_rate`: FLOP/s of the world model's batched rollouts in the planner's layout
  (episodes x samples sequences of goal_H steps), FLOPs counted by torch's FlopCounterMode.
- `matmul_peak`: fp32 FLOP/s of a 2048 x 2048 x 2048 matrix product in this process.

Used by benchmarks/bench_planner.py and available to `mbq bench`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from mbq.env import render_batch, sample_start_goal
from mbq.plan.budgets import Budget
from mbq.plan.mpc import EpisodeResult, EpisodeSpec, _encode_blocked, _model_device, episode_noise_seed, plan_episodes
from mbq.plan.protocol import Latent, WorldModel


@dataclass(frozen=True)
class PlannerBench:
    """Batched planner vs a per-episode loop, one process, same model/budget/episodes."""

    budget: str
    episodes: int
    threads: int
    batched_s: float  # wall time of one batched plan_episodes call over all episodes
    loop_s: float | None  # wall time of one plan_episodes call per episode, in sequence
    success_rate: float
    identical: bool | None  # batched and loop outcomes bit-identical (wall times excluded)

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.episodes / self.batched_s

    @property
    def speedup(self) -> float | None:
        """loop time / batched time (> 1: batching pays)."""
        return None if self.loop_s is None else self.loop_s / self.batched_s

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(episodes_per_min=self.episodes_per_min, speedup=self.speedup)
        return d


def bench_specs(n: int, seed: int = 1, goal_set: str = "bench") -> list[EpisodeSpec]:
    """n paired episodes on the fixed layout, drawn like `mbq goals` draws them ((seed, episode)-keyed)."""
    out = []
    for e in range(n):
        start, goal = sample_start_goal(np.random.default_rng([seed, e]), None)
        out.append(EpisodeSpec(start, goal, 32, 30, episode_noise_seed(goal_set, seed, e)))
    return out


def _outcome_key(r: EpisodeResult) -> tuple:
    d = dataclasses.asdict(r)
    d.pop("wall_time_s")
    sig = tuple(sorted((k, None if math.isnan(v) else v) for k, v in d.pop("signals").items()))
    return tuple(sorted(d.items())) + sig


def bench_planner(model: WorldModel, budget: Budget, specs: Sequence[EpisodeSpec], *, loop: bool = True) -> PlannerBench:
    """Time plan_episodes batched over `specs`, then (if loop) one call per episode; compare outcomes."""
    specs = list(specs)
    t = time.perf_counter()
    batched = plan_episodes(model, specs, budget)
    batched_s = time.perf_counter() - t
    loop_s = identical = None
    if loop:
        t = time.perf_counter()
        looped = [plan_episodes(model, [s], budget)[0] for s in specs]
        loop_s = time.perf_counter() - t
        identical = all(_outcome_key(a) == _outcome_key(b) for a, b in zip(batched, looped))
    return PlannerBench(
        budget=budget.name,
        episodes=len(specs),
        threads=torch.get_num_threads(),
        batched_s=batched_s,
        loop_s=loop_s,
        success_rate=float(np.mean([r.success for r in batched])),
        identical=identical,
    )


def rollout_flop_rate(model: WorldModel, budget: Budget, episodes: int, repeat: int = 2) -> tuple[float, float]:
    """(FLOPs of one planner-shaped rollout call, best seconds) for episodes x samples sequences.

    The call is exactly what one CEM step does: (episodes * samples) sequences of goal_H actions.
    FLOPs are counted by torch.utils.flop_counter (matrix products and attention; elementwise work
    such as layer norms and GELU is not counted, so the rate is that of the FLOP-heavy part).
    """
    from torch.utils.flop_counter import FlopCounterMode

    device = _model_device(model)
    specs = bench_specs(episodes)
    starts = np.stack([s.start for s in specs])
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        z = _encode_blocked(model, render_batch(starts, int(model.img_size), 32, 30), starts, device)
        z0 = Latent(z.visual, z.proprio).expand_batch(budget.samples)
        width = int(model.frameskip) * int(model.action_dim)
        acts = torch.randn((episodes * budget.samples, budget.goal_H, width), generator=g).to(device=device, dtype=z.visual.dtype)
        # FLOPs are linear in the batch (every op is per sequence), so count a small batch and scale.
        # Counted with one torch thread: the counter only sees ops on its own thread, and a model may
        # spread a large batch over worker threads (mbq.model.rowblocks).
        n0 = min(32, acts.shape[0])
        counter = FlopCounterMode(display=False)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with counter:
                model.rollout(Latent(z0.visual[:n0], z0.proprio[:n0]), acts[:n0])
        finally:
            torch.set_num_threads(threads)
        flops = float(counter.get_total_flops()) * acts.shape[0] / n0
        best = math.inf
        for _ in range(repeat):
            t = time.perf_counter()
            model.rollout(z0, acts)
            best = min(best, time.perf_counter() - t)
    return flops, best


def matmul_peak(n: int = 2048, repeat: int = 3) -> float:
    """fp32 FLOP/s of an n x n x n matrix product on the CPU (best of `repeat`)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn((n, n), generator=g)
    b = torch.randn((n, n), generator=g)
    torch.mm(a, b)  # warm-up
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2.0 * n**3 / best
