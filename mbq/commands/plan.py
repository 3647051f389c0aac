"""`mbq plan` (plan the paired episodes not yet stored) and `mbq runs list|show` (read the registry)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, ModelOption, console

runs_app = typer.Typer(name="runs", help="List and show the runs stored in the registry.", no_args_is_help=True)


class RunState(str, Enum):  # = mbq.db.RUN_STATES (a test keeps them equal)
    pending = "pending"
    running = "running"
    done = "done"
    failed = "failed"


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _budget(name: str, budgets_file: Path | None):
    from mbq.plan import get_budget, load_budgets

    extra = load_budgets(budgets_file) if budgets_file is not None else None
    return get_budget(name, extra)


class _RichProgress:
    """Renders plan_cells' progress: one bar over all episodes, with an ETA and the running success."""

    def __init__(self, progress: Progress):
        self.p = progress
        self.task = None
        self.name = ""
        self.ok = self.n = 0

    def start(self, total: int) -> None:
        if self.task is None:
            self.task = self.p.add_task("planning", total=total)
        else:  # runs taken by another process leave fewer episodes to plan
            self.p.update(self.task, total=total)

    def variant(self, name: str, n_tasks: int) -> None:
        self.name, self.ok, self.n = name, 0, 0
        self.p.update(self.task, description=f"{name}")

    def advance(self, task: Any, result: Any) -> None:
        self.n += 1
        self.ok += bool(result.success)
        self.p.update(self.task, advance=1, description=f"{self.name}: {self.ok}/{self.n} succeeded")


