"""Where bits matter, measured: the sensitivity of every quantizable Linear and every block, per width.

For each unit (one Linear layer, or one block: `encoder.blocks.K` / `predictor.transformer.layers.K`,
all its Linear layers together) and each width b, only that unit is quantized (RTN, symmetric per
output channel, the study's method; width 16 rounds through half precision) and the rest of the
model stays at full precision. Measured, against the full-precision model:

- weight_err: relative Frobenius error ||W - W~|| / ||W|| over the unit's weights;
- output_err: relative output error of the unit's layers on the calibration data (mbq.quant.calib,
  recipe `calib`), sum tr(D H D^T) / sum tr(W H W^T), with each layer's inputs taken from the
  full-precision model;
- latent_err: relative squared error of the predicted latents (every predicted frame, visual
  patches) of the rollouts below, ||z~ - z||^2 / ||z||^2;
- planning sensitivity, on `problems` sampled planning problems (start/goal pairs of the model's own
  world's sampler from `seed`, `mbq.quant.calib.model_task`), each with one fixed set of `samples` action sequences of the budget's
  horizon drawn as CEM's first step draws them (candidate 0 the mean 0, the others N(0, var_scale)):
  rank_rho / rank_tau, Spearman's rho and Kendall's tau (scipy.stats) between the quantized and the
  full-precision model's CEM costs of those samples (the last-frame objective of mbq.plan.cem);
  elite_overlap, the share of the full-precision model's top-k samples (k = the budget's topk
  share of the samples, at least 2) that stay in the quantized model's top k; action_shift, the
  Euclidean distance between the first action of the two elite means (the CEM's first planned
  action, normalised action space); all averaged over the problems.
  `planning` = 1 - rank_rho, the scalar `mbq allocate --objective planning` minimises (0 when the
  ranking is untouched). No episode is run.

With `act_bits` (activation widths, 4..16) every block is also measured with its Linear inputs
fake-quantized at each of those widths (mbq.quant.activations, dynamic per token) and every weight at
full precision: rows with `act_bits` set (`bits` 32, weight_err 0; output_err is the relative output
error of the block's layers on the inputs they get in those same planning problems, since the
activation rounding depends on each input). `table` reads the weight rows, `act_table` these.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.calib import CalibRecipe, capture_stats, collect, encode_calib, model_task
from mbq.quant.groups import group_of, quantizable_linears
from mbq.quant.methods import INT_BITS, RTN, dequantize

SENS_WIDTHS: tuple[int, ...] = INT_BITS + (16,)
DEFAULT_BITS: tuple[int, ...] = (2, 3, 4, 6, 8)
METRICS: tuple[str, ...] = ("weight_err", "output_err", "latent_err", "rank_rho", "rank_tau", "elite_overlap",
                            "action_shift", "planning")


def block_of(name: str) -> str:
    """The block a Linear belongs to: 'encoder.blocks.3.attn.qkv' -> 'encoder.blocks.3',
    'predictor.transformer.layers.2.1.net.1' -> 'predictor.transformer.layers.2'; else the name."""
    parts = name.split(".")
    for i, p in enumerate(parts[:-1]):
        if p in ("blocks", "layers") and parts[i + 1].isdigit():
            return ".".join(parts[: i + 2])
    return name


@dataclass(frozen=True)
class SensitivitySettings:
    """What a sensitivity measurement depends on (besides the model); part of its registry key."""

    bits: tuple[int, ...] = DEFAULT_BITS
    problems: int = 4
    samples: int = 32
    horizon: int = 5
    topk: int = 4
    var_scale: float = 1.0
    alpha: float = 1.0
    seed: int = 0
    calib_episodes: int = 8
    calib_seed: int = 0
    method: str = "rtn"
    units: str = "both"  # "layer", "block" or "both"
    # activation widths measured per block (mbq.quant.activations, dynamic per token); () = none, and
    # then the settings' dict (the registry key) is what it was before activation widths existed
    act_bits: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.units not in ("layer", "block", "both"):
            raise ConfigError(f"sensitivity units must be layer, block or both, not {self.units!r}")
        bits = tuple(sorted(set(int(b) for b in self.bits)))
        if not bits or any(b not in SENS_WIDTHS for b in bits):
            raise ConfigError(f"sensitivity widths must be among {', '.join(map(str, SENS_WIDTHS))}, got {self.bits!r}")
        object.__setattr__(self, "bits", bits)
        from mbq.quant.activations import ACT_BITS  # noqa: PLC0415

        act = tuple(sorted(set(int(b) for b in self.act_bits)))
        if any(b not in ACT_BITS for b in act):
            raise ConfigError(f"activation widths must be among 4..16, got {self.act_bits!r}")
        object.__setattr__(self, "act_bits", act)
        for k, lo in (("problems", 1), ("samples", 4), ("horizon", 1), ("topk", 2)):
            if int(getattr(self, k)) < lo:
                raise ConfigError(f"sensitivity {k} must be >= {lo}, got {getattr(self, k)!r}")
        if self.topk > self.samples:
            raise ConfigError(f"sensitivity topk {self.topk} exceeds samples {self.samples}")
        CalibRecipe(self.calib_episodes, self.calib_seed)
        if self.method != "rtn":
            raise ConfigError("sensitivity is measured with rtn (the study's method)")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bits"] = list(self.bits)
        if self.act_bits:
            d["act_bits"] = list(self.act_bits)
        else:
            del d["act_bits"]
        return d


@dataclass(frozen=True)
class SensitivityRow:
    """One unit at one width. unit: layer or block name; kind: 'layer' or 'block'; group:
    encoder/predictor; n_weights: Linear weights in the unit; the metrics: see the module docstring."""

    unit: str
    kind: str
    group: str
    bits: int
    n_weights: int
    weight_err: float
    output_err: float
    latent_err: float
    rank_rho: float
    rank_tau: float
    elite_overlap: float
    action_shift: float
    planning: float
    # None: a weight row (`bits` is the weight width); else the activation width of the unit's inputs
    # (weights at full precision, `bits` 32, weight_err 0, output_err over the planning problems' inputs)
    act_bits: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.act_bits is None:
            del d["act_bits"]
        return d


@dataclass(frozen=True)
class SensitivityResult:
    """Every unit x width; seconds: wall time of the measurement."""

    settings: SensitivitySettings
    rows: tuple[SensitivityRow, ...]
    seconds: float = 0.0
    layers: dict[str, str] = field(default_factory=dict)  # layer -> block

    def table(self, metric: str, kind: str = "block") -> tuple[list[str], list[int], np.ndarray]:
        """(units, widths, values (units x widths)) of one metric."""
        if metric not in METRICS:
            raise ConfigError(f"unknown sensitivity metric {metric!r}; valid: {', '.join(METRICS)}")
        rows = [r for r in self.rows if r.kind == kind and r.act_bits is None]
        return _grid(rows, metric, lambda r: r.bits)

    def act_table(self, metric: str) -> tuple[list[str], list[int], np.ndarray]:
        """(blocks, activation widths, values) of one metric over the activation rows."""
        if metric not in METRICS:
            raise ConfigError(f"unknown sensitivity metric {metric!r}; valid: {', '.join(METRICS)}")
        return _grid([r for r in self.rows if r.act_bits is not None], metric, lambda r: r.act_bits)

    def to_dict(self) -> dict[str, Any]:
        return {"settings": self.settings.to_dict(), "seconds": self.seconds, "rows": [r.to_dict() for r in self.rows]}


def _grid(rows: Sequence[SensitivityRow], metric: str, width: Callable[[SensitivityRow], int]):
    units = list(dict.fromkeys(r.unit for r in rows))
    widths = sorted({width(r) for r in rows})
    vals = np.full((len(units), len(widths)), np.nan)
    ui = {u: i for i, u in enumerate(units)}
    wi = {w: j for j, w in enumerate(widths)}
    for r in rows:
        vals[ui[r.unit], wi[width(r)]] = getattr(r, metric)
    return units, widths, vals


class _ActOutputError:
    """Sum over a layer's calls of ||y(x~) - y(x)||^2 and ||y(x)||^2 (a forward hook on ActQuantLinear)."""

    def __init__(self) -> None:
        self.err = 0.0
        self.ref = 0.0

    def __call__(self, mod: nn.Module, inp: tuple, out: torch.Tensor) -> None:
        y = torch.nn.functional.linear(inp[0], mod.weight, mod.bias)
        self.err += float((out.double() - y.double()).pow(2).sum())
        self.ref += float(y.double().pow(2).sum())


