"""`mbq study run --sequential`: plan a study's declared comparisons look by look and stop each when decided.

A declared comparison with looks (mbq.study.design) is planned in stages: every round plans the
episodes its next look needs, the group-sequential design of mbq.stats.sequential is applied to the
looks whose pairs are all stored, and a comparison stops at the first look that decides it. The state
is the stored episodes alone (each look is also recorded in the registry, which refuses a look that
changes), so a killed run resumes where it was and reaches the same decisions. The study file's text and
hash are recorded before its first episode; `design.md` in the report folder says which comparisons
were declared beforehand and gives each one's stopping look, pairs used and saved, and its repeated
confidence intervals.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from mbq.errors import ConfigError
from mbq.study.executors import Executor
from mbq.study.runner import ResolvedStudy, StudyOutcome, _own_episode_records, run_study, stored_counts

if TYPE_CHECKING:
    from mbq.db import Registry
    from mbq.records import EpisodeRecord


SEQUENTIAL_FILE = "sequential.json"
DESIGN_FILE = "design.md"


@dataclass(frozen=True)
class ComparisonState:
    """A declared comparison's design, its complete looks and what it still needs."""

    plan: Any  # mbq.study.design.ComparisonPlan
    result: Any  # mbq.stats.sequential.SequentialResult over the complete looks
    episodes_needed: int  # per seed, of A and of B: the stopping look's, else the next look's

    @property
    def label(self) -> str:
        return self.plan.label


def _design_of(plan):
    from mbq.stats.sequential import SequentialDesign  # noqa: PLC0415

    c = plan.comparison
    return SequentialDesign(plan.looks, c.alpha, delta=c.delta if c.designed else None,
                            discordance=c.discordance if c.designed else None)


def sequential_plans(rs: ResolvedStudy) -> list[Any]:
    """The declared comparisons with looks (ConfigError when the study declares none)."""
    from mbq.study.design import plan_comparisons  # noqa: PLC0415

    plans = [p for p in plan_comparisons(rs.spec, rs.cells, {n: v.content_hash for n, v in rs.variants.items()})
             if p.looks]
    if not plans:
        raise ConfigError(f"study {rs.spec.name} declares no comparison with looks (or with delta and discordance "
                          "to derive them): --sequential has nothing to plan in stages")
    batch = sorted({p.budget for p in plans if getattr(rs.budgets[p.budget], "oracle_stop", "none") == "batch"})
    if batch:
        raise ConfigError(f"budget(s) {', '.join(batch)} stop a run's episodes as one oracle batch, so an episode's "
                          "outcome depends on the others planned with it and looks cannot add episodes to a run; "
                          "use a budget without the batch oracle for a sequential comparison (a shipped budget's "
                          "_nooracle version, e.g. bA_nooracle, or oracle_stop = \"none\" in your own)")
    return plans


def sequential_state(records: Sequence[EpisodeRecord], plans: Sequence[Any]) -> list[ComparisonState]:
    """Each comparison's design applied to the looks whose pairs are all stored (pure; records in).

    A look of n pairs is complete when episodes 0..n/m - 1 of every one of its m seeds are stored for A
    and for B; its counts use exactly those episodes, whatever else is stored.
    """
    from mbq.stats.sequential import sequential_test  # noqa: PLC0415

    got: dict[tuple[str, str, int, int], bool] = {}
    for r in records:
        got[(r.variant_hash, r.budget, r.seed, r.episode)] = bool(r.success)
    out = []
    for p in plans:
        ha = p.hashes[0]
        hb = p.hashes[1]
        a_cum, b_cum = [], []
        for j in range(1, len(p.looks) + 1):
            e = p.episodes_at(j)
            keys = [(s, ep) for s in p.seeds for ep in range(e)]
            if not all((ha, p.budget, s, ep) in got and (hb, p.budget, s, ep) in got for s, ep in keys):
                break
            ya = [got[(ha, p.budget, s, ep)] for s, ep in keys]
            yb = [got[(hb, p.budget, s, ep)] for s, ep in keys]
            a_cum.append(sum(x and not y for x, y in zip(ya, yb)))
            b_cum.append(sum(y and not x for x, y in zip(ya, yb)))
        res = sequential_test(_design_of(p), a_cum, b_cum)  # its rows end at the look that decided
        need = p.episodes_at(res.stop_look if res.stopped else len(a_cum) + 1)
        out.append(ComparisonState(p, res, need))
    return out


