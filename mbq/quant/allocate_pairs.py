"""Budgeted allocation of a (weight width, activation width) pair per block, under a size budget and a
BitOps budget, as a mixed-integer program (scipy.optimize.milp); the pair version of `allocate`.

Variables x[u, w, a] in {0, 1}: block u at weight width w and activation width a (a = None: float
inputs, counted as 32 bits). Each block takes exactly one pair. Objective: the block's measured
sensitivity at weight width w (the weight rows of mbq.quant.sensitivity, 0 at 32) plus its measured
sensitivity at activation width a (the rows of `--act-bits`, 0 for float inputs): the two effects are
assumed to add up, which per-unit measurements cannot check (as `allocate` assumes across blocks).
Constraints: size (paper convention, from the weight widths only: activations are not stored)
<= size_bytes, and BitOps (mbq.quant.bitops: MACs x w x a summed over the block's layers) <= bitops.
As in `allocate`, a second program takes, among the optimal allocations, the largest in size (then
the one with the most BitOps).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.allocate import OBJECTIVES, _units, fixed_bytes, layer_bytes
from mbq.quant.groups import quantizable_linears
from mbq.quant.sensitivity import SensitivityResult


@dataclass(frozen=True)
class PairAllocation:
    """unit_pairs: block -> (weight width, activation width or None); objective: summed sensitivity;
    paper_bytes and bitops: the allocation's size and BitOps."""

    unit_pairs: dict[str, tuple[int, int | None]]
    objective: float
    paper_bytes: int
    bitops: int

    def bitmap_text(self, model: nn.Module, name: str) -> str:
        """A bit-map TOML file of the allocation (exact layer names, RTN, dynamic per-token activations)."""
        units = _units(model, "block")
        lines = [f'name = "{name}"', "default = 32", "", "[bits]"]
        lines += [f'"{n}" = {w}' for u, (w, _) in self.unit_pairs.items() for n in units[u]]
        acts = [(n, a) for u, (_, a) in self.unit_pairs.items() if a is not None for n in units[u]]
        if acts:
            lines += ["", "[act_bits]"] + [f'"{n}" = {a}' for n, a in acts]
        return "\n".join(lines) + "\n"


def allocate_pairs(model: nn.Module, sens: SensitivityResult, macs: Mapping[str, int], *, size_bytes: int,
                   bitops: int, widths: Sequence[int] = (4, 8, 16, 32), act_widths: Sequence[int | None] = (4, 8, None),
                   objective: str = "planning", options: Mapping[str, Any] | None = None) -> PairAllocation:
    """Solve the pair program (module docstring). macs: `bitops.linear_macs(model)`; every weight width
    but 32 and every activation width but None must have been measured (`mbq sensitivity --bits/--act-bits`)."""
    from scipy.optimize import Bounds, LinearConstraint, milp  # noqa: PLC0415

    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    metric = OBJECTIVES[objective]
    opts = dict(options or {"group_size": None, "symmetric": True})
    wrows = {(r.unit, r.bits): getattr(r, metric) for r in sens.rows if r.kind == "block" and r.act_bits is None}
    arows = {(r.unit, r.act_bits): getattr(r, metric) for r in sens.rows if r.act_bits is not None}
    units = _units(model, "block")
    lins = quantizable_linears(model)
    var: list[tuple[str, int, int | None]] = [(u, w, a) for u in units for w in widths for a in act_widths]
    try:
        cost = np.array([(0.0 if w == 32 else float(wrows[(u, w)])) + (0.0 if a is None else float(arows[(u, a)]))
                         for u, w, a in var])
    except KeyError as e:
        raise ConfigError(f"no sensitivity measured for block {e.args[0][0]} at width {e.args[0][1]} "
                          "(run mbq sensitivity with --bits and --act-bits covering the widths)") from None
    size = np.array([sum(layer_bytes(lins[n], w, opts) for n in units[u]) for u, w, _ in var], dtype=np.float64)
    ops = np.array([sum(int(macs[n]) for n in units[u]) * w * (32 if a is None else a) for u, w, a in var],
                   dtype=np.float64)
    names = list(units)
    one_hot = np.zeros((len(names), len(var)))
    for j, (u, _, _) in enumerate(var):
        one_hot[names.index(u), j] = 1.0
    fixed = fixed_bytes(model)
    cons = [LinearConstraint(one_hot, 1, 1), LinearConstraint(size[None, :], -np.inf, int(size_bytes) - fixed),
            LinearConstraint(ops[None, :] / max(float(bitops), 1.0), -np.inf, 1.0)]
    integ, box = np.ones(len(var)), Bounds(0, 1)
    res = milp(cost, constraints=cons, integrality=integ, bounds=box, options={"mip_rel_gap": 0.0})
    if res.x is None:
        raise ConfigError(f"no (weight, activation) allocation fits {size_bytes} bytes and {bitops:.4g} BitOps "
                          f"({res.message})")
    best = float(cost @ np.round(res.x))
    # among the optimal ones: the largest, then the one with the most BitOps (the widest inputs), since the
    # sum is indifferent between widths of equal measured sensitivity
    res2 = milp(-size / size.sum() - 1e-3 * ops / ops.sum(), constraints=cons + [LinearConstraint(cost[None, :], -np.inf, best + 1e-9 + 1e-9 * abs(best))],
                integrality=integ, bounds=box, options={"mip_rel_gap": 0.0})
    if res2.x is not None:
        res = res2
    x = np.round(res.x).astype(int)
    chosen = [j for j in range(len(var)) if x[j] == 1]
    return PairAllocation(unit_pairs={var[j][0]: (var[j][1], var[j][2]) for j in chosen},
                          objective=float(sum(cost[j] for j in chosen)),
                          paper_bytes=fixed + int(sum(size[j] for j in chosen)),
                          bitops=int(sum(ops[j] for j in chosen)))
