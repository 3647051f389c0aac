"""Assemble a report: LaTeX (`main.tex`, booktabs tables, vector PDF figures) or Markdown (`report.md`,
300-dpi PNGs), with a provenance section. A piece whose data is missing is skipped with a note that
names the command producing it; nothing here reads the database.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

from mbq import __version__
from mbq.errors import ConfigError, MbqError, UnknownNameError
from mbq.records import budget_rules
from mbq.report import figures as F
from mbq.report import planners as PL
from mbq.report import tables as T
from mbq.report.data import Missing, ReportData, ReportInputs
from mbq.report.render import Table, latex_escape, latex_text, markdown_escape

FORMATS = ("latex", "markdown")
TEXTWIDTH_IN = 6.5  # A4 with 2.2 cm margins


@dataclass(frozen=True)
class Piece:
    """One table or figure of the report."""

    key: str
    kind: str  # "table" or "figure"
    section: str
    caption: str  # "{bars}" stands for what the success bars are (interval_text), filled in per report
    make: Callable[[ReportData], Any]  # -> Table or matplotlib Figure; may raise Missing

    def caption_for(self, d: ReportData) -> str:
        return self.caption.replace("{bars}", interval_text(d))


def interval_text(d: ReportData) -> str:
    """What the success bars of the figures are, for this report's data and level."""
    lv = f"{100 * d.inputs.level:g}%"
    if d.interval == "episodes":
        return (f"bars: {lv} Wilson interval over the pooled episodes (this registry's seeds only draw the "
                "start-goal pairs, so episodes are independent units)")
    return (f"bars: {lv} t-interval over the seed means with seeds - 1 degrees of freedom (imported seeds may "
            "differ systematically; Wilson over the pooled episodes where all seeds agree)")


def _difficulty_fig(d: ReportData):
    keep = set(d.focus_hashes())
    bins = d.bins
    # the figure shows a few variants of the same BinsResult, so the edges are those of the table
    from dataclasses import replace

    sub = [replace(b, cells=tuple(c for c in b.cells if c.variant_hash in keep)) for b in bins]
    return F.difficulty_figure(sub, d.families)


def _other_entries(d: ReportData):
    entries = d.paired_entries()
    if not entries:
        d.study  # raises Missing naming the command that would produce a default comparison
        raise Missing("every comparison the study declares is one with the baseline (in the first table)")
    return entries


def _forest(d: ReportData):
    entries = _other_entries(d)
    return F.forest_figure([r for r, _ in entries], d.families, p_holm=[p for _, p in entries])


def _baseline_forest(d: ReportData):
    rows = d.baseline()
    return F.forest_figure([r.result for r in rows], d.families, p_holm=[r.p_holm for r in rows])


def _paired_table(d: ReportData):
    entries = _other_entries(d)
    st = d.study_or_none()
    defaults = list(st.rows) if st is not None else []
    return T.paired_effects_table(defaults, [r for r, _ in entries[len(defaults):]],
                                  declared=d.inputs.comparisons)


def _need(fn, note):
    """`fn` with a figure function's ValueError (nothing to draw) turned into Missing; `note` is the fix, a
    string or a function of the data (so its command names this registry's goal set, model and budget)."""
    def make(d: ReportData):
        try:
            return fn(d)
        except ValueError as e:  # a figure function found nothing to draw
            raise Missing(f"{e}; {note(d) if callable(note) else note}") from e

    return make


def _second_budget(d: ReportData) -> str:
    """A hint for a variant under a second budget: another budget of this registry, or a placeholder."""
    shown = sorted({r.budget for r in d.episodes} | {r.budget for r in d.runs})
    stored = sorted({r.budget for r in d.inputs.episodes} | {r.budget for r in d.inputs.runs})
    other = [b for b in stored if b not in shown[:1]]
    return (f"run the same variants under a second budget of this world, e.g. "
            f"{d.plan_hint(['fp32', 'mixed_int4'], budget=other[0] if other else 'OTHER_BUDGET')}"
            + ("" if other else " (OTHER_BUDGET: a second budget for this world, shipped or from `--budgets FILE.toml`)"))


