"""Where a study's cells are computed: in this process, in local worker processes, or on a Dask cluster.

The parent process (the study runner) is the only registry writer. A worker receives a `WorkUnit`,
a pure, picklable description of one cell's missing episodes (checkpoint path and the weight hash it
must have, the resolved variant as JSON, the budget's settings, the episodes' start/goal states and
noise seeds) and returns a `UnitResult` with the planner's `EpisodeResult`s. Nothing in a worker
touches the registry, so a worker can run on another machine that shares only the checkpoint path.

Outcomes do not depend on where a unit runs: each episode's planner noise comes from its own
generator seeded by `episode_noise_seed(goal set, seed, episode)`, and the planner's outcome is
invariant to the composition of its batch. Under a budget with oracle_stop = "batch" a unit is one
oracle batch (the original's all-of-the-batch stop): the runner then sends all of a run's episodes in
its unit, so an episode's outcome depends on its run's episodes and on nothing else.

Executors:
- `SerialExecutor`: units one after the other in this process;
- `LocalExecutor(workers)`: a spawn-context `ProcessPoolExecutor` (spawn, not fork: a forked child
  would inherit the parent's torch threads and SQLite handles);
- `DaskExecutor(scheduler)`: `dask.distributed.Client.submit` to a running scheduler (an optional
  extra, imported lazily: `pip install 'mbq[dask]'`).

Each executor's `run(units)` yields `UnitResult`s as they complete (any order); closing the
generator early (Ctrl-C, an error) cancels what has not started.
"""

from __future__ import annotations

import os
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterator, Protocol, Sequence

from mbq.errors import ConfigError, IntegrityError
from mbq.records import EpisodeTask

if TYPE_CHECKING:  # workers import the core lazily; these names are for the types only
    from torch import nn

    from mbq.plan import EpisodeResult
    from mbq.quant import ResolvedVariant

DASK_INSTALL = "pip install 'mbq[dask]'"
_CACHE_VARIANTS = 4  # quantized copies a worker keeps (units arrive grouped by variant)


EpisodeWork = EpisodeTask  # one episode of a unit: explicit task, states, parameters and noise seed


@dataclass(frozen=True)
class WorkUnit:
    """One cell's missing episodes, as plain data (picklable, no registry handle, no tensors).

    model_path: checkpoint folder readable where the unit runs; weight_hash: what its weights must hash to.
    variant_json: `ResolvedVariant.to_json()`; budget: `Budget.to_dict()`.
    threads: torch threads to use in the worker (None = leave the worker's setting).
    device: the --device asked for ("auto" or "cuda": the worker's own device, see `pin_device`;
    "cpu", "cuda:N", "mps" as given); max_memory: bytes the planner's batches may use there.
    """

    run_id: int
    label: str  # variant/budget/seed, for messages
    model_path: str
    weight_hash: str
    variant_json: str
    budget: dict[str, Any]
    episodes: tuple[EpisodeTask, ...]
    threads: int | None = None
    device: str = "auto"
    max_memory: int | None = None


@dataclass(frozen=True)
class UnitResult:
    """What a worker sends back: the planner's results in the order of `unit.episodes`."""

    run_id: int
    episodes: tuple[int, ...]
    results: tuple[EpisodeResult, ...]
    wall_s: float  # the unit's wall time in the worker, model loading included
    worker: str  # host:pid that computed it
    machine: dict | None = None  # mbq.kernels.machine_record of the worker, with the model's kernel path


# ----------------------------------------------------------------------------------------------------
# the worker side (pure: no registry)
# ----------------------------------------------------------------------------------------------------

_models: dict[tuple[str, str, str], nn.Module] = {}
_variants: OrderedDict[tuple[str, str, str, str], nn.Module] = OrderedDict()
_pinned: str | None = None  # this worker's own device (`pin_device`), for units that ask for "auto"/"cuda"