def _problems(model: nn.Module, s: SensitivitySettings):
    """The fixed planning problems, drawn in the model's own world (CPU tensors, whatever torch's default device)."""
    task = model_task(model)
    params = task.default_params()
    rng = np.random.default_rng(s.seed)
    pairs = [task.sample_start_goal(rng, params) for _ in range(s.problems)]
    starts = np.stack([p[0] for p in pairs])
    goals = np.stack([p[1] for p in pairs])
    img = lambda st: torch.from_numpy(task.render_batch(st, int(model.img_size), params))  # noqa: E731
    prop = lambda st: torch.from_numpy(np.asarray(task.proprio(st), dtype=np.float32))  # noqa: E731
    a_dim = int(model.frameskip) * int(model.action_dim)
    cpu = torch.device("cpu")
    g = torch.Generator(device=cpu).manual_seed(s.seed)
    noise = torch.randn((s.problems, s.samples - 1, s.horizon, a_dim), generator=g, device=cpu) * s.var_scale
    cand = torch.cat([torch.zeros((s.problems, 1, s.horizon, a_dim), device=cpu), noise], dim=1)
    return (img(starts), prop(starts), img(goals), prop(goals), cand)


class _Planner:
    """CEM's first step on fixed problems and samples: costs, elites, first action, latents."""

    def __init__(self, model: nn.Module, s: SensitivitySettings):
        self.s = s
        self.start_img, self.start_p, self.goal_img, self.goal_p, self.cand = _problems(model, s)

    @torch.no_grad()
    def run(self, model: nn.Module):
        from mbq.plan.cem import last_frame_cost  # noqa: PLC0415
        from mbq.plan.protocol import Latent  # noqa: PLC0415

        s = self.s
        z0 = model.encode(self.start_img, self.start_p)
        zg = model.encode(self.goal_img, self.goal_p)
        cand = self.cand.reshape(-1, s.horizon, self.cand.shape[-1]).to(z0.visual.device)
        pred = model.rollout(z0.expand_batch(s.samples), cand)
        cost = last_frame_cost(pred, Latent(zg.visual, zg.proprio), s.alpha, s.samples).cpu()  # (P, S)
        elite = torch.topk(cost, s.topk, dim=1, largest=False, sorted=True).indices
        first = torch.stack([self.cand[p, elite[p], 0].mean(dim=0) for p in range(s.problems)])
        return cost.double().numpy(), elite.numpy(), first.double().numpy(), pred.visual[:, 1:].double().cpu()


