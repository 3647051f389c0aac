"""In-process measurements: matmul peak, rollout FLOP rate, planner throughput, the w8a8 ratio.

Every figure is a best-of-`repeat` wall time (the machine may be shared; the best run is the one
least disturbed), with the process CPU time of that run alongside where it tells something. Nothing
here asserts a speed.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from mbq.bench.flops import matmul_flops, rollout_attention_flops, rollout_flops
from mbq.env import render_batch
from mbq.plan import Budget, EpisodeSpec, plan_episodes
from mbq.plan.bench import bench_specs
from mbq.plan.mpc import _encode_blocked, _model_device
from mbq.plan.protocol import Latent


def sync(device: torch.device | str) -> None:
    """Wait for queued GPU work, so wall times cover it."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def best_time(fn: Callable[[], object], repeat: int, device: torch.device | str = "cpu") -> tuple[float, float]:
    """(best wall seconds, CPU seconds of that run) over `repeat` calls of fn, after one untimed call."""
    fn()
    sync(device)
    best, best_cpu = math.inf, math.nan
    for _ in range(max(1, repeat)):
        t, c = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        w = time.perf_counter() - t
        if w < best:
            best, best_cpu = w, time.process_time() - c
    return best, best_cpu


def matmul_peak(device: str = "cpu", n: int = 2048, repeat: int = 3) -> float:
    """fp32 FLOP/s of an n x n x n matrix product on `device` (best of `repeat`)."""
    return matmul_rates(device, n, repeat)[0]


def matmul_rates(device: str = "cpu", n: int = 2048, repeat: int = 3) -> tuple[float, float]:
    """(FLOP per wall second, FLOP per process CPU second) of the best of `repeat` fp32 n^3 products.

    The CPU-second rate is what time-slicing by other processes does not change: on a shared
    machine it is the fairer yardstick for a rollout's CPU-second rate.
    """
    g = torch.Generator().manual_seed(0)
    a = torch.randn((n, n), generator=g).to(device)
    b = torch.randn((n, n), generator=g).to(device)
    wall, cpu = best_time(lambda: torch.mm(a, b), repeat, device)
    return matmul_flops(n) / wall, matmul_flops(n) / max(cpu, 1e-9)


def planner_inputs(model, budget: Budget, episodes: int, seed: int = 0) -> tuple[Latent, torch.Tensor]:
    """One CEM step's rollout inputs: z0 (episodes * samples sequences, T = 1) and normalised actions
    (episodes * samples, goal_H, A), encoded from the benchmark episodes' start observations."""
    device = _model_device(model)
    specs = bench_specs(episodes)
    starts = np.stack([s.start for s in specs])
    with torch.inference_mode():
        z = _encode_blocked(model, render_batch(starts, int(model.img_size), 32, 30), starts, device)
    z0 = Latent(z.visual, z.proprio).expand_batch(budget.samples)
    width = int(model.frameskip) * int(model.action_dim)
    g = torch.Generator().manual_seed(seed)
    acts = torch.randn((episodes * budget.samples, budget.goal_H, width), generator=g)
    return z0, acts.to(device=device, dtype=z.visual.dtype)


@dataclass(frozen=True)
class RolloutRate:
    """One CEM step's predictor rollouts: `sequences` x `horizon` steps.

    flops: analytic (mbq.bench.flops); seconds / cpu_seconds: best wall time and its CPU time.
    """

    sequences: int
    horizon: int
    flops: int
    seconds: float
    cpu_seconds: float

    @property
    def rate(self) -> float:
        """FLOP per wall second."""
        return self.flops / self.seconds

    @property
    def cpu_rate(self) -> float:
        """FLOP per process CPU second."""
        return self.flops / max(self.cpu_seconds, 1e-9)

    def to_dict(self) -> dict:
        return {**asdict(self), "rate": self.rate, "cpu_rate": self.cpu_rate}


def rollout_rate(model, budget: Budget, episodes: int, repeat: int = 2) -> RolloutRate:
    """Time `model.rollout` in the planner's layout (episodes * samples sequences of goal_H actions)."""
    z0, acts = planner_inputs(model, budget, episodes)
    device = _model_device(model)
    with torch.inference_mode():
        wall, cpu = best_time(lambda: model.rollout(z0, acts), repeat, device)
    cfg = model.config
    return RolloutRate(int(acts.shape[0]), budget.goal_H, rollout_flops(cfg, acts.shape[0], budget.goal_H), wall, cpu)


