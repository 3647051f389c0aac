"""Orchestration between the registry and the core: goals, and planning the episodes not yet stored.

`mbq goals` and `mbq plan` call into here; so will a later `mbq study` with workers. The work is split
in three separable steps, so that workers can compute while the parent process stays the only writer:

1. `prepare_plan` (parent, writes): resolve the model, variants and budget (all checked before anything
   is written), record them, make missing goals, recover runs left `running` by dead processes, create
   the runs, and list the `EpisodeTask`s not yet stored, grouped per variant (`VariantWork`);
2. `compute_episodes` (pure, any process): plan a list of tasks with `mbq.plan.plan_episodes` on a
   model built once for the variant, handing each finished `EpisodeResult` to a callback;
3. `commit_episode` (parent, writes): store one result under its natural key (run, episode).

`plan_cells` runs the three in one process: it claims a variant's runs just before planning them
(state `running`, heartbeat every `HEARTBEAT_S` from a background thread; a run another live process
holds is left to it, so concurrent sweeps share the work), commits every episode as soon as the planner finishes it,
and closes each run as `done` (all its episodes stored) or back to `pending`. On Ctrl-C the runs it
holds go back to `pending` and `Interrupted` is raised: what finished is committed, and the same
command resumes with exactly the missing episodes.

Goals: for goal set G, seed s and episode e the start and goal states are drawn by
`mbq.env.sample_start_goal(np.random.default_rng([s, e]), layout)`, a generator keyed by
(seed, episode) only, so a goal never depends on how many episodes were asked for or in which order,
and asking for more episodes later appends without touching the stored ones. The stored states, not
the formula, are what planning uses.

The core packages (env, model, quant, plan) are imported inside the functions that need them, so the
registry-only commands (`mbq runs list`, `mbq goals show`) start without loading torch models.
"""

from __future__ import annotations

import copy
import json
import os
import socket
import subprocess
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol, Sequence

import numpy as np

from mbq import __version__, interrupt
from mbq.db import DuplicateError, GoalRow, Registry
from mbq.errors import InputError, Interrupted, RegistryError, UnknownNameError

DEFAULT_GOAL_SET = "wall"
GOAL_SAMPLER = "mbq.env.sample_start_goal(numpy.random.default_rng([seed, episode]), layout)"
PUSHT_GOAL_SAMPLER = "mbq.env.pusht_data.draw_goal(seed, episode): 25 steps along a held-out scripted trajectory"
GOAL_ENVS = ("pusht", "wall")
HEARTBEAT_S = 20.0  # how often a running process refreshes its runs' heartbeat
GRACE_S = 300.0  # a `running` run whose heartbeat is older than this is taken as abandoned
MAX_GOALS = 100_000  # goals per request (seeds x episodes); the paper's study needs about 1,000
GOAL_CHUNK = 2_000  # goals drawn and committed together (progress is reported per chunk)
MAX_BATCH = 64  # episodes per planner call (all their samples go through the model together)