def pin_device(device: str | None) -> str | None:
    """Give this (worker) process its own device: units asking for "auto" or "cuda" run there.

    LocalExecutor calls it in each worker with the next device of its list; on a Dask cluster,
    `DaskExecutor(devices=...)` calls it on each worker. Returns the device pinned before.
    """
    global _pinned
    before, _pinned = _pinned, device
    return before


def unit_device(spec: str | None) -> str:
    """The device a unit asking for `spec` runs on in this process (resolved, as a string)."""
    from mbq.device import resolve_device  # noqa: PLC0415

    if _pinned is not None and (spec is None or spec in ("auto", "cuda")):
        spec = _pinned
    return str(resolve_device(spec))


def remember_model(path: str, weight_hash: str, model: Any, device: str = "auto") -> None:
    """Hand this process's already loaded full-precision model to the in-process executor (so
    `mbq plan` plans with the model it resolved instead of loading the checkpoint a second time)."""
    _models[(str(path), weight_hash, unit_device(device))] = model


def _base_model(path: str, expected_hash: str, device: str = "cpu"):
    """The full-precision model of a checkpoint on `device` (resolved), loaded once per process and
    checked against its hash."""
    key = (path, expected_hash, device)
    if key not in _models:
        from mbq.device import to_device  # noqa: PLC0415
        from mbq.model import load_model, weight_hash  # noqa: PLC0415

        model = load_model(path)
        got = weight_hash(model.state_dict())
        if got != expected_hash:
            raise IntegrityError(
                f"the checkpoint at {path} has weight hash {got[:12]}, but the study was prepared for "
                f"{expected_hash[:12]}; the file changed (or a worker sees another file under that path)"
            )
        _models[key] = to_device(model, device)
    return _models[key]


def _variant_model(unit: WorkUnit, base: nn.Module, resolved: ResolvedVariant) -> nn.Module:
    # keyed by the checkpoint's path too: two folders with the same weights may differ in config
    # (frameskip, task), and each variant is built from its own folder's model
    key = (unit.model_path, unit.weight_hash, resolved.content_hash, str(next(base.parameters()).device))
    if key in _variants:
        _variants.move_to_end(key)
        return _variants[key]
    from mbq.quant import apply_variant  # noqa: PLC0415

    model = apply_variant(base, resolved).eval()
    _variants[key] = model
    while len(_variants) > _CACHE_VARIANTS:
        _variants.popitem(last=False)
    return model


def _unit_model(unit: WorkUnit):
    """(quantized model, full-precision model, budget) of a unit."""
    from mbq.plan import Budget  # noqa: PLC0415
    from mbq.quant import ResolvedVariant  # noqa: PLC0415

    base = _base_model(unit.model_path, unit.weight_hash, unit_device(unit.device))
    model = _variant_model(unit, base, ResolvedVariant.from_json(unit.variant_json))
    b = dict(unit.budget)
    return model, base, Budget.from_dict(b.pop("name"), b)


def run_unit(unit: WorkUnit) -> UnitResult:
    """Plan one unit's episodes (in whatever process this runs); pure apart from the model cache."""
    import socket  # noqa: PLC0415

    import torch  # noqa: PLC0415

    from mbq.plan import plan_episodes  # noqa: PLC0415

    from mbq.execute import run_machine_record  # noqa: PLC0415
    from mbq.model.rowblocks import memory_limit  # noqa: PLC0415

    t0 = time.perf_counter()
    if unit.threads:
        torch.set_num_threads(unit.threads)
    model, base, budget = _unit_model(unit)
    with memory_limit(unit.max_memory):
        results = plan_episodes(model, [e.spec() for e in unit.episodes], budget, reference_model=base)
        machine = run_machine_record(model)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    return UnitResult(
        run_id=unit.run_id,
        episodes=tuple(e.episode for e in unit.episodes),
        results=tuple(results),
        wall_s=time.perf_counter() - t0,
        worker=worker,
        machine={**machine, "worker": worker},
    )


