"""The SQLite registry: table models, sessions, migrations, and the record API others read through.

One file (default `./mbq.db`, `--db` / `MBQ_DB`) holds everything a study produced; packed variants and
figures go in the artifacts folder beside it (`<stem>-artifacts/`, so `mbq.db` -> `mbq-artifacts/`).

Crash and concurrency safety:
- WAL journal, verified after it is set (a filesystem without shared memory cannot do WAL: we refuse with
  a clear RegistryError instead of silently running without it); `busy_timeout`; `foreign_keys=ON`.
- pysqlite's own transaction handling is switched off (`isolation_level=None`) and every write
  transaction is opened with `BEGIN IMMEDIATE`, so two writers never deadlock on a lock upgrade; reads
  use a deferred `BEGIN` and see one snapshot.
- The schema is built only by the named, ordered migrations in `MIGRATIONS` (frozen SQL, never edited
  once released); a registry written by a newer mbq is refused; a file that is not SQLite, or is damaged,
  raises RegistryError.
- Natural unique keys (run = model x variant x budget x goal set x seed; episode = run x index; imported
  episodes keyed by source x variant x budget x seed x episode) make double counting impossible.

The table models here are the storage shape only. What leaves this module are the plain records of
`mbq.records`, which the statistics and the report consume without ever touching SQL.

Variant sizes depend on the model a variant is applied to (the same bit map on the default model and on
the DINO-WM shape give different MiB), so they live in `variant_sizes` keyed by (variant, model), and for
imported results in `external_variants`, rather than on the variant row itself.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import socket
import sqlite3
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy import exc as sa_exc
from sqlmodel import Field, Session, SQLModel, select

from mbq import __version__
from mbq.errors import RegistryError, UnknownNameError
from mbq.records import SIGNALS, EpisodeRecord, RunRecord, VariantInfo, budget_rules

RUN_STATES = ("pending", "running", "done", "failed")
BUSY_TIMEOUT_MS = 30_000

# Run-level signals: the original's batch definitions (one Frobenius norm over all episodes of a run).
RUN_SIGNALS = ("batch_div_visual_emb", "batch_div_proprio_emb")


class DuplicateError(RegistryError):
    """A row with the same natural key is already stored (e.g. the same episode of the same run)."""


def utcnow() -> str:
    """Current UTC time as ISO-8601 text (what every timestamp column stores)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def parse_time(value: str | None) -> datetime | None:
    return datetime.fromisoformat(value) if value else None


def _json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


# ----------------------------------------------------------------------------------------------------
# Table models (storage shape; must match the schema the migrations build, which a test checks)
# ----------------------------------------------------------------------------------------------------


class ModelRow(SQLModel, table=True):
    __tablename__ = "models"
    id: int | None = Field(default=None, primary_key=True)
    name: str
    weight_hash: str = Field(unique=True)
    path: str | None = None
    config_json: str = "{}"
    created_at: str = Field(default_factory=utcnow)


class VariantRow(SQLModel, table=True):
    __tablename__ = "variants"
    id: int | None = Field(default=None, primary_key=True)
    content_hash: str = Field(unique=True)
    name: str  # display name: the first name it was registered under
    aliases_json: str = "[]"  # every other name seen for this configuration
    bitmap_json: str = "{}"  # per-layer bits
    method: str = "rtn"
    options_json: str = "{}"
    family: str = "custom"
    encoder_bits: int | None = None
    predictor_bits: int | None = None
    retention_pct: int | None = None
    retention_order: str | None = None
    config_json: str = "{}"  # the resolved configuration as the quant module serialises it
    created_at: str = Field(default_factory=utcnow)

    @property
    def aliases(self) -> tuple[str, ...]:
        return tuple(json.loads(self.aliases_json))


class VariantSizeRow(SQLModel, table=True):
    __tablename__ = "variant_sizes"
    __table_args__ = (sa.UniqueConstraint("variant_id", "model_id"),)
    id: int | None = Field(default=None, primary_key=True)
    variant_id: int = Field(foreign_key="variants.id")
    model_id: int = Field(foreign_key="models.id")
    size_mib: float | None = None  # paper convention, whole model
    groups_json: str = "{}"  # paper-convention MiB per module group
    disk_bytes: int | None = None
    artifact_path: str | None = None


class GoalSetRow(SQLModel, table=True):
    __tablename__ = "goal_sets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    env: str = "wall"
    layout_json: str = "{}"
    sampler: str = ""  # how the states were drawn (documented generator keying)
    created_at: str = Field(default_factory=utcnow)