# ----------------------------------------------------------------------------------------------------
# provenance
# ----------------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def code_version() -> str:
    """'mbq <version>' plus the git commit of the source tree when it is a checkout ('+dirty' if modified)."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return f"mbq {__version__}"
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", "mbq"],
            capture_output=True, text=True, timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return f"mbq {__version__}"
    return f"mbq {__version__} ({commit}{'+dirty' if dirty else ''})" if commit else f"mbq {__version__}"


# ----------------------------------------------------------------------------------------------------
# goals
# ----------------------------------------------------------------------------------------------------


def layout_dict(layout: Any = None) -> dict[str, int]:
    """A layout as stored with a goal set, {"W": wall_x, "D": door_y}; None = the fixed Wall layout."""
    from mbq.env import Layout

    return Layout.parse(layout).as_dict()


def draw_goals(seeds: Iterable[int], episodes: Iterable[int], layout: Any = None) -> list[dict[str, Any]]:
    """Start and goal states for every (seed, episode): see the module docstring for the keying.

    layout: anything `mbq.env.Layout.parse` takes (None = the fixed layout).
    Returns dicts with seed, episode, start_x, start_y, goal_x, goal_y, layout, init_dist.
    """
    from mbq.env import Layout, sample_start_goal

    lay = Layout.parse(layout)
    stored = lay.as_dict()
    out = []
    for s in seeds:
        for e in episodes:
            if s < 0 or e < 0:
                raise InputError(f"seeds and episodes must be >= 0 (got seed {s}, episode {e})")
            start, goal = sample_start_goal(np.random.default_rng([s, e]), lay)
            start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
            out.append(
                dict(
                    seed=int(s),
                    episode=int(e),
                    start_x=float(start[0]),
                    start_y=float(start[1]),
                    goal_x=float(goal[0]),
                    goal_y=float(goal[1]),
                    layout=stored,
                    init_dist=float(np.linalg.norm(goal - start)),
                )
            )
    return out


def draw_pusht_goals(seeds: Iterable[int], episodes: Iterable[int]) -> list[dict[str, Any]]:
    """PushT start and goal states for every (seed, episode) (mbq.env.pusht_data.draw_goal).

    Returns dicts as `draw_goals` does, with start_x, start_y, goal_x, goal_y = the agent's position,
    the full 7-number states as start_state and goal_state, layout {} and init_dist = the 7-number
    state distance (the original's state_dist).
    """
    from mbq.env.pusht import state_dist
    from mbq.env.pusht_data import draw_goal

    out = []
    for s in seeds:
        for e in episodes:
            g = draw_goal(int(s), int(e))
            start, goal = g["start"], g["goal"]
            out.append(
                dict(
                    seed=int(s), episode=int(e), start_x=float(start[0]), start_y=float(start[1]),
                    goal_x=float(goal[0]), goal_y=float(goal[1]), layout={}, init_dist=float(state_dist(start, goal)),
                    start_state=[float(v) for v in start], goal_state=[float(v) for v in goal],
                )
            )
    return out


def ensure_goals(
    reg: Registry,
    name: str,
    seeds: Sequence[int],
    n_episodes: int,
    env: str = "wall",
    layout: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[int, int]:
    """Make sure goal set `name` has episodes 0..n_episodes-1 for every seed; returns (added, existing).

    A new Wall goal set takes `layout` (default: the fixed Wall layout); an existing one keeps its own.
    PushT goal sets have no layout.
    At most MAX_GOALS goals per request (seeds x episodes), so a typo cannot fill the disk. New goals
    are drawn and committed in chunks of GOAL_CHUNK, each chunk reported as progress(done, total).
    """
    if env not in GOAL_ENVS:
        raise UnknownNameError("env", env, list(GOAL_ENVS))
    if n_episodes < 1:
        raise InputError(f"--episodes must be at least 1 (got {n_episodes})")
    check_goal_count(len(seeds), n_episodes)
    known = reg.goal_set(name)
    if known is not None and known.env != env:
        raise InputError(
            f"goal set {name!r} holds {known.env} goals, not {env} ones"
            + ("; `mbq plan` and `mbq study run` plan Wall goal sets only so far" if env == "wall" else "")
        )
    if env == "pusht":
        if layout is not None:
            raise InputError("PushT has no layout; drop --layout")
        gs = reg.goal_set(name)
        have = {(g.seed, g.episode) for g in reg.goals(name)} if gs is not None else set()
        missing = [(s, e) for s in seeds for e in range(n_episodes) if (s, e) not in have]
        added = 0
        if progress is not None:
            progress(0, len(missing))
        for i in range(0, max(len(missing), 1), GOAL_CHUNK):
            chunk = missing[i : i + GOAL_CHUNK]
            n, _ = reg.add_goals(name, env, {}, PUSHT_GOAL_SAMPLER, [g for s, e in chunk for g in draw_pusht_goals([s], [e])])
            added += n
            if progress is not None:
                progress(i + len(chunk), len(missing))
        return added, len(seeds) * n_episodes - added
    gs = reg.goal_set(name)
    if gs is not None:
        stored = json.loads(gs.layout_json)
        if layout is not None and layout_dict(layout) != stored:
            raise InputError(
                f"goal set {name!r} has layout W={stored['W']}, D={stored['D']}; give another --name for another layout"
            )
        layout = stored
    layout = layout_dict(layout)
    have = {(g.seed, g.episode) for g in reg.goals(name)} if gs is not None else set()
    missing = [(s, e) for s in seeds for e in range(n_episodes) if (s, e) not in have]
    added = 0
    if progress is not None:
        progress(0, len(missing))
    for i in range(0, max(len(missing), 1), GOAL_CHUNK):
        chunk = missing[i : i + GOAL_CHUNK]
        rows = [g for s, e in chunk for g in draw_goals([s], [e], layout)]
        n, _ = reg.add_goals(name, env, layout, GOAL_SAMPLER, rows)  # also creates the goal set when new
        added += n
        if progress is not None:
            progress(i + len(chunk), len(missing))
    return added, len(seeds) * n_episodes - added


def _n(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def check_goal_count(n_seeds: int, n_episodes: int) -> None:
    """InputError when seeds x episodes is more than one request may make (MAX_GOALS)."""
    n = n_seeds * n_episodes
    if n > MAX_GOALS:
        raise InputError(
            f"{n_seeds:,} seeds x {n_episodes:,} episodes = {n:,} goals, more than the {MAX_GOALS:,} one command "
            f"makes (each episode is planned once per variant and budget: that many would take years); ask for fewer"
        )


# ----------------------------------------------------------------------------------------------------
# what to plan
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeTask:
    """One paired episode to plan and where its result goes (run, goal, index)."""

    run_id: int
    goal_id: int
    seed: int
    episode: int
    start: tuple[float, float]
    goal: tuple[float, float]
    wall_x: int
    door_y: int
    noise_seed: int

    @classmethod
    def of(cls, run_id: int, goal_set: str, g: GoalRow, noise_rep: int = 0) -> "EpisodeTask":
        """The task of a stored goal within a run; its CEM noise is keyed by (goal set, seed, episode, rep)."""
        from mbq.plan import episode_noise_seed

        lay = json.loads(g.layout_json)
        return cls(
            run_id=run_id, goal_id=g.id, seed=g.seed, episode=g.episode, start=(g.start_x, g.start_y),
            goal=(g.goal_x, g.goal_y), wall_x=lay["W"], door_y=lay["D"],
            noise_seed=episode_noise_seed(goal_set, g.seed, g.episode, noise_rep),
        )

    def spec(self):
        from mbq.plan import EpisodeSpec

        return EpisodeSpec(
            start=np.array(self.start), goal=np.array(self.goal), wall_x=self.wall_x, door_y=self.door_y,
            noise_seed=self.noise_seed,
        )


@dataclass
class VariantWork:
    """A variant and the tasks still to plan with it (all seeds)."""

    name: str
    resolved: Any  # mbq.quant.ResolvedVariant
    variant_id: int
    tasks: list[EpisodeTask] = field(default_factory=list)


@dataclass
class PlanSetup:
    """Everything `prepare_plan` resolved and recorded."""

    model: Any  # the full-precision model (also the reference model for div_visual_emb_fpenc)
    model_id: int
    model_name: str
    budget: Any  # mbq.plan.Budget
    budget_id: int
    goal_set: str
    seeds: list[int]
    n_episodes: int
    work: list[VariantWork]
    run_ids: dict[tuple[int, int, int], int]  # (variant_id, seed, noise rep) -> run id
    notes: list[str] = field(default_factory=list)
    model_path: str | None = None  # the checkpoint worker processes load (None: not a checkpoint on disk)
    weight_hash: str = ""  # the model's weight hash as recorded

    @property
    def n_tasks(self) -> int:
        return sum(len(w.tasks) for w in self.work)


def resolve_model(reg: Registry, ref: str) -> tuple[Any, str, str | None]:
    """Load a model: a name recorded in the registry (its checkpoint path), 'default', or a checkpoint path.

    Returns (model, name to record, path).
    """
    from mbq.model import default_model_path, load_model

    if ref == "default":
        return load_model("default"), "default", str(default_model_path())
    if not Path(ref).exists():
        known = reg.model_paths()
        if ref in known:
            return load_model(known[ref]), ref, known[ref]
        raise UnknownNameError(
            "model", ref, ["default", *sorted(known)], "or a checkpoint folder / model.json written by `mbq train`"
        )
    path = Path(ref).resolve()
    folder = path.parent if path.is_file() else path  # a checkpoint folder, or its model.json
    return load_model(path), folder.name, str(folder)


def prepare_plan(
    reg: Registry,
    *,
    model_ref: str,
    variants: Sequence[str],
    budget: Any,
    seeds: Sequence[int],
    n_episodes: int,
    goal_set: str = DEFAULT_GOAL_SET,
    grace_s: float = GRACE_S,
    noise_reps: int = 1,
) -> PlanSetup:
    """Resolve and record model, variants and budget; make goals; create runs; list missing episodes.

    noise_reps K plans each goal K times, rep r with its own planner noise seed (rep 0: the usual one);
    each rep is its own run, keyed by the rep.

    Everything that can be wrong with the request (unknown model or variant, bad bit-map file) is found
    before the registry is written to.
    """
    from mbq.quant import aliases_of, resolve_variant, size_report

    if not variants:
        raise InputError("give at least one --variant")
    seeds = sorted(set(int(s) for s in seeds))
    model, model_name, model_path = resolve_model(reg, model_ref)
    resolved = [(name, resolve_variant(name, model)) for name in variants]

    notes: list[str] = []
    for rid in reg.recover_stale_runs(grace_s):
        notes.append(f"run {rid}: recovered (its process stopped without finishing)")
    added, _ = ensure_goals(reg, goal_set, seeds, n_episodes)
    if added:
        notes.append(f"goal set {goal_set!r}: made {added} new goal{'' if added == 1 else 's'}")
    info = getattr(model, "info", None) or {}
    whash = info.get("weight_hash")
    if not whash:
        from mbq.model import weight_hash

        whash = weight_hash(model.state_dict())
    model_id = reg.upsert_model(model_name, whash, model_path, info.get("config"))
    budget_id = reg.upsert_budget(budget.name, budget.settings(), budget.content_hash)
    gs_row = reg.goal_set(goal_set)
    goals = {(g.seed, g.episode): g for g in reg.goals(goal_set, seeds=seeds, episodes=n_episodes)}

    work: list[VariantWork] = []
    by_hash: dict[str, VariantWork] = {}
    run_ids: dict[tuple[int, int], int] = {}
    for name, rv in resolved:
        if rv.content_hash in by_hash:
            notes.append(f"{name} is the same configuration as {by_hash[rv.content_hash].name}: planned once")
            reg.upsert_variant(rv.content_hash, name)
            continue
        vid = reg.upsert_variant(
            rv.content_hash,
            rv.name,
            bitmap=dict(rv.bitmap),
            method=rv.method,
            options=dict(rv.options),
            family=rv.family,
            encoder_bits=rv.encoder_bits,
            predictor_bits=rv.predictor_bits,
            retention_pct=rv.retention_pct,
            retention_order=rv.retention_order,
            config=rv.to_dict(),
        )
        for alias in aliases_of(rv, model):
            reg.upsert_variant(rv.content_hash, alias)
        rep = size_report(model, rv)
        reg.set_variant_size(vid, model_id, size_mib=rep.total_mib, groups={g: rep.mib(g) for g in rep.groups})
        vw = VariantWork(name=reg.variant_name(vid), resolved=rv, variant_id=vid)
        if vw.name != name:
            notes.append(f"{name} is stored as {vw.name} (same configuration)")
        by_hash[rv.content_hash] = vw
        work.append(vw)
        for seed, rep in ((s, r) for s in seeds for r in range(noise_reps)):
            cell = f"{vw.name}/{budget.name}/{seed}" + (f" rep {rep}" if rep else "")
            if budget.oracle_stop == "batch":
                _check_batch_target(reg, (model_id, vid, budget_id, gs_row.id, seed, rep), n_episodes, cell)
            rid = reg.get_or_create_run(model_id, vid, budget_id, gs_row.id, seed, n_episodes, noise_rep=rep)
            run_ids[(vid, seed, rep)] = rid
            stored = reg.stored_episodes(rid)
            todo = [e for e in range(n_episodes) if e not in stored]
            if not todo:
                notes.append(f"{cell}: {'the' if n_episodes == 1 else 'all'} {_n(n_episodes, 'episode')} already stored, skipped")
                reg.close_run_if_complete(rid)
                continue
            if len(todo) < n_episodes:
                notes.append(f"{cell}: {_n(n_episodes - len(todo), 'episode')} already stored, {len(todo)} to plan")
            # oracle_stop = "batch": the run's episodes are one oracle batch, so a resumed run plans
            # all of them again (same outcomes) and stores only the missing ones
            plan = range(n_episodes) if budget.oracle_stop == "batch" else todo
            vw.tasks += [EpisodeTask.of(rid, goal_set, goals[(seed, e)], rep) for e in plan]
    return PlanSetup(
        model=model, model_id=model_id, model_name=model_name, budget=budget, budget_id=budget_id,
        goal_set=goal_set, seeds=seeds, n_episodes=n_episodes, work=work, run_ids=run_ids, notes=notes,
        model_path=model_path, weight_hash=whash,
    )


def _check_batch_target(reg: Registry, key: tuple[int, ...], n_episodes: int, cell: str) -> None:
    """Under oracle_stop = "batch" a run's episodes 0..n-1 are one batch: its n cannot change once stored."""
    run = reg.run_of_cell(*key)
    if run is None or run.n_episodes == n_episodes or not reg.stored_episodes(run.id):
        return
    raise InputError(
        f"{cell}: its budget plans a run's episodes as one oracle batch (oracle_stop = \"batch\"), and the run "
        f"holds episodes planned in a batch of {run.n_episodes}; asking for {n_episodes} would judge them in "
        f"another batch. Ask for {run.n_episodes} episodes, use another goal set, or a budget without the batch "
        "oracle (e.g. the _nooracle version)"
    )


def batch_chunks(tasks: Sequence[EpisodeTask], budget: Any, max_batch: int = MAX_BATCH) -> list[list[EpisodeTask]]:
    """Split tasks into planner calls of at most max_batch episodes (a run over max_batch: one call).

    Under oracle_stop = "batch" a run's tasks (its oracle batch) are never split across calls; the
    other modes split anywhere, since their outcomes do not depend on the batch.
    """
    if budget.oracle_stop != "batch":
        return [list(tasks[i : i + max_batch]) for i in range(0, len(tasks), max_batch)]
    by_run: dict[int, list[EpisodeTask]] = {}
    for t in tasks:
        by_run.setdefault(t.run_id, []).append(t)
    chunks: list[list[EpisodeTask]] = []
    for run_tasks in by_run.values():
        if chunks and len(chunks[-1]) + len(run_tasks) <= max_batch:
            chunks[-1] += run_tasks
        else:
            chunks.append(list(run_tasks))
    return chunks


# ----------------------------------------------------------------------------------------------------
# computing and writing
# ----------------------------------------------------------------------------------------------------


def build_variant_model(base_model: Any, resolved: Any) -> Any:
    """The model quantized under `resolved` (a copy; the base model stays full precision)."""
    from mbq.quant import apply_variant

    return apply_variant(copy.deepcopy(base_model), resolved).eval()


def run_machine_record(model: Any) -> dict:
    """What is stored with a run about the machine planning it (mbq.kernels.machine_record), with
    the kernel path `model` takes here."""
    from mbq.kernels import kernel_path, machine_record

    return machine_record(kernel_path(model))


def compute_episodes(
    model: Any,
    tasks: Sequence[EpisodeTask],
    budget: Any,
    *,
    reference_model: Any = None,
    on_done: Callable[[EpisodeTask, Any], None] | None = None,
    max_batch: int = MAX_BATCH,
) -> list[Any]:
    """Plan `tasks` (pure: no registry); on_done(task, EpisodeResult) as each episode finishes.

    Each run's tasks are its own oracle batch (they matter under oracle_stop = "batch" only); returns
    the results in the order of `tasks`.
    """
    from mbq.plan import plan_episodes

    results: dict[int, Any] = {}
    index = {id(t): i for i, t in enumerate(tasks)}
    for chunk in batch_chunks(tasks, budget, max_batch):
        cb = None if on_done is None else (lambda i, r, chunk=chunk: on_done(chunk[i], r))
        out = plan_episodes(model, [t.spec() for t in chunk], budget, reference_model=reference_model,
                            on_episode_done=cb, batches=[t.run_id for t in chunk])
        results.update({index[id(t)]: r for t, r in zip(chunk, out)})
    return [results[i] for i in range(len(tasks))]


def commit_episode(reg: Registry, task: EpisodeTask, result: Any) -> bool:
    """Store one result; False when that episode is already stored (it is then left as it was)."""
    try:
        reg.record_episode(
            task.run_id,
            task.goal_id,
            task.episode,
            success=result.success,
            init_dist=result.init_dist,
            final_dist=result.final_dist,
            mpc_iters=result.mpc_iters,
            env_steps=result.env_steps,
            wall_time_s=result.wall_time_s,
            forward_passes=result.forward_passes,
            final_xy=result.final_state,
            signals=result.signals,
            actions=getattr(result, "actions", None),
            noise_seed=task.noise_seed,
        )
    except DuplicateError:
        return False
    return True


class Progress(Protocol):
    """What `plan_cells` reports to (the CLI renders it with rich)."""

    def start(self, total: int) -> None: ...  # called again when the total shrinks
    def variant(self, name: str, n_tasks: int) -> None: ...
    def advance(self, task: EpisodeTask, result: Any) -> None: ...


class Heartbeat:
    """Refreshes the heartbeat of the runs this process holds, from a daemon thread.

    Also the list of those runs: `add` after a claim, `discard` once a run is closed, `held()` for
    `release_runs` when the process stops early. Any planner loop (plan_cells, a study runner) uses it.
    """

    def __init__(self, reg: Registry, every_s: float):
        self.reg, self.every_s = reg, every_s
        self._ids: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="mbq-heartbeat", daemon=True)

    def add(self, run_id: int) -> None:
        with self._lock:
            self._ids.add(run_id)

    def discard(self, run_id: int) -> None:
        with self._lock:
            self._ids.discard(run_id)

    def held(self) -> list[int]:
        with self._lock:
            return sorted(self._ids)

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                self.reg.heartbeat(self.held())
            except RegistryError:
                pass  # a busy registry delays one beat; the grace period is many beats long

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@dataclass
class PlanOutcome:
    """What `plan_cells` did."""

    run_ids: list[int]  # every run of the requested cells
    planned: int = 0  # episodes planned and committed now
    planned_for_others: int = 0  # of those, episodes another process asked for (it raised a held run's target)
    skipped_busy: list[str] = field(default_factory=list)  # runs held by another live process
    notes: list[str] = field(default_factory=list)


