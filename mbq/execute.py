"""Orchestration between the registry and the core: goals, and planning the episodes not yet stored.

`mbq goals`, `mbq plan` and `mbq study run` call into here. The work is split in three separable
steps, so that workers can compute while the parent process stays the only writer:

1. `prepare_plan` (parent, writes): resolve the model, variants and budget (all checked before anything
   is written, the model against the goal set's world), record them, make missing goals, recover runs
   left `running` by dead processes, create the runs, and list the `EpisodeTask`s not yet stored,
   grouped per variant (`VariantWork`);
2. computing (pure, any process): `mbq.study.executors` plans `WorkUnit`s (one per run) with
   `mbq.plan.plan_episodes`, in this process (`SerialExecutor`, batched across a variant's runs) or in
   workers;
3. `commit_episode` (parent, writes): store one result under its natural key (run, episode).

`plan_setups` is THE planning loop, used by `mbq plan` (`plan_cells`) and `mbq study run` alike: it
claims runs (state `running`, heartbeat every `HEARTBEAT_S` from a background thread; a run another
live process holds is left to it, so concurrent sweeps share the work), commits every episode as soon
as it is finished, plans a held run up to a target another process raised meanwhile, and closes each
run as `done` (all its episodes stored) or back to `pending`. On Ctrl-C the runs it holds go back to
`pending` and `Interrupted` is raised: what finished is committed, and the same command resumes with
exactly the missing episodes; any other error marks them `failed` and is re-raised as an MbqError.

Goals: for goal set G, seed s and episode e the start and goal states are drawn by the world's Task
(`mbq.env.base.draw_goal`: the Wall's `sample_start_goal(np.random.default_rng([s, e]), layout)`,
PushT's held-out trajectory keyed by (s, e)), keyed by (seed, episode) only, so a goal never depends
on how many episodes were asked for or in which order, and asking for more episodes later appends
without touching the stored ones. The stored states, not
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
from mbq.db import DuplicateError, GoalInfo, Registry
from mbq.errors import ConfigError, InputError, Interrupted, RegistryError, ResourceError, UnknownNameError
from mbq.records import EpisodeTask

DEFAULT_GOAL_SET = "wall"
GOAL_SAMPLER = "mbq.env.sample_start_goal(numpy.random.default_rng([seed, episode]), layout)"  # the Wall's, as stored
GOAL_ENVS = ("pusht", "wall")  # the shipped worlds (any registered task plans: mbq.env.task_names())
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
    """Wall start and goal states for every (seed, episode): `task_goals("wall", ...)` (see the module
    docstring for the keying); layout: anything `mbq.env.Layout.parse` takes (None = the fixed layout)."""
    return task_goals("wall", seeds, episodes, layout)


def draw_pusht_goals(seeds: Iterable[int], episodes: Iterable[int]) -> list[dict[str, Any]]:
    """PushT start and goal states for every (seed, episode): `task_goals("pusht", ...)`, with the full
    7-number states as start_state and goal_state and init_dist the original's state_dist."""
    return task_goals("pusht", seeds, episodes)


def task_goals(env: str, seeds: Iterable[int], episodes: Iterable[int], params: Any = None) -> list[dict[str, Any]]:
    """Start and goal states of world `env` for every (seed, episode) (`mbq.env.base.draw_goal`).

    Returns dicts as `Registry.add_goals` takes them: seed, episode, start_x, start_y, goal_x, goal_y
    (the states' first two numbers), layout (the task parameters' JSON form), init_dist (the task's
    distance), and, for states longer than (x, y), the whole states as start_state and goal_state.
    """
    from mbq.env import get_task
    from mbq.env.base import draw_goal

    task = get_task(env)
    params = task.parse_params(params)
    stored = task.params_json(params)
    full = len(task.state_names) > 2
    out = []
    for s in seeds:
        for e in episodes:
            if s < 0 or e < 0:
                raise InputError(f"seeds and episodes must be >= 0 (got seed {s}, episode {e})")
            start, goal = draw_goal(task, int(s), int(e), params)
            start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
            g = dict(
                seed=int(s), episode=int(e), start_x=float(start[0]), start_y=float(start[1]),
                goal_x=float(goal[0]), goal_y=float(goal[1]), layout=stored,
                init_dist=float(task.distance(start, goal)),
            )
            if full:
                g.update(start_state=[float(v) for v in start], goal_state=[float(v) for v in goal])
            out.append(g)
    return out


