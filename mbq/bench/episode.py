"""Seconds per planning episode of a large model on the CPU (the full DINO-WM shape), per kernel path.

A bA episode of the DINO-WM shape runs 2 MPC iterations x 2 CEM steps x 300 samples x 9 model
steps through a 404-wide predictor over 196 tokens: about 94 TFLOP, an hour or more of one CPU. So
it is projected, not planned: one model step of `rows` sequences is timed through the planner's own
code path (`model.rollout`, blocks spread over the threads as in planning), then scaled by the
analytic FLOP count (mbq.bench.flops) to every CEM step of the episode at max_iter (random weights
never succeed early, so this is also what an episode that fails costs), plus the encoder's time for
one observation per MPC iteration and the goal. Environment steps and Python between calls are not
counted (they are small beside these products).

Paths measured: fp32 (the eager path, or the compiled one under MBQ_COMPILE); `w8a8` (int8 weights
and activations, its products by torch._int_mm where that kernel passed its probe on this machine,
else as exact float32 products); and, where their probes pass here, weight-only int8
(`torch._weight_int8pack_mm`, float32 activations), weight-only int4 (`torch._weight_int4pack_mm_for_cpu`,
groups of 32, float32 activations; mbq.kernels.int4) and bf16. A path whose probe refused it is listed
with the verdict instead of a time. The rtn variants (uniform_int8, uniform_int4, ...) compute
exactly the fp32 function at run time, so they take fp32's time.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from mbq.bench.flops import rollout_flops
from mbq.bench.measure import best_time, planner_inputs
from mbq.plan import Budget
from mbq.plan.bench import bench_specs

ORIGINAL_S_PER_EPISODE = 45.0  # the original study, bA, on an Apple M4's GPU


@dataclass(frozen=True)
class PathCost:
    """One kernel path: projected seconds per episode (None when the path was refused) and why."""

    path: str
    kernel_path: str
    s_per_episode: float | None
    step_s: float | None = None  # measured: one model step of `rows` sequences
    rows: int = 0
    verdict: str = "measured"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EpisodeCost:
    """`mbq bench --model dinowm`: projected seconds per episode per path, beside the original's 45 s."""

    model: str
    budget: str
    cem_steps: int  # opt_steps x max_iter
    episode_flops: int  # analytic, rollouts only
    encode_s: float  # the encoder's share of one episode
    paths: list[PathCost] = field(default_factory=list)
    original_s: float = ORIGINAL_S_PER_EPISODE

    @property
    def fp32(self) -> PathCost | None:
        return next((p for p in self.paths if p.path == "fp32"), None)

    @property
    def fastest_quantized(self) -> PathCost | None:
        q = [p for p in self.paths if p.path != "fp32" and p.s_per_episode is not None]
        return min(q, key=lambda p: p.s_per_episode) if q else None

    def to_dict(self) -> dict:
        f = self.fastest_quantized
        return {"model": self.model, "budget": self.budget, "cem_steps": self.cem_steps,
                "episode_flops": self.episode_flops, "encode_s": self.encode_s, "original_s": self.original_s,
                "paths": [p.to_dict() for p in self.paths], "fastest_quantized": None if f is None else f.path}


class WeightInt8Linear(nn.Module):
    """Weight-only int8 Linear through torch._weight_int8pack_mm (per-channel symmetric codes, float
    activations): used only where its probe passed on this machine."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        w = linear.weight.detach().float()
        scale = w.abs().amax(dim=1).clamp(min=1e-8) / 127.0
        self.register_buffer("codes", torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8))
        self.register_buffer("scales", scale)
        self.bias = None if linear.bias is None else nn.Parameter(linear.bias.detach().clone(), requires_grad=False)
        self.in_features, self.out_features = linear.in_features, linear.out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, self.in_features)
        y = torch._weight_int8pack_mm(flat, self.codes, self.scales.to(flat.dtype))
        if self.bias is not None:
            y = y + self.bias.to(y.dtype)
        return y.reshape(*x.shape[:-1], self.out_features)


class WeightInt4Linear(nn.Module):
    """Weight-only int4 Linear through torch._weight_int4pack_mm_for_cpu (mbq.kernels.int4: groups of
    32 along K, float32 activations): used only where its probe passed on this machine."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        from mbq.kernels import int4

        packed, sz, _ = int4.pack(linear.weight)
        self.register_buffer("packed", packed)
        self.register_buffer("scales_zeros", sz)
        self.bias = None if linear.bias is None else nn.Parameter(linear.bias.detach().clone(), requires_grad=False)
        self.in_features, self.out_features = linear.in_features, linear.out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from mbq.kernels import int4

        y = int4.matmul(x.reshape(-1, self.in_features), self.packed, self.scales_zeros, self.in_features,
                        self.out_features)
        if self.bias is not None:
            y = y + self.bias.to(y.dtype)
        return y.reshape(*x.shape[:-1], self.out_features)