class GoalRow(SQLModel, table=True):
    __tablename__ = "goals"
    __table_args__ = (sa.UniqueConstraint("goal_set_id", "seed", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    goal_set_id: int = Field(foreign_key="goal_sets.id")
    seed: int
    episode: int
    start_x: float
    start_y: float
    goal_x: float
    goal_y: float
    layout_json: str = "{}"
    init_dist: float
    # the full start and goal states as JSON lists, for worlds whose state is more than the Wall's (x, y)
    # (migration 6, "goal_states_json"); NULL on Wall goals, whose states are (start_x, start_y) etc.
    start_json: str | None = None
    goal_json: str | None = None


class BudgetRow(SQLModel, table=True):
    __tablename__ = "budgets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    content_hash: str = Field(unique=True)
    fields_json: str = "{}"
    created_at: str = Field(default_factory=utcnow)
    renamed_from: str | None = None  # the name before migration budget_rules (which named its rules)


class RunRow(SQLModel, table=True):
    __tablename__ = "runs"
    __table_args__ = (
        sa.UniqueConstraint("model_id", "variant_id", "budget_id", "goal_set_id", "seed", "noise_rep"),
    )
    id: int | None = Field(default=None, primary_key=True)
    model_id: int = Field(foreign_key="models.id")
    variant_id: int = Field(foreign_key="variants.id")
    budget_id: int = Field(foreign_key="budgets.id")
    goal_set_id: int = Field(foreign_key="goal_sets.id")
    seed: int
    noise_rep: int = 0  # planner-noise repetition of the same goals (0 = the episode's original noise seed)
    state: str = "pending"
    n_episodes: int = 0  # episodes asked for (the largest --episodes so far)
    attempt: int = 0
    heartbeat: str | None = None
    pid: int | None = None
    host: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    code_version: str | None = None
    error: str | None = None
    created_at: str = Field(default_factory=utcnow)
    # JSON list of the distinct machines that planned the run's episodes (mbq.kernels.machine_record:
    # CPU, vector extensions, torch, oneDNN, kernel path); NULL before migration run_machine
    machine_json: str | None = None


class EpisodeRow(SQLModel, table=True):
    __tablename__ = "episodes"
    __table_args__ = (sa.UniqueConstraint("run_id", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="runs.id")
    goal_id: int = Field(foreign_key="goals.id")
    episode: int
    success: bool
    final_dist: float | None = None
    init_dist: float
    mpc_iters: int | None = None
    env_steps: int | None = None
    wall_time_s: float | None = None
    forward_passes: int | None = None
    final_x: float | None = None
    final_y: float | None = None
    attempt: int = 0
    created_at: str = Field(default_factory=utcnow)
    # The executed raw env actions, (env_steps, 2) little-endian float64 (`pack_actions`), and the
    # episode's CEM noise seed; NULL for episodes stored before migration 5 ("not recorded").
    actions: bytes | None = None
    noise_seed: int | None = Field(default=None, sa_column=sa.Column(sa.BigInteger, nullable=True))


def run_machines(machine_json: str | None) -> list[dict[str, Any]]:
    """runs.machine_json -> the list of machine records ([] when not recorded)."""
    if not machine_json:
        return []
    try:
        got = json.loads(machine_json)
    except ValueError:
        return []
    return [m for m in got if isinstance(m, dict)] if isinstance(got, list) else []


def pack_actions(actions: Any) -> bytes:
    """(T, 2) raw env actions -> the bytes stored in episodes.actions (float64, exact on replay)."""
    import numpy as np

    a = np.ascontiguousarray(np.asarray(actions, dtype="<f8").reshape(-1, 2))
    return a.tobytes()


def unpack_actions(blob: bytes | None):
    """episodes.actions -> (T, 2) float64 array; None when the episode's actions were not recorded."""
    if blob is None:
        return None
    import numpy as np

    return np.frombuffer(blob, dtype="<f8").reshape(-1, 2).copy()


class EpisodeSignalRow(SQLModel, table=True):
    __tablename__ = "episode_signals"
    episode_id: int = Field(foreign_key="episodes.id", primary_key=True)
    name: str = Field(primary_key=True)
    value: float


class RunSignalRow(SQLModel, table=True):
    __tablename__ = "run_signals"
    run_id: int = Field(foreign_key="runs.id", primary_key=True)
    name: str = Field(primary_key=True)
    value: float


class ExternalSourceRow(SQLModel, table=True):
    __tablename__ = "external_sources"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    file_hash: str
    path: str | None = None
    imported_at: str = Field(default_factory=utcnow)
    notes_json: str = "{}"


class ExternalVariantRow(SQLModel, table=True):
    __tablename__ = "external_variants"
    source_id: int = Field(foreign_key="external_sources.id", primary_key=True)
    variant_id: int = Field(foreign_key="variants.id", primary_key=True)
    name: str
    size_mib: float | None = None
    disk_bytes: int | None = None


class ExternalRunRow(SQLModel, table=True):
    __tablename__ = "external_runs"
    __table_args__ = (sa.UniqueConstraint("source_id", "variant_id", "budget", "seed"),)
    id: int | None = Field(default=None, primary_key=True)
    source_id: int = Field(foreign_key="external_sources.id")
    variant_id: int = Field(foreign_key="variants.id")
    variant_name: str
    budget: str
    seed: int
    n_episodes: int
    success_rate: float
    mean_final_dist: float | None = None
    size_mib: float | None = None
    signals_json: str = "{}"


class ExternalEpisodeRow(SQLModel, table=True):
    __tablename__ = "external_episodes"
    __table_args__ = (sa.UniqueConstraint("source_id", "variant_id", "budget", "seed", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    source_id: int = Field(foreign_key="external_sources.id")
    variant_id: int = Field(foreign_key="variants.id")
    variant_name: str
    budget: str
    seed: int
    episode: int
    success: bool
    init_dist: float
    final_dist: float | None = None
    signals_json: str = "{}"


class SensitivityRow(SQLModel, table=True):
    """One `mbq sensitivity` measurement: model x settings (key_hash), every unit x width in result_json."""

    __tablename__ = "sensitivities"
    id: int | None = Field(default=None, primary_key=True)
    model_id: int = Field(foreign_key="models.id")
    key_hash: str = Field(unique=True)
    settings_json: str = "{}"
    result_json: str = "{}"
    seconds: float | None = None
    code_version: str | None = None
    created_at: str = Field(default_factory=utcnow)


# ----------------------------------------------------------------------------------------------------
# Migrations: named, ordered, frozen. Append new ones; never edit a released one.
# ----------------------------------------------------------------------------------------------------

_M1_INITIAL = """
CREATE TABLE models (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    weight_hash TEXT NOT NULL UNIQUE,
    path TEXT,
    config_json TEXT NOT NULL DEFAULT '{}',
    created_at TEXT NOT NULL
);
CREATE TABLE variants (
    id INTEGER PRIMARY KEY,
    content_hash TEXT NOT NULL UNIQUE,
    name TEXT NOT NULL,
    aliases_json TEXT NOT NULL DEFAULT '[]',
    bitmap_json TEXT NOT NULL DEFAULT '{}',
    method TEXT NOT NULL DEFAULT 'rtn',
    options_json TEXT NOT NULL DEFAULT '{}',
    family TEXT NOT NULL DEFAULT 'custom',
    encoder_bits INTEGER,
    predictor_bits INTEGER,
    retention_pct INTEGER,
    retention_order TEXT,
    config_json TEXT NOT NULL DEFAULT '{}',
    created_at TEXT NOT NULL
);
CREATE TABLE variant_sizes (
    id INTEGER PRIMARY KEY,
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    model_id INTEGER NOT NULL REFERENCES models(id),
    size_mib REAL,
    groups_json TEXT NOT NULL DEFAULT '{}',
    disk_bytes INTEGER,
    artifact_path TEXT,
    UNIQUE (variant_id, model_id)
);
CREATE TABLE goal_sets (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    env TEXT NOT NULL,
    layout_json TEXT NOT NULL DEFAULT '{}',
    sampler TEXT NOT NULL DEFAULT '',
    created_at TEXT NOT NULL
);
CREATE TABLE goals (
    id INTEGER PRIMARY KEY,
    goal_set_id INTEGER NOT NULL REFERENCES goal_sets(id),
    seed INTEGER NOT NULL,
    episode INTEGER NOT NULL CHECK (episode >= 0),
    start_x REAL NOT NULL,
    start_y REAL NOT NULL,
    goal_x REAL NOT NULL,
    goal_y REAL NOT NULL,
    layout_json TEXT NOT NULL DEFAULT '{}',
    init_dist REAL NOT NULL,
    UNIQUE (goal_set_id, seed, episode)
);
CREATE TABLE budgets (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    content_hash TEXT NOT NULL UNIQUE,
    fields_json TEXT NOT NULL DEFAULT '{}',
    created_at TEXT NOT NULL
);
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    model_id INTEGER NOT NULL REFERENCES models(id),
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    budget_id INTEGER NOT NULL REFERENCES budgets(id),
    goal_set_id INTEGER NOT NULL REFERENCES goal_sets(id),
    seed INTEGER NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending' CHECK (state IN ('pending', 'running', 'done', 'failed')),
    n_episodes INTEGER NOT NULL DEFAULT 0,
    attempt INTEGER NOT NULL DEFAULT 0,
    heartbeat TEXT,
    pid INTEGER,
    host TEXT,
    started_at TEXT,
    finished_at TEXT,
    code_version TEXT,
    error TEXT,
    created_at TEXT NOT NULL,
    UNIQUE (model_id, variant_id, budget_id, goal_set_id, seed)
);
CREATE INDEX ix_runs_state ON runs (state);
CREATE TABLE episodes (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    goal_id INTEGER NOT NULL REFERENCES goals(id),
    episode INTEGER NOT NULL CHECK (episode >= 0),
    success BOOLEAN NOT NULL,
    final_dist REAL,
    init_dist REAL NOT NULL,
    mpc_iters INTEGER,
    env_steps INTEGER,
    wall_time_s REAL,
    forward_passes INTEGER,
    final_x REAL,
    final_y REAL,
    attempt INTEGER NOT NULL DEFAULT 0,
    created_at TEXT NOT NULL,
    UNIQUE (run_id, episode)
);
CREATE TABLE episode_signals (
    episode_id INTEGER NOT NULL REFERENCES episodes(id),
    name TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (episode_id, name)
);
"""

_M2_RUN_SIGNALS_AND_EXTERNAL = """
CREATE TABLE run_signals (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    name TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (run_id, name)
);
CREATE TABLE external_sources (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    file_hash TEXT NOT NULL,
    path TEXT,
    imported_at TEXT NOT NULL,
    notes_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE external_variants (
    source_id INTEGER NOT NULL REFERENCES external_sources(id),
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    name TEXT NOT NULL,
    size_mib REAL,
    disk_bytes INTEGER,
    PRIMARY KEY (source_id, variant_id)
);
CREATE TABLE external_runs (
    id INTEGER PRIMARY KEY,
    source_id INTEGER NOT NULL REFERENCES external_sources(id),
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    variant_name TEXT NOT NULL,
    budget TEXT NOT NULL,
    seed INTEGER NOT NULL,
    n_episodes INTEGER NOT NULL,
    success_rate REAL NOT NULL,
    mean_final_dist REAL,
    size_mib REAL,
    signals_json TEXT NOT NULL DEFAULT '{}',
    UNIQUE (source_id, variant_id, budget, seed)
);
CREATE TABLE external_episodes (
    id INTEGER PRIMARY KEY,
    source_id INTEGER NOT NULL REFERENCES external_sources(id),
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    variant_name TEXT NOT NULL,
    budget TEXT NOT NULL,
    seed INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    success BOOLEAN NOT NULL,
    init_dist REAL NOT NULL,
    final_dist REAL,
    signals_json TEXT NOT NULL DEFAULT '{}',
    UNIQUE (source_id, variant_id, budget, seed, episode)
);
"""

_M3_BUDGET_RULES_SQL = """
ALTER TABLE budgets ADD COLUMN renamed_from TEXT
"""


def _m3_budget_rules(conn: sqlite3.Connection) -> None:
    """Name the judging rules of every budget stored before budgets had them (frozen; never edit).

    Before this migration a budget's `oracle_stop` was a bool and success was latched at any env
    step: true meant ("any_step", "episode"), false ("any_step", "none"). Such a budget is renamed
    `<name>_anystep` (oracle true) or `<name>_anystep_nooracle` (false), its old name kept in
    `renamed_from`, its settings written in today's form, and its content hash recomputed with the
    budget hash of version 2 (so a stored bA becomes exactly the shipped `bA_anystep`, and new runs
    under that name continue its runs). Its runs and episodes stay attached to it.
    """
    for conn_sql in _split_sql(_M3_BUDGET_RULES_SQL):
        conn.execute(conn_sql)
    rows = conn.execute("SELECT id, name, fields_json FROM budgets ORDER BY id").fetchall()
    taken = {name for _, name, _ in rows}
    for bid, name, fields_json in rows:
        try:
            fields = json.loads(fields_json or "{}")
        except ValueError:
            fields = {}
        if not isinstance(fields, dict) or "success_at" in fields:
            continue
        oracle = fields.get("oracle_stop", True)  # the old default
        fields["oracle_stop"] = "episode" if oracle else "none"
        fields["success_at"] = "any_step"
        base = f"{name}_anystep" if oracle else f"{name}_anystep_nooracle"
        new, k = base, 2
        while new in taken:
            new, k = f"{base}{k}", k + 1
        taken.add(new)
        payload = json.dumps({"v": 2, **fields}, sort_keys=True, separators=(",", ":"))
        conn.execute(
            "UPDATE budgets SET name = ?, content_hash = ?, fields_json = ?, renamed_from = ? WHERE id = ?",
            (new, hashlib.sha256(payload.encode()).hexdigest(), _json(fields), name, bid),
        )


_M4_RUNS = """
CREATE TABLE runs_m4 (
    id INTEGER PRIMARY KEY,
    model_id INTEGER NOT NULL REFERENCES models(id),
    variant_id INTEGER NOT NULL REFERENCES variants(id),
    budget_id INTEGER NOT NULL REFERENCES budgets(id),
    goal_set_id INTEGER NOT NULL REFERENCES goal_sets(id),
    seed INTEGER NOT NULL,
    noise_rep INTEGER NOT NULL DEFAULT 0 CHECK (noise_rep >= 0),
    state TEXT NOT NULL DEFAULT 'pending' CHECK (state IN ('pending', 'running', 'done', 'failed')),
    n_episodes INTEGER NOT NULL DEFAULT 0,
    attempt INTEGER NOT NULL DEFAULT 0,
    heartbeat TEXT,
    pid INTEGER,
    host TEXT,
    started_at TEXT,
    finished_at TEXT,
    code_version TEXT,
    error TEXT,
    created_at TEXT NOT NULL,
    UNIQUE (model_id, variant_id, budget_id, goal_set_id, seed, noise_rep)
);
INSERT INTO runs_m4 (id, model_id, variant_id, budget_id, goal_set_id, seed, noise_rep, state, n_episodes, attempt,
                     heartbeat, pid, host, started_at, finished_at, code_version, error, created_at)
    SELECT id, model_id, variant_id, budget_id, goal_set_id, seed, 0, state, n_episodes, attempt,
           heartbeat, pid, host, started_at, finished_at, code_version, error, created_at FROM runs;
DROP TABLE runs;
ALTER TABLE runs_m4 RENAME TO runs;
CREATE INDEX ix_runs_state ON runs (state)
"""


def _m4_run_noise_rep(conn: sqlite3.Connection) -> None:
    """Runs get `noise_rep`, part of their key: the same goals planned again with another planner noise
    seed (frozen; never edit). Every existing run becomes rep 0, which is today's noise seed.

    SQLite cannot change a table's UNIQUE constraint in place, so the table is rebuilt (SQLite's
    documented procedure: foreign keys off around the transaction, checked before it commits).
    """
    for stmt in _split_sql(_M4_RUNS):
        conn.execute(stmt)


_m4_run_noise_rep.foreign_keys_off = True  # type: ignore[attr-defined]


_M5_EPISODE_ACTIONS = """
ALTER TABLE episodes ADD COLUMN actions BLOB;
ALTER TABLE episodes ADD COLUMN noise_seed INTEGER
"""


_M6_GOAL_STATES_JSON = """
ALTER TABLE goals ADD COLUMN start_json TEXT;
ALTER TABLE goals ADD COLUMN goal_json TEXT
"""

_M7_SENSITIVITIES = """
CREATE TABLE sensitivities (
    id INTEGER PRIMARY KEY,
    model_id INTEGER NOT NULL REFERENCES models(id),
    key_hash TEXT NOT NULL UNIQUE,
    settings_json TEXT NOT NULL DEFAULT '{}',
    result_json TEXT NOT NULL DEFAULT '{}',
    seconds REAL,
    code_version TEXT,
    created_at TEXT NOT NULL
);
"""

# Which machine planned a run (issue 22): runs planned before it say "not recorded"
_M_RUN_MACHINE = """
ALTER TABLE runs ADD COLUMN machine_json TEXT
"""


# (version, name, SQL script or a function of the raw connection). Version i is reached by applying
# migrations 1..i in order, all pending ones in one transaction.
MIGRATIONS: tuple[tuple[int, str, Any], ...] = (
    (1, "initial", _M1_INITIAL),
    (2, "run_signals_and_external_sources", _M2_RUN_SIGNALS_AND_EXTERNAL),
    (3, "budget_rules", _m3_budget_rules),
    (4, "run_noise_rep", _m4_run_noise_rep),
    (5, "episode_actions", _M5_EPISODE_ACTIONS),
    (6, "goal_states_json", _M6_GOAL_STATES_JSON),
    (7, "sensitivities", _M7_SENSITIVITIES),
    (8, "run_machine", _M_RUN_MACHINE),
)
SCHEMA_VERSION = MIGRATIONS[-1][0]

_SCHEMA_TABLE = """
CREATE TABLE IF NOT EXISTS schema_version (
    version INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    applied_at TEXT NOT NULL
)
"""


def _split_sql(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]


def _apply_migrations(conn: sqlite3.Connection, upto: int = SCHEMA_VERSION) -> list[str]:
    """Apply the pending migrations up to `upto` in one BEGIN IMMEDIATE transaction.

    Runs on a raw pysqlite connection in autocommit mode; the version is re-read inside the
    transaction, so two processes opening a fresh registry at once migrate it once. A migration that
    rebuilds a table (marked `foreign_keys_off`) runs with foreign keys off, as SQLite requires; they
    are checked with `PRAGMA foreign_key_check` before the commit and switched back on after it.
    """
    fk_on = bool(conn.execute("PRAGMA foreign_keys").fetchone()[0])
    before = _schema_version(conn)
    rebuild = any(getattr(m, "foreign_keys_off", False) for v, _, m in MIGRATIONS if before < v <= upto)
    if rebuild and fk_on:
        conn.execute("PRAGMA foreign_keys = OFF")  # a no-op inside a transaction: set before BEGIN
    try:
        return _apply_migrations_tx(conn, upto)
    finally:
        if rebuild and fk_on:
            conn.execute("PRAGMA foreign_keys = ON")


def _apply_migrations_tx(conn: sqlite3.Connection, upto: int) -> list[str]:
    conn.execute("BEGIN IMMEDIATE")
    try:
        conn.execute(_SCHEMA_TABLE)
        current = conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()[0]
        applied = []
        for version, name, script in MIGRATIONS:
            if current < version <= upto:
                if callable(script):
                    script(conn)
                else:
                    for stmt in _split_sql(script):
                        conn.execute(stmt)
                conn.execute(
                    "INSERT INTO schema_version (version, name, applied_at) VALUES (?, ?, ?)",
                    (version, name, utcnow()),
                )
                applied.append(name)
        bad = conn.execute("PRAGMA foreign_key_check").fetchall()
        if bad:
            raise RegistryError(f"migration left {len(bad)} dangling references (first: {bad[0]}); nothing was changed")
        conn.execute("COMMIT")
        return applied
    except BaseException:
        conn.execute("ROLLBACK")
        raise


def _schema_version(conn: sqlite3.Connection) -> int:
    has = conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'").fetchone()
    if not has:
        return 0
    return conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()[0]


# ----------------------------------------------------------------------------------------------------
# Opening
# ----------------------------------------------------------------------------------------------------


def _translate(e: BaseException, path: Path) -> RegistryError:
    """One clear RegistryError for whatever SQLite said."""
    orig = getattr(e, "orig", e)
    msg = str(orig)
    low = msg.lower()
    code = getattr(orig, "sqlite_errorname", "")
    if code == "SQLITE_IOERR_SHMMAP":
        # WAL keeps its index in a shared memory map of the -shm file; "disk I/O error" would send the
        # user to check a healthy disk. (A full disk fails earlier, growing the file: SQLITE_IOERR_SHMSIZE.)
        return RegistryError(
            f"registry {path}: SQLite cannot use WAL journaling in this folder ({code}: the filesystem refuses "
            "shared memory maps of the -shm file, as network shares and some FUSE filesystems do); put the "
            "registry on a local disk (--db / MBQ_DB)"
        )
    if "readonly" in low or "read-only" in low:
        return RegistryError(
            f"registry {path} is read-only ({msg}); read-only commands such as `mbq runs list` still work, "
            "write commands need a writable file and folder"
        )
    if "locked" in low or "busy" in low:
        return RegistryError(
            f"registry {path} stayed locked by another process for {BUSY_TIMEOUT_MS // 1000}s ({msg}); retry"
        )
    if "not a database" in low or "malformed" in low or "corrupt" in low:
        return RegistryError(
            f"{path} is not a usable mbq registry (not a SQLite database, or damaged/truncated: {msg}); "
            "point --db / MBQ_DB at another file"
        )
    if ("disk" in low and "full" in low) or "disk i/o error" in low:
        try:
            free = shutil.disk_usage(path.resolve().parent).free
        except OSError:
            free = None
        if "full" in low or (free is not None and free < 4 * 2**20):
            return RegistryError(
                f"registry {path}: the disk is full ({free if free is not None else '?'} bytes free; SQLite said: "
                f"{msg}); nothing half-written was kept: free some space and rerun to resume"
            )
        return RegistryError(f"registry {path}: disk I/O error ({msg}); check the disk and rerun to resume")
    if "unable to open" in low:
        return RegistryError(f"cannot open registry {path} ({msg}); check the path and its folder")
    return RegistryError(f"registry {path}: {msg}")


def _check_journal_mode(mode: str, path: Path) -> None:
    if mode.lower() != "wal":
        raise RegistryError(
            f"registry {path}: SQLite could not switch to WAL journaling (got {mode!r}); the folder is "
            "probably on a filesystem without shared-memory support (a network share). Put the registry "
            "on a local disk (--db / MBQ_DB)"
        )


def _sqlite_header_ok(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(16)
    return head == b"SQLite format 3\x00"


def open_registry(path: str | os.PathLike | None = None, readonly: bool = False) -> "Registry":
    """Open (creating and migrating if needed) the registry at `path` (default `$MBQ_DB` or ./mbq.db).

    readonly=True opens the file without writing to it (it must exist and be at the current schema);
    any write through such a registry raises RegistryError.
    """
    if path is None:
        path = os.environ.get("MBQ_DB", "mbq.db")
    return Registry(Path(path), readonly=readonly)


class Registry:
    """A handle on one registry file. Cheap to create; holds a SQLAlchemy engine."""

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self._check_file()
        self.engine = self._make_engine()
        self._prepare()

    # -- opening ---------------------------------------------------------------------------------

    def _check_file(self) -> None:
        p = self.path
        if p.is_dir():
            raise RegistryError(f"registry path {p} is a folder; give a file name such as {p / 'mbq.db'}")
        if not p.exists():
            if self.readonly:
                raise RegistryError(
                    f"no registry at {p}; create one with `mbq goals` or `mbq plan` (or point --db / MBQ_DB at it)"
                )
            if not p.parent.exists():
                raise RegistryError(f"cannot create registry {p}: folder {p.parent} does not exist")
            return
        try:
            size = p.stat().st_size
            ok = size == 0 or _sqlite_header_ok(p)
        except OSError as e:
            raise RegistryError(f"cannot read registry {p}: {e.strerror}") from e
        if not self.readonly and not (os.access(p, os.W_OK) and os.access(p.parent, os.W_OK)):
            raise RegistryError(
                f"registry {p} is read-only (the file or its folder cannot be written); read-only commands "
                "such as `mbq runs list` and `mbq goals show` still work, write commands need a writable copy"
            )
        if size == 0 and self.readonly:
            raise RegistryError(f"registry {p} is empty; create it with `mbq goals` or `mbq plan`")
        if not ok:
            raise RegistryError(
                f"{p} is not an mbq registry (not a SQLite database); point --db / MBQ_DB at another file"
            )

    def _connect(self) -> sqlite3.Connection:
        if self.readonly:
            uri = f"file:{self.path.resolve().as_posix()}?mode=ro"
            conn = sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False)
            try:
                conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
            except sqlite3.OperationalError:
                # A WAL registry in a folder nobody may write to (read-only mount, another user's folder):
                # SQLite cannot create the shared-memory file, so read it as an immutable file instead.
                conn.close()
                wal = Path(f"{self.path}-wal")
                if wal.exists() and wal.stat().st_size > 0:
                    # Immutable reads ignore the -wal file: they would silently show an older registry.
                    raise RegistryError(
                        f"registry {self.path} has committed changes in {wal.name} that are not yet folded into "
                        f"the main file, and SQLite cannot read them here (no {self.path.name}-shm and the folder "
                        "is read-only); run any mbq command on it once where its folder is writable, or copy the "
                        "-wal and -shm files along with it"
                    )
                conn = sqlite3.connect(
                    uri + "&immutable=1", uri=True, timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False
                )
        else:
            conn = sqlite3.connect(str(self.path), timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False)
        # We issue BEGIN ourselves (IMMEDIATE for writes); pysqlite must not open transactions for us.
        conn.isolation_level = None
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        conn.execute("PRAGMA foreign_keys = ON")
        return conn

    def _make_engine(self) -> sa.Engine:
        engine = sa.create_engine("sqlite://", creator=self._connect, poolclass=sa.pool.QueuePool, pool_size=4)

        @event.listens_for(engine, "begin")
        def _begin(conn: sa.Connection) -> None:
            mode = conn.get_execution_options().get("mbq_begin", "IMMEDIATE")
            if self.readonly:
                mode = "DEFERRED"
            conn.exec_driver_sql(f"BEGIN {mode}")

        return engine

    def _prepare(self) -> None:
        """Verify the file, switch on WAL, and bring the schema to this mbq's version."""
        try:
            with self.engine.connect() as c:
                raw = c.connection.dbapi_connection
                assert raw is not None
                if not self.readonly:
                    mode = raw.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                    _check_journal_mode(mode, self.path)
                check = raw.execute("PRAGMA quick_check").fetchall()
                if [r[0] for r in check] != ["ok"]:
                    raise RegistryError(
                        f"{self.path} is damaged (SQLite integrity check: {check[0][0]}); restore it from a copy"
                    )
                version = _schema_version(raw)
                if version == 0 and raw.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
                    raise RegistryError(
                        f"{self.path} is a SQLite database of something else, not an mbq registry; "
                        "point --db / MBQ_DB at another file"
                    )
                if version > SCHEMA_VERSION:
                    raise RegistryError(
                        f"registry {self.path} was written by a newer mbq (schema v{version}; this mbq knows up "
                        f"to v{SCHEMA_VERSION}); upgrade mbq to use it"
                    )
                if version < SCHEMA_VERSION:
                    if self.readonly:
                        raise RegistryError(
                            f"registry {self.path} has schema v{version} and this mbq needs v{SCHEMA_VERSION}; "
                            "it is opened read-only, so it cannot be upgraded: run a write command "
                            "(e.g. `mbq goals`) on a writable copy once"
                        )
                    _apply_migrations(raw)
        except RegistryError:
            self.engine.dispose()
            raise
        except (sa_exc.DBAPIError, sqlite3.Error) as e:
            self.engine.dispose()
            raise _translate(e, self.path) from e

    def close(self) -> None:
        """Fold the WAL into the main file (writable registries), then close the pooled connections.

        SQLite folds the WAL in only when the last connection to the file closes; a connection held
        elsewhere (another Registry on the file, another process) would leave this command's writes in
        the -wal file, to be folded in by whichever later command closes last, even one that was
        refused. A PASSIVE checkpoint never waits for other connections.
        """
        if not self.readonly:
            try:
                with self.engine.connect() as c:
                    c.connection.dbapi_connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            except (sa_exc.DBAPIError, sqlite3.Error):
                pass  # a busy or failing file: the next command that closes last folds it in
        self.engine.dispose()

    def __enter__(self) -> "Registry":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def artifacts_dir(self) -> Path:
        """Folder beside the registry for packed variants and figures (`mbq.db` -> `mbq-artifacts/`)."""
        return self.path.parent / f"{self.path.stem}-artifacts"

    def schema_version(self) -> int:
        with self.engine.connect() as c:
            return _schema_version(c.connection.dbapi_connection)

    # -- sessions --------------------------------------------------------------------------------

    @contextlib.contextmanager
    def session(self, write: bool = True) -> Iterator[Session]:
        """A session in one transaction: BEGIN IMMEDIATE for writes, deferred for reads.

        Commits on success, rolls back on error; SQLite errors come out as RegistryError
        (DuplicateError for a natural key that is already taken).
        """
        if write and self.readonly:
            raise RegistryError(f"registry {self.path} is opened read-only; this command needs to write")
        bind = self.engine if write else self.engine.execution_options(mbq_begin="DEFERRED")
        s = Session(bind, expire_on_commit=False)
        try:
            yield s
            # A read session commits too: it wrote nothing, and rollback would expire the loaded rows.
            s.commit()
        except sa_exc.IntegrityError as e:
            _rollback(s)
            msg = str(e.orig)
            if "UNIQUE" in msg or "PRIMARY KEY" in msg:
                raise DuplicateError(f"already stored in registry {self.path}: {msg}") from e
            raise RegistryError(f"registry {self.path} refused the write: {msg}") from e
        except (sa_exc.DBAPIError, sqlite3.Error) as e:
            _rollback(s)
            raise _translate(e, self.path) from e
        except BaseException:
            _rollback(s)
            raise
        finally:
            s.close()

    def read(self) -> contextlib.AbstractContextManager[Session]:
        """A read-only snapshot session."""
        return self.session(write=False)

    # -- models, variants, budgets ---------------------------------------------------------------

    def upsert_model(self, name: str, weight_hash: str, path: str | None = None, config: dict | None = None) -> int:
        """The id of the model with this weight hash, recording it first if new."""
        with self.session() as s:
            row = s.exec(select(ModelRow).where(ModelRow.weight_hash == weight_hash)).first()
            if row is None:
                row = ModelRow(name=name, weight_hash=weight_hash, path=path, config_json=_json(config or {}))
                s.add(row)
                s.flush()
            return row.id

    def upsert_variant(
        self,
        content_hash: str,
        name: str,
        *,
        bitmap: dict | None = None,
        method: str = "rtn",
        options: dict | None = None,
        family: str = "custom",
        encoder_bits: int | None = None,
        predictor_bits: int | None = None,
        retention_pct: int | None = None,
        retention_order: str | None = None,
        config: dict | None = None,
    ) -> int:
        """The id of the variant with this content hash; a new name for it is added as an alias."""
        with self.session() as s:
            row = s.exec(select(VariantRow).where(VariantRow.content_hash == content_hash)).first()
            if row is None:
                row = VariantRow(
                    content_hash=content_hash,
                    name=name,
                    bitmap_json=_json(bitmap or {}),
                    method=method,
                    options_json=_json(options or {}),
                    family=family,
                    encoder_bits=encoder_bits,
                    predictor_bits=predictor_bits,
                    retention_pct=retention_pct,
                    retention_order=retention_order,
                    config_json=_json(config or {}),
                )
                s.add(row)
                s.flush()
            elif name != row.name and name not in row.aliases:
                row.aliases_json = _json(sorted(set(row.aliases) | {name}))
                s.add(row)
            return row.id

    def store_sensitivity(self, model_id: int, key_hash: str, settings: dict, result: dict,
                          seconds: float | None = None) -> int:
        """Record a sensitivity measurement (model x settings); an existing one with the key is kept."""
        with self.session() as s:
            row = s.exec(select(SensitivityRow).where(SensitivityRow.key_hash == key_hash)).first()
            if row is None:
                row = SensitivityRow(model_id=model_id, key_hash=key_hash, settings_json=_json(settings),
                                     result_json=_json(result), seconds=seconds, code_version=__version__)
                s.add(row)
                s.flush()
            return row.id

    def find_sensitivity(self, key_hash: str) -> dict | None:
        """The stored result JSON of the sensitivity measurement with this key, or None."""
        with self.read() as s:
            row = s.exec(select(SensitivityRow).where(SensitivityRow.key_hash == key_hash)).first()
            return None if row is None else json.loads(row.result_json)

    def set_variant_size(
        self,
        variant_id: int,
        model_id: int,
        *,
        size_mib: float | None,
        groups: dict[str, float] | None = None,
        disk_bytes: int | None = None,
        artifact_path: str | None = None,
    ) -> None:
        """Record (or update) the sizes of a variant applied to a model."""
        with self.session() as s:
            row = s.exec(
                select(VariantSizeRow).where(VariantSizeRow.variant_id == variant_id, VariantSizeRow.model_id == model_id)
            ).first()
            if row is None:
                row = VariantSizeRow(variant_id=variant_id, model_id=model_id)
            row.size_mib = size_mib
            row.groups_json = _json(groups or {})
            if disk_bytes is not None:
                row.disk_bytes = disk_bytes
            if artifact_path is not None:
                row.artifact_path = artifact_path
            s.add(row)

    def model_paths(self) -> dict[str, str]:
        """Recorded model name -> checkpoint path (the most recent model of each name with a path)."""
        with self.read() as s:
            return {m.name: m.path for m in s.exec(select(ModelRow).order_by(ModelRow.id)) if m.path}

    def variant_name(self, variant_id: int) -> str:
        with self.read() as s:
            row = s.get(VariantRow, variant_id)
            if row is None:
                raise RegistryError(f"variant {variant_id} is not in registry {self.path}")
            return row.name

    def find_variant(self, name_or_hash: str) -> VariantRow:
        """A stored variant by display name, alias, or (prefix of) content hash."""
        with self.read() as s:
            rows = list(s.exec(select(VariantRow)))
        for r in rows:
            if name_or_hash == r.name or name_or_hash in r.aliases:
                return r
        hits = [r for r in rows if len(name_or_hash) >= 6 and r.content_hash.startswith(name_or_hash)]
        if len(hits) == 1:
            return hits[0]
        raise UnknownNameError("variant", name_or_hash, sorted(r.name for r in rows), "variants stored in the registry")

    def upsert_budget(self, name: str, fields: dict[str, Any], content_hash: str | None = None) -> int:
        """The id of the budget (identity: content_hash of its settings, by default a hash of `fields`).

        Other settings under a stored name, or stored settings under a new name, are refused: results
        are grouped by budget name, so one name must mean one setting.
        """
        content_hash = content_hash or hashlib.sha256(_json(fields).encode()).hexdigest()
        with self.session() as s:
            row = s.exec(select(BudgetRow).where(BudgetRow.name == name)).first()
            if row is not None:
                if row.content_hash != content_hash:
                    raise RegistryError(
                        f"budget {name!r} is already stored with other settings ({row.fields_json}); "
                        "give the new budget another name"
                    )
                return row.id
            other = s.exec(select(BudgetRow).where(BudgetRow.content_hash == content_hash)).first()
            if other is not None:
                raise RegistryError(
                    f"budget {name!r} has the same settings as the stored budget {other.name!r}; use that name"
                )
            row = BudgetRow(name=name, content_hash=content_hash, fields_json=_json(fields))
            s.add(row)
            s.flush()
            return row.id

    # -- goals -----------------------------------------------------------------------------------

    def goal_set(self, name: str) -> GoalSetRow | None:
        with self.read() as s:
            return s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()

    def goal_set_names(self) -> list[str]:
        with self.read() as s:
            return sorted(s.exec(select(GoalSetRow.name)))

    def add_goals(
        self, name: str, env: str, layout: dict, sampler: str, goals: Iterable[dict[str, Any]]
    ) -> tuple[int, int]:
        """Store goals of a goal set (created if new), keeping every goal already stored unchanged.

        goals: dicts with seed, episode, start_x, start_y, goal_x, goal_y, layout, init_dist, and for
        worlds with longer states optionally start_state and goal_state (sequences of floats).
        Returns (added, already_there).
        """
        added = existing = 0
        with self.session() as s:
            gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()
            if gs is None:
                gs = GoalSetRow(name=name, env=env, layout_json=_json(layout), sampler=sampler)
                s.add(gs)
                s.flush()
            elif gs.env != env or json.loads(gs.layout_json) != layout:
                raise RegistryError(
                    f"goal set {name!r} exists for env {gs.env} with layout {gs.layout_json}; "
                    "choose another --name for a different environment or layout"
                )
            have = {(g.seed, g.episode) for g in s.exec(select(GoalRow).where(GoalRow.goal_set_id == gs.id))}
            for g in goals:
                if (g["seed"], g["episode"]) in have:
                    existing += 1
                    continue
                s.add(
                    GoalRow(
                        goal_set_id=gs.id,
                        seed=g["seed"],
                        episode=g["episode"],
                        start_x=g["start_x"],
                        start_y=g["start_y"],
                        goal_x=g["goal_x"],
                        goal_y=g["goal_y"],
                        layout_json=_json(g.get("layout", layout)),
                        init_dist=g["init_dist"],
                        start_json=None if g.get("start_state") is None else _json([float(v) for v in g["start_state"]]),
                        goal_json=None if g.get("goal_state") is None else _json([float(v) for v in g["goal_state"]]),
                    )
                )
                have.add((g["seed"], g["episode"]))
                added += 1
        return added, existing

    def goals(self, name: str, seeds: Sequence[int] | None = None, episodes: int | None = None) -> list[GoalRow]:
        """Stored goals of a goal set, ordered by (seed, episode); optionally only some seeds / the first N."""
        with self.read() as s:
            gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()
            if gs is None:
                raise UnknownNameError("goal set", name, sorted(s.exec(select(GoalSetRow.name))), "make one with `mbq goals`")
            q = select(GoalRow).where(GoalRow.goal_set_id == gs.id)
            if seeds is not None:
                q = q.where(GoalRow.seed.in_(list(seeds)))
            if episodes is not None:
                q = q.where(GoalRow.episode < episodes)
            return list(s.exec(q.order_by(GoalRow.seed, GoalRow.episode)))

    # -- runs and episodes -----------------------------------------------------------------------

    def get_or_create_run(
        self, model_id: int, variant_id: int, budget_id: int, goal_set_id: int, seed: int, n_episodes: int,
        noise_rep: int = 0,
    ) -> int:
        """The id of the run of this cell (created pending if new); raises its episode target if asked for more.

        noise_rep > 0 is the same goals planned again under another planner noise seed (part of the key).
        """
        with self.session() as s:
            row = s.exec(
                select(RunRow).where(
                    RunRow.model_id == model_id,
                    RunRow.variant_id == variant_id,
                    RunRow.budget_id == budget_id,
                    RunRow.goal_set_id == goal_set_id,
                    RunRow.seed == seed,
                    RunRow.noise_rep == noise_rep,
                )
            ).first()
            if row is None:
                row = RunRow(
                    model_id=model_id,
                    variant_id=variant_id,
                    budget_id=budget_id,
                    goal_set_id=goal_set_id,
                    seed=seed,
                    noise_rep=noise_rep,
                    n_episodes=n_episodes,
                )
                s.add(row)
                s.flush()
            elif n_episodes > row.n_episodes:
                row.n_episodes = n_episodes
                if row.state == "done":
                    row.state = "pending"
                s.add(row)
            return row.id

    def run_of_cell(
        self, model_id: int, variant_id: int, budget_id: int, goal_set_id: int, seed: int, noise_rep: int = 0
    ) -> RunRow | None:
        """The run of this cell, or None (read only)."""
        with self.read() as s:
            return s.exec(
                select(RunRow).where(
                    RunRow.model_id == model_id,
                    RunRow.variant_id == variant_id,
                    RunRow.budget_id == budget_id,
                    RunRow.goal_set_id == goal_set_id,
                    RunRow.seed == seed,
                    RunRow.noise_rep == noise_rep,
                )
            ).first()

    def run(self, run_id: int) -> RunRow:
        with self.read() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise UnknownNameError("run", str(run_id), [str(i) for i in s.exec(select(RunRow.id))])
            return row

    def stored_episodes(self, run_id: int) -> set[int]:
        with self.read() as s:
            return set(s.exec(select(EpisodeRow.episode).where(EpisodeRow.run_id == run_id)))

    def close_run_if_complete(self, run_id: int, release: bool = False) -> bool:
        """Mark a run `done` when all its target episodes are stored; returns whether it is complete.

        release=True (the caller held the run): an incomplete run goes back to `pending`.
        """
        run = self.run(run_id)
        stored = self.stored_episodes(run_id)
        complete = all(e in stored for e in range(run.n_episodes))
        if complete:
            if run.state != "done" or release:
                self.finish_run(run_id, "done")
        elif release:
            self.finish_run(run_id, "pending")
        return complete

    def claim_run(self, run_id: int, grace_s: float, code_version: str | None = None) -> tuple[bool, str]:
        """Atomically mark a run `running` by this process.

        Returns (claimed, note). A run `running` under a live owner (fresh heartbeat) is not claimed;
        one whose owner is gone (heartbeat older than grace_s, or a dead pid on this host) is recovered.
        """
        now = datetime.now(timezone.utc)
        host, pid = socket.gethostname(), os.getpid()
        note = ""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise RegistryError(f"run {run_id} vanished from registry {self.path}")
            if row.state == "running":
                beat = parse_time(row.heartbeat)
                age = (now - beat).total_seconds() if beat else math.inf
                dead_here = row.host == host and row.pid is not None and not _pid_alive(row.pid)
                if row.host == host and row.pid == pid:
                    pass  # already ours
                elif age <= grace_s and not dead_here:
                    return False, f"being planned by pid {row.pid} on {row.host} (heartbeat {age:.0f}s ago)"
                else:
                    why = "its process is gone" if dead_here else f"no heartbeat for {age:.0f}s"
                    note = f"recovered from attempt {row.attempt} ({why})"
            row.state = "running"
            row.attempt += 1
            row.pid, row.host = pid, host
            row.heartbeat = now.isoformat(timespec="milliseconds")
            row.started_at = row.started_at or row.heartbeat
            row.finished_at = None
            row.error = None
            row.code_version = code_version or row.code_version
            s.add(row)
        return True, note

    def record_run_machine(self, run_id: int, machine: dict[str, Any]) -> None:
        """Add `machine` (mbq.kernels.machine_record) to the run's machines unless it is listed already."""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise RegistryError(f"run {run_id} vanished from registry {self.path}")
            have = run_machines(row.machine_json)
            if machine not in have:
                row.machine_json = _json(have + [dict(machine)])
                s.add(row)

    def heartbeat(self, run_ids: Iterable[int]) -> None:
        ids = list(run_ids)
        if not ids:
            return
        with self.session() as s:
            s.exec(
                sa.update(RunRow)
                .where(RunRow.id.in_(ids), RunRow.state == "running", RunRow.pid == os.getpid())
                .values(heartbeat=utcnow())
            )

    def record_episode(
        self,
        run_id: int,
        goal_id: int,
        episode: int,
        *,
        success: bool,
        init_dist: float,
        final_dist: float | None = None,
        mpc_iters: int | None = None,
        env_steps: int | None = None,
        wall_time_s: float | None = None,
        forward_passes: int | None = None,
        final_xy: Sequence[float] | None = None,
        signals: dict[str, float] | None = None,
        actions: Any = None,
        noise_seed: int | None = None,
    ) -> int:
        """Insert one finished episode and its signals in one transaction (DuplicateError if stored).

        actions: the executed raw env actions, (env_steps, 2), stored exactly (float64); None = not recorded.
        """
        with self.session() as s:
            run = s.get(RunRow, run_id)
            row = EpisodeRow(
                run_id=run_id,
                goal_id=goal_id,
                episode=episode,
                success=bool(success),
                init_dist=float(init_dist),
                final_dist=_finite_or_none(final_dist),
                mpc_iters=mpc_iters,
                env_steps=env_steps,
                wall_time_s=wall_time_s,
                forward_passes=forward_passes,
                final_x=None if final_xy is None else float(final_xy[0]),
                final_y=None if final_xy is None else float(final_xy[1]),
                attempt=run.attempt if run else 0,
                actions=None if actions is None else pack_actions(actions),
                noise_seed=None if noise_seed is None else int(noise_seed),
            )
            s.add(row)
            s.flush()
            for name, value in (signals or {}).items():
                v = _finite_or_none(value)
                if v is not None:  # SQLite cannot store NaN; a missing signal is simply absent
                    s.add(EpisodeSignalRow(episode_id=row.id, name=name, value=v))
            if run is not None and run.pid == os.getpid():
                run.heartbeat = utcnow()
                s.add(run)
            return row.id

    def finish_run(self, run_id: int, state: str = "done", error: str | None = None) -> None:
        """Close a run: done (with its run-level signals), failed (with the error), or back to pending."""
        if state not in RUN_STATES or state == "running":
            raise ValueError(f"cannot finish a run as {state!r}")
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                return
            row.state = state
            row.error = error
            row.pid = None
            row.heartbeat = None
            row.finished_at = utcnow() if state in ("done", "failed") else None
            s.add(row)
            if state == "done":
                self._store_run_signals(s, run_id)

    @staticmethod
    def _store_run_signals(s: Session, run_id: int) -> None:
        # The original's batch definition: one Frobenius norm over the run's episodes, i.e. the root of
        # the sum of the per-episode squared norms. It grows with the number of episodes (kept only to
        # compare with published numbers).
        for run_signal, ep_signal in zip(RUN_SIGNALS, ("div_visual_emb", "div_proprio_emb")):
            vals = list(
                s.exec(
                    select(EpisodeSignalRow.value)
                    .join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
                    .where(EpisodeRow.run_id == run_id, EpisodeSignalRow.name == ep_signal)
                )
            )
            existing = s.get(RunSignalRow, (run_id, run_signal))
            if not vals:
                if existing is not None:
                    s.delete(existing)
                continue
            value = math.sqrt(sum(v * v for v in vals))
            if existing is None:
                s.add(RunSignalRow(run_id=run_id, name=run_signal, value=value))
            else:
                existing.value = value
                s.add(existing)

    def recover_stale_runs(self, grace_s: float) -> list[int]:
        """Put runs left `running` by a dead process (stale heartbeat or dead pid here) back to pending."""
        now = datetime.now(timezone.utc)
        host = socket.gethostname()
        recovered = []
        with self.session() as s:
            for row in s.exec(select(RunRow).where(RunRow.state == "running")):
                beat = parse_time(row.heartbeat)
                age = (now - beat).total_seconds() if beat else math.inf
                dead_here = row.host == host and row.pid is not None and row.pid != os.getpid() and not _pid_alive(row.pid)
                if age > grace_s or dead_here:
                    row.state, row.pid, row.heartbeat = "pending", None, None
                    row.error = f"recovered: attempt {row.attempt} stopped without finishing"
                    s.add(row)
                    recovered.append(row.id)
        return recovered

    # -- listing ---------------------------------------------------------------------------------

    def run_summaries(
        self,
        *,
        variant: str | None = None,
        budget: str | None = None,
        state: str | None = None,
        run_ids: Sequence[int] | None = None,
    ) -> list[RunSummary]:
        """Runs with their names and episode counts, for `mbq runs list/show` and the plan summary."""
        with self.read() as s:
            q = (
                select(RunRow, VariantRow, BudgetRow, ModelRow, GoalSetRow)
                .join(VariantRow, VariantRow.id == RunRow.variant_id)
                .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                .join(ModelRow, ModelRow.id == RunRow.model_id)
                .join(GoalSetRow, GoalSetRow.id == RunRow.goal_set_id)
            )
            if budget is not None:
                q = q.where(BudgetRow.name == budget)
            if state is not None:
                q = q.where(RunRow.state == state)
            if run_ids is not None:
                q = q.where(RunRow.id.in_(list(run_ids)))
            rows = list(s.exec(q.order_by(RunRow.id)))
            stats = {
                rid: (n, succ, fd, wt)
                for rid, n, succ, fd, wt in s.exec(
                    select(
                        EpisodeRow.run_id,
                        sa.func.count(EpisodeRow.id),
                        sa.func.sum(sa.cast(EpisodeRow.success, sa.Integer)),
                        sa.func.avg(EpisodeRow.final_dist),
                        sa.func.avg(EpisodeRow.wall_time_s),
                    ).group_by(EpisodeRow.run_id)
                )
            }
        out = []
        for run, var, bud, model, gs in rows:
            if variant is not None and variant not in (var.name, *var.aliases) and not var.content_hash.startswith(variant):
                continue
            n, succ, fd, wt = stats.get(run.id, (0, 0, None, None))
            out.append(
                RunSummary(
                    run=run,
                    variant=var.name,
                    variant_hash=var.content_hash,
                    aliases=var.aliases,
                    budget=bud.name,
                    model=model.name,
                    model_hash=model.weight_hash,
                    goal_set=gs.name,
                    n_done=n,
                    n_success=int(succ or 0),
                    mean_final_dist=fd,
                    mean_wall_time_s=wt,
                    budget_rules=budget_rules(json.loads(bud.fields_json or "{}")),
                    budget_renamed_from=bud.renamed_from,
                )
            )
        return out

    def find_run(self, ref: str) -> RunSummary:
        """A run by id or by 'variant/budget/seed' (variant by name, alias or hash prefix)."""
        ref = ref.strip()
        if ref.isdigit():
            hits = self.run_summaries(run_ids=[int(ref)])
        else:
            parts = ref.split("/")
            if len(parts) != 3 or not parts[2].lstrip("-").isdigit():
                raise UnknownNameError(
                    "run", ref, self._run_refs(), "give a run id or variant/budget/seed, e.g. fp32/bA/1"
                )
            hits = [r for r in self.run_summaries(variant=parts[0], budget=parts[1]) if r.run.seed == int(parts[2])]
        if not hits:
            raise UnknownNameError("run", ref, self._run_refs())
        if len(hits) > 1:
            ids = ", ".join(f"{h.run.id} (model {h.model}, goals {h.goal_set})" for h in hits)
            raise RegistryError(f"run {ref!r} is ambiguous: runs {ids}; give the run id")
        return hits[0]

    def _run_refs(self) -> list[str]:
        return [f"{r.run.id}={r.variant}/{r.budget}/{r.run.seed}" for r in self.run_summaries()]

    def episode_rows(self, run_id: int) -> list[tuple[EpisodeRow, dict[str, float]]]:
        with self.read() as s:
            eps = list(s.exec(select(EpisodeRow).where(EpisodeRow.run_id == run_id).order_by(EpisodeRow.episode)))
            sig: dict[int, dict[str, float]] = {}
            for r in s.exec(
                select(EpisodeSignalRow)
                .join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
                .where(EpisodeRow.run_id == run_id)
            ):
                sig.setdefault(r.episode_id, {})[r.name] = r.value
        return [(e, sig.get(e.id, {})) for e in eps]

    def run_signals(self, run_id: int) -> dict[str, float]:
        with self.read() as s:
            return {r.name: r.value for r in s.exec(select(RunSignalRow).where(RunSignalRow.run_id == run_id))}

    # -- records for statistics and the report (the contract others code against) ------------------

    def episode_records(
        self,
        *,
        budget: str | Sequence[str] | None = None,
        variants: Sequence[str] | None = None,
        source: str | None = None,
        model: str | None = None,
        goal_set: str | None = None,
        noise_rep: int | None = 0,
    ) -> list[EpisodeRecord]:
        """Every stored episode as an EpisodeRecord, ordered by (source, budget, variant, seed, episode).

        budget: a name or names; variants: names, aliases or content hashes; source: "mbq" for this
        registry's own runs, "import:<name>" (or just the name) for one imported source, None for all.
        model and goal_set (names or hash) filter mbq's own runs. Records of different sources are never
        paired by the registry; a caller mixing sources should group by `record.source`. noise_rep: the
        planner-noise repetition of mbq's own runs (0, today's noise seed, by default; None for all).
        """
        out: list[EpisodeRecord] = []
        budgets = _as_set(budget)
        with self.read() as s:
            vmatch = self._variant_matcher(s, variants)
            if source in (None, "mbq"):
                q = (
                    select(EpisodeRow, RunRow, VariantRow, BudgetRow)
                    .join(RunRow, RunRow.id == EpisodeRow.run_id)
                    .join(VariantRow, VariantRow.id == RunRow.variant_id)
                    .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                )
                q = self._run_filters(s, q, model, goal_set)
                if noise_rep is not None:  # the statistics use one noise rep; `mbq stats variance` takes all
                    q = q.where(RunRow.noise_rep == noise_rep)
                rows = list(s.exec(q))
                sig: dict[int, dict[str, float]] = {}
                for r in s.exec(select(EpisodeSignalRow)):
                    sig.setdefault(r.episode_id, {})[r.name] = r.value
                for ep, run, var, bud in rows:
                    if budgets and bud.name not in budgets or not vmatch(var.id):
                        continue
                    rec = _episode_record(ep, var, bud.name, run.seed, sig.get(ep.id, {}), "mbq",
                                          budget_rules(json.loads(bud.fields_json or "{}")))
                    out.append(dataclasses.replace(rec, noise_rep=int(run.noise_rep)) if run.noise_rep else rec)
            if source != "mbq":
                for ep, src, var in self._external_rows(s, ExternalEpisodeRow, source, budgets, vmatch):
                    out.append(_episode_record(ep, var, ep.budget, ep.seed, json.loads(ep.signals_json), f"import:{src.name}"))
        out.sort(key=lambda r: (r.source, r.budget, r.variant, r.seed, r.noise_rep, r.episode))
        return out

    def run_records(
        self,
        *,
        budget: str | Sequence[str] | None = None,
        variants: Sequence[str] | None = None,
        source: str | None = None,
        model: str | None = None,
        goal_set: str | None = None,
        noise_rep: int | None = 0,
    ) -> list[RunRecord]:
        """One RunRecord per (variant, budget, seed) cell with at least one episode (filters as episode_records).

        For mbq's runs the signals are the per-episode means plus the run-level batch definitions
        (`batch_div_visual_emb`, `batch_div_proprio_emb`); imported runs carry what their source gave.
        """
        out: list[RunRecord] = []
        budgets = _as_set(budget)
        with self.read() as s:
            vmatch = self._variant_matcher(s, variants)
            if source in (None, "mbq"):
                q = (
                    select(RunRow, VariantRow, BudgetRow, VariantSizeRow)
                    .join(VariantRow, VariantRow.id == RunRow.variant_id)
                    .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                    .join(
                        VariantSizeRow,
                        sa.and_(VariantSizeRow.variant_id == RunRow.variant_id, VariantSizeRow.model_id == RunRow.model_id),
                        isouter=True,
                    )
                )
                q = self._run_filters(s, q, model, goal_set)
                if noise_rep is not None:  # the statistics use one noise rep; `mbq stats variance` takes all
                    q = q.where(RunRow.noise_rep == noise_rep)
                runs = [r for r in s.exec(q) if (not budgets or r[2].name in budgets) and vmatch(r[1].id)]
                eps: dict[int, list[EpisodeRow]] = {}
                for e in s.exec(select(EpisodeRow)):
                    eps.setdefault(e.run_id, []).append(e)
                sig: dict[int, dict[str, list[float]]] = {}
                for sr, run_id in s.exec(
                    select(EpisodeSignalRow, EpisodeRow.run_id).join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
                ):
                    sig.setdefault(run_id, {}).setdefault(sr.name, []).append(sr.value)
                run_sig: dict[int, dict[str, float]] = {}
                for rs in s.exec(select(RunSignalRow)):
                    run_sig.setdefault(rs.run_id, {})[rs.name] = rs.value
                for run, var, bud, size in runs:
                    es = eps.get(run.id, [])
                    if not es:
                        continue
                    fds = [e.final_dist for e in es if e.final_dist is not None]
                    signals = {k: sum(v) / len(v) for k, v in sig.get(run.id, {}).items()}
                    signals.update(run_sig.get(run.id, {}))
                    out.append(
                        RunRecord(
                            variant=var.name,
                            variant_hash=var.content_hash,
                            budget=bud.name,
                            seed=run.seed,
                            n_episodes=len(es),
                            success_rate=sum(bool(e.success) for e in es) / len(es),
                            mean_final_dist=sum(fds) / len(fds) if fds else None,
                            signals=signals,
                            size_mib=size.size_mib if size is not None else None,
                            source="mbq",
                        )
                    )
            if source != "mbq":
                for run, src, var in self._external_rows(s, ExternalRunRow, source, budgets, vmatch):
                    out.append(
                        RunRecord(
                            variant=var.name,
                            variant_hash=var.content_hash,
                            budget=run.budget,
                            seed=run.seed,
                            n_episodes=run.n_episodes,
                            success_rate=run.success_rate,
                            mean_final_dist=run.mean_final_dist,
                            signals=json.loads(run.signals_json),
                            size_mib=run.size_mib,
                            source=f"import:{src.name}",
                        )
                    )
        out.sort(key=lambda r: (r.source, r.budget, r.variant, r.seed))
        return out

    def variant_infos(self, *, model: str | None = None, source: str | None = None) -> list[VariantInfo]:
        """Every stored variant as a VariantInfo (one per content hash), sorted by name.

        Sizes: of the given model (name or weight hash), else of the imported source, else of the model
        this variant was last planned or quantized with in this registry, else of an imported source.
        """
        with self.read() as s:
            variants = list(s.exec(select(VariantRow).order_by(VariantRow.name)))
            sizes: dict[int, list[tuple[VariantSizeRow, ModelRow]]] = {}
            for sz, m in s.exec(
                select(VariantSizeRow, ModelRow).join(ModelRow, ModelRow.id == VariantSizeRow.model_id).order_by(VariantSizeRow.id)
            ):
                sizes.setdefault(sz.variant_id, []).append((sz, m))
            ext: dict[int, list[tuple[ExternalVariantRow, ExternalSourceRow]]] = {}
            for ev, src in s.exec(
                select(ExternalVariantRow, ExternalSourceRow).join(
                    ExternalSourceRow, ExternalSourceRow.id == ExternalVariantRow.source_id
                )
            ):
                ext.setdefault(ev.variant_id, []).append((ev, src))
        out = []
        for v in variants:
            size_mib = disk = None
            own = sizes.get(v.id, [])
            imported = ext.get(v.id, [])
            if model is not None:
                own = [(sz, m) for sz, m in own if model in (m.name, m.weight_hash) or m.weight_hash.startswith(model)]
                imported = []
            if source is not None:
                own = []
                imported = [(ev, src) for ev, src in imported if src.name == _source_name(source)]
            if own:
                size_mib, disk = own[-1][0].size_mib, own[-1][0].disk_bytes
            elif imported:
                size_mib, disk = imported[-1][0].size_mib, imported[-1][0].disk_bytes
            out.append(
                VariantInfo(
                    name=v.name,
                    content_hash=v.content_hash,
                    family=v.family,
                    encoder_bits=v.encoder_bits,
                    predictor_bits=v.predictor_bits,
                    retention_pct=v.retention_pct,
                    retention_order=v.retention_order,
                    size_mib=size_mib,
                    disk_bytes=disk,
                    aliases=v.aliases,
                )
            )
        return out

    def import_external(
        self,
        source: str,
        episodes: Sequence[EpisodeRecord],
        runs: Sequence[RunRecord] = (),
        variants: Sequence[VariantInfo] = (),
        *,
        file_hash: str | None = None,
        path: str | None = None,
        replace: bool = False,
        notes: dict[str, Any] | None = None,
    ) -> ImportSummary:
        """Store outcomes from another pipeline as the external source `source`, in one transaction.

        Every record's variant must be among `variants` (matched by content hash) or already stored.
        Rows are keyed (source, variant hash, budget, seed[, episode]): a repeated key (e.g. two alias
        names of one configuration for the same unit) keeps the first occurrence in the given order and
        is counted in `ImportSummary.duplicates_dropped`. Importing the same content again (same
        file_hash, by default a hash of the records) changes nothing; different content under a name
        already stored needs replace=True, which swaps the old rows for the new ones.
        """
        name = _source_name(source)
        if file_hash is None:
            file_hash = _records_hash(episodes, runs, variants)
        known = {v.content_hash: v for v in variants}
        replaced = False
        with self.session() as s:
            src = s.exec(select(ExternalSourceRow).where(ExternalSourceRow.name == name)).first()
            if src is not None:
                if src.file_hash == file_hash:
                    return ImportSummary(source=name, already_imported=True)
                if not replace:
                    raise RegistryError(
                        f"source {name!r} was already imported from other content (hash {src.file_hash[:12]}); "
                        "import under another name or replace it"
                    )
                replaced = True
                for table in (ExternalEpisodeRow, ExternalRunRow, ExternalVariantRow):
                    s.exec(sa.delete(table).where(table.source_id == src.id))
                src.file_hash, src.path, src.imported_at = file_hash, path, utcnow()
                src.notes_json = _json(notes or {})
                s.add(src)
            else:
                src = ExternalSourceRow(name=name, file_hash=file_hash, path=path, notes_json=_json(notes or {}))
                s.add(src)
            s.flush()

            ids: dict[str, int] = {}

            def variant_id(content_hash: str, shown: str) -> int:
                if content_hash in ids:
                    return ids[content_hash]
                row = s.exec(select(VariantRow).where(VariantRow.content_hash == content_hash)).first()
                info = known.get(content_hash)
                if row is None:
                    if info is None:
                        raise RegistryError(
                            f"import {name!r}: variant {shown!r} ({content_hash[:12]}) is neither stored nor "
                            "among the imported variants"
                        )
                    row = VariantRow(
                        content_hash=content_hash,
                        name=info.name,
                        aliases_json=_json(sorted(set(info.aliases) - {info.name})),
                        family=info.family,
                        encoder_bits=info.encoder_bits,
                        predictor_bits=info.predictor_bits,
                        retention_pct=info.retention_pct,
                        retention_order=info.retention_order,
                    )
                    s.add(row)
                    s.flush()
                new_names = {shown} | (set(info.aliases) | {info.name} if info else set())
                extra = sorted(new_names - {row.name} - set(row.aliases))
                if extra:
                    row.aliases_json = _json(sorted(set(row.aliases) | set(extra)))
                    s.add(row)
                if info is not None:
                    s.add(
                        ExternalVariantRow(
                            source_id=src.id, variant_id=row.id, name=info.name, size_mib=info.size_mib, disk_bytes=info.disk_bytes
                        )
                    )
                ids[content_hash] = row.id
                return row.id

            for info in variants:
                variant_id(info.content_hash, info.name)
            seen_ep: set[tuple] = set()
            n_ep = dup_ep = 0
            for r in episodes:
                vid = variant_id(r.variant_hash, r.variant)
                key = (vid, r.budget, r.seed, r.episode)
                if key in seen_ep:
                    dup_ep += 1
                    continue
                seen_ep.add(key)
                s.add(
                    ExternalEpisodeRow(
                        source_id=src.id,
                        variant_id=vid,
                        variant_name=r.variant,
                        budget=r.budget,
                        seed=r.seed,
                        episode=r.episode,
                        success=bool(r.success),
                        init_dist=float(r.init_dist),
                        final_dist=_finite_or_none(r.final_dist),
                        signals_json=_json(_finite_signals(r.signals)),
                    )
                )
                n_ep += 1
            seen_run: set[tuple] = set()
            n_run = dup_run = 0
            for r in runs:
                vid = variant_id(r.variant_hash, r.variant)
                key = (vid, r.budget, r.seed)
                if key in seen_run:
                    dup_run += 1
                    continue
                seen_run.add(key)
                s.add(
                    ExternalRunRow(
                        source_id=src.id,
                        variant_id=vid,
                        variant_name=r.variant,
                        budget=r.budget,
                        seed=r.seed,
                        n_episodes=r.n_episodes,
                        success_rate=r.success_rate,
                        mean_final_dist=_finite_or_none(r.mean_final_dist),
                        size_mib=_finite_or_none(r.size_mib),
                        signals_json=_json(_finite_signals(r.signals)),
                    )
                )
                n_run += 1
        return ImportSummary(
            source=name,
            episodes=n_ep,
            runs=n_run,
            variants=len(ids),
            duplicates_dropped=dup_ep + dup_run,
            replaced=replaced,
        )

    def sources(self) -> list[str]:
        """Sources with results: "mbq" when this registry has planned episodes, then "import:<name>" per import."""
        with self.read() as s:
            out = ["mbq"] if s.exec(select(EpisodeRow.id).limit(1)).first() is not None else []
            out += [f"import:{n}" for n in s.exec(select(ExternalSourceRow.name).order_by(ExternalSourceRow.name))]
        return out

    def provenance(self) -> dict[str, Any]:
        """What produced the stored results: models, code versions, budgets, goal sets, sources, counts, dates."""
        with self.read() as s:
            models = [
                {"name": m.name, "weight_hash": m.weight_hash, "path": m.path}
                for m in s.exec(select(ModelRow).order_by(ModelRow.id))
            ]
            budget_rows = list(s.exec(select(BudgetRow).order_by(BudgetRow.name)))
            budgets = {b.name: json.loads(b.fields_json) for b in budget_rows}
            renamed = {b.name: b.renamed_from for b in budget_rows if b.renamed_from}
            goal_sets = []
            for gs in s.exec(select(GoalSetRow).order_by(GoalSetRow.name)):
                seeds = sorted(set(s.exec(select(GoalRow.seed).where(GoalRow.goal_set_id == gs.id))))
                n = s.exec(select(sa.func.count(GoalRow.id)).where(GoalRow.goal_set_id == gs.id)).one()
                goal_sets.append(
                    {"name": gs.name, "env": gs.env, "layout": json.loads(gs.layout_json), "seeds": seeds, "n_goals": n, "sampler": gs.sampler}
                )
            code_versions = sorted({v for v in s.exec(select(RunRow.code_version)) if v})
            machines: list[dict[str, Any]] = []
            for mj in s.exec(select(RunRow.machine_json).where(RunRow.machine_json.is_not(None))):
                machines += [m for m in run_machines(mj) if m not in machines]
            n_runs = s.exec(select(sa.func.count(RunRow.id))).one()
            n_done = s.exec(select(sa.func.count(RunRow.id)).where(RunRow.state == "done")).one()
            n_eps = s.exec(select(sa.func.count(EpisodeRow.id))).one()
            first, last = s.exec(select(sa.func.min(EpisodeRow.created_at), sa.func.max(EpisodeRow.created_at))).one()
            srcs = [
                {
                    "name": src.name,
                    "file_hash": src.file_hash,
                    "path": src.path,
                    "imported_at": src.imported_at,
                    "n_episodes": s.exec(
                        select(sa.func.count(ExternalEpisodeRow.id)).where(ExternalEpisodeRow.source_id == src.id)
                    ).one(),
                }
                for src in s.exec(select(ExternalSourceRow).order_by(ExternalSourceRow.name))
            ]
        return {
            "registry": str(self.path),
            "schema_version": SCHEMA_VERSION,
            "mbq_version": __version__,
            "models": models,
            "code_versions": code_versions,
            "machines": machines,  # distinct machine records of the runs (migration run_machine)
            "budgets": budgets,
            "budget_renames": renamed,  # name -> name before migration budget_rules
            "goal_sets": goal_sets,
            "runs": n_runs,
            "runs_done": n_done,
            "episodes": n_eps,
            "first_episode_at": first,
            "last_episode_at": last,
            "external_sources": srcs,
            "generated_at": utcnow(),
        }

    # -- helpers ---------------------------------------------------------------------------------

    def _variant_matcher(self, s: Session, names: Sequence[str] | None):
        if not names:
            return lambda vid: True
        rows = list(s.exec(select(VariantRow)))
        wanted: set[int] = set()
        for n in names:
            hit = [r.id for r in rows if n == r.name or n in r.aliases or (len(n) >= 6 and r.content_hash.startswith(n))]
            if not hit:
                raise UnknownNameError("variant", n, sorted(r.name for r in rows), "variants stored in the registry")
            wanted.update(hit)
        return lambda vid: vid in wanted

    @staticmethod
    def _external_rows(s: Session, table, source: str | None, budgets: set[str], vmatch):
        """(row, source, variant) of an imported table, filtered by source name, budgets and variants."""
        q = (
            select(table, ExternalSourceRow, VariantRow)
            .join(ExternalSourceRow, ExternalSourceRow.id == table.source_id)
            .join(VariantRow, VariantRow.id == table.variant_id)
        )
        if source is not None:
            q = q.where(ExternalSourceRow.name == _source_name(source))
        return [(row, src, var) for row, src, var in s.exec(q) if (not budgets or row.budget in budgets) and vmatch(var.id)]

    @staticmethod
    def _run_filters(s: Session, q, model: str | None, goal_set: str | None):
        if model is not None:
            ids = [
                m.id
                for m in s.exec(select(ModelRow))
                if model in (m.name, m.weight_hash) or (len(model) >= 6 and m.weight_hash.startswith(model))
            ]
            if not ids:
                raise UnknownNameError("model", model, sorted({m.name for m in s.exec(select(ModelRow))}))
            q = q.where(RunRow.model_id.in_(ids))
        if goal_set is not None:
            gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == goal_set)).first()
            if gs is None:
                raise UnknownNameError("goal set", goal_set, sorted(s.exec(select(GoalSetRow.name))))
            q = q.where(RunRow.goal_set_id == gs.id)
        return q


@dataclass
class RunSummary:
    """A run with the names it refers to and what is stored of it."""

    run: RunRow
    variant: str
    variant_hash: str
    budget: str
    model: str
    model_hash: str
    goal_set: str
    n_done: int
    n_success: int
    mean_final_dist: float | None
    mean_wall_time_s: float | None
    aliases: tuple[str, ...] = ()
    budget_rules: str = ""  # "success_at/oracle_stop" of its budget
    budget_renamed_from: str | None = None  # the budget's name before migration budget_rules

    @property
    def ref(self) -> str:
        return f"{self.variant}/{self.budget}/{self.run.seed}"

    @property
    def success_rate(self) -> float | None:
        return self.n_success / self.n_done if self.n_done else None


@dataclass(frozen=True)
class ImportSummary:
    """What `Registry.import_external` stored."""

    source: str
    episodes: int = 0
    runs: int = 0
    variants: int = 0
    duplicates_dropped: int = 0
    already_imported: bool = False
    replaced: bool = False
    notes: dict[str, Any] = field(default_factory=dict)


def _source_name(source: str) -> str:
    return source[len("import:") :] if source.startswith("import:") else source


def _rollback(s: Session) -> None:
    """Roll `s` back, unless its transaction has already ended.

    A Ctrl-C can land inside `Session.commit` after the database committed (the session is then in
    the `committed` state, where rollback is refused): the KeyboardInterrupt, not sqlalchemy's
    complaint about the state, is what the caller must see.
    """
    try:
        s.rollback()
    except sa_exc.InvalidRequestError:
        pass


def _episode_record(
    ep: Any, var: VariantRow, budget: str, seed: int, signals: dict[str, float], source: str, rules: str | None = None
) -> EpisodeRecord:
    """An EpisodeRecord from a stored episode row (mbq's own or an imported one) and its variant."""
    return EpisodeRecord(
        variant=var.name, variant_hash=var.content_hash, budget=budget, seed=seed, episode=ep.episode,
        success=bool(ep.success), init_dist=ep.init_dist, final_dist=ep.final_dist, signals=signals, source=source,
        rules=rules,
    )


def _as_set(x: str | Sequence[str] | None) -> set[str]:
    if x is None or x == "all":
        return set()
    return {x} if isinstance(x, str) else set(x)


def _finite_or_none(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _finite_signals(signals: dict[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in signals.items() if v is not None and math.isfinite(float(v))}


def _records_hash(episodes: Sequence[EpisodeRecord], runs: Sequence[RunRecord], variants: Sequence[VariantInfo]) -> str:
    h = hashlib.sha256()
    for group in (episodes, runs, variants):
        for r in group:
            h.update(repr(r).encode())
        h.update(b"|")
    return h.hexdigest()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


__all__ = [
    "SCHEMA_VERSION",
    "MIGRATIONS",
    "pack_actions",
    "unpack_actions",
    "RUN_STATES",
    "SIGNALS",
    "DuplicateError",
    "ImportSummary",
    "Registry",
    "RunSummary",
    "open_registry",
]