def plan(
    variant: Annotated[
        list[str], typer.Option("--variant", "-v", help="Variant name or bit-map file (repeatable).", show_default=False)
    ],
    budget: Annotated[str, typer.Option("--budget", "-b", help="Budget name: bA, bB, bB_light, dinowm or one from --budgets.")],
    seeds: Annotated[int, typer.Option("--seeds", min=1, max=10_000, help="Seeds 1..N.")] = 3,
    seed: Annotated[Optional[list[int]], typer.Option("--seed", help="Explicit seed (repeatable); overrides --seeds.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, max=100_000, help="Episodes per seed.")] = 10,
    model: ModelOption = "default",
    goals: Annotated[str, typer.Option("--goals", help="Goal set (made if missing).")] = "wall",
    budgets_file: Annotated[
        Optional[Path],
        typer.Option("--budgets", envvar="MBQ_BUDGETS", exists=True, dir_okay=False, help="TOML file of user budgets."),
    ] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Plan every paired episode of (variant x seed) under a budget that is not yet in the registry.

    Episodes are committed as they finish: Ctrl-C or a crash loses at most the ones in flight, and
    rerunning the same command plans exactly the missing ones.
    """
    from mbq.commands.goals import seed_list
    from mbq.db import open_registry
    from mbq.execute import plan_cells

    from mbq.commands.quantize import _check_name

    b = _budget(budget, budgets_file)
    for v in variant:  # unknown names fail before anything is loaded or written
        _check_name(v)
    seed_ids = seed_list(seeds, seed)
    with open_registry(db) as reg:
        columns = (
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
        )
        with Progress(*columns, console=console, transient=False) as progress:
            outcome = plan_cells(
                reg, model_ref=model, variants=variant, budget=b, seeds=seed_ids, n_episodes=episodes,
                goal_set=goals, progress=_RichProgress(progress),
            )
        for note in outcome.notes:
            console.print(f"[dim]{note}[/]")
        for note in outcome.skipped_busy:
            console.print(f"[yellow]skipped {note}[/]")
        summaries = reg.run_summaries(run_ids=outcome.run_ids)
    console.print(_summary_table(summaries, title=f"budget {b.name}: {outcome.planned} episodes planned now"))


def _summary_table(summaries, title: str) -> Table:
    t = Table(title=title, caption="success: share of episodes; final dist: mean pixels to the goal; s/ep: planning seconds per episode")
    t.add_column("run", justify="right")
    t.add_column("variant", no_wrap=True)
    t.add_column("budget", no_wrap=True)
    for col in ("seed", "state", "eps", "success", "final dist", "s/ep"):
        t.add_column(col, justify="left" if col == "state" else "right")
    for r in summaries:
        t.add_row(
            str(r.run.id), r.variant, r.budget, str(r.run.seed), r.run.state, f"{r.n_done}/{r.run.n_episodes}",
            _fmt(r.success_rate), _fmt(r.mean_final_dist), _fmt(r.mean_wall_time_s),
        )
    if len(summaries) > 1:
        n = sum(r.n_done for r in summaries)
        ok = sum(r.n_success for r in summaries)
        t.add_row("", "all", "", "", "", str(n), _fmt(ok / n if n else None), "", "", style="bold")
    return t


@runs_app.command("list")
def runs_list(
    variant: Annotated[Optional[str], typer.Option("--variant", "-v", help="Only this variant (name, alias or hash).")] = None,
    budget: Annotated[Optional[str], typer.Option("--budget", "-b", help="Only this budget.")] = None,
    state: Annotated[Optional[RunState], typer.Option("--state", help="Only runs in this state.")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the runs (variant x budget x seed cells) with their state and outcomes."""
    from mbq.db import open_registry

    with open_registry(db, readonly=True) as reg:
        if variant is not None:
            reg.find_variant(variant)  # unknown names list the stored ones
        rows = reg.run_summaries(variant=variant, budget=budget, state=state.value if state else None)
    if not rows:
        console.print("no runs match; plan some with `mbq plan --variant fp32 --budget bA`")
        return
    console.print(_summary_table(rows, title=f"{len(rows)} runs in {db}"))


_RULE_WORDS = {"iteration_end": "at the end of each MPC iteration", "any_step": "at any env step"}


@runs_app.command("show")
def runs_show(
    run: Annotated[str, typer.Argument(help="Run id, or variant/budget/seed (e.g. fp32/bA/1).")],
    db: DbOption = DEFAULT_DB,
) -> None:
    """Show one run: what produced it, its state, every episode and its signals."""
    from mbq.db import open_registry

    with open_registry(db, readonly=True) as reg:
        r = reg.find_run(run)
        episodes = reg.episode_rows(r.run.id)
        run_signals = reg.run_signals(r.run.id)
    rr = r.run
    aliases = f" (also: {', '.join(r.aliases)})" if r.aliases else ""
    lines = [
        f"run {rr.id}: {r.ref}{aliases}",
        f"variant hash {r.variant_hash}",
        f"model {r.model} ({r.model_hash[:16]}), goal set {r.goal_set}, seed {rr.seed}",
        f"budget {r.budget}: success judged {_RULE_WORDS.get(r.budget_rules.split('/')[0], '?')}, "
        f"oracle stop {r.budget_rules.split('/')[-1]} (rules {r.budget_rules})"
        + (f"; named {r.budget_renamed_from!r} before migration budget_rules" if r.budget_renamed_from else ""),
        f"state {rr.state}, attempt {rr.attempt}, episodes {r.n_done}/{rr.n_episodes}, success {_fmt(r.success_rate)}",
        f"started {rr.started_at or '-'}, finished {rr.finished_at or '-'}, code {rr.code_version or '-'}",
    ]
    if rr.state == "running":
        lines.append(f"held by pid {rr.pid} on {rr.host}, heartbeat {rr.heartbeat}")
    if rr.error:
        lines.append(f"note: {rr.error}")
    for k, v in sorted(run_signals.items()):
        lines.append(f"{k} (the original's batch definition): {v:.4f}")
    console.print("\n".join(lines))
    if not episodes:
        return
    t = Table()
    signal_names = sorted({k for _, sig in episodes for k in sig})
    for col in ("episode", "success", "init dist", "final dist", "MPC iters", "env steps", "wall s", "forward passes", *signal_names):
        t.add_column(col, justify="right")
    for e, sig in episodes:
        t.add_row(
            str(e.episode), "yes" if e.success else "no", _fmt(e.init_dist), _fmt(e.final_dist), str(e.mpc_iters),
            str(e.env_steps), _fmt(e.wall_time_s), f"{e.forward_passes:,}" if e.forward_passes is not None else "-",
            *(_fmt(sig.get(k), ".3f") for k in signal_names),
        )
    console.print(t)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("plan")(plan)
    app.add_typer(runs_app)


__all__ = ["plan", "register", "runs_app"]