PIECES: tuple[Piece, ...] = (
    Piece("baseline-effects", "table", "Against the baseline", "Against the baseline.",
          lambda d: T.baseline_effects_table(d.baseline(), d.inputs.baseline)),
    Piece("baseline-forest", "figure", "Against the baseline",
          "Each variant's paired success difference against the baseline (variant − baseline) on the start-goal "
          "pairs both have, with Tango score intervals; right: delta [CI], the sign-test p Holm-adjusted over "
          "these comparisons together, and the number of pairs.",
          _need(_baseline_forest, "plan the baseline and a quantized variant on the same goals")),
    Piece("core-outcomes", "table", "Outcomes", "Core outcomes.", lambda d: T.core_outcomes_table(d.points)),
    Piece("frontier", "figure", "Outcomes",
          "Success against model size per budget, every variant labelled; {bars}; rings: Pareto-optimal variants "
          "(no other variant is smaller and more successful), joined by the dashed frontier; n per point under "
          "each panel's title.",
          _need(lambda d: F.frontier_figure(d.sized_points(), interval=d.interval),
                "record variant sizes with `mbq plan`")),
    Piece("frontier-table", "table", "Outcomes", "Frontier.", lambda d: T.frontier_table(d.points)),
    Piece("bit-ladder", "figure", "Bit widths",
          "Uniform and predictor-only (mixed) quantization over bit widths; dashed line and band: full precision "
          "and its interval; {bars}.",
          _need(lambda d: F.bit_ladder_figure(d.points, interval=d.interval),
                lambda d: "run " + d.plan_hint(["uniform_int8", "mixed_int8", "uniform_int4", "mixed_int4"]))),
    Piece("budget-sensitivity", "figure", "Bit widths",
          "Success of each variant under each planning budget (variants run under two or more budgets); {bars}.",
          _need(lambda d: F.budget_sensitivity_figure(d.points, interval=d.interval),
                _second_budget)),
    Piece("allocation-map", "figure", "Bit allocation",
          "Asymmetric allocation map: encoder bits against predictor bits; colour and the value in each cell: success, "
          "marker area: model size, "
          "rings: Pareto-optimal variants of the budget; n per cell under each title.",
          _need(lambda d: F.allocation_map_figure(d.points),
                lambda d: "run asymmetric variants, e.g. " + d.plan_hint(["e8p4", "e4p8"]))),
    Piece("retention", "figure", "Bit allocation",
          "Encoder retention: share of encoder blocks kept at full precision (INT4 elsewhere, predictor INT4); "
          "0% is uniform INT4, 100% predictor-only INT4; {bars}.",
          _need(lambda d: F.retention_figure(d.points, interval=d.interval),
                lambda d: "run " + d.plan_hint(["ret25_tail", "ret50_tail", "ret75_tail"]))),
    Piece("paired-effects", "table", "Paired effects", "Paired effects.", _paired_table),
    Piece("forest", "figure", "Paired effects",
          "Paired success differences (A − B) on the start-goal pairs both variants have, with Tango score "
          "intervals (they keep their coverage with few discordant pairs and never collapse to zero width); "
          "right: delta [CI], the exact sign-test p Holm-adjusted within its family (the default comparisons; "
          "the declared ones) and the number of pairs.",
          _need(_forest, "run two variants on the same goals")),
    Piece("episodes-needed", "table", "Paired effects", "Episodes needed.",
          lambda d: T.episodes_needed_table(d.episodes_needed)),
    Piece("noise-split", "table", "Noise", "Noise split.", lambda d: T.noise_split_table(d.noise_splits)),
    Piece("size-fairness", "table", "Size fairness", "Size fairness.",
          lambda d: T.size_fairness_table(d.near_size_pairs, d.inputs.size_tolerance)),
    Piece("matchups", "table", "Strict replication", "Matchups.", lambda d: T.matchups_table(d.matchup_tables)),
    Piece("difficulty-bins", "table", "Difficulty", "Difficulty bins.", lambda d: T.difficulty_bins_table(d.bins)),
    Piece("difficulty", "figure", "Difficulty",
          "Success by start-goal distance bin (quantile bins with the edges of the difficulty table) for a few key "
          "variants; bars: Wilson intervals over the bin's episodes; n: episodes per variant in the bin.",
          _need(_difficulty_fig, "plan episodes with `mbq plan`")),
    Piece("mechanistic", "figure", "Mechanism",
          "Run-level success against divergence signals, one point per (variant, budget, seed). Above each panel: "
          "Spearman's rho over the runs (bootstrap over runs, which are not independent) and over every episode "
          "(cluster bootstrap over whole seeds; no interval with fewer than 4 seeds, whose few distinct resamples "
          "cannot support one). Final distance has no panel: success is defined from it. Runs whose markers would coincide are spread "
          "sideways by a marker's width, so every run stays visible.",
          _need(lambda d: F.mechanistic_figure(d.mech, _dedup_runs(d), d.families),
                "plan runs with `mbq plan` (signals are recorded per episode)")),
)