def ensure_goals(
    reg: Registry,
    name: str,
    seeds: Sequence[int],
    n_episodes: int,
    env: str | None = None,
    layout: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[int, int]:
    """Make sure goal set `name` has episodes 0..n_episodes-1 for every seed; returns (added, existing).

    env: the world (a registered task name); None = the goal set's own, or the Wall for a new one.
    A new goal set takes `layout` (the task's parameters; default: the task's default, e.g. the fixed
    Wall layout); an existing one keeps its own. Worlds without parameters (PushT) refuse a layout.
    At most MAX_GOALS goals per request (seeds x episodes), so a typo cannot fill the disk. New goals
    are drawn and committed in chunks of GOAL_CHUNK, each chunk reported as progress(done, total).
    """
    from mbq.env import get_task, task_names
    from mbq.env.base import goal_sampler

    known = reg.goal_set(name)
    env = env if env is not None else (known.env if known is not None else "wall")
    if env not in task_names():
        raise UnknownNameError("env", env, task_names())
    if n_episodes < 1:
        raise InputError(f"--episodes must be at least 1 (got {n_episodes})")
    check_goal_count(len(seeds), n_episodes)
    if known is not None and known.env != env:
        raise InputError(f"goal set {name!r} holds {known.env} goals, not {env} ones")
    task = get_task(env)
    if layout is not None and task.params_json(task.default_params()) == {}:
        raise InputError(f"{env} has no layout; drop --layout")
    sampler = goal_sampler(task)
    if known is not None:
        stored = dict(known.layout)
        if layout is not None and task.params_json(layout) != stored:
            raise InputError(
                f"goal set {name!r} has layout {_layout_words(stored)}; give another --name for another layout"
            )
        layout = stored
    params_json = task.params_json(layout)
    have = {(g.seed, g.episode) for g in reg.goals(name)} if known is not None else set()
    missing = [(s, e) for s in seeds for e in range(n_episodes) if (s, e) not in have]
    added = 0
    if progress is not None:
        progress(0, len(missing))
    for i in range(0, max(len(missing), 1), GOAL_CHUNK):
        chunk = missing[i : i + GOAL_CHUNK]
        rows = [g for s, e in chunk for g in task_goals(env, [s], [e], params_json)]
        n, _ = reg.add_goals(name, env, params_json, sampler, rows)  # also creates the goal set when new
        added += n
        if progress is not None:
            progress(i + len(chunk), len(missing))
    return added, len(seeds) * n_episodes - added


def _layout_words(stored: dict) -> str:
    return f"W={stored['W']}, D={stored['D']}" if set(stored) == {"W", "D"} else json.dumps(stored, sort_keys=True)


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


def goal_states(g: GoalInfo) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A stored goal's (start, goal) states: the whole states where the goal set stores them (worlds
    whose state is more than (x, y)), else (start_x, start_y) and (goal_x, goal_y)."""
    start = tuple(g.start_state) if g.start_state else (g.start_x, g.start_y)
    goal = tuple(g.goal_state) if g.goal_state else (g.goal_x, g.goal_y)
    return start, goal


def episode_task(run_id: int, goal_set: str, task: str, g: GoalInfo, noise_rep: int = 0) -> EpisodeTask:
    """The task of a stored goal within a run of world `task`; its CEM noise is keyed by (goal set, seed,
    episode, rep)."""
    from mbq.plan import episode_noise_seed

    start, goal = goal_states(g)
    return EpisodeTask(
        run_id=run_id, goal_id=g.id, seed=g.seed, episode=g.episode, task=task, start=start, goal=goal,
        params_json=json.dumps(g.layout, sort_keys=True, separators=(",", ":")) if g.layout else "{}", noise_seed=episode_noise_seed(goal_set, g.seed, g.episode, noise_rep),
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
    task: str = "wall"  # the goal set's world
    model_path: str | None = None  # the checkpoint folder the model was loaded from
    weight_hash: str = ""
    device: str = "auto"  # the --device asked for (workers resolve "auto" and "cuda" to their own device)
    max_memory: int | None = None  # --max-memory in bytes (None: the device's default share)

    @property
    def n_tasks(self) -> int:
        return sum(len(w.tasks) for w in self.work)


def resolve_model(reg: Registry, ref: str) -> tuple[Any, str, str | None]:
    """Load a model by the one `--model` rule (`mbq.model.resolve.resolve_model_ref`): a shipped model
    ('default', 'pusht': mbq/assets/<name>), a checkpoint path, or a name recorded in the registry.
    Returns (model, name to record, path)."""
    from mbq.model.resolve import resolve_model_ref

    choice = resolve_model_ref(ref, reg.model_paths, hashes=reg.model_hashes)
    return choice.model, choice.name, choice.path


def check_model_fits(model: Any, task_name: str) -> None:
    """ConfigError when a model cannot plan world `task_name` (`mbq.preflight.check_model_fits`)."""
    from mbq.preflight import check_model_fits as check

    check(model, task_name)


def record_model(reg: Registry, model: Any, name: str, path: str | None) -> tuple[int, str]:
    """Record a model (by its weight hash); returns (model id, weight hash)."""
    info = getattr(model, "info", None) or {}
    whash = info.get("weight_hash")
    if not whash:
        from mbq.model import weight_hash

        whash = weight_hash(model.state_dict())
    return reg.upsert_model(name, whash, path, info.get("config")), whash


def record_variant(reg: Registry, rv: Any, model: Any, model_id: int, *, artifact: Any = None,
                   artifact_path: str | None = None) -> int:
    """Record a resolved variant, its aliases and its sizes on a model; with `artifact` (the ArtifactInfo
    `write_artifact` returned) also the packed artifact's bytes and folder, so a study finds it
    written and does not quantize again. Returns the variant id."""
    from mbq.quant import aliases_of, size_report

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
    reg.set_variant_size(vid, model_id, size_mib=rep.total_mib, groups={g: rep.mib(g) for g in rep.groups},
                         disk_bytes=None if artifact is None else artifact.disk_bytes, artifact_path=artifact_path)
    return vid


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
    env: str | None = None,
    device: str | None = None,
    max_memory: int | None = None,
) -> PlanSetup:
    """Resolve and record model, variants and budget; make goals; create runs; list missing episodes.

    device: where the model runs (`mbq.device.resolve_device`: None = $MBQ_DEVICE or auto); an
    unreachable device is refused before anything is written. max_memory: bytes the planner's
    batches may use there (None: the device's default).

    The world is the goal set's (`goal_sets.env`); env names it for a new goal set (None: the Wall)
    and must match an existing one's. noise_reps K plans
    each goal K times, rep r with its own planner noise seed (rep 0: the usual one); each rep is its
    own run, keyed by the rep.

    Everything that can be wrong with the request (unknown model or variant, bad bit-map file, a
    model of another world) is found before the registry is written to.
    """
    from mbq.quant import resolve_variant

    if not variants:
        raise InputError("give at least one --variant")
    seeds = sorted(set(int(s) for s in seeds))
    from mbq.device import DEVICE_ENV, to_device

    spec = device if device is not None else (os.environ.get(DEVICE_ENV) or "auto")
    model, model_name, model_path = resolve_model(reg, model_ref)
    model = to_device(model, spec)
    known = reg.goal_set(goal_set)
    from mbq.preflight import check_goal_set_world, check_request

    # the one validation pass (mbq.preflight): world, model vs budget, variants, all before any write
    task = check_goal_set_world(goal_set, known.env if known is not None else None, env)
    (budget,) = check_request(model, [budget], task, model_label=f"model {model_name!r}")
    resolved = [(name, resolve_variant(name, model)) for name in variants]

    notes: list[str] = []
    for rid in reg.recover_stale_runs(grace_s):
        notes.append(f"run {rid}: recovered (its process stopped without finishing)")
    added, _ = ensure_goals(reg, goal_set, seeds, n_episodes, env=task)
    if added:
        notes.append(f"goal set {goal_set!r}: made {added} new goal{'' if added == 1 else 's'}")
    model_id, whash = record_model(reg, model, model_name, model_path)
    budget_id = reg.upsert_budget(budget.name, budget.settings(), budget.content_hash)
    gs_row = reg.goal_set(goal_set)
    goals = {(g.seed, g.episode): g for g in reg.goals(goal_set, seeds=seeds, episodes=n_episodes)}

    work: list[VariantWork] = []
    by_hash: dict[str, VariantWork] = {}
    run_ids: dict[tuple[int, int, int], int] = {}
    for name, rv in resolved:
        if rv.content_hash in by_hash:
            notes.append(f"{name} is the same configuration as {by_hash[rv.content_hash].name}: planned once")
            reg.upsert_variant(rv.content_hash, name)
            continue
        vid = record_variant(reg, rv, model, model_id)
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
            vw.tasks += [episode_task(rid, goal_set, task, goals[(seed, e)], rep) for e in plan]
    return PlanSetup(
        model=model, model_id=model_id, model_name=model_name, budget=budget, budget_id=budget_id,
        goal_set=goal_set, seeds=seeds, n_episodes=n_episodes, work=work, run_ids=run_ids, notes=notes,
        task=task, model_path=model_path, weight_hash=whash, device=spec, max_memory=max_memory,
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
    the kernel path `model` takes here, the device it is on and its compute precision."""
    from mbq.kernels import kernel_path, machine_record
    from mbq.model.rowblocks import current_memory_limit

    rec = machine_record(kernel_path(model), str(_device_of(model)), getattr(model, "compute_precision", "fp32"))
    if current_memory_limit() is not None:
        rec["max_memory"] = current_memory_limit()
    return rec


def _device_of(model: Any) -> Any:
    import torch

    p = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    return p.device if p is not None else torch.device("cpu")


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
    full = getattr(result, "final_state_full", None) or getattr(result, "final_state", None)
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
            task=task.task,
            final_state=full,
        )
    except DuplicateError:
        return False
    return True