def sequential_targets(rs: ResolvedStudy, states: Sequence[ComparisonState]) -> dict[tuple[str, str, int], int]:
    """Episodes per cell: a comparison's cells get what their comparisons need now (the most any of them
    needs); every other cell what the study file declares."""
    targets = rs.cell_targets()
    mine: dict[tuple[str, str, int], int] = {}
    for st in states:
        for h in st.plan.hashes:
            for s in st.plan.seeds:
                k = (h, st.plan.budget, s)
                mine[k] = max(mine.get(k, 0), st.episodes_needed)
    targets.update(mine)
    return targets


def with_targets(rs: ResolvedStudy, targets: dict[tuple[str, str, int], int]) -> ResolvedStudy:
    """The resolved study with each cell asking for targets[cell] episodes (stages regrouped to match)."""
    from dataclasses import replace  # noqa: PLC0415

    from mbq.study.spec import Stage  # noqa: PLC0415

    cells = [replace(c, episodes=targets[c.key]) for c in rs.cells]
    groups: dict[tuple[str, int, str], list[int]] = {}
    for c in cells:
        groups.setdefault((c.budget, c.episodes, c.variant), []).append(c.seed)
    by_seeds: dict[tuple[str, int, tuple[int, ...]], list[str]] = {}
    for (b, e, v), seeds in groups.items():
        by_seeds.setdefault((b, e, tuple(sorted(seeds))), []).append(v)
    stages = tuple(Stage(f"look-{b}-{e}-{i}", tuple(vs), (b,), seeds, e)
                   for i, ((b, e, seeds), vs) in enumerate(by_seeds.items()))
    spec = replace(rs.spec, stages=stages)
    return replace(rs, spec=spec, cells=cells)


@dataclass
class SequentialOutcome:
    """What `run_sequential` did: the final analysis, the comparisons' states and the study file record."""

    outcome: StudyOutcome
    states: list[ComparisonState]
    study_file: Any  # mbq.registry.studies.StudyFileInfo
    rounds: int = 0
    episodes_planned: int = 0
    fixed_pairs: dict[str, int] = field(default_factory=dict)  # what the study file's fixed cells plan
    files: list[Path] = field(default_factory=list)


def register_study_file(reg: Registry, rs: ResolvedStudy):
    """Record the study file's text and hash (once), with how many of its episodes were already stored."""
    from mbq.study.design import study_hash  # noqa: PLC0415

    text = Path(rs.spec.source).read_text(encoding="utf-8") if rs.spec.source and Path(rs.spec.source).is_file() else ""
    before = sum(stored_counts(reg, rs).values())
    return reg.register_study_file(rs.spec.name, study_hash(text), text, rs.spec.source or None, before)