def _predictor_shapes(model, rows: int) -> list[tuple[int, int, int]]:
    m = rows * model.config.num_patches
    return sorted({(m, lin.in_features, lin.out_features) for lin in model.predictor.modules() if isinstance(lin, nn.Linear)})


def _weight_only(model, layer: type[nn.Module]):
    """A copy of `model` whose predictor Linears are `layer`s (weight-only kernels)."""
    out = copy.deepcopy(model)
    for name, mod in list(out.predictor.named_modules()):
        for leaf, child in list(mod.named_children()):
            if type(child) is nn.Linear:
                setattr(mod, leaf, layer(child))
    return out


# weight-only paths: name -> (the kernel probed first, the Linear that replaces the predictor's, label)
WEIGHT_ONLY = {
    "weight_int8": ("weight_int8pack_mm", WeightInt8Linear, "torch._weight_int8pack_mm (int8 weights, fp32 activations)"),
    "weight_int4": ("weight_int4pack_mm", WeightInt4Linear,
                    "torch._weight_int4pack_mm_for_cpu (int4 weights, groups of 32, fp32 activations)"),
}


def episode_cost(model, desc: str, budget: Budget, *, rows: int | None = None, repeat: int = 1,
                 paths: tuple[str, ...] = ("fp32", "w8a8", "weight_int8", "weight_int4", "bf16"), progress=None) -> EpisodeCost:
    """Project seconds per `budget` episode of `model` for each kernel path (module docstring).

    rows: sequences in the timed model step (default: two of the planner's CPU blocks per thread).
    """
    from mbq.kernels.paths import kernel_path
    from mbq.kernels.probe import PROBE_M, probe
    from mbq.model.rowblocks import rows_per_block
    from mbq.quant import apply_variant, resolve_variant

    say = progress or (lambda msg: None)
    cfg = model.config
    tokens = cfg.num_patches * cfg.num_hist
    rows = rows or rows_per_block(tokens) * max(1, torch.get_num_threads())
    one = Budget(budget.name, goal_H=1, opt_steps=1, max_iter=1, samples=max(rows, 2), topk=2)
    z0, acts = planner_inputs(model, one, 1)
    cem = budget.opt_steps * budget.max_iter
    ep_flops = cem * rollout_flops(cfg, budget.samples, budget.goal_H)
    step_flops = rollout_flops(cfg, rows, 1)

    # the encoder: one observation per MPC iteration, and the goal
    specs = bench_specs(1)
    from mbq.env import render_batch

    img = torch.from_numpy(render_batch(np.stack([specs[0].start]), int(model.img_size), 32, 30))
    prop = torch.from_numpy(np.stack([specs[0].start]).astype(np.float32))
    with torch.inference_mode():
        enc_s, _ = best_time(lambda: model.encode(img, prop), max(1, repeat))
    encode_s = enc_s * (budget.max_iter + 1)

    out: list[PathCost] = []
    for name in paths:
        say(f"{desc}: {name}")
        m, refuse = model, None
        if name == "w8a8":
            m = apply_variant(model, resolve_variant("w8a8", model))
        elif name in WEIGHT_ONLY:
            kernel, layer, _ = WEIGHT_ONLY[name]
            v = probe(kernel, _predictor_shapes(model, PROBE_M // cfg.num_patches or 1), warn=False)
            refuse = None if v.ok else f"refused by its probe: {v.status} ({v.detail})"
            m = None if refuse else _weight_only(model, layer)
        elif name == "bf16":
            v = probe("bf16_linear", _predictor_shapes(model, PROBE_M // cfg.num_patches or 1), warn=False)
            refuse = None if v.ok else f"refused by its probe: {v.status} ({v.detail})"
            m = None if refuse else copy.deepcopy(model).to(torch.bfloat16)
        if refuse:
            label = WEIGHT_ONLY[name][2] if name in WEIGHT_ONLY else "bf16 F.linear"
            out.append(PathCost(name, label, None, None, rows, refuse))
            continue
        z = z0 if name != "bf16" else type(z0)(z0.visual.to(torch.bfloat16), z0.proprio.to(torch.bfloat16))
        a = acts if name != "bf16" else acts.to(torch.bfloat16)
        with torch.inference_mode():
            t = time.perf_counter()
            m.rollout(z, a)  # warm-up (and compilation, under MBQ_COMPILE)
            first = time.perf_counter() - t
            step_s = first if repeat < 1 else best_time(lambda: m.rollout(z, a), repeat)[0]
        s_ep = step_s * ep_flops / step_flops + encode_s
        out.append(PathCost(name, kernel_path(m), s_ep, step_s, rows))
        del m
    return EpisodeCost(desc, budget.name, cem, ep_flops, encode_s, out)