class Progress(Protocol):
    """What the planning loop reports to (`mbq plan` renders it with rich). Every method is optional:
    the loop calls those a sink has (`mbq study run`'s sink has `unit_done` only)."""

    def start(self, total: int) -> None: ...  # called again when the total changes
    def variant(self, name: str, n_tasks: int) -> None: ...  # a variant's runs are about to be planned
    def advance(self, task: EpisodeTask, result: Any) -> None: ...  # one episode finished (committed)
    def unit_done(self, unit: Any, result: Any, n_ok: int) -> None: ...  # one run's work unit finished
    def prepared(self, setup: PlanSetup) -> None: ...  # model, runs and tasks resolved, before any claim


class Heartbeat:
    """Refreshes the heartbeat of the runs this process holds, from a daemon thread.

    Also the list of those runs: `add` after a claim, `discard` once a run is closed, `held()` for
    `release_runs` when the process stops early.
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
    """What the planning loop did."""

    run_ids: list[int]  # every run of the requested cells
    planned: int = 0  # episodes planned and committed now
    planned_for_others: int = 0  # of those, episodes another process asked for (it raised a held run's target)
    skipped_busy: list[str] = field(default_factory=list)  # runs held by another live process
    notes: list[str] = field(default_factory=list)
    units_done: int = 0  # work units (runs) finished
    timings: list[tuple[Any, Any]] = field(default_factory=list)  # (WorkUnit, UnitResult) per finished unit


def work_units(setup: PlanSetup, vw: VariantWork, tasks: Sequence[EpisodeTask] | None = None) -> list[Any]:
    """One `WorkUnit` per run of a variant's tasks (plain data a worker plans without the registry)."""
    from mbq.study.executors import WorkUnit

    by_run: dict[int, list[EpisodeTask]] = {}
    for t in (vw.tasks if tasks is None else tasks):
        by_run.setdefault(t.run_id, []).append(t)
    budget = setup.budget.to_dict()
    return [
        WorkUnit(
            run_id=rid, label=f"{vw.name}/{setup.budget.name}/{ts[0].seed}", model_path=str(setup.model_path),
            weight_hash=setup.weight_hash, variant_json=vw.resolved.to_json(), budget=budget,
            episodes=tuple(sorted(ts, key=lambda t: t.episode)), device=setup.device, max_memory=setup.max_memory,
        )
        for rid, ts in by_run.items()
    ]