# torch.profiler op names by kind (self CPU time; the wrappers aten::linear and aten::matmul count as GEMM)
_GEMM_OPS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm", "aten::linear", "aten::matmul",
             "mkldnn::_linear_pointwise", "aten::_int_mm", "aten::_weight_int8pack_mm", "aten::_weight_int4pack_mm_for_cpu")
_ATTENTION_MARKS = ("scaled_dot_product", "flash_attention", "softmax")
BREAKDOWN_KINDS = ("gemm", "attention", "layer_norm", "other ops", "between ops")


def _op_kind(name: str) -> str:
    if name in _GEMM_OPS:
        return "gemm"
    if any(m in name for m in _ATTENTION_MARKS):
        return "attention"
    return "layer_norm" if "layer_norm" in name else "other ops"


@dataclass(frozen=True)
class RolloutBreakdown:
    """Where one thread's time goes in one CEM step's rollouts (the inputs of `rollout_rate`), from
    torch.profiler's self CPU time per op: GEMMs (the Linear layers), attention, LayerNorm, the other
    ops (residual adds, GELU where unfused, copies, concatenation) and the time between ops (Python,
    dispatch, and the profiler's own overhead). seconds: kind -> seconds, summing to the profiled wall
    time; gemm_flops / flops: the Linear layers' FLOPs and all counted FLOPs (mbq.bench.flops)."""

    seconds: dict[str, float]
    gemm_flops: int
    flops: int

    @property
    def total_s(self) -> float:
        return sum(self.seconds.values())

    def share(self, kind: str) -> float:
        return self.seconds[kind] / max(self.total_s, 1e-12)

    @property
    def gemm_rate(self) -> float:
        """FLOP/s of the Linear layers' GEMMs alone, at the rollout's own shapes (one thread)."""
        return self.gemm_flops / max(self.seconds["gemm"], 1e-12)

    @property
    def all_free_rate(self) -> float:
        """The rollout's FLOP/s if everything but its GEMMs took no time: the most fusing the rest can give."""
        return self.flops / max(self.seconds["gemm"], 1e-12)

    @property
    def max_speedup(self) -> float:
        """How much faster the rollouts would be with everything but their GEMMs free."""
        return self.total_s / max(self.seconds["gemm"], 1e-12)

    def to_dict(self) -> dict:
        return {"seconds": dict(self.seconds), "gemm_flops": self.gemm_flops, "flops": self.flops,
                "gemm_rate": self.gemm_rate, "all_free_rate": self.all_free_rate}


@contextlib.contextmanager
def _quiet_stderr():
    """Send file descriptor 2 to /dev/null for a while: torch's profiler writes two log lines there
    from C++ at every start and stop, which no setting silences."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def rollout_breakdown(model, budget: Budget, episodes: int) -> RolloutBreakdown:
    """Profile one CEM step's rollouts on one thread (after an unprofiled call); see RolloutBreakdown."""
    from torch.profiler import ProfilerActivity, profile

    z0, acts = planner_inputs(model, budget, episodes)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the row blocks run in turn on this thread: one clean timeline
    try:
        with torch.inference_mode():
            model.rollout(z0, acts)
            with _quiet_stderr(), profile(activities=[ProfilerActivity.CPU]) as prof:
                t = time.perf_counter()
                model.rollout(z0, acts)
                wall = time.perf_counter() - t
    finally:
        torch.set_num_threads(threads)
    secs = dict.fromkeys(BREAKDOWN_KINDS, 0.0)
    for ev in prof.key_averages():
        secs[_op_kind(ev.key)] += ev.self_cpu_time_total / 1e6
    secs["between ops"] = max(0.0, wall - sum(secs.values()))
    cfg = model.config
    flops = rollout_flops(cfg, acts.shape[0], budget.goal_H)
    return RolloutBreakdown(secs, flops - rollout_attention_flops(cfg, acts.shape[0], budget.goal_H), flops)