# The planner axis (mbq.report.planners): only where the records hold two planners or more.
PIECES += (
    Piece("planners", "table", "Planners", "Planners.", PL.planner_table),
    Piece("planner-interaction-table", "table", "Planners", "Planner interaction.", PL.interaction_table),
    Piece("planner-interaction", "figure", "Planners",
          "Left: each variant's success drop against the baseline under each planner, with the paired Tango "
          "interval; right: the interaction, the difference of a variant's drops under two planners on the "
          "start-goal pairs all four cells share, with its percentile bootstrap interval over those pairs.",
          PL.interaction_figure),
)
PIECE_KEYS = tuple(p.key for p in PIECES)
SECTION_ORDER = ("Against the baseline", "Outcomes", "Bit widths", "Bit allocation", "Paired effects", "Planners", "Noise", "Size fairness",
                 "Strict replication", "Difficulty", "Mechanism")


def _dedup_runs(d: ReportData):
    from mbq.stats import dedupe_runs

    kept, _ = dedupe_runs(d.runs)
    return kept


def piece(key: str) -> Piece:
    """The piece named `key` (UnknownNameError listing the valid names)."""
    for p in PIECES:
        if p.key == key:
            return p
    raise UnknownNameError("report piece", key, PIECE_KEYS)


# --------------------------------------------------------------------------------------------------


@dataclass
class BuildResult:
    """What a build wrote: the main file (None for --only), figure/table files, and skipped pieces."""

    out_dir: Path
    main: Path | None = None
    files: list[Path] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (key, note)
    pdf: Path | None = None


def render_table(inputs: ReportInputs | ReportData, key: str, fmt: str) -> str:
    """One table as LaTeX or Markdown text, for pasting into a paper (raises MbqError when data is missing)."""
    _check_fmt(fmt)
    p = piece(key)
    if p.kind != "table":
        raise ConfigError(f"{key!r} is a figure; only tables can be printed as text (give --out DIR for figures)")
    d = inputs if isinstance(inputs, ReportData) else ReportData(inputs)
    try:
        t = p.make(d)
    except Missing as e:
        raise MbqError(f"cannot build {key}: {e.note}") from e
    return t.to_latex() if fmt == "latex" else t.to_markdown()


