"""Budgeted bit allocation: a width per block (or per Linear) minimising summed sensitivity under a size
budget, as a mixed-integer program (scipy.optimize.milp).

Variables x[u, w] in {0, 1}: unit u (a block or a Linear; see mbq.quant.sensitivity) at width w.
Each unit takes exactly one width. Objective: sum of the measured sensitivity of u at w (`planning`
or `output_err`), width 32 costing 0. A second program then picks, among the allocations whose
objective is within 1e-9 of the optimum, the largest one under the budget, since the sum is
indifferent between widths of equal measured sensitivity (for instance every width where it is 0).
Summing assumes the units' effects add up, which the per-unit measurement cannot check; the paired
planning study (`mbq study run allocate`) is the test of the result.

Size, under the paper's convention (mbq.quant.size), is exactly linear in x: the bytes of everything
that is never quantized, plus per layer round(O*I*b/8) + 4*O*G (+ the bias at full precision) at an
integer width, 2 bytes per value (weight and bias) at 16 and 4 at 32. The constraint is
`size <= budget` in bytes (a MiB budget is floor(MiB * 2^20) bytes), and `allocation_variant` checks
the written variant's `size_report` against the program's size to the byte. `--avg-bits B` bounds
the mean code width over the quantizable weights instead: sum numel(u) * w * x[u, w] <= B * numel.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.groups import quantizable_linears
from mbq.quant.methods import INT_BITS
from mbq.quant.sensitivity import SensitivityResult, block_of
from mbq.quant.size import MIB, quantized_weight_bytes, size_report
from mbq.quant.variants import ResolvedVariant, parse_bitmap_text, resolve_bitmap, resolve_variant

ALLOC_WIDTHS: tuple[int, ...] = (2, 3, 4, 6, 8, 16)
OBJECTIVES: dict[str, str] = {"planning": "planning", "output": "output_err"}


@dataclass(frozen=True)
class Allocation:
    """unit_bits: unit -> width; layer_bits: layer -> width; objective: summed sensitivity;
    paper_bytes: the allocation's exact size (paper convention); budget_bytes / avg_bits: the bound."""

    unit_bits: dict[str, int]
    layer_bits: dict[str, int]
    objective: float
    paper_bytes: int
    budget_bytes: int | None
    avg_bits: float | None
    mean_bits: float

    @property
    def paper_mib(self) -> float:
        return self.paper_bytes / MIB

    def to_dict(self) -> dict[str, Any]:
        return {"unit_bits": self.unit_bits, "layer_bits": self.layer_bits, "objective": self.objective,
                "paper_bytes": self.paper_bytes, "paper_mib": self.paper_mib, "budget_bytes": self.budget_bytes,
                "avg_bits": self.avg_bits, "mean_bits": self.mean_bits}


def layer_bytes(lin: nn.Linear, width: int, options: Mapping[str, Any]) -> int:
    """Paper-convention bytes of one Linear (weight and bias) at `width`."""
    o, i = lin.weight.shape
    nb = 0 if lin.bias is None else lin.bias.numel()
    if width in INT_BITS:
        return quantized_weight_bytes(o, i, width, options, paper=True) + 4 * nb
    if width == 16:
        return 2 * (o * i + nb)
    return 4 * (o * i + nb)


