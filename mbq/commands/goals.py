"""`mbq goals`: store the explicit start and goal states every variant and budget is planned on."""

from __future__ import annotations

from collections import defaultdict
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, JsonFlag, console, emit_json, plural

goals_app = typer.Typer(
    name="goals",
    help="Make the paired goals (start and goal states per seed and episode) and list them.",
    invoke_without_command=True,
    no_args_is_help=False,
)

SeedsOption = Annotated[
    int, typer.Option("--seeds", min=1, max=10_000, help="Seeds 1..N (each seed has its own episodes).")
]
EpisodesOption = Annotated[int, typer.Option("--episodes", "-n", min=1, max=100_000, help="Episodes per seed.")]
NameOption = Annotated[str, typer.Option("--name", help="Goal set name.")]
NewNameOption = Annotated[
    Optional[str],
    typer.Option("--name", help="Goal set name (default: the env's name, 'wall', or wall-W<W>-D<D> with --layout)."),
]


def seed_list(seeds: int | None, seed: list[int] | None, default: int = 3) -> list[int]:
    """--seed N (repeatable) wins over --seeds N (= 1..N)."""
    if seed:
        bad = [s for s in seed if s < 0]
        if bad:
            raise typer.BadParameter(f"seeds must be >= 0, got {bad[0]}", param_hint="--seed")
        return sorted(set(seed))
    return list(range(1, (seeds or default) + 1))


@goals_app.callback()
def goals(
    ctx: typer.Context,
    env: Annotated[str, typer.Option("--env", help="Environment: 'wall' or 'pusht'.")] = "wall",
    seeds: SeedsOption = 3,
    seed: Annotated[Optional[list[int]], typer.Option("--seed", help="Explicit seed (repeatable); overrides --seeds.")] = None,
    episodes: EpisodesOption = 10,
    name: NewNameOption = None,
    layout: Annotated[
        Optional[str], typer.Option("--layout", help="Wall layout W,D for a new goal set (default: the fixed 32,30).")
    ] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Store start and goal states for seeds x episodes (idempotent; more episodes append)."""
    if ctx.invoked_subcommand is not None:
        return
    from mbq.db import open_registry
    from mbq.errors import InputError, UnknownNameError
    from mbq.env import task_names
    from mbq.execute import GOAL_CHUNK, check_goal_count, ensure_goals, layout_dict

    if env not in task_names():
        raise UnknownNameError("env", env, task_names())
    if env == "pusht" and layout is not None:
        raise typer.BadParameter("PushT has no layout", param_hint="--layout")
    if name is not None and not name.strip():
        raise InputError("--name must not be empty; leave it out for the default goal set name")
    if name is None and env == "pusht":
        name = env
    if name is None:
        lay = layout_dict(layout)
        name = env if lay == layout_dict(None) else f"{env}-W{lay['W']}-D{lay['D']}"
    seed_ids = seed_list(seeds, seed)
    check_goal_count(len(seed_ids), episodes)  # before the registry is opened (or made)
    with open_registry(db) as reg:
        with Progress(TextColumn("drawing goals"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console, transient=True) as bar:
            task = None

            def report(done: int, total: int) -> None:
                nonlocal task
                if total > GOAL_CHUNK:  # only long work gets a bar
                    if task is None:
                        task = bar.add_task("goals", total=total)
                    bar.update(task, completed=done)

            added, existing = ensure_goals(reg, name, seed_ids, episodes, env=env, layout=layout, progress=report)
        n_total = len(reg.goals(name))
    console.print(
        f"goal set [bold]{name}[/]: {added:,} new, {existing:,} already stored "
        f"(seeds {_ranges(seed_ids)}, episodes 0..{episodes - 1}); {plural(n_total, 'goal')} in {db}"
    )


@goals_app.command("show")
def show(
    name: NameOption = "wall",
    seed: Annotated[Optional[list[int]], typer.Option("--seed", help="Only this seed (repeatable).")] = None,
    as_json: JsonFlag = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List a goal set's start and goal states with their start-goal distances."""
    from mbq.db import open_registry
    from mbq.execute import goal_states

    with open_registry(db, readonly=True) as reg:
        gs = reg.goal_set(name)
        rows = reg.goals(name, seeds=seed or None)
    layout = gs.layout if gs else {}
    if as_json:
        emit_json({
            "name": name, "env": gs.env if gs else None, "layout": layout, "sampler": gs.sampler if gs else None,
            "goals": [{"seed": g.seed, "episode": g.episode, "start": list(goal_states(g)[0]),
                       "goal": list(goal_states(g)[1]), "init_dist": g.init_dist} for g in rows],
        })
        return
    full = gs is not None and gs.env != "wall"
    t = Table(title=f"goal set {name} (env {gs.env if gs else '?'}" + (")" if full else f", layout {layout})"))
    cols = ("start state", "goal state") if full else ("start (x, y)", "goal (x, y)")
    for col in ("seed", "episode", *cols, "start-goal dist"):
        t.add_column(col, justify="right")
    per_seed: dict[int, list[float]] = defaultdict(list)

    def state(full_state: tuple[float, ...] | None, x: float, y: float) -> str:
        vals = full_state if full_state is not None else (x, y)
        return "(" + ", ".join(f"{v:.2f}" for v in vals) + ")"

    for g in rows:
        t.add_row(
            str(g.seed), str(g.episode), state(g.start_state, g.start_x, g.start_y), state(g.goal_state, g.goal_x, g.goal_y),
            f"{g.init_dist:.2f}",
        )
        per_seed[g.seed].append(g.init_dist)
    console.print(t)
    for s, d in sorted(per_seed.items()):
        console.print(f"seed {s}: {len(d)} episodes, mean start-goal distance {sum(d) / len(d):.2f}" + ("" if full else " px"))


def _ranges(xs: list[int]) -> str:
    if xs and xs == list(range(xs[0], xs[-1] + 1)) and len(xs) > 2:
        return f"{xs[0]}..{xs[-1]}"
    return ", ".join(map(str, xs))


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.add_typer(goals_app)


__all__ = ["goals_app", "register", "seed_list"]