def _rank_stats(c_ref: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    from scipy.stats import kendalltau, spearmanr  # noqa: PLC0415

    rhos, taus = [], []
    for a, b in zip(c_ref, c):
        if np.array_equal(a, b):
            rhos.append(1.0)
            taus.append(1.0)
            continue
        rho = spearmanr(a, b).statistic
        tau = kendalltau(a, b).statistic
        rhos.append(0.0 if not math.isfinite(rho) else float(rho))
        taus.append(0.0 if not math.isfinite(tau) else float(tau))
    return float(np.mean(rhos)), float(np.mean(taus))


@torch.no_grad()
def measure_sensitivity(model: nn.Module, settings: SensitivitySettings | None = None, *,
                        progress: Callable[[int, int, str], None] | None = None) -> SensitivityResult:
    """Sensitivity of every quantizable Linear and block of `model` (a WorldModelNet, real device)
    at every width of `settings`; see the module docstring. The model is restored on return.

    progress(done, total, what): called once the calibration data and the reference plans are
    ready (done 0) and after each unit (a Linear or a block, all widths) is measured."""
    s = settings or SensitivitySettings()
    t0 = time.perf_counter()
    model = model.eval()
    linears = quantizable_linears(model)
    if not linears:
        raise ConfigError("the model has no Linear layer under 'encoder.' or 'predictor.' to measure")
    data = collect(model, CalibRecipe(s.calib_episodes, s.calib_seed))
    enc = [n for n in linears if group_of(n) == "encoder"]
    pred = [n for n in linears if group_of(n) == "predictor"]
    stats = capture_stats(model, data, enc, "encoder") if enc else {}
    if pred:
        stats.update(capture_stats(model, data, pred, "predictor", encode_calib(model, data)))
    planner = _Planner(model, s)
    c_ref, e_ref, a_ref, z_ref = planner.run(model)
    z_norm = float(z_ref.pow(2).sum())
    rtn = RTN()
    blocks: dict[str, list[str]] = {}
    for n in linears:
        blocks.setdefault(block_of(n), []).append(n)
    units = ([(n, "layer", [n]) for n in linears] if s.units != "block" else []) + (
        [(b, "block", ls) for b, ls in blocks.items()] if s.units != "layer" else [])
    originals = {n: linears[n].weight.detach().clone() for n in linears}
    w_norm = {n: float(originals[n].double().pow(2).sum()) for n in linears}
    out_norm = {n: stats[n].output_sq_error(originals[n], torch.zeros_like(originals[n])) for n in linears}
    deq: dict[tuple[str, int], torch.Tensor] = {}
    for n in linears:
        for b in s.bits:
            w = originals[n]
            deq[(n, b)] = w.half().float() if b == 16 else dequantize(rtn.quantize(w, b, {}))
    rows: list[SensitivityRow] = []
    if progress is not None:
        progress(0, len(units), "calibration data and reference plans ready")
    try:
        for ui, (unit, kind, names) in enumerate(units):
            for b in s.bits:
                for n in names:
                    linears[n].weight.copy_(deq[(n, b)])
                c, e, a, z = planner.run(model)
                for n in names:
                    linears[n].weight.copy_(originals[n])
                werr = sum(float((originals[n].double() - deq[(n, b)].double()).pow(2).sum()) for n in names)
                oerr = sum(stats[n].output_sq_error(originals[n], deq[(n, b)]) for n in names)
                rho, tau = _rank_stats(c_ref, c)
                overlap = float(np.mean([len(set(x) & set(y)) / s.topk for x, y in zip(e_ref, e)]))
                rows.append(SensitivityRow(
                    unit=unit, kind=kind, group=group_of(unit), bits=b,
                    n_weights=sum(originals[n].numel() for n in names),
                    weight_err=math.sqrt(werr / max(sum(w_norm[n] for n in names), 1e-30)),
                    output_err=oerr / max(sum(out_norm[n] for n in names), 1e-30),
                    latent_err=float((z - z_ref).pow(2).sum()) / max(z_norm, 1e-30),
                    rank_rho=rho, rank_tau=tau, elite_overlap=overlap,
                    action_shift=float(np.linalg.norm(a - a_ref, axis=1).mean()),
                    planning=1.0 - rho,
                ))
            if kind == "block":
                for a in s.act_bits:
                    rows.append(_act_row(model, planner, unit, names, a, linears, (c_ref, e_ref, a_ref, z_ref), z_norm))
            if progress is not None:
                progress(ui + 1, len(units), unit)
    finally:
        for n in linears:
            linears[n].weight.copy_(originals[n])
    return SensitivityResult(settings=s, rows=tuple(rows), seconds=time.perf_counter() - t0,
                             layers={n: block_of(n) for n in linears})


def _act_row(model: nn.Module, planner: _Planner, unit: str, names: Sequence[str], a: int,
             linears: dict[str, nn.Module], ref: tuple, z_norm: float) -> SensitivityRow:
    """One block with its Linear inputs fake-quantized at `a` bits (dynamic per token), the rest of
    the model (and every weight) at full precision."""
    from mbq.quant.activations import ActQuantLinear  # noqa: PLC0415

    c_ref, e_ref, a_ref, z_ref = ref
    s = planner.s
    mods = dict(model.named_modules())
    swapped, hooks, errs = [], [], []
    try:
        for n in names:
            parent_name, _, leaf = n.rpartition(".")
            parent = mods[parent_name] if parent_name else model
            aq = ActQuantLinear(linears[n], a, "token")
            setattr(parent, leaf, aq)
            swapped.append((parent, leaf, linears[n]))
            e = _ActOutputError()
            errs.append(e)
            hooks.append(aq.register_forward_hook(e))
        c, e, act, z = planner.run(model)
    finally:
        for h in hooks:
            h.remove()
        for parent, leaf, lin in swapped:
            setattr(parent, leaf, lin)
    rho, tau = _rank_stats(c_ref, c)
    overlap = float(np.mean([len(set(x) & set(y)) / s.topk for x, y in zip(e_ref, e)]))
    return SensitivityRow(
        unit=unit, kind="block", group=group_of(unit), bits=32,
        n_weights=sum(linears[n].weight.numel() for n in names), weight_err=0.0,
        output_err=sum(x.err for x in errs) / max(sum(x.ref for x in errs), 1e-30),
        latent_err=float((z - z_ref).pow(2).sum()) / max(z_norm, 1e-30),
        rank_rho=rho, rank_tau=tau, elite_overlap=overlap,
        action_shift=float(np.linalg.norm(act - a_ref, axis=1).mean()), planning=1.0 - rho, act_bits=a)


def result_from_dict(d: dict[str, Any]) -> SensitivityResult:
    """Inverse of SensitivityResult.to_dict (the registry's JSON)."""
    st = dict(d["settings"])
    st["bits"] = tuple(st["bits"])
    st["act_bits"] = tuple(st.get("act_bits", ()))
    rows = tuple(SensitivityRow(**r) for r in d["rows"])
    s = SensitivitySettings(**st)
    layers = {r.unit: block_of(r.unit) for r in rows if r.kind == "layer"}
    return SensitivityResult(settings=s, rows=rows, seconds=float(d.get("seconds", 0.0)), layers=layers)


def units_of(result: SensitivityResult, kind: str) -> Sequence[str]:
    return list(dict.fromkeys(r.unit for r in result.rows if r.kind == kind))