def _plan_in_process(units: Sequence[WorkUnit], on_episode: Any, max_batch: int) -> Iterator[UnitResult]:
    """Units of one configuration (model, variant, budget) planned together in this process, in
    planner calls of at most max_batch episodes (`mbq.execute.batch_chunks`: a batch-oracle run is
    never split); on_episode(task, result) as each episode finishes; a unit's result once its
    episodes are all done (wall_s: the sum of its episodes' batch shares, model loading not included)."""
    import socket  # noqa: PLC0415

    from mbq.execute import compute_episodes, run_machine_record  # noqa: PLC0415
    from mbq.model.rowblocks import memory_limit  # noqa: PLC0415

    model, base, budget = _unit_model(units[0])
    with memory_limit(units[0].max_memory):
        machine = run_machine_record(model)
    left = {u.run_id: len(u.episodes) for u in units}
    got: dict[tuple[int, int], Any] = {}
    emitted: list[UnitResult] = []
    worker = f"{socket.gethostname()}:{os.getpid()}"

    def done(task: EpisodeTask, result: Any) -> None:
        got[(task.run_id, task.episode)] = result
        left[task.run_id] -= 1
        if on_episode is not None:
            on_episode(task, result)
        if left[task.run_id] == 0:
            u = next(x for x in units if x.run_id == task.run_id)
            res = tuple(got[(u.run_id, e.episode)] for e in u.episodes)
            emitted.append(UnitResult(u.run_id, tuple(e.episode for e in u.episodes), res,
                                      float(sum(r.wall_time_s for r in res)), worker, machine=machine))

    tasks = [e for u in units for e in u.episodes]
    # one planner call at a time, so the units it finished are handed on before the next call starts
    from mbq.execute import batch_chunks  # noqa: PLC0415

    for chunk in batch_chunks(tasks, budget, max_batch):
        with memory_limit(units[0].max_memory):
            compute_episodes(model, chunk, budget, reference_model=base, on_done=done, max_batch=max_batch)
        while emitted:
            yield emitted.pop(0)


def _init_local_worker(threads: int, parent_pid: int, devices: Any = None) -> None:
    import threading  # noqa: PLC0415

    import torch  # noqa: PLC0415

    torch.set_num_threads(threads)
    if devices is not None:  # a queue of the devices to hand out, one per worker
        import queue  # noqa: PLC0415

        try:
            pin_device(devices.get(timeout=30))
        except queue.Empty:
            pass  # more workers than devices (a replaced worker): it takes what the unit asks for

    # A parent killed outright (SIGKILL, the OOM killer) cannot shut the pool down; without this watch
    # its idle workers would wait on the task queue forever.
    def watch_parent() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(0)

    threading.Thread(target=watch_parent, name="mbq-parent-watch", daemon=True).start()


# ----------------------------------------------------------------------------------------------------
# executors (the parent side)
# ----------------------------------------------------------------------------------------------------


class Executor(Protocol):
    """Runs units somewhere and yields their results as they complete."""

    name: str
    n_workers: int

    def describe(self) -> str: ...
    def run(self, units: Sequence[WorkUnit]) -> Iterator[UnitResult]: ...


class SerialExecutor:
    """Every unit in this process, in order; consecutive units of one configuration (model, variant,
    budget) are planned together in planner calls of at most max_batch episodes, and on_episode
    (task, result) is called as each episode finishes (the planning loop commits it there)."""

    name = "serial"
    n_workers = 1

    def __init__(self, max_batch: int = 64):
        self.max_batch = max_batch

    def describe(self) -> str:
        return "serial (this process)"

    def run(self, units: Sequence[WorkUnit], on_episode: Any = None) -> Iterator[UnitResult]:
        i = 0
        while i < len(units):
            key = _config_key(units[i])
            j = i
            while j < len(units) and _config_key(units[j]) == key:
                j += 1
            yield from _plan_in_process(units[i:j], on_episode, self.max_batch)
            i = j


