"""Time estimates before planning starts, from the throughput this registry has measured.

One estimator for every command that prints one (`mbq plan`, `mbq study show`). It takes the run
summaries a registry returns (`Registry.run_summaries()`: each run's budget, model and variant hash,
episodes stored and their mean planning seconds per episode) and answers, for a cell (budget, and
where known model and variant), how many seconds one episode takes, from the closest measurement:

1. episodes stored at the same budget, model and variant;
2. at the same budget and model (any variant);
3. at the same budget (any model);
4. a rough estimate when nothing was planned at this budget: the seconds per episode of another
   budget, scaled by the planner work per episode of the two budgets (max_iter x opt_steps x samples x
   goal_H predictor steps, 3 forward-pass units per gradient step in place of samples, all MPC iterations run: an upper bound where the oracle stops early).
   Only budgets whose settings are known (built-in names, or those passed in) can be scaled from.

None when the registry has planned nothing usable. `mbq plan` then (and whenever the figure comes
from other models' episodes) projects the model's own time before it plans (`flop_estimate`: its
rollout FLOPs and one timed model step on its device).

The figures are per-episode planning seconds of this registry's machine(s), in one process; they
do not know about the load of the machine now.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping


@dataclass(frozen=True)
class Estimate:
    """Seconds per episode for one cell, and what they come from."""

    seconds_per_episode: float
    n_measured: int  # stored episodes the figure is the mean of
    basis: str  # e.g. "same budget, model and variant"
    rough: bool = False  # True: scaled from another budget

    def describe(self) -> str:
        what = (f"mean of {self.n_measured:,} episode{'' if self.n_measured == 1 else 's'} stored, {self.basis}"
                if self.n_measured else self.basis)
        return f"rough estimate: {what}" if self.rough else what


def rollouts_per_step(budget: Any) -> int:
    """Sequences one episode pushes through the predictor per optimisation step, in forward-pass units:
    `samples` for CEM and MPPI; for the gradient planner one sequence, whose backward pass costs about
    two forward passes more (3)."""
    return 3 if getattr(budget, "planner", "cem") == "gd" else int(budget.samples)


def planner_work(budget: Any) -> int:
    """Predictor steps one episode may take under `budget` (all MPC iterations run)."""
    return int(budget.max_iter) * int(budget.opt_steps) * rollouts_per_step(budget) * int(budget.goal_H)


def _mean(rows: list[Any]) -> tuple[float, int] | None:
    n = sum(r.n_done for r in rows)
    if not n:
        return None
    return sum(r.mean_wall_time_s * r.n_done for r in rows) / n, n


def estimate_cell(
    summaries: Iterable[Any],
    budget: Any,
    *,
    model_hash: str | None = None,
    variant_hash: str | None = None,
    budgets: Mapping[str, Any] | None = None,
) -> Estimate | None:
    """Seconds per episode of one cell (see the module docstring for the order of the fallbacks).

    summaries: RunSummary-like rows (budget, model_hash, variant_hash, n_done, mean_wall_time_s).
    budget: the cell's mbq.plan.Budget. budgets: settings of other budget names to scale from (user
    budgets); built-in names are known anyway.
    """
    rows = [r for r in summaries if r.n_done and r.mean_wall_time_s is not None]
    same = [r for r in rows if r.budget == budget.name]
    steps = []
    if model_hash is not None and variant_hash is not None:
        steps.append(("same budget, model and variant",
                      [r for r in same if r.model_hash == model_hash and r.variant_hash == variant_hash]))
    if model_hash is not None:
        steps.append(("same budget and model, other variants", [r for r in same if r.model_hash == model_hash]))
    steps.append(("same budget" + (", other models" if model_hash is not None else ""), same))
    for basis, subset in steps:
        m = _mean(subset)
        if m is not None:
            return Estimate(m[0], m[1], basis)
    return _scaled(rows, budget, model_hash, budgets or {})


def _scaled(rows: list[Any], budget: Any, model_hash: str | None, budgets: Mapping[str, Any]) -> Estimate | None:
    from mbq.errors import MbqError  # noqa: PLC0415
    from mbq.plan import get_budget  # noqa: PLC0415

    work = planner_work(budget)
    by_budget: dict[str, list[Any]] = {}
    for r in rows:
        by_budget.setdefault(r.budget, []).append(r)
    best: tuple[int, str, float, int, bool] | None = None  # (n, name, s/ep scaled, n, this model's own)
    for name, rs in sorted(by_budget.items()):
        other = budgets.get(name)
        if other is None:
            try:
                other = get_budget(name)
            except MbqError:
                continue  # a user budget whose settings are not known here
        own = [r for r in rs if model_hash is not None and r.model_hash == model_hash]
        m = _mean(own or rs)
        if m is None or not planner_work(other):
            continue
        scaled = m[0] * work / planner_work(other)
        if best is None or (bool(own), m[1]) > (best[4], best[0]):
            best = (m[1], name, scaled, m[1], bool(own))
    if best is None:
        return None
    _, name, s_ep, n, own = best
    whose = "" if model_hash is None else (", same model" if own else ", other models")
    return Estimate(s_ep, n, f"at budget {name}{whose}, scaled by the planner work per episode "
                             "(max_iter x opt_steps x samples x goal_H; an upper bound)", rough=True)


def duration(s: float) -> str:
    """12 s, 3.5 min, 2.1 h."""
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def flop_estimate(model: Any, budget: Any, *, rows: int = 32, repeat: int = 2) -> Estimate:
    """Seconds per episode of `model` under `budget` before any of its episodes is stored: one model
    step of `rows` sequences is timed on the model's own device (after a warm-up, best of `repeat`)
    and scaled by the analytic rollout FLOPs of an episode that runs every MPC iteration and CEM step
    (mbq.bench.flops; an upper bound where episodes succeed early), plus the encoder's time for one
    observation per MPC iteration and the goal. Takes a few seconds for the full DINO-WM shape on a CPU."""
    import time  # noqa: PLC0415

    import torch  # noqa: PLC0415

    from mbq.bench.flops import rollout_flops  # noqa: PLC0415
    from mbq.plan.protocol import Latent  # noqa: PLC0415

    cfg = model.config
    p = next(model.parameters())
    dev, dt = p.device, p.dtype
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    tokens = cfg.num_patches
    z0 = Latent(torch.zeros((rows, 1, tokens, cfg.visual_dim), device=dev, dtype=dt),
                torch.zeros((rows, 1, cfg.proprio_emb_dim), device=dev, dtype=dt))
    acts = torch.zeros((rows, 1, cfg.model_action_dim), device=dev, dtype=dt)
    img = torch.zeros((1, int(model.img_size), int(model.img_size), 3), dtype=torch.uint8, device=dev)
    prop = torch.zeros((1, cfg.proprio_dim), device=dev)

    def timed(fn: Any) -> float:
        best = float("inf")
        for _ in range(max(1, repeat) + 1):  # the first call warms up
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            best = min(best, time.perf_counter() - t0)
        return best

    with torch.inference_mode():
        step_s = timed(lambda: model.rollout(z0, acts))
        enc_s = timed(lambda: model.encode(img, prop))
    cem = int(budget.opt_steps) * int(budget.max_iter)
    ep_flops = cem * rollout_flops(cfg, rollouts_per_step(budget), int(budget.goal_H))
    s_ep = step_s * ep_flops / rollout_flops(cfg, rows, 1) + enc_s * (int(budget.max_iter) + 1)
    return Estimate(s_ep, 0, f"projected from this model's rollout FLOPs ({ep_flops / 1e12:.3g} TFLOP per episode "
                             f"at every MPC iteration) and one measured model step on {dev}; none of its "
                             "episodes is stored yet", rough=True)


def needs_projection(est: Estimate | None) -> bool:
    """Whether an estimate says nothing about the model itself (no estimate, or another model's
    episodes), so `flop_estimate` is the better figure."""
    return est is None or "other models" in est.basis


NO_ESTIMATE = ("no time estimate: this registry has no planned episodes to measure from "
               "(`mbq bench` measures this machine's planning speed)")


__all__ = ["Estimate", "NO_ESTIMATE", "duration", "estimate_cell", "flop_estimate", "needs_projection", "planner_work"]
