"""Options and helpers shared by the command modules."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer
from rich.console import Console, ConsoleDimensions

from mbq.errors import InputError

if TYPE_CHECKING:
    from mbq.db import EpisodeInfo
    from mbq.model.resolve import ModelChoice

DEFAULT_DB = Path("mbq.db")

DbOption = Annotated[
    Path,
    typer.Option(
        "--db",
        envvar="MBQ_DB",
        help="SQLite registry file (env MBQ_DB). Artifacts are stored in a folder beside it.",
        dir_okay=False,
    ),
]

ModelOption = Annotated[
    str,
    typer.Option("--model", "-m", envvar="MBQ_MODEL", help="Model name in the registry, a checkpoint path, or 'default'."),
]

DeviceOption = Annotated[
    str,
    typer.Option(
        "--device", envvar="MBQ_DEVICE",
        help="Where the model runs: auto (CUDA, then MPS, then the CPU), cpu, cuda, cuda:N or mps (env MBQ_DEVICE). "
             "Outcomes are computed in fp32 (TF32 off) on every device; the device is recorded with every run.",
    ),
]

MaxMemoryOption = Annotated[
    Optional[str],
    typer.Option(
        "--max-memory", envvar="MBQ_MAX_MEMORY",
        help="Device memory the planner's batches may use, e.g. 8GiB or 500MB (default: 80 % of a GPU's memory; "
             "on the CPU only when given). CPU outcomes do not depend on it; on a GPU keep one value per study "
             "(the kernels' row count follows it).",
    ),
]

PrecisionOption = Annotated[
    str,
    typer.Option(
        "--precision",
        help="Compute precision of the model's forward: fp32 (default), or bf16 / fp16 autocast, which plans each "
             "variant as <variant>@bf16 (its own variant, never pooled with fp32 outcomes).",
    ),
]


def pick_device(device: str) -> str:
    """Check --device before any work (one clear line for a device torch cannot reach); returns it."""
    from mbq.device import resolve_device

    resolve_device(device)
    return device


def with_precision(variants: list[str], precision: str) -> list[str]:
    """--precision bf16: each variant as <variant>@bf16 (a variant that already names one is kept)."""
    from mbq.device import PRECISIONS

    if precision not in PRECISIONS:
        raise InputError(f"--precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return list(variants)
    return [v if "@" in v else f"{v}@{precision}" for v in variants]


PIPE_WIDTH = 10_000  # piped or redirected output: wide enough that no table cuts a number or a header


class _Console(Console):
    """A rich console that, when its output is not a terminal, never narrows tables to 80 columns
    (rich's default then, or $COLUMNS): a file or a pipe gets every number and header whole."""

    @property
    def size(self) -> ConsoleDimensions:
        if not self.is_terminal:
            return ConsoleDimensions(PIPE_WIDTH, super().size.height)
        return super().size

    @size.setter
    def size(self, new_size) -> None:
        Console.size.fset(self, new_size)

    def on_broken_pipe(self) -> None:
        """The reader of the output went away (`mbq variants list | head -1`): stop quietly with exit 0, as
        `git log | head` does (rich's default exits 1)."""
        self.quiet = True
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self.file.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        raise SystemExit(0)


PROGRESS_EVERY_S = 30.0  # a line this often when the output is a file or a pipe ($MBQ_PROGRESS_S overrides)


class PlainProgress:
    """What a rich Progress shows, as a plain line every PROGRESS_EVERY_S seconds, for output that is not a
    terminal (`mbq study run > run.log`): rich draws nothing there until the end, so a long command
    looked dead. Implements the part of rich.progress.Progress that mbq's commands use."""

    def __init__(self, *columns: Any, console: Any = None, transient: bool = False, every_s: float | None = None):
        import time

        self.console = console
        self._clock = time.monotonic
        env = os.environ.get("MBQ_PROGRESS_S")
        self.every_s = every_s if every_s is not None else float(env) if env else PROGRESS_EVERY_S
        self._tasks: dict[int, dict[str, Any]] = {}
        self._t0 = self._last = self._clock()

    def __enter__(self) -> "PlainProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._t0 = self._last = self._clock()

    def stop(self) -> None:
        if self._tasks and any(t["completed"] for t in self._tasks.values()):
            self._line()
        self._tasks = {}

    def add_task(self, description: str, total: float | None = None, completed: float = 0, **fields: Any) -> int:
        tid = len(self._tasks)
        self._tasks[tid] = {"description": description, "total": total, "completed": completed, "start": completed,
                            "fields": {k: v for k, v in fields.items() if k not in ("start", "visible")}}
        return tid

    def update(self, task_id: int, *, advance: float | None = None, completed: float | None = None,
               total: float | None = None, description: str | None = None, **fields: Any) -> None:
        t = self._tasks.get(task_id)
        if t is None:
            return
        t["fields"].update({k: v for k, v in fields.items() if k not in ("refresh", "visible")})
        if total is not None:
            t["total"] = total
        if completed is not None:
            t["completed"] = completed
        if advance:
            t["completed"] += advance
        if description is not None:
            t["description"] = description
        if self._clock() - self._last >= self.every_s:
            self._line()

    def _line(self) -> None:
        now = self._clock()
        self._last = now
        elapsed = now - self._t0
        parts = []
        for t in self._tasks.values():
            done, total = t["completed"], t["total"]
            part = f"{t['description']}: {done:g}" + (f"/{total:g}" if total else "")
            rate = (done - t["start"]) / elapsed if elapsed > 0 else 0.0
            if total and rate > 0 and done < total:
                part += f", ETA {_duration((total - done) / rate)}"
            extra = " ".join(str(v) for v in t["fields"].values() if str(v).strip())
            parts.append(part + (f" ({extra})" if extra else ""))
        (self.console or console).print(f"[{_duration(elapsed)}] " + "; ".join(parts), markup=False,
                                        highlight=False, soft_wrap=True)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def make_progress(*columns: Any, console: Any, transient: bool = False) -> Any:
    """A rich Progress on a terminal; elsewhere a PlainProgress printing a line every ~30 s."""
    if getattr(console, "is_terminal", False):
        from rich.progress import Progress

        return Progress(*columns, console=console, transient=transient)
    return PlainProgress(*columns, console=console, transient=transient)


JsonFlag = Annotated[bool, typer.Option("--json", help="Print one JSON document instead of tables.")]


def emit_json(doc) -> None:
    """Print `doc` as JSON on stdout (non-finite floats as null, so any JSON reader takes it)."""
    import json
    import math

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    typer.echo(json.dumps(clean(doc), indent=2, default=str, allow_nan=False))


console = _Console()
err_console = _Console(stderr=True)


@dataclass(frozen=True)
class StoredEpisode:
    """One stored episode with what it takes to replay it (read by `runs show --episode`, `env render --run`)."""

    run_ref: str  # e.g. "3 (fp32/bA/1)"
    episode: int
    success: bool
    start: tuple[float, ...]  # the task's whole start state ((x, y) for the Wall)
    goal: tuple[float, ...]
    layout: dict  # the task parameters as stored ({"W": ..., "D": ...} for the Wall, {} for PushT)
    final: tuple[float, ...] | None  # the whole final state (None: not stored)
    actions: Any  # (T, 2) float64 raw env actions, or None: stored before mbq recorded them
    row: EpisodeInfo
    signals: dict
    task: str = "wall"  # the world (the goal set's env)


def stored_episode(db: Path, run: str, episode: int) -> StoredEpisode:
    """Episode `episode` of run `run` (id or variant/budget/seed); one clear error when it is not stored."""
    from mbq.db import open_registry

    with open_registry(db, readonly=True) as reg:
        r = reg.find_run(run)
        rows = {e.episode: (e, sig) for e, sig in reg.episode_rows(r.run.id)}
        if episode not in rows:
            have = sorted(rows)
            shown = f"{have[0]}..{have[-1]}" if have and have == list(range(have[0], have[-1] + 1)) else ", ".join(map(str, have))
            raise InputError(f"run {r.run.id} ({r.ref}) has no stored episode {episode}; stored: {shown or 'none'}")
        e, sig = rows[episode]
        g = reg.goal(e.goal_id)
        gs = reg.goal_set(r.goal_set)
    start = g.start_state or (g.start_x, g.start_y)
    goal = g.goal_state or (g.goal_x, g.goal_y)
    return StoredEpisode(
        run_ref=f"{r.run.id} ({r.ref})", episode=episode, success=bool(e.success), start=start, goal=goal,
        layout=g.layout, final=e.final_state, actions=e.executed_actions(), row=e, signals=sig,
        task=e.task or gs.env,
    )


def pick_source(present: list[str], wanted: str | None) -> str:
    """The source to read (`mbq stats`, `mbq report`): `wanted` ("mbq", "import:<name>" or just the name),
    or the only one with results; one clear error when there is none, several, or no such source."""
    from mbq.errors import UnknownNameError

    if wanted is not None:
        for cand in (wanted, f"import:{wanted}"):
            if cand in present:
                return cand
        raise UnknownNameError("source", wanted, present, hint="sources with results in the registry")
    if not present:
        raise InputError("the registry has no results yet; run `mbq plan` or `mbq import outcomes FILE.csv` first")
    if len(present) > 1:
        raise InputError(
            f"the registry holds results of several sources ({', '.join(present)}); choose one with --source"
        )
    return present[0]


def known_budget(name: str) -> bool:
    """True if `name` is a built-in budget or one of the user budgets file ($MBQ_BUDGETS)."""
    from mbq.errors import MbqError
    from mbq.plan import get_budget, load_budgets

    try:
        extra = load_budgets(Path(os.environ["MBQ_BUDGETS"])) if os.environ.get("MBQ_BUDGETS") else None
        get_budget(name, extra)
    except (MbqError, OSError):
        return False
    return True


def check_variant_name(variant: str) -> None:
    """Reject an unknown variant name before any model is loaded (a bit-map path is checked when resolved)."""
    from mbq.quant.variants import looks_like_path, parse_variant_name, split_compute

    variant = split_compute(variant)[0]
    if not looks_like_path(variant):
        parse_variant_name(variant)


def known_variant(name: str) -> bool:
    """True if `name` follows the variant naming grammar (a file path is not a name)."""
    from mbq.errors import MbqError
    from mbq.quant.variants import looks_like_path

    if looks_like_path(name):
        return False
    try:
        check_variant_name(name)
    except MbqError:
        return False
    return True


def load_model_ref(ref: str, db: Path | None = None, *, allow_preset: bool = False) -> ModelChoice:
    """Resolve --model (`mbq.model.resolve.resolve_model_ref`), names recorded in the registry at `db`
    included; the registry is opened read-only, and only when the reference is no file, preset or 'default'."""
    from mbq.model.resolve import resolve_model_ref

    def recorded(what: str):
        def read():
            if db is None or not Path(db).exists():
                return {}
            from mbq.db import open_registry

            with open_registry(db, readonly=True) as reg:
                return getattr(reg, what)()
        return read

    hint = "or a checkpoint folder / model.json written by `mbq train`" + (f"; registry {db}" if db else "")
    return resolve_model_ref(ref, recorded("model_paths"), allow_preset=allow_preset, hint=hint,
                             hashes=recorded("model_hashes"))


def no_results(kind: str, name: str, source: str, have: list[str], plan_hint: str) -> Exception:
    """NoMatch for a known variant or budget that has no results yet: not a typo, so not an error (exit 0),
    and it says how to get them. An unknown name is an UnknownNameError instead (`check_filters`)."""
    from mbq.errors import NoMatch

    msg = f"no runs match: {kind} {name!r} is known but has no results in {source}"
    msg += f" ({kind}s with results: {', '.join(have) or 'none'})"
    if source == "mbq":
        msg += f"; plan it with `{plan_hint}`"
    return NoMatch(msg)


def check_filters(reg: Any, *, variant: str | None = None, budget: str | None = None, goals: str | None = None,
                  model: str | None = None) -> None:
    """The one rule of every command that filters (export, runs list, stats, report): a name that names
    nothing stored and nothing mbq knows is an UnknownNameError listing the valid names; a name that
    exists (stored, shipped, or a valid variant name) passes, and matching nothing is then NoMatch."""
    from mbq.errors import UnknownNameError
    from mbq.records import match_name

    if variant is not None:
        try:
            reg.find_variant(variant)
        except UnknownNameError:
            if not known_variant(variant):
                raise
    if budget is None and goals is None and model is None:
        return
    prov = reg.provenance(source="mbq")
    if budget is not None:
        stored = sorted(prov.get("budgets") or {})
        if budget not in stored and not known_budget(budget):
            raise UnknownNameError("budget", budget, stored, hint="budgets stored in the registry")
    if goals is not None:
        names = reg.goal_set_names()
        if goals not in names:
            raise UnknownNameError("goal set", goals, names, hint="goal sets stored in the registry")
    if model is not None:
        from mbq.model.checkpoint import SHIPPED_MODELS

        models = prov.get("models") or []
        if model not in SHIPPED_MODELS and not match_name(model, models, lambda m: (m["name"],),
                                                          lambda m: m["weight_hash"]):
            raise UnknownNameError("model", model, sorted({m["name"] for m in models}),
                                   hint="models stored in the registry (name or weight hash)")


def plural(n: int, word: str, many: str | None = None) -> str:
    """'1 run', '2 runs', '1,000 goals'."""
    return f"{n:,} {word if n == 1 else (many or word + 's')}"


def check_writable_dir(folder: Path, option: str = "--out", shown: Path | None = None) -> None:
    """Fail with one clear line, before any work, when `folder` cannot be created or written to.

    Probes with a real temporary entry (permissions, read-only file systems and /proc all answer
    honestly that way), and leaves nothing behind: a folder that does not exist yet is not made here.
    """
    folder = Path(folder)
    shown = folder if shown is None else shown
    probe_in = folder
    while not probe_in.exists():
        if probe_in.parent == probe_in:
            break
        probe_in = probe_in.parent
    if probe_in.exists() and not probe_in.is_dir():
        what = "is not a folder" if probe_in == shown else f"cannot be written: {probe_in} is not a folder"
        raise InputError(f"{option} {shown} {what}; choose another {option}")
    try:
        if probe_in == folder:
            with tempfile.TemporaryFile(dir=folder):
                pass
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".mbq-probe-", dir=probe_in))
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise InputError(f"{option} {shown} cannot be written ({reason} in {probe_in}); choose another {option}") from None


def check_writable_file(path: Path, option: str = "--out") -> None:
    """Like `check_writable_dir` for a file to write: its folder must be writable, and it not a folder."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{option} {path} is a folder; give a file name")
    check_writable_dir(path.parent, option, shown=path)
