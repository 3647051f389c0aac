"""Migrations: named, ordered, frozen. Append new ones; never edit a released one.

The schema is built only by these migrations (frozen SQL or functions of the raw pysqlite connection);
version i is reached by applying migrations 1..i in order, all pending ones in one transaction.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from typing import Any

from mbq.errors import RegistryError
from mbq.registry.util import _json, utcnow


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


_M8_EPISODE_FINAL_STATE_SQL = """
ALTER TABLE episodes ADD COLUMN task TEXT;
ALTER TABLE episodes ADD COLUMN final_state_json TEXT
"""


def _m8_episode_final_state_json(conn: sqlite3.Connection) -> None:
    """Episodes get the world's name and their whole final state as JSON (frozen; never edit).

    Existing episodes are filled from their goal set's env and from (final_x, final_y), which held the
    whole final state of every world planned before this migration (the Wall's). The JSON is written
    by Python (repr of each float), so a state read back is bit for bit the stored columns.
    """
    for stmt in _split_sql(_M8_EPISODE_FINAL_STATE_SQL):
        conn.execute(stmt)
    conn.execute(
        "UPDATE episodes SET task = (SELECT goal_sets.env FROM goals JOIN goal_sets ON goal_sets.id = goals.goal_set_id"
        " WHERE goals.id = episodes.goal_id)"
    )
    rows = conn.execute("SELECT id, final_x, final_y FROM episodes WHERE final_x IS NOT NULL AND final_y IS NOT NULL").fetchall()
    conn.executemany(
        "UPDATE episodes SET final_state_json = ? WHERE id = ?",
        [(_json([float(x), float(y)]), i) for i, x, y in rows],
    )


# Which machine planned a run (issue 22): runs planned before it say "not recorded"
_M9_RUN_MACHINE = """
ALTER TABLE runs ADD COLUMN machine_json TEXT
"""


# Study files as first met and the looks of sequential comparisons (issue 36)
_M10_STUDY_FILES = """
CREATE TABLE study_files (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    content_hash TEXT NOT NULL,
    text TEXT NOT NULL,
    source TEXT,
    episodes_before INTEGER NOT NULL DEFAULT 0,
    created_at TEXT NOT NULL,
    UNIQUE (name, content_hash)
);
CREATE TABLE sequential_looks (
    id INTEGER PRIMARY KEY,
    study_file_id INTEGER NOT NULL REFERENCES study_files(id),
    comparison TEXT NOT NULL,
    look INTEGER NOT NULL,
    pairs INTEGER NOT NULL,
    a_only INTEGER NOT NULL,
    b_only INTEGER NOT NULL,
    decision TEXT NOT NULL,
    created_at TEXT NOT NULL,
    UNIQUE (study_file_id, comparison, look)
);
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
    (8, "episode_final_state_json", _m8_episode_final_state_json),
    (9, "run_machine", _M9_RUN_MACHINE),
    (10, "study_files", _M10_STUDY_FILES),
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

