"""Registry opening: pragmas, migrations (blank and checked-in v1), refusals with clear errors."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlmodel import SQLModel

from mbq import db
from mbq.registry import connection, migrations
from mbq.db import SCHEMA_VERSION, open_registry
from mbq.errors import RegistryError

V1 = Path(__file__).parent / "data" / "registry_v1.db"


def _pragma(reg, name):
    with reg.engine.connect() as c:
        return c.exec_driver_sql(f"PRAGMA {name}").scalar()


def test_blank_registry_is_migrated_with_wal_and_pragmas(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    assert reg.schema_version() == SCHEMA_VERSION
    assert _pragma(reg, "journal_mode") == "wal"
    assert _pragma(reg, "foreign_keys") == 1
    assert _pragma(reg, "busy_timeout") == db.BUSY_TIMEOUT_MS
    names = [n for _, n, _ in db.MIGRATIONS]
    with sqlite3.connect(tmp_path / "r.db") as c:
        rows = c.execute("SELECT version, name FROM schema_version ORDER BY version").fetchall()
    assert rows == list(enumerate(names, start=1))


def test_schema_built_by_migrations_matches_table_models(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    insp = sa.inspect(reg.engine)
    tables = set(insp.get_table_names()) - {"schema_version"}
    assert tables == set(SQLModel.metadata.tables)
    for name, table in SQLModel.metadata.tables.items():
        assert {c["name"] for c in insp.get_columns(name)} == {c.name for c in table.columns}, name


def test_reopening_applies_each_migration_once(tmp_path):
    open_registry(tmp_path / "r.db").close()
    open_registry(tmp_path / "r.db").close()
    with sqlite3.connect(tmp_path / "r.db") as c:
        assert c.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == SCHEMA_VERSION


def test_checked_in_v1_registry_is_migrated_and_keeps_its_rows(tmp_path):
    path = tmp_path / "old.db"
    shutil.copy(V1, path)
    with sqlite3.connect(path) as c:
        assert c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == 1
    reg = open_registry(path)
    assert reg.schema_version() == SCHEMA_VERSION
    eps = reg.episode_records()
    # migration budget_rules names the rules the old budget judged by (any env step, per-episode oracle)
    assert [(e.variant, e.budget, e.seed, e.episode, e.success, e.rules) for e in eps] == [
        ("uniform_int4", "bA_anystep", 1, 0, True, "any_step/episode"),
        ("uniform_int4", "bA_anystep", 1, 1, False, "any_step/episode"),
    ]
    assert reg.provenance()["budget_renames"] == {"bA_anystep": "bA"}
    assert eps[1].signals == {"div_visual_emb": 4.0}
    (run,) = reg.run_records()
    assert run.success_rate == 0.5 and run.size_mib == 1.25
    # the tables migration 2 added work on the migrated file
    reg.finish_run(1)
    assert reg.run_signals(1)["batch_div_visual_emb"] == pytest.approx((3.0**2 + 4.0**2) ** 0.5)


def test_registry_from_newer_mbq_is_refused(tmp_path):
    path = tmp_path / "r.db"
    open_registry(path).close()
    with sqlite3.connect(path) as c:
        c.execute("INSERT INTO schema_version VALUES (?, 'future', 'x')", (SCHEMA_VERSION + 1,))
    with pytest.raises(RegistryError, match="newer mbq"):
        open_registry(path)


def test_non_sqlite_file_is_a_registry_error(tmp_path):
    path = tmp_path / "r.db"
    path.write_text("this is a CSV, not a database\n" * 50)
    with pytest.raises(RegistryError, match="not an mbq registry"):
        open_registry(path)


def test_another_programs_sqlite_file_is_left_alone(tmp_path):
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as c:
        c.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY)")
    with pytest.raises(RegistryError, match="something else, not an mbq registry"):
        open_registry(path)
    with sqlite3.connect(path) as c:
        assert [r[0] for r in c.execute("SELECT name FROM sqlite_master")] == ["photos"]


def test_truncated_registry_is_a_registry_error(tmp_path):
    path = tmp_path / "r.db"
    shutil.copy(V1, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(RegistryError, match="damaged|not a usable"):
        reg = open_registry(path)
        reg.episode_records()


def test_read_only_registry_reads_and_refuses_writes(tmp_path):
    path = tmp_path / "r.db"
    shutil.copy(V1, path)
    open_registry(path).close()  # upgrade once
    ro = open_registry(path, readonly=True)
    assert len(ro.episode_records()) == 2
    with pytest.raises(RegistryError, match="read-only"):
        ro.upsert_model("m", "h" * 64)


def test_read_only_open_of_missing_or_old_registry_says_what_to_do(tmp_path):
    with pytest.raises(RegistryError, match="no registry"):
        open_registry(tmp_path / "none.db", readonly=True)
    path = tmp_path / "old.db"
    shutil.copy(V1, path)
    with pytest.raises(RegistryError, match="cannot be upgraded"):
        open_registry(path, readonly=True)
    with sqlite3.connect(path) as c:  # and it was left as it was
        assert c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == 1


def test_journal_mode_other_than_wal_is_refused():
    with pytest.raises(RegistryError, match="WAL"):
        connection._check_journal_mode("delete", Path("x.db"))
    connection._check_journal_mode("wal", Path("x.db"))


def test_write_sessions_take_the_write_lock_at_begin(tmp_path):
    path = tmp_path / "r.db"
    reg = open_registry(path)
    other = sqlite3.connect(path, timeout=0, isolation_level=None)
    with reg.session() as s:
        s.exec(sa.select(sa.literal(1)))  # a read only: a deferred BEGIN would not lock yet
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            other.execute("BEGIN IMMEDIATE")
    other.execute("BEGIN IMMEDIATE")  # free again after commit
    other.execute("ROLLBACK")
    with reg.read() as s:  # read sessions do not block writers
        s.exec(sa.select(sa.literal(1)))
        other.execute("BEGIN IMMEDIATE")
        other.execute("ROLLBACK")


def test_default_path_and_artifacts_dir(tmp_path):
    reg = open_registry()  # MBQ_DB points into tmp_path (conftest)
    assert reg.path == tmp_path / "mbq.db"
    assert reg.artifacts_dir == tmp_path / "mbq-artifacts"
    assert open_registry(tmp_path / "study.db").artifacts_dir == tmp_path / "study-artifacts"


_NO_MOUNT = "needs root and mount namespaces (unshare -m) to mount a read-only folder or a tiny tmpfs"


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount --bind / /mnt && mount -o remount,ro,bind /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount(), reason=_NO_MOUNT)
def test_registry_on_a_read_only_mount_reads_and_refuses_writes_clearly(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    shutil.copy(V1, folder / "r.db")
    open_registry(folder / "r.db").close()  # upgrade; closing removes the -wal and -shm files
    py = f"{sys.executable} -m mbq"
    script = (
        f"mount --bind {folder} {folder} && mount -o remount,ro,bind {folder} && "
        f"{py} runs list --db {folder}/r.db && {py} goals --db {folder}/r.db --seeds 1 --episodes 1"
    )
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    assert "uniform_int4" in r.stdout  # the read-only command worked
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].startswith("error: registry") and "read-only" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.skipif(not _can_mount(), reason=_NO_MOUNT)
def test_full_disk_is_a_clear_error_and_the_registry_stays_readable(tmp_path):
    folder = tmp_path / "small"
    folder.mkdir()
    py = f"{sys.executable} -m mbq"
    script = (
        f"mount -t tmpfs -o size=400k tmpfs {folder} && cp {V1} {folder}/r.db && "
        f"{py} goals --db {folder}/r.db --seeds 1 --episodes 1 >/dev/null && "
        f"(dd if=/dev/zero of={folder}/fill bs=1k count=10000 2>/dev/null; true) && "
        f"{{ {py} goals --db {folder}/r.db --seeds 50 --episodes 100; echo rc=$?; }} && "
        f"{py} goals show --db {folder}/r.db"
    )
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    assert "rc=1" in r.stdout, r.stdout + r.stderr
    assert "the disk is full" in r.stderr and "Traceback" not in r.stderr
    assert "seed 1: 2 episodes" in r.stdout  # unchanged and readable


def _v2_registry_with_old_budgets(path):
    """A registry at schema 2 holding budgets stored by an mbq whose oracle_stop was a bool."""
    import json

    conn = sqlite3.connect(path, isolation_level=None)
    migrations._apply_migrations(conn, upto=2)
    t = "2026-01-01T00:00:00.000+00:00"
    x = conn.execute
    old_ba = {"goal_H": 9, "opt_steps": 2, "max_iter": 2, "samples": 300, "topk": 30, "var_scale": 1.0, "alpha": 1.0,
              "oracle_stop": True, "frameskip": 5}
    mine = {**old_ba, "goal_H": 2, "samples": 16, "topk": 4, "oracle_stop": False}
    x("BEGIN IMMEDIATE")
    x("INSERT INTO models (id, name, weight_hash, path, config_json, created_at) VALUES (1, 'default', ?, NULL, '{}', ?)", ("ab" * 32, t))
    x("INSERT INTO variants (id, content_hash, name, aliases_json, family, created_at) VALUES (1, ?, 'fp32', '[]', 'full', ?)", ("cd" * 32, t))
    x("INSERT INTO goal_sets (id, name, env, layout_json, sampler, created_at) VALUES (1, 'wall', 'wall', '{\"D\":30,\"W\":32}', 'v1', ?)", (t,))
    x("INSERT INTO goals (id, goal_set_id, seed, episode, start_x, start_y, goal_x, goal_y, init_dist) VALUES (1, 1, 1, 0, 10, 20, 50, 20, 40)")
    for bid, name, f in ((1, "bA", old_ba), (2, "mine", mine), (3, "mine_anystep_nooracle", {**mine, "goal_H": 3})):
        x("INSERT INTO budgets (id, name, content_hash, fields_json, created_at) VALUES (?, ?, ?, ?, ?)",
          (bid, name, f"{bid:064x}", json.dumps(f), t))
        x("INSERT INTO runs (id, model_id, variant_id, budget_id, goal_set_id, seed, state, n_episodes, created_at)"
          " VALUES (?, 1, 1, ?, 1, 1, 'done', 1, ?)", (bid, bid, t))
        x("INSERT INTO episodes (run_id, goal_id, episode, success, final_dist, init_dist, attempt, created_at)"
          " VALUES (?, 1, 0, 1, 2.0, 40.0, 1, ?)", (bid, t))
    x("COMMIT")
    conn.close()


def test_migration_budget_rules_names_old_budgets_and_maps_them_to_any_step(tmp_path):
    from mbq.plan import get_budget

    path = tmp_path / "v2.db"
    _v2_registry_with_old_budgets(path)
    reg = open_registry(path)
    runs = {r.run.id: r for r in reg.run_summaries()}
    assert (runs[1].budget, runs[1].budget_rules, runs[1].budget_renamed_from) == ("bA_anystep", "any_step/episode", "bA")
    assert (runs[2].budget, runs[2].budget_rules) == ("mine_anystep_nooracle2", "any_step/none")  # the name was taken
    # every old budget is renamed by the same rule, whatever its old name
    assert (runs[3].budget, runs[3].budget_rules, runs[3].budget_renamed_from) == (
        "mine_anystep_nooracle_anystep_nooracle", "any_step/none", "mine_anystep_nooracle")
    # the old bA is now exactly the shipped bA_anystep: planning under that name continues its runs
    b = get_budget("bA_anystep")
    assert reg.upsert_budget(b.name, b.settings(), b.content_hash) == runs[1].run.budget_id
    # ... while the shipped bA (iteration end, batch oracle) is a new budget, never mixed with it
    a = get_budget("bA")
    assert reg.upsert_budget(a.name, a.settings(), a.content_hash) not in {r.run.budget_id for r in runs.values()}
    with sqlite3.connect(path) as c:
        assert c.execute("SELECT name FROM schema_version WHERE version = 3").fetchone()[0] == "budget_rules"
    # a run's rules show in `mbq runs show`
    from typer.testing import CliRunner

    from mbq.cli import app

    reg.close()
    r = CliRunner().invoke(app, ["runs", "show", "1", "--db", str(path)])
    assert r.exit_code == 0, r.output
    assert "success judged at any env step, oracle stop episode" in r.output and "named 'bA' before migration" in r.output


def test_db_upgrade_migrates_an_old_registry_keeps_a_copy_and_stats_read_it_as_it_was(tmp_path):
    """The registry an older release wrote (schema 7, two runs on shared goals) is refused by a read
    command with the upgrade command to run; after `mbq db upgrade` `mbq stats paired` reads the same
    episodes: counts, the paired delta and the exact sign test equal those computed from the old file's
    own rows."""
    import json
    import subprocess
    import sys

    from scipy.stats import binomtest

    old = tmp_path / "old.db"
    shutil.copy(Path(__file__).parent / "data" / "registry_r7.db", old)
    with sqlite3.connect(old) as c:
        rows = c.execute(
            "SELECT v.name, r.seed, e.episode, e.success FROM episodes e JOIN runs r ON r.id = e.run_id "
            "JOIN variants v ON v.id = r.variant_id").fetchall()
    by = {}
    for name, seed, ep, ok in rows:
        by.setdefault(name, {})[(seed, ep)] = bool(ok)
    units = sorted(set(by["fp32"]) & set(by["uniform_int4"]))
    a, b = [by["fp32"][u] for u in units], [by["uniform_int4"][u] for u in units]
    disc = sum(x != y for x, y in zip(a, b))
    want_p = binomtest(sum(x and not y for x, y in zip(a, b)), disc).pvalue if disc else 1.0

    def mbq(*args):
        return subprocess.run([sys.executable, "-m", "mbq", *args, "--db", str(old)], capture_output=True, text=True,
                              cwd=tmp_path, timeout=300)

    refused = mbq("stats", "paired", "fp32", "uniform_int4")
    assert refused.returncode == 1 and f"mbq db upgrade --db {old}" in refused.stderr
    up = mbq("db", "upgrade")
    assert up.returncode == 0 and "schema v7 -> v" in up.stdout, up.stderr
    backup = tmp_path / "old.db.v7.bak"
    with sqlite3.connect(backup) as c:  # the copy is the old file, untouched
        assert c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == 7
    assert not (tmp_path / "old.db-wal").exists() and not (tmp_path / "old.db-shm").exists()
    assert "nothing to upgrade" in mbq("db", "upgrade").stdout
    doc = json.loads(mbq("stats", "paired", "fp32", "uniform_int4", "--json").stdout)
    (row,) = [r["stats"] for r in doc["per_budget"] if r["budget"] == "t1"]
    assert row["n_units"] == len(units) and row["delta"] == pytest.approx((sum(a) - sum(b)) / len(units))
    assert row["p_sign"] == pytest.approx(want_p)
    assert (row["a_only"], row["b_only"]) == (sum(x and not y for x, y in zip(a, b)), sum(y and not x for x, y in zip(a, b)))