def rollout_ratio(models: Sequence, budget: Budget, episodes: int, repeat: int = 3) -> list[float]:
    """Best rollout wall time of each model on the same inputs, timed in interleaved rounds
    (so drift on a shared machine hits every model alike). Returns seconds per model."""
    z0, acts = planner_inputs(models[0], budget, episodes)
    device = _model_device(models[0])
    best = [math.inf] * len(models)
    with torch.inference_mode():
        for m in models:
            m.rollout(z0, acts)  # warm-up (kernel selection, caches)
        for _ in range(max(1, repeat)):
            for i, m in enumerate(models):
                w, _ = _once(m, z0, acts, device)
                best[i] = min(best[i], w)
    return best


def _once(m, z0: Latent, acts: torch.Tensor, device) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    m.rollout(z0, acts)
    sync(device)
    return time.perf_counter() - t, time.process_time() - c


@dataclass(frozen=True)
class Throughput:
    """Planning `episodes` benchmark episodes under one budget.

    batched_s / batched_cpu_s: one batched plan_episodes call (the fastest of the repeats); loop_s: one
    call per episode in sequence (the fastest of as many; None when not measured); identical: the two
    gave bit-identical outcomes in every repeat (success, steps, actions, final states; wall times and
    divergence signals aside); signals_rel_diff: the largest relative
    difference of a divergence signal between the two (the signals of episodes that finish together
    are measured in one batched rollout, so a different batch can change their last bits).
    """

    budget: str
    episodes: int
    batched_s: float
    batched_cpu_s: float
    success_rate: float
    loop_s: float | None = None
    identical: bool | None = None
    signals_rel_diff: float | None = None

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.episodes / self.batched_s

    @property
    def s_per_episode(self) -> float:
        return self.batched_s / self.episodes

    @property
    def speedup(self) -> float | None:
        """Per-episode loop time / batched time."""
        return None if self.loop_s is None else self.loop_s / self.batched_s

    def to_dict(self) -> dict:
        return {**asdict(self), "episodes_per_min": self.episodes_per_min, "s_per_episode": self.s_per_episode,
                "speedup": self.speedup}


_SIGNAL_KEYS = ("signals", "div_visual_sq", "div_proprio_sq")


def _outcome(r) -> tuple:
    """An episode's outcome without its wall time and divergence signals."""
    d = r.to_dict()
    for k in ("wall_time_s", *_SIGNAL_KEYS):
        d.pop(k, None)
    return tuple(sorted((k, str(v)) for k, v in d.items()))


def _signals(r) -> dict[str, float]:
    d = r.to_dict()
    out = {f"signals.{k}": v for k, v in d.get("signals", {}).items()}
    out.update({k: d[k] for k in _SIGNAL_KEYS[1:] if k in d})
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float)) and v == v}


def _signal_rel_diff(a, b) -> float:
    sa, sb = _signals(a), _signals(b)
    diffs = [abs(sa[k] - sb[k]) / max(abs(sa[k]), abs(sb[k]), 1e-12) for k in sa.keys() & sb.keys()]
    return max(diffs, default=0.0)


def throughput(model, budget: Budget, specs: Sequence[EpisodeSpec], *, loop: bool = False, repeat: int = 1) -> Throughput:
    """Plan `specs` in one batched call (and, if loop, one episode per call) `repeat` times and time both,
    keeping the fastest of each. The two alternate within each repeat, so a slow spell of the machine
    meets both alike and the ratio compares best with best. Planning is deterministic, so every repeat
    gives the same outcomes."""
    specs = list(specs)
    device = _model_device(model)
    wall = cpu = math.inf
    loop_s = identical = sig = None
    for _ in range(max(1, repeat)):
        t, c = time.perf_counter(), time.process_time()
        # each episode its own oracle batch (oracle_stop = "batch"), as in the per-episode loop below, so
        # the two compare like with like; the other modes ignore the labels
        batched = plan_episodes(model, specs, budget, batches=list(range(len(specs))))
        sync(device)
        w, cp = time.perf_counter() - t, time.process_time() - c
        if w < wall:
            wall, cpu = w, cp
        if loop:
            t = time.perf_counter()
            looped = [plan_episodes(model, [s], budget)[0] for s in specs]
            sync(device)
            loop_s = min(loop_s or math.inf, time.perf_counter() - t)
            same = all(_outcome(a) == _outcome(b) for a, b in zip(batched, looped))
            identical = same and identical is not False
            sig = max([_signal_rel_diff(a, b) for a, b in zip(batched, looped)] + [sig or 0.0])
    return Throughput(budget.name, len(specs), wall, cpu, float(np.mean([r.success for r in batched])), loop_s, identical, sig)