def plan_cells(
    reg: Registry,
    *,
    model_ref: str,
    variants: Sequence[str],
    budget: Any,
    seeds: Sequence[int],
    n_episodes: int,
    goal_set: str = DEFAULT_GOAL_SET,
    progress: Progress | None = None,
    grace_s: float = GRACE_S,
    heartbeat_s: float = HEARTBEAT_S,
    max_batch: int = MAX_BATCH,
    noise_reps: int = 1,
    executor: Any = None,
) -> PlanOutcome:
    """Plan every requested (variant, seed, noise rep) episode not yet stored, committing each as it finishes.

    executor: an `mbq.study.executors` executor with more than one worker plans the runs there, through
    the study runner's loop (`plan_units`: all runs claimed first, one unit per run, each committed as
    it returns); None or one worker: in this process, below. The stored outcomes are the same.
    """
    setup = prepare_plan(
        reg, model_ref=model_ref, variants=variants, budget=budget, seeds=seeds, n_episodes=n_episodes,
        goal_set=goal_set, grace_s=grace_s, noise_reps=noise_reps,
    )
    outcome = PlanOutcome(run_ids=sorted(set(setup.run_ids.values())), notes=list(setup.notes))
    version = code_version()
    if executor is not None and getattr(executor, "n_workers", 1) > 1:
        _plan_on_workers(reg, setup, executor, outcome, progress, version)
        return outcome

    total = setup.n_tasks
    if progress is not None:
        progress.start(total)

    asked = {(t.run_id, t.episode) for w in setup.work for t in w.tasks}

    def on_done(task: EpisodeTask, result: Any) -> None:
        with interrupt.deferred():  # a Ctrl-C waits until the episode is stored and counted
            if commit_episode(reg, task, result):
                outcome.planned += 1
                outcome.planned_for_others += (task.run_id, task.episode) not in asked
        if progress is not None:
            progress.advance(task, result)
        interrupt.check()  # a Ctrl-C that an earlier step swallowed stops here, after the commit

    beat = Heartbeat(reg, heartbeat_s)  # also the list of runs this process holds
    try:
        with beat:
            for vw in setup.work:
                before = len(vw.tasks)
                vw.tasks = _claim(reg, vw.tasks, grace_s, version, outcome, beat, setup.budget.oracle_stop == "batch")
                if len(vw.tasks) != before and progress is not None:
                    total -= before - len(vw.tasks)
                    progress.start(total)
                if not vw.tasks:
                    continue
                if progress is not None:
                    progress.variant(vw.name, len(vw.tasks))
                model = build_variant_model(setup.model, vw.resolved)
                interrupt.check()  # deepcopy can swallow a KeyboardInterrupt; the latch still has it
                tasks = vw.tasks
                while tasks:
                    compute_episodes(model, tasks, setup.budget, reference_model=setup.model, on_done=on_done, max_batch=max_batch)
                    for rid in sorted({t.run_id for t in tasks}):  # the machine and kernel path that planned them
                        reg.record_run_machine(rid, run_machine_record(model))
                    # Another process may have raised a held run's target (asked for more episodes) and
                    # left the run to us because we hold it: plan up to that target before letting go.
                    tasks = [t for rid in sorted({t.run_id for t in tasks})
                             for t in _missing_tasks(reg, setup.goal_set, rid, setup.budget.oracle_stop == "batch")]
                    if tasks and progress is not None:
                        total += len(tasks)
                        progress.start(total)
                del model
                for rid in sorted({t.run_id for t in vw.tasks}):
                    reg.close_run_if_complete(rid, release=True)
                    beat.discard(rid)
    except KeyboardInterrupt:
        # All the cells' runs: release_runs closes only the runs this process really holds.
        release_runs(reg, outcome.run_ids, "pending")
        raise Interrupted(
            f"interrupted after committing {outcome.planned} episode(s); the runs are resumable: "
            "rerun the same command to plan the missing episodes"
        ) from None
    except BaseException as e:
        release_runs(reg, outcome.run_ids, "failed", f"{type(e).__name__}: {e}")
        raise
    return outcome