def _config_key(u: WorkUnit) -> tuple:
    return (u.model_path, u.weight_hash, u.variant_json, sorted(u.budget.items()), u.threads, u.device, u.max_memory)


def worker_devices(spec: str | None, workers: int) -> list[str] | None:
    """The device of each of `workers` local workers: on a machine with several CUDA devices, a
    `--device` of auto or cuda gives worker i the device cuda:(i mod count); None otherwise (every
    worker then takes the device `spec` names)."""
    import torch  # noqa: PLC0415

    if spec not in (None, "auto", "cuda") or not torch.cuda.is_available() or torch.cuda.device_count() < 2:
        return None
    n = torch.cuda.device_count()
    return [f"cuda:{i % n}" for i in range(workers)]


class LocalExecutor:
    """`workers` spawned processes on this machine, each with `threads` torch threads; with
    `devices`, worker i owns devices[i] (see `worker_devices`)."""

    name = "local"

    def __init__(self, workers: int, threads: int | None = None, devices: Sequence[str] | None = None):
        if workers < 1:
            raise ConfigError(f"--workers must be at least 1 (got {workers})")
        if devices is not None and len(devices) < workers:
            raise ConfigError(f"{workers} workers but {len(devices)} devices; give one device per worker")
        self.n_workers = workers
        # Split the cores between the workers: oversubscribed torch threads slow every worker down.
        self.threads = threads or max(1, (os.cpu_count() or 1) // workers)
        self.devices = None if devices is None else list(devices)

    def describe(self) -> str:
        on = f", devices {', '.join(self.devices[: self.n_workers])}" if self.devices else ""
        return f"{self.n_workers} local worker processes ({self.threads} torch thread(s) each{on})"

    def run(self, units: Sequence[WorkUnit]) -> Iterator[UnitResult]:
        import multiprocessing as mp  # noqa: PLC0415
        from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: PLC0415

        if not units:
            return
        ctx = mp.get_context("spawn")
        n = min(self.n_workers, len(units))
        queue = None
        if self.devices:
            queue = ctx.Queue()
            for d in self.devices[:n]:
                queue.put(d)
        pool = ProcessPoolExecutor(
            max_workers=n, mp_context=ctx, initializer=_init_local_worker, initargs=(self.threads, os.getpid(), queue),
        )
        futures = [pool.submit(run_unit, u) for u in units]
        finished = False
        try:
            for f in as_completed(futures):
                yield f.result()
            finished = True
        finally:
            for f in futures:
                f.cancel()
            if not finished:
                # stopping early (Ctrl-C, a failed cell): the cells in flight are abandoned (their runs are
                # released by the caller), so their workers are stopped rather than waited for
                stop = getattr(pool, "terminate_workers", None)  # Python >= 3.14
                if stop is not None:
                    stop()
                else:
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.terminate()
            pool.shutdown(wait=finished, cancel_futures=True)


def _import_distributed():
    try:
        import distributed  # noqa: PLC0415
    except ImportError:
        raise ConfigError(f"--executor dask needs dask.distributed, which is not installed: {DASK_INSTALL}") from None
    return distributed


class DaskExecutor:
    """Units as tasks on a dask.distributed cluster (the scheduler at `address`).

    The workers need mbq installed and the checkpoint readable under the same path.
    threads: torch threads per task (default 1, to match one Dask thread per task).
    resources: Dask worker resources each unit asks for (e.g. {"GPU": 1} on workers started with
    `--resources GPU=1`: one unit per GPU at a time). devices: worker i (in the scheduler's order of
    addresses) owns devices[i], pinned when the executor connects (`pin_device`); without it a unit
    asking for auto or cuda takes the worker's default device (its CUDA_VISIBLE_DEVICES GPU).
    """

    name = "dask"

    def __init__(self, address: str, threads: int | None = 1, timeout_s: float = 30.0,
                 resources: dict[str, float] | None = None, devices: Sequence[str] | None = None):
        if not address:
            raise ConfigError("--executor dask needs --scheduler ADDRESS (e.g. tcp://10.0.0.5:8786)")
        self.address, self.threads, self.timeout_s = address, threads, timeout_s
        self.resources = dict(resources) if resources else None
        self.devices = list(devices) if devices else None
        self.n_workers = 0
        self._client = None

    def describe(self) -> str:
        out = f"Dask cluster at {self.address}" + (f" ({self.n_workers} workers)" if self.n_workers else "")
        if self.resources:
            out += ", each unit holding " + ", ".join(f"{k}={v:g}" for k, v in sorted(self.resources.items()))
        return out

    def connect(self):
        """Connect (once); raises ConfigError when the scheduler cannot be reached."""
        if self._client is None:
            distributed = _import_distributed()
            try:
                self._client = distributed.Client(self.address, timeout=self.timeout_s, set_as_default=False)
            except (OSError, TimeoutError) as e:
                raise ConfigError(f"cannot reach the Dask scheduler at {self.address}: {e}") from None
            workers = sorted(self._client.scheduler_info(n_workers=-1).get("workers", {}))
            self.n_workers = len(workers)
            if self.devices:
                if len(self.devices) < len(workers):
                    raise ConfigError(f"the Dask cluster has {len(workers)} workers but {len(self.devices)} devices "
                                      "were given; give one device per worker")
                for addr, dev in zip(workers, self.devices):
                    self._client.run(pin_device, dev, workers=[addr])
        return self._client

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def run(self, units: Sequence[WorkUnit]) -> Iterator[UnitResult]:
        if not units:
            return
        distributed = _import_distributed()
        client = self.connect()
        units = [u if u.threads is not None or self.threads is None else _with_threads(u, self.threads) for u in units]
        # pure=False: a unit is cheap to describe but must run even if an identical one ran before
        # (the parent decides what is missing; the cluster must not answer from a cache).
        futures = [client.submit(run_unit, u, pure=False, key=f"mbq-run{u.run_id}-{uuid.uuid4().hex[:12]}",
                                 resources=self.resources) for u in units]
        try:
            for f in distributed.as_completed(futures, loop=client.loop):
                yield f.result()
        finally:
            client.cancel(futures)


def _with_threads(u: WorkUnit, threads: int) -> WorkUnit:
    from dataclasses import replace  # noqa: PLC0415

    return replace(u, threads=threads)


def default_workers() -> int:
    """Local workers when none are asked for: one per CPU core this process may use.

    One single-threaded process per core plans faster than one process with a thread per core (the
    model's small matrix products scale poorly over threads, worst on a busy machine), and the outcome
    is the same either way.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def make_executor(kind: str = "local", *, workers: int | None = None, scheduler: str | None = None,
                  device: str | None = None, resources: dict[str, float] | None = None) -> Executor:
    """The executor for `mbq study run`: 'local' (serial when workers == 1; None = one per core) or 'dask'.

    device: the --device asked for; on a machine with several CUDA devices, local workers asking
    for auto or cuda get one each (`worker_devices`). resources: Dask worker resources per unit.
    """
    if kind == "local":
        workers = default_workers() if workers is None else workers
        if workers <= 1:
            return SerialExecutor()
        return LocalExecutor(workers, threads=1, devices=worker_devices(device, workers))
    if kind == "dask":
        _import_distributed()
        return DaskExecutor(scheduler or "", resources=resources)
    raise ConfigError(f"unknown executor {kind!r}; valid: local, dask")


__all__ = [
    "DASK_INSTALL",
    "DaskExecutor",
    "EpisodeWork",
    "Executor",
    "LocalExecutor",
    "SerialExecutor",
    "UnitResult",
    "WorkUnit",
    "default_workers",
    "make_executor",
    "pin_device",
    "remember_model",
    "run_unit",
    "unit_device",
    "worker_devices",
]
