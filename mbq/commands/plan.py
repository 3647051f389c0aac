"""`mbq plan` (plan the paired episodes not yet stored) and `mbq runs list|show` (read the registry)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from mbq.commands.common import (DEFAULT_DB, DbOption, DeviceOption, JsonFlag, MaxMemoryOption, ModelOption,
                                 PrecisionOption, check_variant_name, console, emit_json, make_progress, pick_device,
                                 plural, with_precision)

runs_app = typer.Typer(name="runs", help="List and show the runs stored in the registry.", no_args_is_help=True)


class RunState(str, Enum):  # = mbq.db.RUN_STATES (a test keeps them equal)
    pending = "pending"
    running = "running"
    done = "done"
    failed = "failed"


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _user_budgets(budgets_file: Path | None) -> dict:
    from mbq.plan import load_budgets

    return dict(load_budgets(budgets_file)) if budgets_file is not None else {}


def _budget(name: str, budgets_file: Path | None):
    from mbq.plan import get_budget, load_budgets

    extra = load_budgets(budgets_file) if budgets_file is not None else None
    return get_budget(name, extra)


class _RichProgress:
    """Renders plan_cells' progress: one bar over all episodes, with an ETA and the running success;
    before the first episode, an estimate of the time from the registry's measured throughput."""

    def __init__(self, progress: Progress, estimate: Any = None, workers: int = 1, summaries: Any = (),
                 budgets: Any = None):
        self.p = progress
        self.task = None
        self.name = ""
        self.ok = self.n = 0
        self.estimate = estimate  # an mbq.estimate.Estimate, or None
        self.workers = workers
        self.summaries, self.budgets = list(summaries), budgets

    def prepared(self, setup: Any) -> None:
        """With the model loaded: its own stored episodes, else a projection from its FLOPs."""
        from mbq.estimate import estimate_cell, flop_estimate, needs_projection

        vh = setup.work[0].resolved.content_hash if len(setup.work) == 1 else None
        est = estimate_cell(self.summaries, setup.budget, model_hash=setup.weight_hash, variant_hash=vh,
                            budgets=self.budgets)
        if needs_projection(est) and setup.n_tasks and hasattr(setup.model, "config"):
            with self.p.console.status(f"projecting the time per episode of {setup.model_name} ..."):
                est = flop_estimate(setup.model, setup.budget)
        self.estimate = est

    def start(self, total: int) -> None:
        if self.task is None:
            if total:
                self.p.console.print(plan_estimate_line(self.estimate, total, self.workers))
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
    budget: Annotated[str, typer.Option("--budget", "-b", help="Budget name: bA, bB, bB_light, dinowm (the original's rules: success at iteration end, batch oracle stop), the same with _nooracle (no oracle) or _anystep (success at any env step, per-episode oracle), or one from --budgets.")],
    seeds: Annotated[int, typer.Option("--seeds", min=1, max=10_000, help="Seeds 1..N.")] = 3,
    seed: Annotated[Optional[list[int]], typer.Option("--seed", help="Explicit seed (repeatable); overrides --seeds.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, max=100_000, help="Episodes per seed.")] = 10,
    noise_reps: Annotated[int, typer.Option(
        "--noise-reps", min=1, max=100,
        help="Plan each goal K times, each with its own planner noise seed (rep 0 is the usual one); the reps "
             "feed `mbq stats variance`.")] = 1,
    model: ModelOption = "default",
    goals: Annotated[
        str,
        typer.Option("--goals", help="Goal set, made with `mbq goals --name NAME`; only the default 'wall' is made "
                                     "here when missing (new seeds and episodes are added to an existing set)."),
    ] = "wall",
    budgets_file: Annotated[
        Optional[Path],
        typer.Option("--budgets", envvar="MBQ_BUDGETS", exists=True, dir_okay=False, help="TOML file of user budgets."),
    ] = None,
    threads: Annotated[
        Optional[int], typer.Option("--threads", min=1, max=256,
                                    help="torch CPU threads (default: torch's own choice; with --workers N: per worker, default 1).")
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", "-w", min=1, max=512,
                          help="Worker processes that plan the runs (one run per task, as `mbq study run`); this "
                               "process stays the only registry writer. 1 = plan in this process. The stored "
                               "outcomes do not depend on it.")
    ] = 1,
    device: DeviceOption = "auto",
    max_memory: MaxMemoryOption = None,
    precision: PrecisionOption = "fp32",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Plan every paired episode of (variant x seed) under a budget that is not yet in the registry.

    Episodes are committed as they finish: Ctrl-C or a crash loses at most the ones in flight, and
    rerunning the same command plans exactly the missing ones. A run another live process is planning
    is left to it (that process also plans the episodes asked for here); the command then says so and
    still exits 0, so check `mbq runs list` once that process is done.

    Before planning it prints a time estimate from this registry's measured seconds per episode
    (see mbq/estimate.py). With --workers N the runs are claimed together and planned in N
    processes; each run's episodes are committed when its worker returns them.
    """
    import mbq.api as api
    from mbq.commands.goals import seed_list
    from mbq.db import open_registry
    from mbq.device import parse_memory
    from mbq.execute import DEFAULT_GOAL_SET, check_goal_count

    b = _budget(budget, budgets_file)
    variant = with_precision(variant, precision)
    for v in variant:  # unknown names fail before anything is loaded or written
        check_variant_name(v)
    pick_device(device)
    limit = parse_memory(max_memory)
    seed_ids = seed_list(seeds, seed)
    check_goal_count(len(seed_ids), episodes)
    if goals != DEFAULT_GOAL_SET:
        _check_goal_set(db, goals, seed_ids, episodes)
    from mbq.estimate import estimate_cell

    summaries = []
    if Path(db).exists():
        with open_registry(db) as reg:  # writable: an old registry is migrated, as planning would
            summaries = reg.run_summaries()
    estimate = estimate_cell(summaries, b, budgets=_user_budgets(budgets_file))
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    # a terminal gets rich's bar; a file or a pipe a line every ~30 s (rich would print nothing until the end)
    with make_progress(*columns, console=console, transient=False) as progress:
        sink = _RichProgress(progress, estimate, workers, summaries, _user_budgets(budgets_file))
        res = api.plan(variant, b, seeds=seed_ids, episodes=episodes, model=model, goals=goals, noise_reps=noise_reps,
                       workers=workers, threads=threads, device=device, max_memory=limit, db=db, progress=sink)
    for note in res.notes:
        console.print(f"[dim]{note}[/]")
    for note in res.busy:
        console.print(f"[yellow]skipped {note}; that process also plans the episodes asked for here[/]")
    outcome, summaries = res, list(res.summaries)
    title = f"budget {b.name}: {plural(outcome.planned, 'episode')} planned now"
    if outcome.planned_for_others:
        title += (f" ({outcome.planned_for_others} of them because another process raised a run's episode "
                  "target while this one held it)")
    console.print(_summary_table(summaries, title=title))


def plan_estimate_line(est: Any, n_episodes: int, workers: int = 1) -> str:
    """'estimate: N episodes x s = total (...)', or the no-estimate line (see mbq.estimate)."""
    from mbq.estimate import NO_ESTIMATE, duration

    if est is None:
        return NO_ESTIMATE
    total = n_episodes * est.seconds_per_episode
    line = f"estimate: {plural(n_episodes, 'episode')} x {est.seconds_per_episode:.2f} s = {duration(total)}"
    if workers > 1:
        line += f" in one process; about {duration(total / workers)} over {workers} workers"
    return line + f" ({est.describe()})"


def _check_goal_set(db: Path, name: str, seeds: list[int], episodes: int) -> None:
    """A goal set other than the default must exist already: a typo must not make a new one."""
    from mbq.db import open_registry
    from mbq.errors import UnknownNameError

    names: list[str] = []
    if Path(db).exists():
        with open_registry(db, readonly=True) as reg:
            if reg.goal_set(name) is not None:
                return
            names = reg.goal_set_names()
    seeds_opt = f"--seeds {seeds[-1]}" if seeds == list(range(1, len(seeds) + 1)) else " ".join(f"--seed {s}" for s in seeds)
    raise UnknownNameError(
        "goal set", name, names,
        hint=f"make it with `mbq goals --name {name} {seeds_opt} --episodes {episodes}`; "
             "`mbq plan` makes only the default goal set 'wall' by itself",
    )


S_EP_NOTE = ("s/ep: planning seconds per episode, its share of the batch it was planned in (a variant's "
             "seeds are planned together, so the shares of a batch are alike)")


def _summary_table(summaries, title: str) -> Table:
    t = Table(title=title, caption="success: share of episodes; final dist: mean pixels to the goal; " + S_EP_NOTE)
    t.add_column("run", justify="right")
    t.add_column("variant", no_wrap=True)
    t.add_column("budget", no_wrap=True)
    t.add_column("goals", no_wrap=True)
    for col in ("seed", "state", "eps", "success", "final dist", "s/ep"):
        t.add_column(col, justify="left" if col == "state" else "right", no_wrap=True)
    for r in summaries:
        t.add_row(
            str(r.run.id), r.variant, r.budget, r.goal_set, str(r.run.seed) + (f" rep {r.run.noise_rep}" if r.run.noise_rep else ""),
            r.run.state, f"{r.n_done}/{r.run.n_episodes}",
            _fmt(r.success_rate), _fmt(r.mean_final_dist), _fmt(r.mean_wall_time_s),
        )
    if len(summaries) > 1:
        n = sum(r.n_done for r in summaries)
        ok = sum(r.n_success for r in summaries)
        t.add_row("", "all", "", "", "", "", str(n), _fmt(ok / n if n else None), "", "", style="bold")
    return t


@runs_app.command("list")
def runs_list(
    variant: Annotated[Optional[str], typer.Option("--variant", "-v", help="Only this variant (name, alias or hash).")] = None,
    budget: Annotated[Optional[str], typer.Option("--budget", "-b", help="Only this budget.")] = None,
    state: Annotated[Optional[RunState], typer.Option("--state", help="Only runs in this state.")] = None,
    as_json: JsonFlag = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the runs (variant x budget x seed cells) with their state and outcomes."""
    from mbq.db import open_registry

    from mbq.commands.common import check_filters

    with open_registry(db, readonly=True) as reg:
        check_filters(reg, variant=variant, budget=budget)  # unknown names list the valid ones
        rows = reg.run_summaries(variant=variant, budget=budget, state=state.value if state else None)
        goal_sets = [reg.goal_set(n) for n in reg.goal_set_names()] if not rows else []
    if as_json:
        emit_json({"registry": str(db), "runs": [_run_doc(r) for r in rows]})
        return
    if not rows:
        # the hint plans in this registry's world: its only goal set, and the budget asked for
        world = goal_sets[0].env if len(goal_sets) == 1 else "wall"
        hint = f"mbq plan --variant {variant or 'fp32'} --budget {budget or ('pusht_study' if world == 'pusht' else 'bA')}"
        if len(goal_sets) == 1 and goal_sets[0].name != "wall":
            hint += f" --goals {goal_sets[0].name}" + (" --model pusht" if world == "pusht" else "")
        console.print(f"no runs match; plan some with `{hint}`")
        return
    console.print(_summary_table(rows, title=f"{plural(len(rows), 'run')} in {db}"))


def _run_doc(r) -> dict:
    rr = r.run
    return {
        "id": rr.id, "variant": r.variant, "variant_hash": r.variant_hash, "aliases": list(r.aliases),
        "budget": r.budget, "budget_planner": r.budget_planner, "goal_set": r.goal_set, "model": r.model,
        "model_hash": r.model_hash, "seed": rr.seed,
        "noise_rep": rr.noise_rep,
        "state": rr.state, "episodes_done": r.n_done, "episodes_asked": rr.n_episodes, "successes": r.n_success,
        "success_rate": r.success_rate, "mean_final_dist": r.mean_final_dist,
        "mean_wall_time_s_batch_share": r.mean_wall_time_s, "attempt": rr.attempt, "code_version": rr.code_version,
        "started_at": rr.started_at, "finished_at": rr.finished_at, "pid": rr.pid, "host": rr.host, "note": rr.error,
        "machines": _machines(rr),
    }


def _machines(rr) -> list[dict]:
    from mbq.db import run_machines

    return run_machines(getattr(rr, "machine_json", None))


def _machine_lines(rr) -> list[str]:
    from mbq.kernels.machine import describe_machine, describe_threads

    ms = _machines(rr)
    if not ms:
        return ["machine: not recorded (planned before mbq recorded machines, or not planned yet)"]
    return [f"machine: {describe_machine(m)}, {describe_threads(m.get('threads'))}; kernel path {m.get('kernel_path') or '-'}"
            for m in ms]


def _episode_doc(e, sig: dict) -> dict:
    return {
        "episode": e.episode, "success": bool(e.success), "init_dist": e.init_dist, "final_dist": e.final_dist,
        "final_xy": None if e.final_x is None else [e.final_x, e.final_y],
        "final_state": json.loads(e.final_state_json) if e.final_state_json else None, "task": e.task,
        "mpc_iters": e.mpc_iters,
        "env_steps": e.env_steps, "wall_time_s_batch_share": e.wall_time_s, "forward_passes": e.forward_passes,
        "attempt": e.attempt, "created_at": e.created_at, "signals": dict(sorted(sig.items())),
    }


_RULE_WORDS = {"iteration_end": "at the end of each MPC iteration", "any_step": "at any env step"}


@runs_app.command("show")
def runs_show(
    run: Annotated[str, typer.Argument(help="Run id, or variant/budget/seed (e.g. fp32/bA/1).")],
    episode: Annotated[
        Optional[int], typer.Option("--episode", "-e", min=0, help="List this episode's executed steps instead.")
    ] = None,
    as_json: JsonFlag = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Show one run: what produced it, its state, every episode and its signals (or one episode's steps)."""
    from mbq.db import open_registry

    if episode is not None:
        _show_steps(db, run, episode, as_json)
        return

    with open_registry(db, readonly=True) as reg:
        r = reg.find_run(run)
        episodes = reg.episode_rows(r.run.id)
        run_signals = reg.run_signals(r.run.id)
    if as_json:
        emit_json({**_run_doc(r), "run_signals": dict(sorted(run_signals.items())),
                   "episodes": [_episode_doc(e, sig) for e, sig in episodes]})
        return
    rr = r.run
    aliases = f" (also: {', '.join(r.aliases)})" if r.aliases else ""
    lines = [
        f"run {rr.id}: {r.ref}{aliases}",
        f"variant hash {r.variant_hash}",
        f"model {r.model} ({r.model_hash[:16]}), goal set {r.goal_set}, seed {rr.seed}",
        f"budget {r.budget}: success judged {_RULE_WORDS.get(r.budget_rules.split('/')[0], '?')}, "
        f"oracle stop {r.budget_rules.split('/')[-1]} (rules {r.budget_rules}); planner {r.budget_planner}"
        + (f"; named {r.budget_renamed_from!r} before migration budget_rules" if r.budget_renamed_from else ""),
        f"state {rr.state}, attempt {rr.attempt}, episodes {r.n_done}/{rr.n_episodes}, success {_fmt(r.success_rate)}",
        f"started {rr.started_at or '-'}, finished {rr.finished_at or '-'}, code {rr.code_version or '-'}",
    ]
    lines += _machine_lines(rr)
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
    for col in ("episode", "success", "init dist", "final dist", "MPC iters", "env steps", "s (batch share)",
                "forward passes", *signal_names):
        t.add_column(col, justify="right")
    t.caption = ("s (batch share): this episode's share of the wall time of the batch it was planned in; "
                 "episodes that ran the same MPC iterations together get the same share")
    for e, sig in episodes:
        t.add_row(
            str(e.episode), "yes" if e.success else "no", _fmt(e.init_dist), _fmt(e.final_dist), str(e.mpc_iters),
            str(e.env_steps), _fmt(e.wall_time_s), f"{e.forward_passes:,}" if e.forward_passes is not None else "-",
            *(_fmt(sig.get(k), ".3f") for k in signal_names),
        )
    console.print(t)


def _show_steps(db: Path, run: str, episode: int, as_json: bool) -> None:
    """The executed steps of one stored episode, replayed from its start under the Wall rules."""
    import numpy as np

    from mbq.commands.common import stored_episode
    from mbq.env import distance, rollout_batch

    ep = stored_episode(db, run, episode)
    if ep.task != "wall":
        _show_task_steps(ep, as_json)
        return
    head = (f"run {ep.run_ref}, episode {episode}: {'success' if ep.success else 'no success'}; start "
            f"({ep.start[0]:.2f}, {ep.start[1]:.2f}), goal ({ep.goal[0]:.2f}, {ep.goal[1]:.2f}), layout "
            f"W={ep.layout['W']}, D={ep.layout['D']}")
    if ep.actions is None:
        if as_json:
            emit_json({"run": ep.run_ref, "episode": episode, "success": ep.success, "steps": None,
                       "actions": "not recorded", "final": ep.final})
            return
        console.print(head)
        fin = "-" if ep.final is None else f"({ep.final[0]:.2f}, {ep.final[1]:.2f})"
        console.print(f"steps: not recorded (stored before mbq kept each episode's actions); final position {fin}")
        return
    traj = rollout_batch(np.array(ep.start)[None], ep.actions[None], ep.layout["W"], ep.layout["D"])[0]
    goal = np.array(ep.goal)
    steps = [{"step": t + 1, "action": [float(a[0]), float(a[1])], "state": [float(x[0]), float(x[1])],
              "dist": float(distance(x, goal))} for t, (a, x) in enumerate(zip(ep.actions, traj[1:]))]
    if as_json:
        emit_json({"run": ep.run_ref, "episode": episode, "success": ep.success, "start": list(ep.start),
                   "goal": list(ep.goal), "layout": ep.layout, "steps": steps})
        return
    console.print(head)
    t = Table(caption="action: raw env action (the move proposed is 2 x action pixels); state after the step; "
                      "dist: pixels to the goal")
    for col in ("step", "ax", "ay", "x", "y", "dist"):
        t.add_column(col, justify="right")
    for s in steps:
        t.add_row(str(s["step"]), f"{s['action'][0]:+.3f}", f"{s['action'][1]:+.3f}", f"{s['state'][0]:.2f}",
                  f"{s['state'][1]:.2f}", f"{s['dist']:.2f}")
    console.print(t)
    if ep.final is not None and not np.allclose(traj[-1], ep.final, atol=1e-9):
        console.print(f"[yellow]note: the replay ends at ({traj[-1][0]:.2f}, {traj[-1][1]:.2f}), the stored final "
                      f"state is ({ep.final[0]:.2f}, {ep.final[1]:.2f})[/]")


def _show_task_steps(ep, as_json: bool) -> None:
    """The executed steps of a stored episode of any world, replayed from its start through its Task."""
    import numpy as np

    from mbq.env import get_task

    task = get_task(ep.task)
    names = list(task.state_names)
    head = (f"run {ep.run_ref}, episode {ep.episode} ({ep.task}): {'success' if ep.success else 'no success'} as "
            f"stored; start {_vec(ep.start)}, goal {_vec(ep.goal)}")
    if ep.actions is None:
        if as_json:
            emit_json({"run": ep.run_ref, "episode": ep.episode, "task": ep.task, "success": ep.success,
                       "steps": None, "actions": "not recorded", "final": ep.final})
            return
        console.print(head)
        console.print(f"steps: not recorded; final state {_vec(ep.final) if ep.final else '-'}")
        return
    goal = np.array(ep.goal, dtype=np.float64)
    sim = task.simulate(np.array(ep.start, dtype=np.float64)[None], task.parse_params(ep.layout or None) if ep.layout else None)
    steps = []
    for t, a in enumerate(ep.actions):
        x = np.asarray(sim.step(np.asarray(a, dtype=np.float64)[None]), dtype=np.float64)[0]
        steps.append({"step": t + 1, "action": [float(v) for v in a], "state": [float(v) for v in x],
                      "dist": float(task.distance(x, goal))})
    if as_json:
        emit_json({"run": ep.run_ref, "episode": ep.episode, "task": ep.task, "success": ep.success,
                   "start": list(ep.start), "goal": list(ep.goal), "layout": ep.layout, "state_names": names,
                   "steps": steps, "final": list(ep.final) if ep.final else None})
        return
    console.print(head)
    t = Table(caption=f"action: raw env action; state after the step ({', '.join(names)}); dist: the task's "
                      "distance to the goal")
    for col in ("step", "action", "state", "dist"):
        t.add_column(col, justify="right")
    for st in steps:
        t.add_row(str(st["step"]), _vec(st["action"], "+.3f"), _vec(st["state"]), f"{st['dist']:.2f}")
    console.print(t)
    if ep.final is not None and steps and not np.allclose(steps[-1]["state"], ep.final, atol=1e-9):
        console.print(f"[yellow]note: the replay ends at {_vec(steps[-1]['state'])}, the stored final state is "
                      f"{_vec(ep.final)}[/]")


def _vec(v, spec: str = ".2f") -> str:
    return "(" + ", ".join(format(float(x), spec) for x in v) + ")"


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("plan")(plan)
    app.add_typer(runs_app)


__all__ = ["plan", "register", "runs_app"]
