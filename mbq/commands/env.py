"""`mbq env render` (a PNG of a start/goal pair and a trajectory), `mbq data wall` and `mbq data pusht` (datasets).

The core (mbq.env) is imported inside the commands so that `mbq --help` stays fast; matplotlib is
used here only, never by the core.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from mbq.commands.common import DEFAULT_DB, DbOption, check_writable_file, console, make_progress
from mbq.errors import InputError

env_app = typer.Typer(name="env", help="Look at the environments (Wall, PushT).", no_args_is_help=True)
data_app = typer.Typer(name="data", help="Generate training data.", no_args_is_help=True)


def parse_point(text: str, option: str) -> tuple[float, float]:
    """"X,Y" -> (x, y) floats; InputError naming the option otherwise."""
    parts = text.replace(" ", "").split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"{option} takes two numbers X,Y (e.g. {option} 12.5,30), got {text!r}") from None
    return x, y


def read_actions(path: Path) -> list[tuple[float, float]]:
    """A JSON list of [ax, ay] pairs (or {"actions": [...]}) -> list of pairs; InputError otherwise."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"cannot read actions from {path}: {e}") from None
    if isinstance(data, dict):
        data = data.get("actions")
    if not isinstance(data, list):
        raise InputError(f"{path} must hold a JSON list of [ax, ay] pairs (or {{\"actions\": [...]}})")
    out = []
    for i, a in enumerate(data):
        ok = isinstance(a, list) and len(a) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a)
        if not ok:
            raise InputError(f"{path}: action {i} must be a pair of numbers [ax, ay], got {a!r}")
        out.append((float(a[0]), float(a[1])))
    return out