def _plan_on_workers(reg: Registry, setup: PlanSetup, executor: Any, outcome: PlanOutcome, progress: Any,
                     version: str) -> None:
    """plan_cells on an executor's workers: the study runner's `plan_units` over one unit per run."""
    from mbq.study.runner import StudyOutcome, plan_units, units_of  # noqa: PLC0415

    if setup.model_path is None:
        raise InputError("--workers needs a model checkpoint on disk that worker processes can load")
    units, tasks = units_of([setup], setup.model_path, setup.weight_hash)
    if progress is not None:
        progress.start(sum(len(u.episodes) for u in units))
    if not units:
        return
    study_outcome = StudyOutcome()

    class _Adapter:  # the study runner reports units; plan_cells' Progress counts episodes
        def unit_done(self, unit: Any, result: Any, n_success: int) -> None:
            if progress is not None:
                for e, r in zip(result.episodes, result.results):
                    progress.advance(tasks[(result.run_id, e)], r)

    def started() -> None:
        if progress is not None:
            progress.variant(executor.describe(), len(tasks))

    try:
        plan_units(reg, units, tasks, executor, study_outcome, version, progress=_Adapter(), on_start=started,
                   rerun="the runs are resumable: rerun the same command to plan the missing episodes")
    finally:
        outcome.planned = study_outcome.episodes_planned
        outcome.skipped_busy += study_outcome.skipped_busy
        outcome.notes += study_outcome.notes


