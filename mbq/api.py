"""mbq's Python API: the commands' work, as functions that return records (the CLI renders them).

For a notebook or a script::

    import mbq.api as mbq

    res = mbq.plan(["fp32", "uniform_int4", "mixed_int4"], "bA", seeds=[1, 2, 3], episodes=10)
    res.planned, [s.success_rate for s in res.summaries]
    rows = mbq.episodes()                      # one plain dict per stored episode: pandas.DataFrame(rows)
    cmp = mbq.paired("mixed_int4", "uniform_int4")
    cmp.per_budget[0].stats.delta, cmp.per_budget[0].stats.p_sign
    study = mbq.run_study("demo", workers=2)   # goals -> quantize -> plan -> stats -> frontier -> report

Every function takes the registry path (`db`, default `mbq.db`), raises the `mbq.errors` hierarchy
for bad input (nothing stored is changed then), and plans on `device` ("auto": CUDA, then MPS, then
the CPU; see mbq.device). `mbq plan` and `mbq study run` are these functions plus rendering.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from mbq.errors import InputError

DEFAULT_DB = Path("mbq.db")


@dataclass(frozen=True)
class PlanResult:
    """What `plan` did: the planning loop's outcome and the requested runs' summaries after it.

    planned: episodes planned and committed by this call; run_ids: every run of the request;
    summaries: `mbq.db.RunSummary` per run (success rate, episodes, seconds per episode, machine);
    notes: what was skipped, recovered or already stored; busy: runs another live process holds.
    """

    planned: int
    planned_for_others: int
    run_ids: tuple[int, ...]
    summaries: tuple[Any, ...]
    notes: tuple[str, ...] = ()
    busy: tuple[str, ...] = ()
    budget: Any = field(default=None, repr=False)


def _db(db: str | os.PathLike | None) -> Path:
    return Path(db) if db is not None else Path(os.environ.get("MBQ_DB") or DEFAULT_DB)


def budget(name: str, budgets_file: str | os.PathLike | None = None) -> Any:
    """A built-in budget by name, or one from a TOML budgets file (`mbq.plan.Budget`)."""
    from mbq.plan import get_budget, load_budgets

    extra = load_budgets(Path(budgets_file)) if budgets_file is not None else None
    return get_budget(name, extra)


def plan(
    variants: Sequence[str],
    budget_name: str | Any,
    *,
    seeds: Sequence[int] = (1, 2, 3),
    episodes: int = 10,
    model: str = "default",
    goals: str = "wall",
    budgets_file: str | os.PathLike | None = None,
    noise_reps: int = 1,
    workers: int = 1,
    threads: int | None = None,
    device: str | None = None,
    max_memory: int | str | None = None,
    db: str | os.PathLike | None = None,
    progress: Any = None,
) -> PlanResult:
    """Plan every (variant x seed x noise rep) episode not yet stored (`mbq plan`), committing each as
    it finishes; returns a PlanResult.

    budget_name: a budget name (or an `mbq.plan.Budget`); goals: a goal set (only the default 'wall'
    is made here when missing); workers > 1 plans the runs in that many local processes (each on its
    own GPU where several are present); progress: an `mbq.execute.Progress`-like sink (optional).
    Everything wrong with the request (names, device, sizes, a model of another world) is refused
    before the registry is written to.
    """
    from mbq.db import open_registry
    from mbq.device import parse_memory, resolve_device
    from mbq.execute import DEFAULT_GOAL_SET, check_goal_count, plan_cells
    from mbq.quant.variants import looks_like_path, parse_variant_name, split_compute

    b = budget(budget_name, budgets_file) if isinstance(budget_name, str) else budget_name
    if not variants:
        raise InputError("give at least one variant")
    for v in variants:  # unknown names fail before anything is loaded or written
        base = split_compute(v)[0]
        if not looks_like_path(base):
            parse_variant_name(base)
    resolve_device(device)
    limit = parse_memory(max_memory) if isinstance(max_memory, str) else max_memory
    seed_ids = sorted(set(int(s) for s in seeds))
    if not seed_ids or any(s < 0 for s in seed_ids):
        raise InputError(f"seeds must be integers >= 0, got {list(seeds)!r}")
    check_goal_count(len(seed_ids), episodes)
    path = _db(db)
    if goals != DEFAULT_GOAL_SET:
        _check_goal_set(path, goals)
    executor = None
    if workers > 1:
        from mbq.study.executors import LocalExecutor, worker_devices

        executor = LocalExecutor(workers, threads=threads or 1, devices=worker_devices(device, workers))
    elif threads is not None:
        import torch

        torch.set_num_threads(threads)
    with open_registry(path) as reg:
        outcome = plan_cells(reg, model_ref=model, variants=list(variants), budget=b, seeds=seed_ids,
                             n_episodes=episodes, goal_set=goals, progress=progress, noise_reps=noise_reps,
                             executor=executor, device=device, max_memory=limit)
        summaries = reg.run_summaries(run_ids=outcome.run_ids)
    return PlanResult(outcome.planned, outcome.planned_for_others, tuple(outcome.run_ids), tuple(summaries),
                      tuple(outcome.notes), tuple(outcome.skipped_busy), b)


def _check_goal_set(path: Path, name: str) -> None:
    from mbq.db import open_registry
    from mbq.errors import UnknownNameError

    names: list[str] = []
    if path.exists():
        with open_registry(path, readonly=True) as reg:
            if reg.goal_set(name) is not None:
                return
            names = reg.goal_set_names()
    raise UnknownNameError("goal set", name, names, hint="make it with `mbq goals --name NAME` first")


def run_study(
    study: str | os.PathLike,
    *,
    db: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    workers: int | None = 1,
    device: str | None = None,
    max_memory: int | str | None = None,
    formats: Sequence[str] | None = None,
    analyse: bool = True,
    progress: Any = None,
) -> Any:
    """Run a study (a shipped name such as 'demo', or a study TOML file): every step the registry and
    `out` (default `study-<name>/`) do not already hold. Returns the `mbq.study.runner.StudyOutcome`
    (episodes and cells planned, the report's files, timings per cell)."""
    from mbq.db import open_registry
    from mbq.device import parse_memory, resolve_device
    from mbq.study import load_study
    from mbq.study.executors import make_executor
    from mbq.study.runner import resolve_study
    from mbq.study.runner import run_study as _run

    resolve_device(device)
    limit = parse_memory(max_memory) if isinstance(max_memory, str) else max_memory
    spec = load_study(study)
    ex = make_executor("local", workers=workers, device=device)
    with open_registry(_db(db)) as reg:
        rs = resolve_study(spec, reg)
        return _run(reg, rs, Path(out) if out is not None else Path(f"study-{spec.name}"), executor=ex,
                    progress=progress, formats=formats, analyse=analyse, device=device, max_memory=limit)


def runs(db: str | os.PathLike | None = None) -> list[Any]:
    """Every run's summary (`mbq.db.RunSummary`: variant, budget, seed, state, episodes, success rate,
    mean final distance and seconds per episode, the machines that planned it)."""
    from mbq.db import open_registry

    with open_registry(_db(db), readonly=True) as reg:
        return list(reg.run_summaries())


def episodes(db: str | os.PathLike | None = None, **filters: Any) -> list[dict[str, Any]]:
    """Every stored episode as a plain dict (`mbq.export.load_episodes`: provenance, outcome, signals);
    filters: budget, variant, goal_set, model. `pandas.DataFrame(episodes())` is the usual next step."""
    from mbq.export import load_episodes

    return load_episodes(_db(db), **filters)


def paired(
    a: str, b: str, *, db: str | os.PathLike | None = None, budget: str = "all", seed: int = 0,
    resamples: int = 4000, level: float = 0.95,
) -> Any:
    """The paired comparison A - B per budget and pooled (`mbq stats paired`): an
    `mbq.stats.PairedComparison` whose rows carry n, both rates, the delta with its score interval,
    the bootstrap interval and the exact sign test."""
    from mbq.db import open_registry
    from mbq.errors import UnknownNameError
    from mbq.stats import VariantIndex, budgets_of, compare_paired

    with open_registry(_db(db), readonly=True) as reg:
        eps = reg.episode_records(source="mbq", noise_rep=0)
        infos = reg.variant_infos()
    index = VariantIndex.build([v for v in infos if v.content_hash in {e.variant_hash for e in eps}], eps)
    found = [index.resolve(name) for name in (a, b)]  # UnknownNameError lists the variants with results
    if found[0].content_hash == found[1].content_hash:
        raise InputError(f"{a} and {b} are one configuration (content hash {found[0].content_hash[:12]})")
    budgets = sorted(set(budgets_of(eps)))
    if budget != "all":
        if budget not in budgets:
            raise UnknownNameError("budget", budget, ["all", *budgets], hint="budgets with results")
        budgets = [budget]
    return compare_paired(eps, found[0], found[1], budgets=budgets, pooled=len(budgets) > 1, seed=seed,
                          n_resamples=resamples, level=level)


__all__ = ["PlanResult", "budget", "episodes", "paired", "plan", "run_study", "runs"]
