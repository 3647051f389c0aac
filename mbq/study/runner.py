"""Run a study end to end: goals -> quantize -> plan -> stats -> frontier -> report.

A study file names variants, budgets and seeds; here they are resolved against the model, so cells
are identified by content (variant content hash, budget, seed): two names of one configuration
(ret0_tail and uniform_int4) make ONE cell, planned once and counted once.

Every step skips what the registry already holds:
- goals: made once per (goal set, seed, episode) and reused by every variant and budget;
- quantize: a variant's packed artifact is written once per model (under the registry's artifacts folder);
- plan: only the episodes not stored are planned (runs are claimed, so two studies sharing a registry
  never plan one cell twice; runs of a killed study are recovered and resumed);
- stats, frontier, report: rebuilt only when the study's stored results (or the study file, or mbq)
  changed since the report was written, which a fingerprint in `<out>/study.json` records.
A second `mbq study run` after completion therefore writes nothing and says so.

The runner is the only registry writer; `mbq.study.executors` computes the episodes wherever it runs
them and hands the results back, and each cell's episodes are committed as soon as they return.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Protocol, Sequence

from mbq.errors import ConfigError, IntegrityError, UnknownNameError
from mbq.study.executors import Executor, SerialExecutor, UnitResult, WorkUnit
from mbq.study.spec import StudySpec

if TYPE_CHECKING:  # the registry and the core are imported lazily; these names are for the types only
    from mbq.db import Registry
    from mbq.model.world import WorldModelNet
    from mbq.plan import Budget
    from mbq.quant import ResolvedVariant
    from mbq.records import EpisodeRecord

STATE_FILE = "study.json"
STATE_VERSION = 1


# ----------------------------------------------------------------------------------------------------
# resolving a study against its model
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyCell:
    """One distinct unit of work: a configuration (content hash) under a budget for one seed.

    names: every declared variant name that resolved to this configuration (first = display name).
    """

    variant: str
    variant_hash: str
    budget: str
    seed: int
    episodes: int
    stages: tuple[str, ...]
    names: tuple[str, ...]

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.variant_hash, self.budget, self.seed)

    @property
    def label(self) -> str:
        return f"{self.variant}/{self.budget}/{self.seed}"


@dataclass
class ResolvedStudy:
    """A study file resolved against a model: budgets, variants (name -> ResolvedVariant), distinct cells."""

    spec: StudySpec
    model: WorldModelNet  # the full-precision model
    model_ref: str  # what the registry resolves (as `mbq plan --model` takes it)
    model_path: str  # the checkpoint folder workers load
    weight_hash: str
    budgets: dict[str, Budget]
    variant_refs: dict[str, str]  # declared name -> what resolve_variant got (a bit-map path is made absolute)
    variants: dict[str, ResolvedVariant]  # declared name -> its resolution
    cells: list[StudyCell]
    n_declared: int  # declared (variant, budget, seed) cells, before collapsing equal configurations

    @property
    def n_episodes(self) -> int:
        return sum(c.episodes for c in self.cells)

    @property
    def collapsed(self) -> list[tuple[str, str]]:
        """(declared name, name it is the same configuration as), once per pair."""
        out = []
        for c in self.cells:
            for n in c.names[1:]:
                if (n, c.names[0]) not in out:
                    out.append((n, c.names[0]))
        return out

    @property
    def seeds(self) -> list[int]:
        return sorted({c.seed for c in self.cells})

    @property
    def max_episodes(self) -> int:
        return max(c.episodes for c in self.cells)

    def cell_targets(self) -> dict[tuple[str, str, int], int]:
        """(variant hash, budget, seed) -> episodes the study asks for."""
        return {c.key: c.episodes for c in self.cells}


def _study_dir(spec: StudySpec) -> Path | None:
    p = Path(spec.source) if spec.source else None
    return p.parent if p is not None and p.is_file() else None


def _relative_to_study(ref: str, spec: StudySpec) -> str:
    """A relative path in a study file means relative to the file (if it exists there)."""
    d = _study_dir(spec)
    if d is not None and not Path(ref).is_absolute() and (d / ref).exists():
        return str((d / ref).resolve())
    return ref


def resolve_study(spec: StudySpec, reg: Registry | None = None) -> ResolvedStudy:
    """Resolve budgets, the model and the variants of `spec`; collapse equal configurations into one cell.

    reg: an open Registry to resolve model names recorded there (None: 'default' or a checkpoint path).
    Unknown budgets or variant names are reported before any model is loaded.
    """
    from mbq.model import weight_hash  # noqa: PLC0415
    from mbq.plan import budgets_from_tables, get_budget  # noqa: PLC0415
    from mbq.quant import resolve_variant  # noqa: PLC0415
    from mbq.quant.variants import looks_like_path, parse_variant_name  # noqa: PLC0415

    user = budgets_from_tables(spec.budgets, source=spec.source or spec.name)
    budgets = {b: get_budget(b, user) for b in spec.budget_names}
    refs: dict[str, str] = {}
    from mbq.allocation import ALLOC_NAME_RE  # noqa: PLC0415

    allocs: list[str] = []
    for name in spec.variants:
        m_alloc = ALLOC_NAME_RE.match(name)
        if m_alloc:  # an allocation at a named variant's size: computed below, once the model is loaded
            parse_variant_name(m_alloc.group("target"))
            allocs.append(name)
        elif looks_like_path(name):
            refs[name] = _relative_to_study(name, spec)
        else:
            parse_variant_name(name)
            refs[name] = name

    ref = spec.model if spec.model == "default" else _relative_to_study(spec.model, spec)
    from mbq.model.resolve import resolve_model_ref  # noqa: PLC0415

    choice = resolve_model_ref(ref, reg.model_paths if reg is not None else {})
    model, path = choice.model, str(choice.path)
    whash = weight_hash(model.state_dict())
    recorded = (getattr(model, "info", None) or {}).get("weight_hash")
    if recorded and recorded != whash:
        raise IntegrityError(f"the checkpoint at {path} records weight hash {recorded[:12]} but its weights hash to {whash[:12]}")
    # the one validation pass (mbq.preflight), shared with `mbq plan`: world, goal set, budgets vs model
    from mbq.preflight import check_goal_set_world, check_request  # noqa: PLC0415

    known = reg.goal_set(spec.goal_set) if reg is not None else None
    check_goal_set_world(spec.goal_set, known.env if known is not None else None, spec.env)
    budgets = dict(zip(budgets, check_request(model, list(budgets.values()), spec.env,
                                              model_label=f"model {spec.model!r}")))
    if allocs:
        from mbq.allocation import resolve_allocation_name  # noqa: PLC0415

        folder = (reg.artifacts_dir if reg is not None else Path.cwd() / "mbq-artifacts") / "allocations"
        for name in allocs:
            refs[name] = str(resolve_allocation_name(name, model, reg, folder, model_name=spec.model,
                                                     model_path=path))
    resolved = {name: resolve_variant(refs[name], model) for name in spec.variants}

    cells: dict[tuple[str, str, int], StudyCell] = {}
    n_declared = 0
    for c in spec.cells():
        n_declared += 1
        rv = resolved[c.variant]
        key = (rv.content_hash, c.budget, c.seed)
        old = cells.get(key)
        if old is None:
            cells[key] = StudyCell(c.variant, rv.content_hash, c.budget, c.seed, c.episodes, (c.stage,), (c.variant,))
        else:
            cells[key] = StudyCell(
                old.variant, old.variant_hash, old.budget, old.seed, max(old.episodes, c.episodes),
                tuple(dict.fromkeys(old.stages + (c.stage,))), tuple(dict.fromkeys(old.names + (c.variant,))),
            )
    return ResolvedStudy(
        spec=spec, model=model, model_ref=ref, model_path=path, weight_hash=whash, budgets=budgets,
        variant_refs=refs, variants=resolved, cells=list(cells.values()), n_declared=n_declared,
    )


# ----------------------------------------------------------------------------------------------------
# what the registry holds
# ----------------------------------------------------------------------------------------------------


def stored_counts(reg: Registry | None, rs: ResolvedStudy) -> dict[tuple[str, str, int], int]:
    """Per cell key: how many of the study's episodes (0..episodes-1) are stored for this model and goal set."""
    targets = rs.cell_targets()
    out = {k: 0 for k in targets}
    if reg is None:
        return out
    for r in _own_episode_records(reg, rs):
        k = (r.variant_hash, r.budget, r.seed)
        if k in targets and r.episode < targets[k]:
            out[k] += 1
    return out