@dataclass(frozen=True)
class Claim:
    """The outcome of `claim_for_planning` for one run."""

    held: bool  # this process now holds the run and must plan `missing` episodes of it
    busy: bool  # another live process holds it (left alone)
    note: str  # why it was busy, or what was recovered
    stored: frozenset[int] = frozenset()  # the run's stored episode indexes, read after the claim


def claim_for_planning(reg: Registry, run_id: int, grace_s: float, version: str) -> Claim:
    """Claim a run just before planning it (recovering it from a dead owner if need be).

    A run held by another live process is left to it (busy). Another process may have stored episodes
    since the caller listed its work, so what is stored is read after the claim; a run found complete
    is closed as done and not held.
    """
    ok, note = reg.claim_run(run_id, grace_s, code_version=version)
    if not ok:
        return Claim(held=False, busy=True, note=note)
    if reg.close_run_if_complete(run_id):
        return Claim(held=False, busy=False, note=note)
    return Claim(held=True, busy=False, note=note, stored=frozenset(reg.stored_episodes(run_id)))


def _claim(
    reg: Registry, tasks: list[EpisodeTask], grace_s: float, version: str, outcome: PlanOutcome, beat: Heartbeat,
    batch: bool = False,
) -> list[EpisodeTask]:
    """Claim the runs of `tasks`; keep the tasks of the runs now held that are still missing."""
    keep: list[EpisodeTask] = []
    for rid in sorted({t.run_id for t in tasks}):
        # Listed before the claim, so a Ctrl-C right after it still releases the run (release_runs
        # and the heartbeat only touch runs this process really holds).
        beat.add(rid)
        c = claim_for_planning(reg, rid, grace_s, version)
        if c.busy:
            outcome.skipped_busy.append(f"run {rid}: {c.note}")
        elif c.note:
            outcome.notes.append(f"run {rid}: {c.note}")
        if c.held:
            mine = [t for t in tasks if t.run_id == rid]
            missing = [t for t in mine if t.episode not in c.stored]
            # a batch-oracle run is planned whole (its batch) as long as anything is missing
            keep += mine if missing and batch else missing
        else:
            beat.discard(rid)
    return keep