def run_sequential(
    reg: Registry,
    rs: ResolvedStudy,
    out_dir: Path,
    *,
    executor: Executor | None = None,
    new_progress: Any = None,
    formats: Sequence[str] | None = None,
    report_seed: int = 0,
    n_resamples: int | None = None,
    say: Any = None,
    **study_kw: Any,
) -> SequentialOutcome:
    """Plan the declared comparisons look by look until each is decided or at its cap, then analyse.

    Every round plans the episodes the comparisons still going need for their next look (and the
    study's other cells as declared), records each complete look in the registry, and stops a
    comparison at the first look its design decides. The state is the stored episodes alone: a killed
    run resumes where it was and reaches the same decisions. new_progress(n_steps): a StudyProgress per
    round (None: silent); say(text): one line per round; study_kw: passed on to every `run_study`.
    """
    plans = sequential_plans(rs)
    info = register_study_file(reg, rs)
    fixed = {p.label: p.pairs_planned for p in plans}
    planned, rounds, cells, plan_s, timings = 0, 0, 0, 0.0, []
    while True:
        states = sequential_state(_own_episode_records(reg, rs), plans)
        for st in states:
            for row in st.result.rows:
                reg.record_look(info.id, st.label, row.look, row.pairs, row.a_only, row.b_only, row.decision)
        rt = with_targets(rs, sequential_targets(rs, states))
        stored = stored_counts(reg, rt)
        if all(stored[c.key] >= c.episodes for c in rt.cells):
            break
        if say is not None:
            going = [f"{st.label} -> look {len(st.result.rows) + 1} ({st.plan.looks[len(st.result.rows)]} pairs)"
                     for st in states if not st.result.stopped]
            say(f"round {rounds + 1}: " + ("; ".join(going) or "the study's other cells"))
        prog = new_progress(3) if new_progress else None
        try:
            o = run_study(reg, rt, out_dir, executor=executor, progress=prog, formats=formats,
                          report_seed=report_seed, n_resamples=n_resamples, analyse=False, **study_kw)
        finally:
            _close(prog)
        rounds += 1
        planned += o.episodes_planned
        cells += o.cells_planned
        plan_s += o.step_s.get("plan", 0.0)
        timings += o.timings
        if o.episodes_planned == 0:  # another process holds the missing cells: leave them to it
            break
    prog = new_progress(6) if new_progress else None
    try:
        final = run_study(reg, rt, out_dir, executor=executor, progress=prog, formats=formats,
                          report_seed=report_seed, n_resamples=n_resamples, **study_kw)
    finally:
        _close(prog)
    final.episodes_planned += planned
    final.cells_planned += cells
    final.step_s["plan"] = final.step_s.get("plan", 0.0) + plan_s  # the rounds' planning, for the summary
    final.timings = timings + final.timings
    res = SequentialOutcome(final, states, info, rounds, planned, fixed)
    res.files = write_design_files(rt, states, info, out_dir)
    return res


def _close(progress: Any) -> None:
    close = getattr(progress, "close", None)
    if close is not None:
        close()


def write_design_files(rs: ResolvedStudy, states: Sequence[ComparisonState], info: Any, out_dir: Path) -> list[Path]:
    """sequential.json (every look) and design.md (declared vs exploratory, stopping looks, intervals)."""
    out_dir = Path(out_dir)
    report_dir = rs.spec.report_dir(out_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    doc = {"study": rs.spec.name, "study_hash": info.content_hash, "preregistered": info.preregistered,
           "registered_at": info.created_at, "episodes_before": info.episodes_before,
           "comparisons": [{"comparison": st.label, "seeds": list(st.plan.seeds), "looks": list(st.plan.looks),
                            "result": st.result.to_dict()} for st in states]}
    jpath = out_dir / SEQUENTIAL_FILE
    jpath.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str) + "\n")
    mpath = report_dir / DESIGN_FILE
    mpath.write_text(design_markdown(rs, states, info))
    return [jpath, mpath]