def _own_episode_records(reg: Registry, rs: ResolvedStudy) -> list[EpisodeRecord]:
    try:
        return reg.episode_records(source="mbq", model=rs.weight_hash, goal_set=rs.spec.goal_set)
    except UnknownNameError:  # the model or goal set is not recorded yet: nothing is stored
        return []


def study_inputs(reg: Registry, rs: ResolvedStudy, *, seed: int = 0, n_resamples: int | None = None):
    """ReportInputs of exactly the study's cells: this model, this goal set, episodes 0..n-1 of each cell."""
    from mbq.report.data import ReportInputs  # noqa: PLC0415

    targets = rs.cell_targets()
    names = {c.variant_hash: c.variant for c in rs.cells}
    episodes = [r for r in _own_episode_records(reg, rs)
                if r.episode < targets.get((r.variant_hash, r.budget, r.seed), 0)]
    try:
        runs = reg.run_records(source="mbq", model=rs.weight_hash, goal_set=rs.spec.goal_set)
    except UnknownNameError:
        runs = []
    # A stored run that holds more episodes than the study asks for would summarise others than the
    # study's; the report then aggregates the study's episodes itself.
    runs = [r for r in runs if (r.variant_hash, r.budget, r.seed) in targets
            and r.n_episodes == targets[(r.variant_hash, r.budget, r.seed)]]
    variants = [v for v in reg.variant_infos(model=rs.weight_hash) if v.content_hash in names]
    kw = {} if n_resamples is None else {"n_resamples": n_resamples}
    return ReportInputs(
        episodes=episodes, runs=runs, variants=variants, provenance=reg.provenance(),
        comparisons=list(dict.fromkeys((c.a, c.b) for c in rs.spec.comparisons)), budgets=None,
        title=f"mbq study {rs.spec.name}" + (f": {rs.spec.description}" if rs.spec.description else ""),
        source="mbq", seed=seed, goal_set=rs.spec.goal_set, model_name=rs.model_ref,
        baseline=rs.spec.baseline, **kw,
    )