def _missing_tasks(reg: Registry, goal_set: str, run_id: int, batch: bool = False) -> list[EpisodeTask]:
    """Tasks for the episodes of a run not stored yet, up to its current target (batch: all, if any is missing)."""
    run = reg.run(run_id)
    stored = reg.stored_episodes(run_id)
    missing = [e for e in range(run.n_episodes) if e not in stored]
    if not missing:
        return []
    if batch:
        missing = list(range(run.n_episodes))
    goals = {g.episode: g for g in reg.goals(goal_set, seeds=[run.seed], episodes=run.n_episodes)}
    # the goal is made before any run asks for it; without it there is nothing to plan
    return [EpisodeTask.of(run_id, goal_set, goals[e], run.noise_rep) for e in missing if e in goals]


def release_runs(reg: Registry, run_ids: Iterable[int], state: str, error: str | None = None) -> None:
    """Close runs a stopping process still holds: `done` if complete, else `state` (pending or failed).

    Runs among `run_ids` that this process does not hold (never claimed, closed already, or held by
    another process) are left as they are.
    """
    me = (os.getpid(), socket.gethostname())
    for rid in sorted(run_ids):
        try:
            run = reg.run(rid)
            if run.state != "running" or (run.pid, run.host) != me:
                continue
            if not reg.close_run_if_complete(rid):
                reg.finish_run(rid, state, error=error)
        except (RegistryError, UnknownNameError):
            pass  # the recovery on the next invocation puts it right


__all__ = [
    "DEFAULT_GOAL_SET",
    "Claim",
    "Heartbeat",
    "EpisodeTask",
    "PlanOutcome",
    "PlanSetup",
    "VariantWork",
    "MAX_GOALS",
    "build_variant_model",
    "check_goal_count",
    "claim_for_planning",
    "code_version",
    "batch_chunks",
    "commit_episode",
    "compute_episodes",
    "draw_goals",
    "ensure_goals",
    "layout_dict",
    "plan_cells",
    "prepare_plan",
    "release_runs",
    "resolve_model",
]