def _units(model: nn.Module, kind: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for n in quantizable_linears(model):
        out.setdefault(block_of(n) if kind == "block" else n, []).append(n)
    return out


def fixed_bytes(model: nn.Module) -> int:
    """Paper-convention bytes of everything no allocation changes (all but the quantizable Linears)."""
    fp = resolve_variant("fp32", model)
    lins = quantizable_linears(model)
    return size_report(model, fp).paper_bytes - sum(layer_bytes(l, 32, {}) for l in lins.values())


def check_request(model: nn.Module, *, size_bytes: int | None = None, avg_bits: float | None = None,
                  objective: str = "planning", widths: Sequence[int] = ALLOC_WIDTHS, kind: str = "block",
                  options: Mapping[str, Any] | None = None) -> list[int]:
    """Everything `allocate` can refuse without the sensitivity (so a caller refuses before measuring):
    the budget, the objective, the units and the widths. Returns the sorted widths."""
    if (size_bytes is None) == (avg_bits is None):
        raise ConfigError("give exactly one of --size and --avg-bits")
    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    if kind not in ("block", "layer"):
        raise ConfigError(f"allocation units must be 'block' or 'layer', not {kind!r}")
    ws = sorted(set(int(w) for w in widths))
    bad = [w for w in ws if w not in INT_BITS + (16, 32)]
    if bad or not ws:
        raise ConfigError(f"allocation widths must be among 2..8, 16, 32; got {', '.join(map(str, bad)) or 'none'}")
    opts = dict(options or {"group_size": None, "symmetric": True})
    if size_bytes is not None:
        lins = quantizable_linears(model)
        floor = fixed_bytes(model) + sum(
            min(sum(layer_bytes(lins[n], w, opts) for n in names) for w in ws) for names in _units(model, kind).values())
        if int(size_bytes) < floor:
            raise ConfigError(f"no allocation fits {size_bytes} bytes ({size_bytes / MIB:.4f} MiB): the smallest "
                              f"with widths {', '.join(map(str, ws))} is {int(floor)} bytes ({floor / MIB:.4f} MiB)")
    else:
        if not math.isfinite(avg_bits) or avg_bits <= 0:
            raise ConfigError(f"--avg-bits must be a positive number, not {avg_bits!r}")
        if min(ws) > avg_bits:
            raise ConfigError(f"no allocation has a mean width <= {avg_bits}: the smallest width is {min(ws)}")
    return ws


def allocate(model: nn.Module, sens: SensitivityResult, *, size_bytes: int | None = None,
             avg_bits: float | None = None, objective: str = "planning", widths: Sequence[int] = ALLOC_WIDTHS,
             kind: str = "block", options: Mapping[str, Any] | None = None) -> Allocation:
    """Solve the allocation program (module docstring) for `model` from its measured sensitivity.

    Exactly one of size_bytes / avg_bits. widths: candidate widths (2..8, 16, 32); every width but
    32 must have been measured. kind: 'block' or 'layer'. options: the RTN options of the written
    variant (default per channel, symmetric), which decide the scales' bytes.
    """
    from scipy.optimize import Bounds, LinearConstraint, milp  # noqa: PLC0415

    widths = check_request(model, size_bytes=size_bytes, avg_bits=avg_bits, objective=objective, widths=widths,
                           kind=kind, options=options)
    opts = dict(options or {"group_size": None, "symmetric": True})
    metric = OBJECTIVES[objective]
    measured = {(r.unit, r.bits): getattr(r, metric) for r in sens.rows
                if r.kind == kind and getattr(r, "act_bits", None) is None}
    units = _units(model, kind)
    missing = [w for w in widths if w != 32 and not any((u, w) in measured for u in units)]
    if missing:
        raise ConfigError(f"no sensitivity measured at width(s) {', '.join(map(str, missing))}; "
                          f"measured: {', '.join(map(str, sens.settings.bits))} (run mbq sensitivity --bits ...)")
    lins = quantizable_linears(model)
    fixed = fixed_bytes(model)
    names = list(units)
    var: list[tuple[str, int]] = [(u, w) for u in names for w in widths]
    cost = np.array([0.0 if w == 32 else float(measured[(u, w)]) for u, w in var])
    if not np.all(np.isfinite(cost)):
        raise ConfigError("the sensitivity holds non-finite values; measure again")
    size = np.array([sum(layer_bytes(lins[n], w, opts) for n in units[u]) for u, w in var], dtype=np.float64)
    numel = np.array([sum(lins[n].weight.numel() for n in units[u]) for u, w in var], dtype=np.float64)
    one_hot = np.zeros((len(names), len(var)))
    for j, (u, _) in enumerate(var):
        one_hot[names.index(u), j] = 1.0
    cons = [LinearConstraint(one_hot, 1, 1)]
    if size_bytes is not None:
        cap = int(size_bytes) - fixed
        cons.append(LinearConstraint(size[None, :], -np.inf, cap))
    else:
        total = sum(l.weight.numel() for l in lins.values())
        wv = np.array([w for _, w in var], dtype=np.float64)
        cons.append(LinearConstraint((numel * wv)[None, :], -np.inf, avg_bits * total))
    integ, box = np.ones(len(var)), Bounds(0, 1)
    res = milp(cost, constraints=cons, integrality=integ, bounds=box, options={"mip_rel_gap": 0.0})
    if res.x is None:
        raise ConfigError(f"the allocation program has no solution ({res.message})")
    # second stage: among the allocations as good as the optimum, the largest (the sum is indifferent
    # between widths of equal measured sensitivity, e.g. all the widths where it is 0)
    best = float(cost @ np.round(res.x))
    tol = 1e-9 + 1e-9 * abs(best)
    res2 = milp(-size / size.sum(), constraints=cons + [LinearConstraint(cost[None, :], -np.inf, best + tol)],
                integrality=integ, bounds=box, options={"mip_rel_gap": 0.0})
    if res2.x is not None:
        res = res2
    x = np.round(res.x).astype(int)
    unit_bits = {u: w for (u, w), xi in zip(var, x) if xi == 1}
    layer_bits = {n: unit_bits[u] for u in names for n in units[u]}
    nbytes = fixed + int(sum(size[j] for j in range(len(var)) if x[j] == 1))
    total_numel = sum(l.weight.numel() for l in lins.values())
    mean_bits = sum(lins[n].weight.numel() * b for n, b in layer_bits.items()) / total_numel
    obj = float(sum(0.0 if w == 32 else measured[(u, w)] for u, w in unit_bits.items()))
    if size_bytes is not None and nbytes > size_bytes:
        raise ConfigError(f"internal: the solution's {nbytes} bytes exceed the budget {size_bytes}")
    return Allocation(unit_bits=unit_bits, layer_bits=layer_bits, objective=obj, paper_bytes=nbytes,
                      budget_bytes=None if size_bytes is None else int(size_bytes), avg_bits=avg_bits,
                      mean_bits=mean_bits)


def bitmap_text(alloc: Allocation, name: str, method: str = "rtn", method_options: Mapping[str, Any] | None = None) -> str:
    """The allocation as a bit-map TOML file (one exact layer name per line)."""
    lines = [f'name = "{name}"', "default = 32", "rest_bits = 32", "", "[bits]"]
    lines += [f'"{n}" = {b}' for n, b in alloc.layer_bits.items()]
    lines += ["", "[method]", f'name = "{method}"']
    for k, v in (method_options or {}).items():
        lines.append(f"{k} = {'true' if v is True else 'false' if v is False else v}")
    return "\n".join(lines) + "\n"


def allocation_variant(model: nn.Module, alloc: Allocation, name: str, method: str = "rtn",
                       method_options: Mapping[str, Any] | None = None) -> tuple[ResolvedVariant, str]:
    """(ResolvedVariant, bit-map TOML text) of an allocation, its size checked to the byte."""
    text = bitmap_text(alloc, name, method, method_options)
    rv = resolve_bitmap(parse_bitmap_text(text, "toml", name=name), model, source=f"allocation {name}")
    if method == "rtn":
        got = size_report(model, rv).paper_bytes
        if got != alloc.paper_bytes:
            raise ConfigError(f"internal: allocation size {alloc.paper_bytes} != size report {got} bytes")
    return rv, text


def frontier_sizes(model: nn.Module, widths: Sequence[int], n: int, options: Mapping[str, Any] | None = None) -> list[int]:
    """n budgets (bytes) evenly spaced from the smallest to the largest allocation of `widths`."""
    if n < 2:
        raise ConfigError("--frontier needs at least 2 points")
    opts = dict(options or {"group_size": None, "symmetric": True})
    lins = quantizable_linears(model)
    fixed = fixed_bytes(model)
    lo = fixed + sum(min(layer_bytes(l, w, opts) for w in widths) for l in lins.values())
    hi = fixed + sum(max(layer_bytes(l, w, opts) for w in widths) for l in lins.values())
    return [int(math.floor(lo + (hi - lo) * k / (n - 1))) for k in range(n)]