@env_app.command("render")
def render(
    start: Annotated[Optional[str], typer.Option("--start", help="Start state: X,Y canvas pixels (Wall); PushT: agent x,y, block x,y, angle[, vx, vy] (not with --run).")] = None,
    goal: Annotated[Optional[str], typer.Option("--goal", help="Goal state, in the form of --start (not with --run).")] = None,
    layout: Annotated[Optional[str], typer.Option("--layout", help="Wall layout W,D (default 32,30).")] = None,
    img_size: Annotated[Optional[int], typer.Option("--img-size", min=8, max=512, help="Side of the model's view (default: Wall 32, PushT 64).")] = None,
    actions: Annotated[
        Optional[Path],
        typer.Option("--actions", exists=True, dir_okay=False,
                     help="JSON file: a list of [ax, ay] raw env actions (one per env step; Wall: each proposes a move "
                          "of 2 x action canvas pixels before the wall rules; PushT: relative targets in units of 100 px), "
                          "executed from the start."),
    ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", dir_okay=False, help="PNG file to write (default ENV.png; with --run, the run's world: wall.png or pusht.png).")] = None,
    run: Annotated[
        Optional[str], typer.Option("--run", help="Draw a stored episode of this run (id or variant/budget/seed).")
    ] = None,
    episode: Annotated[Optional[int], typer.Option("--episode", "-e", min=0, help="The episode of --run.")] = None,
    db: DbOption = DEFAULT_DB,
    env: Annotated[str, typer.Option("--env", help="Environment: 'wall' or 'pusht'.")] = "wall",
) -> None:
    """Write a PNG of the world: the canvas with start, goal and trajectory, and the model's views.

    Either --start and --goal (and --actions to execute), or --run and --episode for a stored episode
    (its start, goal, layout and executed actions; failures included).
    """
    import numpy as np

    from mbq.env import CANVAS, Layout, check_states, distance, render_batch, rollout_batch
    from mbq.errors import UnknownNameError

    if env not in ("wall", "pusht"):
        raise UnknownNameError("env", env, ["pusht", "wall"])
    out_given = out is not None
    out = out if out is not None else Path(f"{env}.png")
    if env == "pusht":
        if layout is not None:
            raise InputError("PushT has no layout; drop --layout")
        if run is not None or episode is not None:
            raise InputError("--run draws a stored episode in the world it was planned in: drop --env")
        if start is None or goal is None:
            raise InputError("give --start and --goal (5 or 7 numbers each) for PushT")
        _render_pusht(start, goal, img_size or 64, actions, out)
        return

    check_writable_file(out)
    stored_final, not_recorded = None, False
    if run is not None or episode is not None:
        if run is None or episode is None:
            raise InputError("--run and --episode go together (e.g. --run 3 --episode 0)")
        if start is not None or goal is not None or actions is not None or layout is not None:
            raise InputError("--run draws a stored episode: drop --start, --goal, --layout and --actions")
        from mbq.commands.common import stored_episode

        ep = stored_episode(db, run, episode)
        if not out_given and ep.task != env:  # the default file is named after the run's own world
            out = Path(f"{ep.task}.png")
            check_writable_file(out)
        if ep.task == "pusht":
            _draw_pusht(np.array(ep.start, dtype=np.float64), np.array(ep.goal, dtype=np.float64),
                        [] if ep.actions is None else [tuple(a) for a in ep.actions], img_size or 64, out, stored=ep)
            return
        if ep.task != "wall":
            raise InputError(f"run {ep.run_ref} was planned in world {ep.task!r}; `mbq env render` draws the Wall and PushT")
        lay = Layout.parse(f"{ep.layout['W']},{ep.layout['D']}")
        s, g = np.array(ep.start, dtype=np.float64), np.array(ep.goal, dtype=np.float64)
        if ep.actions is None:  # stored before mbq kept actions: at most the final position is known
            acts, stored_final, not_recorded = [], ep.final, True
        else:
            acts = [tuple(a) for a in ep.actions]
    else:
        if start is None or goal is None:
            raise InputError("give --start X,Y and --goal X,Y, or --run R --episode E for a stored episode")
        lay = Layout.parse(layout)
        s = check_states(parse_point(start, "--start"), lay)
        g = check_states(parse_point(goal, "--goal"), lay)
        acts = read_actions(actions) if actions is not None else []
    img_size = img_size or 32
    traj = rollout_batch(s[None], np.array(acts, dtype=np.float64).reshape(1, -1, 2), lay.wall_x, lay.door_y)[0]
    final = traj[-1] if stored_final is None else np.array(stored_final, dtype=np.float64)
    canvas = render_batch(final[None], CANVAS, lay.wall_x, lay.door_y)[0]
    views = render_batch(np.stack([s, g, final]), img_size, lay.wall_x, lay.door_y)
    d_final = float(distance(final, g))
    _figure(canvas, views, traj, g, lay, img_size, d_final, bool(acts) or stored_final is not None, out,
            final_only=stored_final)
    msg = f"wrote {out}: start ({s[0]:.2f}, {s[1]:.2f}), goal ({g[0]:.2f}, {g[1]:.2f}), distance {float(distance(s, g)):.2f}"
    if not_recorded:
        msg += "; actions not recorded (episode stored before mbq kept them): "
        msg += ("no final position stored either" if stored_final is None else
                f"final position only, ({final[0]:.2f}, {final[1]:.2f}), distance {d_final:.2f}")
        msg += f", {'success' if ep.success else 'no success'} as stored"
    if acts:
        verdict = ("success" if d_final < 4.5 else "no success") if run is None else (
            f"{'success' if ep.success else 'no success'} as stored (judged by the run's budget)")
        msg += f"; after {len(acts)} actions at ({final[0]:.2f}, {final[1]:.2f}), distance {d_final:.2f}, {verdict}"
    console.print(msg, highlight=False, soft_wrap=True)


def _parse_pusht_state(text: str, option: str):
    import numpy as np

    from mbq.env.pusht import check_states

    try:
        vals = [float(p) for p in text.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (5, 7):
        raise InputError(
            f"{option} takes a PushT state: agent x,y, block x,y, angle[, agent vx, vy] (5 or 7 numbers), got {text!r}"
        )
    return check_states(np.array(vals + [0.0, 0.0] if len(vals) == 5 else vals))


def _render_pusht(start: str, goal: str, img_size: int, actions: Optional[Path], out: Path) -> None:
    """`mbq env render --env pusht`: the 512-px world with the agent's and the block's paths."""
    import numpy as np

    from mbq.env import pusht

    s = _parse_pusht_state(start, "--start")
    g = _parse_pusht_state(goal, "--goal")
    acts = read_actions(actions) if actions is not None else []
    check_writable_file(out)
    _draw_pusht(s, g, acts, img_size, out)


def _draw_pusht(s, g, acts, img_size: int, out: Path, stored=None) -> None:
    """The PushT figure of start s, goal g (7-number states) and the trajectory of `acts` replayed from s;
    stored: a StoredEpisode (`--run`), whose stored final state and success are shown as stored."""
    import numpy as np

    from mbq.env import pusht

    traj = pusht.rollout_batch(s[None], np.array(acts, dtype=np.float64).reshape(1, -1, 2))[0].astype(np.float64)
    final = traj[-1]
    if stored is not None and stored.final is not None and len(stored.final) == len(final):
        final = np.array(stored.final, dtype=np.float64)  # what the planner's worlds reached, as stored
    canvas = pusht.render_batch(final[None], 256)[0]
    views = pusht.render_batch(np.stack([traj[0], g, final]), img_size)
    ok = bool(pusht.is_success(final, g)) if stored is None else stored.success

    from matplotlib.patches import Polygon

    from mbq.report.palette import subplots  # its own Agg canvas: the process's backend is left alone

    n_views = 3 if acts else 2
    fig, axes = subplots(
        1, 1 + n_views, figsize=(4.2 + 2.6 * n_views, 4.9), gridspec_kw={"width_ratios": [1.6] + [1] * n_views},
        layout="constrained",
    )
    ax = axes[0]
    ax.imshow(canvas, extent=(0, 512, 512, 0))
    if len(traj) > 1:
        ax.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue", lw=1.2, marker=".", ms=3, label="agent")
        ax.plot(traj[:, 2], traj[:, 3], "-", color="tab:gray", lw=1.2, marker=".", ms=3, label="block origin")
    ax.plot(*traj[0, :2], "o", mfc="none", mec="tab:red", ms=10, mew=1.5, label="agent start")
    ax.plot(*g[:2], "x", color="tab:green", ms=10, mew=2.5, label="agent goal")
    gx, gy = pusht.block_polygons(g[2], g[3], g[4])[0], pusht.block_polygons(g[2], g[3], g[4])[1]
    for poly in (gx, gy):
        ax.add_patch(Polygon(poly, closed=True, fill=False, ec="tab:green", ls="--", lw=1.2))
    title = "PushT world 512x512 (goal block dashed)"
    if acts:
        title += f"\n{len(acts)} steps, state_dist {float(pusht.state_dist(final, g)):.1f}, {'success' if ok else 'no success'}"
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.9)
    for a, img, name in zip(axes[1:], views, ["start", "goal", "final"][:n_views]):
        a.imshow(img, interpolation="nearest")
        a.set_title(f"{name}, as the model sees it ({img_size}x{img_size})", fontsize=8)
        a.set_xticks([])
        a.set_yticks([])
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    msg = f"wrote {out}: PushT start {_state(traj[0])}, goal {_state(g)}"
    if stored is not None:
        msg = f"wrote {out}: run {stored.run_ref} episode {stored.episode}, PushT start {_state(s)}, goal {_state(g)}"
        if stored.final is not None:
            msg += f"; final state {_state(final)} as stored, state_dist {float(pusht.state_dist(final, g)):.2f}"
        if stored.actions is None:
            msg += "; actions not recorded"
        elif stored.final is not None:
            same = np.array_equal(traj[-1], final) if len(traj) > 1 else True
            msg += f"; {len(acts)} stored actions replayed from the start {'reach it' if same else 'end elsewhere (replay differs)'}"
        msg += f", {'success' if ok else 'no success'} as stored (judged by the run's budget)"
    elif acts:
        msg += f"; after {len(acts)} actions {_state(final)}, {'success' if ok else 'no success'}"
    console.print(msg, highlight=False, soft_wrap=True)


def _state(v) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")"


def _figure(canvas, views, traj, goal, lay, img_size: int, d_final: float, with_actions: bool, out: Path,
            final_only=None) -> None:
    from matplotlib.patches import Circle

    from mbq.report.palette import subplots  # its own Agg canvas: the process's backend is left alone

    n_views = 3 if with_actions else 2
    fig, axes = subplots(
        1, 1 + n_views, figsize=(4.2 + 2.6 * n_views, 4.9), gridspec_kw={"width_ratios": [1.6] + [1] * n_views},
        layout="constrained",
    )
    ax = axes[0]
    ax.imshow(canvas, interpolation="nearest", extent=(-0.5, 64.5, 64.5, -0.5))
    if len(traj) > 1:
        ax.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue", lw=1.2, marker=".", ms=3, label="trajectory")
    ax.plot(*traj[0], "o", mfc="none", mec="tab:red", ms=10, mew=1.5, label="start")
    ax.plot(*goal, "x", color="tab:green", ms=10, mew=2.5, label="goal")
    if final_only is not None:
        ax.plot(*final_only, "s", mfc="none", mec="tab:blue", ms=8, mew=1.5, label="final (actions not recorded)")
    ax.add_patch(Circle(tuple(goal), 4.5, fill=False, ec="tab:green", ls="--", lw=1))
    title = f"world 65x65, W={lay.wall_x}, D={lay.door_y}"
    if final_only is not None:
        title += f"\nsteps not recorded, final distance {d_final:.2f}"
    elif with_actions:
        title += f"\n{len(traj) - 1} steps, final distance {d_final:.2f}"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (column)")
    ax.set_ylabel("y (row)")
    ax.legend(loc="lower left", fontsize=7, framealpha=0.9)
    names = ["start", "goal", "final"][:n_views]
    for a, img, name in zip(axes[1:], views, names):
        a.imshow(img, interpolation="nearest")
        a.set_title(f"{name}, as the model sees it ({img_size}x{img_size})", fontsize=8)
        a.set_xticks([])
        a.set_yticks([])
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


@data_app.command("wall")
def data_wall(
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, max=1_000_000, help="Number of episodes.")] = 1920,
    length: Annotated[int, typer.Option("--length", "-T", min=1, max=10_000, help="Actions per episode (T + 1 frames).")] = 16,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the whole dataset.")] = 0,
    out: Annotated[Path, typer.Option("--out", "-o", dir_okay=False, help="safetensors file to write.")] = Path(
        "wall-data.safetensors"
    ),
    img_size: Annotated[int, typer.Option("--img-size", min=8, max=512, help="Image side.")] = 32,
    door_share: Annotated[
        float, typer.Option("--door-share", min=0.0, max=1.0, help="Share of episodes built to pass through the door.")
    ] = 0.3,
    random_layout: Annotated[
        bool, typer.Option("--random-layout", help="A random layout per episode (W in [20,45), D in [10,55)).")
    ] = False,
) -> None:
    """Generate random-walk (and door-passing) Wall trajectories with images and statistics."""
    from mbq.env.data import generate_dataset, save_dataset

    check_writable_file(out)
    frames = episodes * (length + 1)
    est = frames * img_size * img_size * 3
    if est > 8 * 2**30:
        raise InputError(f"{episodes} x {length + 1} frames at {img_size}px would need {est / 2**30:.1f} GiB; ask for fewer")
    t0 = time.perf_counter()
    columns = (
        TextColumn("{task.description:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    )
    with make_progress(*columns, console=console, transient=False) as progress:
        tasks: dict[str, int] = {}

        def report(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=total)
            progress.update(tasks[stage], completed=done)

        ds = generate_dataset(
            episodes, length, seed, img_size=img_size, door_share=door_share, random_layout=random_layout, progress=report
        )
        digest = save_dataset(ds, out)
    m, st = ds.meta, ds.stats
    console.print(
        f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB) in {time.perf_counter() - t0:.1f} s: {episodes} episodes x "
        f"{length + 1} frames at {img_size}x{img_size}, layout {m['layout']}\n"
        f"door episodes {m['door_episodes']} (crossing {m['door_crossed']}); episodes visiting both rooms {m['crossed']}\n"
        f"action mean {_pair(st.action_mean)} std {_pair(st.action_std)}; "
        f"proprio mean {_pair(st.proprio_mean)} std {_pair(st.proprio_std)}\n"
        f"content hash {digest}",
        highlight=False,
        soft_wrap=True,
    )


@data_app.command("pusht")
def data_pusht(
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, max=1_000_000, help="Number of episodes.")] = 400,
    length: Annotated[int, typer.Option("--length", "-T", min=1, max=10_000, help="Actions per episode (T + 1 frames).")] = 50,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the whole dataset.")] = 0,
    out: Annotated[Path, typer.Option("--out", "-o", dir_okay=False, help="safetensors file to write.")] = Path(
        "pusht-data.safetensors"
    ),
    img_size: Annotated[int, typer.Option("--img-size", min=8, max=512, help="Image side.")] = 64,
    scripted_share: Annotated[
        float,
        typer.Option("--scripted-share", min=0.0, max=1.0, help="Share of episodes from the scripted pushing policy (the rest: random actions)."),
    ] = 0.7,
    workers: Annotated[
        Optional[int],
        typer.Option("--workers", min=1, help="Processes that render the frames (default: one per CPU core); the data is the same for any number."),
    ] = None,
    burst_share: Annotated[
        float,
        typer.Option(
            "--burst-share", min=0.0, max=1.0,
            help="Share of the scripted policy's contacts followed by a burst of random actions instead of a push "
            "(glancing and sliding contacts like the planner's samples; 0 gives earlier versions' data).",
        ),
    ] = 0.0,
) -> None:
    """Generate PushT trajectories (random actions and a scripted policy that pushes the block) with images and statistics."""
    from mbq.env.pusht_data import generate_dataset, save_dataset

    frames = episodes * (length + 1)
    est = frames * img_size * img_size * 3
    if est > 8 * 2**30:
        raise InputError(f"{episodes} x {length + 1} frames at {img_size}px would need {est / 2**30:.1f} GiB; ask for fewer")
    check_writable_file(out)
    t0 = time.perf_counter()
    columns = (
        TextColumn("{task.description:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    )
    with make_progress(*columns, console=console, transient=False) as progress:
        tasks: dict[str, int] = {}

        def report(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=total)
            progress.update(tasks[stage], completed=done)

        ds = generate_dataset(
            episodes, length, seed, img_size=img_size, scripted_share=scripted_share, progress=report,
            workers=workers or os.cpu_count() or 1, burst_share=burst_share,
        )
        digest = save_dataset(ds, out)
    m, st = ds.meta, ds.stats
    n_s, n_r = int(m["scripted"]), episodes - int(m["scripted"])
    console.print(
        f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB) in {time.perf_counter() - t0:.1f} s: {episodes} episodes x "
        f"{length + 1} frames at {img_size}x{img_size} (pymunk {m['pymunk_version']})\n"
        f"episodes that move the block: {int(m['moved'])}/{episodes} ({int(m['moved']) / episodes:.0%}); scripted "
        f"{m['moved_scripted']}/{n_s}, random {m['moved_random']}/{n_r}\n"
        f"action mean {_pair(st.action_mean)} std {_pair(st.action_std)} (units of 100 px)\n"
        f"proprio mean {_pair(st.proprio_mean)} std {_pair(st.proprio_std)}\n"
        f"state mean {_pair(st.state_mean)} std {_pair(st.state_std)}\n"
        f"content hash {digest}",
        highlight=False,
        soft_wrap=True,
    )


def _pair(v) -> str:
    return "(" + ", ".join(f"{float(x):.4g}" for x in v) + ")"


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.add_typer(env_app)
    app.add_typer(data_app)


__all__ = ["data_app", "env_app", "parse_point", "read_actions", "register"]