def save_figure(fig, stem: Path, formats: Sequence[str] = ("pdf", "png")) -> list[Path]:
    """Write a figure as vector PDF and/or 300-dpi PNG next to each other; returns the paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext in formats:
        path = stem.with_suffix("." + ext)
        fig.savefig(path, **({"dpi": 300} if ext == "png" else {}))
        out.append(path)
    return out


def build_report(
    inputs: ReportInputs | ReportData,
    out_dir: Path,
    fmt: str = "latex",
    *,
    only: str | None = None,
    compile_pdf: bool = False,
    on_piece: Callable[[str], None] | None = None,
) -> BuildResult:
    """Write the report (or one piece of it) under out_dir.

    Args:
        inputs: records and settings (ReportInputs), or a ReportData whose stats results were already
            computed (they are reused, not recomputed).
        out_dir: target folder (created); figures go to out_dir/figures, tables also to out_dir/tables.
        fmt: "latex" (main.tex, PDF figures) or "markdown" (report.md, PNG figures).
        only: a piece key (see PIECE_KEYS) to build alone; no main file is written then.
        compile_pdf: run pdflatex on main.tex (LaTeX only).
        on_piece: called with each piece key before it is built (progress display).
    """
    _check_fmt(fmt)
    if compile_pdf and fmt != "latex":
        raise ConfigError("--compile needs --latex")
    data = inputs if isinstance(inputs, ReportData) else ReportData(inputs)
    inputs = data.inputs
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = BuildResult(out_dir)
    chosen = [piece(only)] if only else list(PIECES)
    built: dict[str, Any] = {}
    for p in chosen:
        if on_piece:
            on_piece(p.key)
        try:
            obj = p.make(data)
        except Missing as e:
            if not only and isinstance(e, PL.NotApplicable):
                continue  # a piece of an axis the records do not have: left out, not listed as missing
            res.skipped.append((p.key, e.note))
            continue
        if p.kind == "figure":
            # the document embeds one format (vector PDF in LaTeX, PNG in Markdown); a piece asked for
            # alone comes in both
            kinds = ("pdf", "png") if only else (("pdf",) if fmt == "latex" else ("png",))
            paths = save_figure(obj, out_dir / "figures" / p.key, kinds)
            size = tuple(obj.get_size_inches())
            res.files += paths
            built[p.key] = size
        else:
            path = out_dir / "tables" / (p.key + (".tex" if fmt == "latex" else ".md"))
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(obj.to_latex(here=True) if fmt == "latex" else obj.to_markdown())
            res.files.append(path)
            built[p.key] = obj
    if only:
        if res.skipped:
            raise MbqError(f"cannot build {only}: {res.skipped[0][1]}")
        return res
    prov = provenance_items(inputs, data)
    if fmt == "latex":
        res.main = out_dir / "main.tex"
        res.main.write_text(_latex_document(inputs.title, built, res.skipped, prov, data))
        if compile_pdf:
            res.pdf = compile_latex(res.main)
    else:
        res.main = out_dir / "report.md"
        res.main.write_text(_markdown_document(inputs.title, built, res.skipped, prov, data))
    return res


def _check_fmt(fmt: str) -> None:
    if fmt not in FORMATS:
        raise UnknownNameError("report format", fmt, FORMATS)


# --------------------------------------------------------------------------------------------------
# Provenance


def provenance_items(inputs: ReportInputs, data: ReportData) -> list[tuple[str, str]]:
    """(label, value) lines describing what produced the numbers: models, code, budgets, goals, counts, date."""
    prov = inputs.provenance or {}
    items: list[tuple[str, str]] = []
    date = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    items.append(("Report generated", f"{date} by mbq {__version__}"))
    models = prov.get("models") or []
    for m in models:
        items.append(("Model", f"{m.get('name')} (weights sha256 {m.get('weight_hash')})"))
    if not models:
        items.append(("Model", "not recorded (imported results)"))
    cv = prov.get("code_versions") or []
    items.append(("Code version", ", ".join(map(str, cv)) if cv else f"not recorded per run; report by mbq {__version__}"))
    from mbq.kernels.machine import describe_machine, describe_threads

    machines = prov.get("machines") or []
    for m in machines:
        items.append(("Machine", f"{describe_machine(m)}, {describe_threads(m.get('threads'))}; kernel path "
                                 f"{m.get('kernel_path') or '-'}"))
    if not machines and models:
        items.append(("Machine", "not recorded (runs planned before mbq recorded machines)"))
    budgets = sorted({r.budget for r in data.episodes} | {r.budget for r in data.runs}, key=F.budget_sort_key)
    known = prov.get("budgets") or {}
    renamed = prov.get("budget_renames") or {}
    for b in budgets:
        fields = known.get(b)
        if isinstance(fields, dict):
            rules = budget_rules(fields).split("/")
            desc = (f"success judged at {rules[0]}, oracle stop {rules[1]}; "
                    + ", ".join(f"{k}={v}" for k, v in fields.items() if k not in ("name", "success_at", "oracle_stop")))
            if b in renamed:
                desc += f" (stored as {renamed[b]} before migration budget_rules)"
        else:
            desc = "as imported"
        items.append((f"Budget {b}", desc))
    for g in prov.get("goal_sets") or []:
        seeds = g.get("seeds") or []
        items.append(("Goal set", f"{g.get('name')} ({g.get('env')}; seeds {', '.join(map(str, seeds))}; "
                                  f"{g.get('n_goals')} start-goal pairs)"))
    for s in prov.get("external_sources") or []:
        items.append(("Imported source", f"{s.get('name')} ({s.get('n_episodes')} episodes, file sha256 {s.get('file_hash')})"))
    if inputs.source:
        items.append(("Records used", f"source {inputs.source}"))
    n_var = len({r.variant_hash for r in data.episodes} | {r.variant_hash for r in data.runs})
    n_runs = len({(r.variant_hash, r.budget, r.seed) for r in data.runs})
    items.append(("Episodes", f"{len(data.episodes)} paired episodes, {n_runs} runs, {n_var} distinct variant configurations"))
    items.append(("Statistics", f"percentile bootstrap with {inputs.n_resamples} resamples, seed {inputs.seed}; "
                                f"duplicates: {_dup_rule()}"))
    if prov.get("registry"):
        items.append(("Registry", f"{prov['registry']} (schema {prov.get('schema_version')})"))
    return items


def _dup_rule() -> str:
    from mbq.stats import DUPLICATE_RULE

    return DUPLICATE_RULE


# --------------------------------------------------------------------------------------------------
# Documents


def _sections(built: dict[str, Any], skipped: list[tuple[str, str]]):
    skipped_d = dict(skipped)
    for sec in SECTION_ORDER:
        ps = [p for p in PIECES if p.section == sec and (p.key in built or p.key in skipped_d)]
        if ps:
            yield sec, [(p, built.get(p.key), skipped_d.get(p.key)) for p in ps]


def _latex_document(title: str, built: dict[str, Any], skipped, prov, data: ReportData) -> str:
    L = [
        r"\documentclass[10pt,a4paper]{article}",
        r"\usepackage[T1]{fontenc}",
        r"\usepackage{lmodern}",
        r"\usepackage[margin=2.2cm]{geometry}",
        r"\usepackage{booktabs}",
        r"\usepackage{graphicx}",
        r"\usepackage{caption}",
        r"\usepackage{float}",
        r"\usepackage[section]{placeins}",  # figures stay in their section
        r"\usepackage{needspace}",  # a section heading never ends a page alone
        r"\renewcommand{\topfraction}{0.9}\renewcommand{\bottomfraction}{0.8}",
        r"\renewcommand{\textfraction}{0.07}\renewcommand{\floatpagefraction}{0.75}",
        r"\usepackage[hidelinks]{hyperref}",
        r"\setlength{\parindent}{0pt}\setlength{\parskip}{0.5em}",
        rf"\title{{{latex_escape(title)}}}",
        rf"\date{{{latex_escape(prov[0][1])}}}",
        r"\author{generated by mbq}",
        r"\begin{document}",
        r"\maketitle",
        "Every number in this report is computed by \\texttt{mbq.stats} from the records in the registry; "
        "no value was typed by hand. The provenance section at the end says what produced them.",
    ]
    for sec, items in _sections(built, skipped):
        # a heading needs room for what follows it on the same page: its first figure (placed [H], so it
        # cannot float away from the heading) at its printed height plus a caption, or a table's start
        first = next((obj for p, obj, note in items if note is None), None)
        need = r"0.3\textheight"
        if isinstance(first, tuple):
            w, h = first
            need = f"{h * min(1.0, TEXTWIDTH_IN / w) + 1.3:.2f}in"
        L.append(rf"\Needspace{{{need}}}")
        L.append(rf"\section{{{latex_escape(sec)}}}")
        for p, obj, note in items:
            if note is not None:
                L.append(rf"\paragraph{{Not available: {latex_escape(p.key)}.}} {latex_text(note)}.")
            elif p.kind == "table":
                L.append(rf"\input{{tables/{p.key}.tex}}")
            else:
                w, _h = obj
                width = r"\linewidth" if w >= TEXTWIDTH_IN else f"{w:.2f}in"
                L += [
                    r"\begin{figure}[H]",
                    r"\centering",
                    rf"\includegraphics[width={width}]{{figures/{p.key}.pdf}}",
                    rf"\caption{{{latex_text(p.caption_for(data))}}}",
                    rf"\label{{fig:{p.key}}}",
                    r"\end{figure}",
                ]
    L.append(r"\section{Provenance}")
    L.append(r"\begin{itemize}\itemsep0pt\small\raggedright")
    for k, v in prov:
        L.append(rf"\item \textbf{{{latex_escape(k)}:}} {_latex_hashes(latex_escape(v))}")
    L += [r"\end{itemize}", r"\end{document}", ""]
    return "\n".join(L)


def _latex_hashes(text: str) -> str:
    """Typeset long hex digests in monospace with break points, so they never run into the margin."""
    import re

    def tt(m):
        h = m.group(0)
        return r"\texttt{" + r"\allowbreak{}".join(h[i:i + 16] for i in range(0, len(h), 16)) + "}"

    return re.sub(r"\b[0-9a-f]{16,}\b", tt, text)


def _markdown_document(title: str, built: dict[str, Any], skipped, prov, data: ReportData) -> str:
    M = [f"# {title}", "",
         "Every number in this report is computed by `mbq.stats` from the records in the registry; no value was "
         "typed by hand. The provenance section at the end says what produced them.", ""]
    for sec, items in _sections(built, skipped):
        M += [f"## {sec}", ""]
        for p, obj, note in items:
            if note is not None:
                M += [f"> **Not available: {p.key}.** {note}.", ""]
            elif p.kind == "table":
                M += [obj.to_markdown(), ""]
            else:
                M += [f"![{p.key}](figures/{p.key}.png)", "", f"*Figure ({p.key}).* {p.caption_for(data)}", ""]
    M += ["## Provenance", ""]
    M += [f"- **{k}:** {markdown_escape(v)}" for k, v in prov]
    return "\n".join(M) + "\n"


# --------------------------------------------------------------------------------------------------


def compile_latex(main_tex: Path, *, runs: int = 2, timeout_s: float = 180) -> Path:
    """Compile main.tex with pdflatex (twice, for references) in its folder; returns the PDF path.

    Raises MbqError with the first LaTeX error lines when pdflatex is missing or fails.
    """
    exe = shutil.which("pdflatex")
    if exe is None:
        raise MbqError("pdflatex not found; install TeX Live (Debian: apt-get install texlive-latex-extra) "
                       "or drop --compile and compile main.tex yourself")
    main_tex = Path(main_tex)
    for _ in range(runs):
        try:
            proc = subprocess.run(
                [exe, "-interaction=nonstopmode", "-halt-on-error", main_tex.name],
                cwd=main_tex.parent, capture_output=True, text=True, timeout=timeout_s,
            )
        except subprocess.TimeoutExpired as e:
            raise MbqError(f"pdflatex did not finish within {timeout_s:.0f} s") from e
        if proc.returncode != 0:
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("!") or ln.startswith("l.")]
            raise MbqError(f"pdflatex failed on {main_tex}: {' | '.join(lines[:4]) or 'see ' + main_tex.stem + '.log'}")
    return main_tex.with_suffix(".pdf")