def plan_setups(
    reg: Registry,
    setups: Sequence[PlanSetup],
    *,
    executor: Any = None,
    progress: Any = None,
    grace_s: float = GRACE_S,
    heartbeat_s: float = HEARTBEAT_S,
    max_batch: int = MAX_BATCH,
    resume_hint: str = "rerun the same command to plan the missing episodes",
) -> PlanOutcome:
    """THE planning loop of `mbq plan` and `mbq study run`: plan every task of `setups`, committing
    each episode as it is stored, and leave every run closed (done, pending or failed).

    executor: where episodes are computed (`mbq.study.executors`; None = this process, serially).
    In this process a variant's runs are claimed just before they are planned (so concurrent sweeps
    share the work) and its episodes are committed one by one as the planner finishes them; with
    workers every run is claimed first and each run's episodes are committed when its unit returns.
    Runs are claimed (state `running`, heartbeat every heartbeat_s from a background thread; a run
    another live process holds is left to it), and once planned closed as `done` (complete) or back to
    `pending`; a held run whose target another process raised meanwhile is planned up to it first.
    On Ctrl-C the runs this process holds go back to `pending` and `Interrupted` is raised (what
    finished is committed; resume_hint says how to resume); on any other error they are marked
    `failed` and the error is re-raised, wrapped as an MbqError unless it is one.
    """
    from mbq.errors import MbqError
    from mbq.study.executors import SerialExecutor, remember_model

    executor = executor if executor is not None else SerialExecutor(max_batch=max_batch)
    in_process = isinstance(executor, SerialExecutor)
    outcome = PlanOutcome(run_ids=sorted({rid for st in setups for rid in st.run_ids.values()}))
    for st in setups:
        outcome.notes += [n for n in st.notes if n not in outcome.notes]
        if in_process and st.model_path:
            remember_model(st.model_path, st.weight_hash, st.model, st.device)  # the loaded model, not a second copy
    version = code_version()
    call = _caller(progress)
    asked = {(t.run_id, t.episode) for st in setups for w in st.work for t in w.tasks}
    committed: set[tuple[int, int]] = set()
    tasks_of: dict[tuple[int, int], EpisodeTask] = {}
    owner: dict[int, tuple[PlanSetup, VariantWork]] = {}
    groups: list[list[tuple[PlanSetup, VariantWork]]] = []
    seen: set[tuple[int, int]] = set()
    for st in setups:
        for vw in st.work:
            # a run two setups share (a study's stages) is planned once, by the first that lists it
            vw.tasks = [t for t in vw.tasks if (t.run_id, t.episode) not in seen and not seen.add((t.run_id, t.episode))]
            if vw.tasks:
                groups.append([(st, vw)])
                for t in vw.tasks:
                    owner.setdefault(t.run_id, (st, vw))
    if not in_process and groups:
        groups = [[g for grp in groups for g in grp]]  # workers: claim everything, plan it all at once
    total = sum(len(vw.tasks) for grp in groups for _, vw in grp)
    call("start", total)

    def on_episode(task: EpisodeTask, result: Any) -> None:
        key = (task.run_id, task.episode)
        if key in committed:
            return
        committed.add(key)
        with interrupt.deferred():  # a Ctrl-C waits until the episode is stored and counted
            if commit_episode(reg, task, result):
                outcome.planned += 1
                outcome.planned_for_others += key not in asked
        call("advance", task, result)
        interrupt.check()  # a Ctrl-C that an earlier step swallowed stops here, after the commit

    def run(units: list[Any]) -> None:
        results = executor.run(units, on_episode=on_episode) if in_process else executor.run(units)
        for res in results:
            unit = next(u for u in units if u.run_id == res.run_id)
            by_ep = {t.episode: t for t in unit.episodes}
            for e, r in zip(res.episodes, res.results):
                on_episode(by_ep[e], r)
            if getattr(res, "machine", None):  # which machine and kernel path planned it (issue 22)
                reg.record_run_machine(res.run_id, res.machine)
            outcome.units_done += 1
            outcome.timings.append((unit, res))
            call("unit_done", unit, res, sum(bool(r.success) for r in res.results))
            interrupt.check()

    beat = Heartbeat(reg, heartbeat_s)  # also the list of runs this process holds
    try:
        with beat:
            for group in groups:
                units = []
                for st, vw in group:
                    before = len(vw.tasks)
                    kept = _claim(reg, vw.tasks, grace_s, version, outcome, beat, st.budget.oracle_stop == "batch")
                    if len(kept) != before:
                        total -= before - len(kept)
                        call("start", total)
                    if kept:
                        if in_process:
                            call("variant", vw.name, len(kept))
                        units += work_units(st, vw, kept)
                if not in_process and units:
                    call("variant", executor.describe(), sum(len(u.episodes) for u in units))
                units = _merge_units(units)
                while units:
                    run(units)
                    interrupt.check()
                    # Another process may have raised a held run's target (asked for more episodes) and
                    # left the run to us because we hold it: plan up to that target before letting go.
                    # Closing a complete run and reading its target are one transaction, so a raise
                    # lands either before (planned here) or after (it reopens the done run for the
                    # process that raised it); a raise between a check and a release would be lost.
                    more = []
                    for rid in sorted({u.run_id for u in units}):
                        if reg.close_run_if_complete(rid):
                            beat.discard(rid)
                            continue
                        st, vw = owner[rid]
                        missing = _missing_tasks(reg, st.goal_set, rid, st.budget.oracle_stop == "batch", st.task)
                        if not missing:  # incomplete with nothing to plan (no goal for it): back to pending
                            reg.close_run_if_complete(rid, release=True)
                            beat.discard(rid)
                            continue
                        committed.difference_update({(t.run_id, t.episode) for t in missing})
                        more += work_units(st, vw, missing)
                    if more:
                        total += sum(len(u.episodes) for u in more)
                        call("start", total)
                    units = more
    except BaseException as e:
        # A Ctrl-C is a KeyboardInterrupt, or, where it landed inside a library that cleans up on the
        # way out (SQLAlchemy closing a transaction), that library's error; the latched request tells.
        if isinstance(e, KeyboardInterrupt) or (interrupt.requested() and isinstance(e, Exception)
                                                and not isinstance(e, MbqError)):
            # every run of the request, not only the heartbeat's list: a Ctrl-C can land between a
            # claim and its `beat.add`; release_runs closes only the runs this process really holds.
            # A press that landed in an import is retried on a timer; the stop is being handled now,
            # and a retry firing inside SQLite would abort the release half-way (an `interrupted`
            # database error), so the timer is cancelled first.
            interrupt.disarm()
            release_runs(reg, outcome.run_ids, "pending")
            raise Interrupted(f"interrupted after committing {outcome.planned} episode(s); the runs are resumable: "
                              f"{resume_hint}") from None
        release_runs(reg, outcome.run_ids, "failed", f"{type(e).__name__}: {e}")
        if isinstance(e, MbqError) or not isinstance(e, Exception):
            raise
        if _out_of_memory(e):
            raise ResourceError(
                f"the device ran out of memory while planning; give a smaller --max-memory (the planner then "
                f"sends fewer candidates through the model at once; now {_limit_words(setups)}) or fewer "
                f"episodes per call; the {outcome.planned} episode(s) that finished are committed: {resume_hint}"
            ) from e
        raise MbqError(f"planning failed ({type(e).__name__}: {e}); the runs it held are marked failed, what "
                       f"finished is committed; {resume_hint}") from e
    return outcome