def design_markdown(rs: ResolvedStudy, states: Sequence[ComparisonState], info: Any) -> str:
    """The design section: which comparisons were declared before any data, and each one's sequential result."""
    from mbq.stats.power import row_power  # noqa: PLC0415

    lines = [f"# Design of study {rs.spec.name}", "", _prereg_line(info), "",
             "Declared comparisons (below) are the study's questions; every other comparison in the report "
             "(each variant against fp32, the default pairs) is exploratory.", "",
             "Group-sequential design on the discordant pairs (mbq.stats.sequential): exact sign-test boundaries "
             "conditional on the discordant counts, Lan-DeMets O'Brien-Fleming-type alpha spending over the "
             "declared looks, non-binding futility at the declared smallest difference (the interval for pi "
             "inside the difference at the discordance prior, or the discordance rate's upper bound below it); "
             "intervals are repeated confidence intervals, valid at every look together: pi = share of "
             "discordant pairs A wins (exact, 1 - alpha), delta = q (2 pi - 1) over pi's interval and the "
             "discordance rate's Clopper-Pearson bounds (at least 1 - alpha - 0.01).", "",
             "| comparison | decision | stopping look | pairs used | pairs saved | A only | B only | "
             "RCI pi | RCI delta | power of pairs used |", "|" + "---|" * 10]
    for st in states:
        r, c = st.result, st.plan.comparison
        last = r.last
        look = f"{r.stop_look} of {len(st.plan.looks)}" if r.stopped else f"going ({len(r.rows)} of {len(st.plan.looks)} taken)"
        pw = row_power(r.pairs_used, c.delta, c.discordance, c.alpha)
        pw_txt = f"{pw.power:.0%}" + (f" ({pw.words()})" if pw.words() else "")
        if last is None:
            lines.append(f"| {st.label} | no look complete | - | 0 | - | - | - | - | - | - |")
            continue
        d_ci = f"[{last.delta_low:+.3f}, {last.delta_high:+.3f}]"
        lines.append(f"| {st.label} | {r.decision} | {look} | {r.pairs_used} | {r.pairs_saved} | {last.a_only} | "
                     f"{last.b_only} | [{last.pi_low:.3f}, {last.pi_high:.3f}] | {d_ci} | {pw_txt} |")
    return "\n".join(lines) + "\n"


__all__ = [
    "ComparisonState",
    "SequentialOutcome",
    "design_markdown",
    "register_study_file",
    "run_sequential",
    "sequential_plans",
    "sequential_state",
    "sequential_targets",
    "with_targets",
    "write_design_files",
    "write_fixed_design",
]


def write_fixed_design(reg: Registry, rs: ResolvedStudy, info: Any, out_dir: Path) -> Path | None:
    """design.md of a fixed (not sequential) run: each declared comparison's pairs, sign test and power.

    None when the study declares no comparison.
    """
    from mbq.stats.paired import sign_test_p  # noqa: PLC0415
    from mbq.stats.power import row_power  # noqa: PLC0415
    from mbq.study.design import plan_comparisons  # noqa: PLC0415

    if not rs.spec.comparisons:
        return None
    plans = plan_comparisons(rs.spec, rs.cells, {n: v.content_hash for n, v in rs.variants.items()})
    targets = rs.cell_targets()
    got = {(r.variant_hash, r.budget, r.seed, r.episode): bool(r.success) for r in _own_episode_records(reg, rs)
           if r.episode < targets.get((r.variant_hash, r.budget, r.seed), 0)}
    lines = [f"# Design of study {rs.spec.name}", "", _prereg_line(info), "",
             "Declared comparisons (below) are the study's questions; every other comparison in the report "
             "is exploratory. Fixed design: one exact sign test on the pairs the study planned.", "",
             "| comparison | pairs | A only | B only | sign p | pairs needed | power of these pairs |", "|" + "---|" * 7]
    for p in plans:
        ha, hb = p.hashes
        keys = [(s, e) for s in p.seeds for e in range(targets.get((ha, p.budget, s), 0))
                if (ha, p.budget, s, e) in got and (hb, p.budget, s, e) in got]
        a = sum(got[(ha, p.budget, s, e)] and not got[(hb, p.budget, s, e)] for s, e in keys)
        b = sum(got[(hb, p.budget, s, e)] and not got[(ha, p.budget, s, e)] for s, e in keys)
        c = p.comparison
        pw = row_power(len(keys), c.delta, c.discordance, c.alpha)
        lines.append(f"| {p.label} | {len(keys)} | {a} | {b} | {sign_test_p(a, b):.3g} | "
                     f"{p.pairs_needed if p.pairs_needed is not None else '-'} | {pw.power:.0%}"
                     + (f" ({pw.words()})" if pw.words() else "") + " |")
    path = rs.spec.report_dir(Path(out_dir)) / DESIGN_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _prereg_line(info: Any) -> str:
    pre = ("before any of its episodes were stored" if info.preregistered
           else f"when {info.episodes_before} of its episodes were already stored: its declared comparisons were "
                "fixed after data existed")
    return f"Study file hash {info.content_hash[:12]}, recorded {info.created_at} {pre}."
