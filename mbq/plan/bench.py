"""Planner throughput measurements (figures only; nothing here asserts a speed).

- `bench_planner`: the batched planner against a per-episode loop (one `plan_episodes` call per
  episode) on the same model, budget and episodes, measured in one process, with a check that both
  give bit-identical outcomes (the determinism guarantee, at the benchmark's thread count).
- `bench_specs`: the benchmark's paired episodes, drawn like `mbq goals` draws them.

Used by benchmarks/bench_planner.py and `mbq bench` (mbq.bench, which also measures the rollouts'
FLOP rate against the matmul peak).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from mbq.env import DEFAULT_LAYOUT, sample_start_goal
from mbq.plan.budgets import Budget
from mbq.plan.mpc import EpisodeResult, EpisodeSpec, episode_noise_seed, plan_episodes
from mbq.plan.protocol import WorldModel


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
        out.append(EpisodeSpec.wall(start, goal, DEFAULT_LAYOUT.wall_x, DEFAULT_LAYOUT.door_y,
                               episode_noise_seed(goal_set, seed, e)))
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
    # each episode its own oracle batch (oracle_stop = "batch"), as in the per-episode loop below, so the
    # two compare like with like; the other modes ignore the labels
    batched = plan_episodes(model, specs, budget, batches=list(range(len(specs))))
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