def _out_of_memory(e: BaseException) -> bool:
    """A device's out-of-memory error (torch.OutOfMemoryError, or the RuntimeError older torch and MPS raise)."""
    return type(e).__name__ == "OutOfMemoryError" or (isinstance(e, RuntimeError) and "out of memory" in str(e).lower())


def _limit_words(setups: Sequence[PlanSetup]) -> str:
    limits = {st.max_memory for st in setups}
    if limits == {None}:
        return "the default, 80 % of the device's memory"
    return ", ".join(f"{n / 2**30:.1f} GiB" for n in sorted(x for x in limits if x is not None))


def _merge_units(units: Sequence[Any]) -> list[Any]:
    """One unit per run: the units of a run two setups list (a study's stages) joined, episodes in order."""
    from dataclasses import replace

    by_run: dict[int, Any] = {}
    for u in units:
        if u.run_id in by_run:
            eps = {t.episode: t for t in by_run[u.run_id].episodes + u.episodes}
            by_run[u.run_id] = replace(by_run[u.run_id], episodes=tuple(eps[e] for e in sorted(eps)))
        else:
            by_run[u.run_id] = u
    return list(by_run.values())


def _caller(progress: Any) -> Callable[..., None]:
    def call(name: str, *args: Any) -> None:
        f = getattr(progress, name, None) if progress is not None else None
        if f is not None:
            f(*args)

    return call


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
    device: str | None = None,
    max_memory: int | None = None,
) -> PlanOutcome:
    """Plan every requested (variant, seed, noise rep) episode not yet stored (`prepare_plan`, then the
    planning loop `plan_setups`), committing each as it finishes. device, max_memory: see `prepare_plan`."""
    setup = prepare_plan(
        reg, model_ref=model_ref, variants=variants, budget=budget, seeds=seeds, n_episodes=n_episodes,
        goal_set=goal_set, grace_s=grace_s, noise_reps=noise_reps, device=device, max_memory=max_memory,
    )
    _caller(progress)("prepared", setup)  # e.g. a time estimate that needs the loaded model
    return plan_setups(reg, [setup], executor=executor, progress=progress, grace_s=grace_s,
                       heartbeat_s=heartbeat_s, max_batch=max_batch)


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


def _missing_tasks(reg: Registry, goal_set: str, run_id: int, batch: bool = False, task: str = "wall") -> list[EpisodeTask]:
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
    return [episode_task(run_id, goal_set, task, goals[e], run.noise_rep) for e in missing if e in goals]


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
    "check_model_fits",
    "claim_for_planning",
    "code_version",
    "batch_chunks",
    "commit_episode",
    "compute_episodes",
    "draw_goals",
    "draw_pusht_goals",
    "ensure_goals",
    "episode_task",
    "goal_states",
    "layout_dict",
    "plan_cells",
    "plan_setups",
    "prepare_plan",
    "record_model",
    "record_variant",
    "release_runs",
    "resolve_model",
    "task_goals",
    "work_units",
]