def fingerprint(inputs: Any, rs: ResolvedStudy, formats: Sequence[str]) -> str:
    """sha256 over what the report is made of: records, sizes, comparisons, the study's cells, formats, mbq.

    mbq enters by its release version, not its git commit: a checkout that moves on does not make a
    finished study's report stale.
    """
    from mbq import __version__  # noqa: PLC0415

    def ep(r):
        return [r.variant_hash, r.budget, r.seed, r.episode, r.success, r.init_dist, r.final_dist, sorted(r.signals.items())]

    doc = {
        "episodes": sorted(ep(r) for r in inputs.episodes),
        "runs": sorted([r.variant_hash, r.budget, r.seed, r.n_episodes, r.success_rate, r.mean_final_dist,
                        sorted(r.signals.items())] for r in inputs.runs),
        "variants": sorted([v.content_hash, v.name, v.size_mib, v.disk_bytes] for v in inputs.variants),
        "comparisons": [list(c) for c in inputs.comparisons],
        "seed": inputs.seed,
        "n_resamples": inputs.n_resamples,
        "formats": sorted(formats),
        "study": [[c.variant_hash, c.budget, c.seed, c.episodes] for c in rs.cells],
        "title": inputs.title,
        "mbq": __version__,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def read_state(out_dir: Path) -> dict[str, Any]:
    """The state file of a previous run in `out_dir` ({} when there is none or it is unreadable)."""
    try:
        d = json.loads((Path(out_dir) / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) and d.get("version") == STATE_VERSION else {}


@dataclass
class StudyStatus:
    """Where a study stands in a registry (read-only)."""

    stored: dict[tuple[str, str, int], int]
    artifacts_missing: list[str]  # content hashes of the study's configurations without an artifact for this model
    report_current: bool

    def cells_done(self, rs: ResolvedStudy) -> int:
        return sum(1 for c in rs.cells if self.stored.get(c.key, 0) >= c.episodes)

    def episodes_done(self, rs: ResolvedStudy) -> int:
        return sum(min(self.stored.get(c.key, 0), c.episodes) for c in rs.cells)

    def complete(self, rs: ResolvedStudy) -> bool:
        return self.cells_done(rs) == len(rs.cells) and not self.artifacts_missing and self.report_current


def study_status(
    reg: Registry | None,
    rs: ResolvedStudy,
    out_dir: Path | None = None,
    formats: Sequence[str] | None = None,
    *,
    report_seed: int | None = None,
    n_resamples: int | None = None,
) -> StudyStatus:
    """Stored episodes per cell, missing artifacts and whether the report in out_dir is current.

    formats, report_seed, n_resamples: the report settings to compare with; None = those the report in
    out_dir was built with (so `study show` judges the report by its own settings).
    """
    stored = stored_counts(reg, rs)
    hashes = {c.variant_hash: c.variant for c in rs.cells}
    if reg is None:
        return StudyStatus(stored, list(hashes), False)
    # variant_infos(model=...) gives this model's sizes only; a model not yet recorded has none
    with_artifact = {v.content_hash for v in reg.variant_infos(model=rs.weight_hash) if v.disk_bytes is not None}
    missing = [h for h in hashes if h not in with_artifact]
    current = False
    if out_dir is not None and all(stored.get(c.key, 0) >= c.episodes for c in rs.cells) and not missing:
        state = read_state(out_dir)
        settings = state.get("settings", {})
        fmts = list(formats or settings.get("formats") or rs.spec.report_formats)
        seed = settings.get("seed", 0) if report_seed is None else report_seed
        res = settings.get("n_resamples") if n_resamples is None else n_resamples
        mains = [Path(p) for p in state.get("report_main", [])]
        if state.get("fingerprint") and mains and all(p.exists() for p in mains):
            current = state["fingerprint"] == fingerprint(study_inputs(reg, rs, seed=seed, n_resamples=res), rs, fmts)
    return StudyStatus(stored, missing, current)


# ----------------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------------


class StudyProgress(Protocol):
    """What `run_study` reports to (the CLI renders it with rich; None = silent)."""

    def step(self, name: str, detail: str = "") -> None: ...  # goals, quantize, plan, stats, frontier, report
    def plan_start(self, cells_total: int, cells_done: int, episodes_total: int, episodes_done: int) -> None: ...
    def unit_done(self, unit: WorkUnit, result: UnitResult, n_success: int) -> None: ...
    def note(self, text: str) -> None: ...


@dataclass
class CellTiming:
    label: str
    budget: str
    episodes: int
    wall_s: float  # in the worker, model loading included
    worker: str


@dataclass
class StudyOutcome:
    """What `run_study` did."""

    nothing_to_do: bool = False
    goals_added: int = 0
    artifacts_written: list[str] = field(default_factory=list)
    cells_planned: int = 0
    episodes_planned: int = 0
    skipped_busy: list[str] = field(default_factory=list)
    timings: list[CellTiming] = field(default_factory=list)
    step_s: dict[str, float] = field(default_factory=dict)
    report_files: list[Path] = field(default_factory=list)
    report_main: list[Path] = field(default_factory=list)
    skipped_pieces: list[tuple[str, str]] = field(default_factory=list)
    stats_file: Path | None = None
    frontier_file: Path | None = None
    notes: list[str] = field(default_factory=list)
    points: list[Any] = field(default_factory=list)  # FrontierPoints, for the summary


def _safe(name: str) -> str:
    import re  # noqa: PLC0415

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60] or "variant"


def run_study(
    reg: Registry,
    rs: ResolvedStudy,
    out_dir: Path,
    *,
    executor: Executor | None = None,
    progress: StudyProgress | None = None,
    formats: Sequence[str] | None = None,
    report_seed: int = 0,
    n_resamples: int | None = None,
    analyse: bool = True,
    device: str | None = None,
    max_memory: int | None = None,
) -> StudyOutcome:
    """Run every step of the study that the registry (and out_dir) does not already hold.

    device, max_memory: where every worker runs the model and the memory its batches may use
    (`mbq.execute.prepare_plan`; "auto" lets each worker take its own device).

    reg: an open, writable Registry (this process is its only writer for the study).
    out_dir: where stats.json, frontier.json, the report folder and the state file go.
    analyse=False stops after planning (no stats, frontier or report; `study show` then lists it as done).
    Raises Interrupted on Ctrl-C (what finished is committed; rerun to resume).
    """
    from mbq.stats import DEFAULT_RESAMPLES  # noqa: PLC0415

    executor = executor or SerialExecutor()
    formats = list(formats or rs.spec.report_formats)
    out_dir = Path(out_dir)
    outcome = StudyOutcome()
    n_resamples = DEFAULT_RESAMPLES if n_resamples is None else n_resamples
    status = study_status(reg, rs, out_dir, formats, report_seed=report_seed, n_resamples=n_resamples)
    if status.complete(rs):
        outcome.nothing_to_do = True
        outcome.report_main = [Path(p) for p in read_state(out_dir).get("report_main", [])]
        return outcome

    say = progress.step if progress is not None else (lambda *a, **k: None)
    t = time.perf_counter()

    # 1. goals, model/variant/budget records, runs and the missing episodes (execute.prepare_plan)
    say("goals", f"goal set {rs.spec.goal_set!r}: seeds {_ranges(rs.seeds)}, up to {rs.max_episodes} episodes")
    setups = _prepare(reg, rs, outcome, device=device, max_memory=max_memory)
    outcome.step_s["goals"] = time.perf_counter() - t

    # 2. quantize: one packed artifact per configuration and model
    t = time.perf_counter()
    missing = status.artifacts_missing
    say("quantize", f"{len(missing)} packed artifact(s) to write" if missing else "all packed artifacts stored")
    if missing and setups:
        _write_artifacts(reg, rs, setups[0].model_id, missing, outcome)
    outcome.step_s["quantize"] = time.perf_counter() - t

    # 3. plan
    t = time.perf_counter()
    say("plan", executor.describe())
    _plan(reg, rs, setups, executor, progress, outcome)
    outcome.step_s["plan"] = time.perf_counter() - t

    # 4-6. stats, frontier, report
    if analyse:
        _analyse(reg, rs, out_dir, formats, outcome, say, report_seed, n_resamples)
    return outcome


def _ranges(xs: Sequence[int]) -> str:
    xs = sorted(xs)
    if xs and xs == list(range(xs[0], xs[-1] + 1)) and len(xs) > 2:
        return f"{xs[0]}-{xs[-1]}"
    return ", ".join(map(str, xs))


def _prepare(reg: Registry, rs: ResolvedStudy, outcome: StudyOutcome, *, device: str | None = None,
             max_memory: int | None = None) -> list[Any]:
    """One `prepare_plan` per (stage, budget): records, goals, runs, and the tasks not yet stored."""
    from mbq.execute import prepare_plan  # noqa: PLC0415

    setups = []
    before = _n_goals(reg, rs.spec.goal_set)
    for st in rs.spec.stages:
        for b in st.budgets:
            setup = prepare_plan(
                reg, model_ref=rs.model_ref, variants=[rs.variant_refs[v] for v in st.variants], budget=rs.budgets[b],
                seeds=list(st.seeds), n_episodes=st.episodes, goal_set=rs.spec.goal_set, env=rs.spec.env,
                device=device, max_memory=max_memory,
            )
            # keep what is news (recoveries); "already stored" and alias notes are what `study show` lists
            outcome.notes += [n for n in setup.notes if n.startswith("run ")]
            setups.append(setup)
    outcome.goals_added = _n_goals(reg, rs.spec.goal_set) - before
    return setups


def _n_goals(reg: Registry, goal_set: str) -> int:
    return len(reg.goals(goal_set)) if reg.goal_set(goal_set) is not None else 0


def _write_artifacts(reg: Registry, rs: ResolvedStudy, model_id: int, missing: Sequence[str], outcome: StudyOutcome) -> None:
    """Write the packed artifact of each configuration in `missing` (content hashes) and record its bytes."""
    from mbq.quant import size_report, write_artifact  # noqa: PLC0415

    by_hash = {}
    for c in rs.cells:
        by_hash.setdefault(c.variant_hash, (c.variant, rs.variants[c.variant]))
    for h in missing:
        display, rv = by_hash[h]
        folder = reg.artifacts_dir / "variants" / f"{rv.short_hash}-{_safe(rv.name)}"
        info = write_artifact(rs.model, rv, folder,
                              extra_meta={"model": rs.model_ref, "model_weight_hash": rs.weight_hash})
        rep = size_report(rs.model, rv)
        vid = reg.find_variant(rv.content_hash).id
        reg.set_variant_size(vid, model_id, size_mib=rep.total_mib, groups={g: rep.mib(g) for g in rep.groups},
                             disk_bytes=info.disk_bytes, artifact_path=str(folder))
        outcome.artifacts_written.append(display)


def _units(rs: ResolvedStudy, setups: Sequence[Any], threads: int | None = None) -> tuple[list[WorkUnit], dict]:
    """One WorkUnit per run (cell) with its missing episodes (`mbq.execute.work_units`; a run two
    stages share appears once), and the tasks by (run_id, episode)."""
    from dataclasses import replace  # noqa: PLC0415

    from mbq.execute import _merge_units, work_units  # noqa: PLC0415

    tasks: dict[tuple[int, int], Any] = {}
    units: list[WorkUnit] = []
    for setup in setups:
        for vw in setup.work:
            mine = [t for t in vw.tasks if (t.run_id, t.episode) not in tasks]
            tasks.update({(t.run_id, t.episode): t for t in mine})
            units += [u if threads is None else replace(u, threads=threads) for u in work_units(setup, vw, mine)]
    return _merge_units(units), tasks


def _plan(reg, rs, setups, executor, progress, outcome: StudyOutcome) -> None:
    """The study's missing episodes through the planning loop `mbq.execute.plan_setups` (claims,
    heartbeat, commits, release on Ctrl-C or error), one work unit per cell."""
    from mbq.execute import plan_setups  # noqa: PLC0415

    stored = stored_counts(reg, rs)
    cells_done = sum(1 for c in rs.cells if stored.get(c.key, 0) >= c.episodes)
    eps_done = sum(min(stored.get(c.key, 0), c.episodes) for c in rs.cells)
    if not any(vw.tasks for st in setups for vw in st.work):
        if progress is not None:
            progress.note(f"all {len(rs.cells)} cells are stored; nothing to plan")
        return
    if progress is not None:
        progress.plan_start(len(rs.cells), cells_done, rs.n_episodes, eps_done)
    res = plan_setups(reg, setups, executor=executor, progress=progress,
                      resume_hint="rerun the same `mbq study run` to resume with the missing ones")
    outcome.episodes_planned += res.planned
    outcome.cells_planned += res.units_done
    outcome.skipped_busy += res.skipped_busy
    outcome.notes += [n for n in res.notes if n.startswith("run ") and n not in outcome.notes]
    for unit, r in res.timings:
        outcome.timings.append(CellTiming(unit.label, unit.budget["name"], len(r.episodes), r.wall_s, r.worker))


def _analyse(reg, rs, out_dir: Path, formats, outcome: StudyOutcome, say, report_seed: int, n_resamples) -> None:
    from mbq.report.build import build_report  # noqa: PLC0415
    from mbq.report.data import Missing, ReportData  # noqa: PLC0415

    inputs = study_inputs(reg, rs, seed=report_seed, n_resamples=n_resamples)
    data = ReportData(inputs)
    out_dir.mkdir(parents=True, exist_ok=True)

    t = time.perf_counter()
    say("stats", "paired effects, matchups, difficulty bins, mechanistic correlations")
    doc: dict[str, Any] = {"study": rs.spec.name, "model_weight_hash": rs.weight_hash, "seed": inputs.seed,
                           "n_resamples": inputs.n_resamples}
    for key, get in (
        ("paired_effects", lambda: data.study.to_dict()),
        ("declared_comparisons", lambda: [r.to_dict() for r in data.declared]),
        ("matchups", lambda: [m.to_dict() for m in data.matchup_tables]),
        ("difficulty_bins", lambda: [b.to_dict() for b in data.bins]),
        ("mechanistic", lambda: data.mech.to_dict()),
    ):
        try:
            doc[key] = get()
        except Missing as e:
            doc[key] = {"missing": e.note}
    outcome.stats_file = out_dir / "stats.json"
    outcome.stats_file.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str) + "\n")
    outcome.step_s["stats"] = time.perf_counter() - t

    t = time.perf_counter()
    say("frontier", "success against size per budget, Pareto flags")
    try:
        outcome.points = list(data.points)
        fdoc: dict[str, Any] = {"points": [p.to_dict() for p in outcome.points]}
    except Missing as e:
        fdoc = {"missing": e.note}
    outcome.frontier_file = out_dir / "frontier.json"
    outcome.frontier_file.write_text(json.dumps(fdoc, indent=1, sort_keys=True, default=str) + "\n")
    outcome.step_s["frontier"] = time.perf_counter() - t

    t = time.perf_counter()
    report_dir = rs.spec.report_dir(out_dir)
    say("report", f"{' and '.join(formats)} in {report_dir}")  # one step, whatever the formats
    for fmt in formats:
        res = build_report(inputs, report_dir, fmt)
        outcome.report_files += res.files
        if res.main is not None:
            outcome.report_main.append(res.main)
        outcome.skipped_pieces += [s for s in res.skipped if s not in outcome.skipped_pieces]
    _sensitivity_figure(reg, rs, report_dir, outcome)
    outcome.step_s["report"] = time.perf_counter() - t

    state = {
        "version": STATE_VERSION,
        "study": rs.spec.name,
        "source": rs.spec.source,
        "fingerprint": fingerprint(inputs, rs, formats),
        "settings": {"formats": list(formats), "seed": inputs.seed, "n_resamples": inputs.n_resamples},
        "report_main": [str(p) for p in outcome.report_main],
        "cells": len(rs.cells),
        "episodes": len(inputs.episodes),
        "registry": str(reg.path),
        "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out_dir / STATE_FILE).write_text(json.dumps(state, indent=1) + "\n")


def _sensitivity_figure(reg: Registry, rs: ResolvedStudy, report_dir: Path, outcome: StudyOutcome) -> None:
    """For a study with allocations: the heat map of the planning sensitivity they were solved from."""
    from mbq.allocation import ALLOC_NAME_RE, _study_settings, sensitivity_key  # noqa: PLC0415

    if not any(ALLOC_NAME_RE.match(v) for v in rs.spec.variants):
        return
    from mbq.quant.sensitivity import result_from_dict  # noqa: PLC0415
    from mbq.report.build import save_figure  # noqa: PLC0415
    from mbq.report.sensitivity import sensitivity_heatmap  # noqa: PLC0415

    stored = reg.find_sensitivity(sensitivity_key(rs.weight_hash, _study_settings()))
    if stored is None:
        return
    res = result_from_dict(stored)
    for metric in ("planning", "output_err"):
        units, widths, vals = res.table(metric)
        outcome.report_files += save_figure(sensitivity_heatmap(units, widths, vals, metric),
                                            report_dir / f"sensitivity-{metric}", ("png",))


def check_formats(formats: Sequence[str]) -> list[str]:
    out = []
    for f in formats:
        if f not in ("markdown", "latex"):
            raise ConfigError(f"unknown report format {f!r}; valid: markdown, latex")
        out.append(f)
    return out


__all__ = [
    "CellTiming",
    "ResolvedStudy",
    "StudyCell",
    "StudyOutcome",
    "StudyProgress",
    "StudyStatus",
    "check_formats",
    "fingerprint",
    "read_state",
    "resolve_study",
    "run_study",
    "stored_counts",
    "study_inputs",
    "study_status",
]
