"""Opening a registry file: checks, the SQLAlchemy engine, WAL, migrations on open, and sessions.

Crash and concurrency safety:
- WAL journal, verified after it is set (a filesystem without shared memory cannot do WAL: we refuse with
  a clear RegistryError instead of silently running without it); `busy_timeout`; `foreign_keys=ON`.
- pysqlite's own transaction handling is switched off (`isolation_level=None`) and every write
  transaction is opened with `BEGIN IMMEDIATE`, so two writers never deadlock on a lock upgrade; reads
  use a deferred `BEGIN` and see one snapshot.
- A registry written by a newer mbq is refused; a file that is not SQLite, or is damaged, raises
  RegistryError.
"""

from __future__ import annotations

import contextlib
import shutil
import os
import sqlite3
from pathlib import Path
from typing import Iterator

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy import exc as sa_exc
from sqlmodel import Session

from mbq.errors import RegistryError
from mbq.registry.migrations import SCHEMA_VERSION, _apply_migrations, _schema_version
from mbq.registry.util import BUSY_TIMEOUT_MS, DuplicateError, _rollback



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



class Store:
    """A handle on one registry file: the engine and its sessions. The record API is added by the
    mixins of `mbq.registry` that `mbq.db.Registry` combines."""

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self._check_file()
        # a read-only command must leave the folder as it found it: SQLite's read-only connections create
        # the -wal and -shm files of a WAL registry but never remove them
        self._own_side_files = readonly and not any(f.exists() for f in self._side_files())
        self.engine = self._make_engine()
        try:
            self._prepare()
        except BaseException:
            self._drop_side_files()
            raise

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
                            "it is opened read-only, so it cannot be upgraded here: run "
                            f"`mbq db upgrade --db {self.path}` once (it keeps a copy of the old file)"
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
        self._drop_side_files()

    def _side_files(self) -> tuple[Path, Path]:
        return Path(f"{self.path}-wal"), Path(f"{self.path}-shm")

    def _drop_side_files(self) -> None:
        """Remove the -wal/-shm files this read-only registry made. A writable connection that reads and
        closes lets SQLite delete them itself, and only if no other connection uses the file (then they
        stay, as they must); where SQLite cannot read the file (damaged, truncated) they are empty and
        ours, and are unlinked."""
        if not getattr(self, "_own_side_files", False):
            return
        self._own_side_files = False
        wal, shm = self._side_files()
        if not (wal.exists() or shm.exists()):
            return
        if not (os.access(self.path, os.W_OK) and os.access(self.path.parent, os.W_OK)):
            return  # a read-only folder: SQLite could not have made them here either
        try:
            c = sqlite3.connect(str(self.path), timeout=0.2)
            try:
                c.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
            finally:
                c.close()
        except sqlite3.Error:
            if not wal.exists() or wal.stat().st_size == 0:
                for f in (wal, shm):
                    f.unlink(missing_ok=True)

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



def upgrade_registry(path: str | os.PathLike) -> tuple[int, int, list[str], Path | None]:
    """Bring the registry at `path` to this mbq's schema (`mbq db upgrade`), keeping a copy first.

    Returns (version before, version after, names of the migrations applied, the copy's path or None
    when nothing was to do). The copy (`<name>.v<before>.bak` beside it, SQLite's online backup, so a
    WAL registry is copied whole) is made before any migration runs; a copy of that name already
    there is refused rather than overwritten. RegistryError for a missing, foreign or newer file.
    """
    from mbq.registry.migrations import MIGRATIONS  # noqa: PLC0415

    p = Path(path)
    if not p.is_file():
        raise RegistryError(f"no registry at {p}; give the registry to upgrade with --db (or MBQ_DB)")
    if not _sqlite_header_ok(p):
        raise RegistryError(f"{p} is not an mbq registry (not a SQLite database)")
    if not (os.access(p, os.W_OK) and os.access(p.parent, os.W_OK)):
        raise RegistryError(f"registry {p} is read-only (the file or its folder cannot be written); upgrade a "
                            "writable copy of it")
    # a writable connection, so closing it removes the -wal and -shm files a WAL registry gets on open
    src = sqlite3.connect(str(p), timeout=BUSY_TIMEOUT_MS / 1000)
    try:
        before = _schema_version(src)
        if before == 0 and src.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
            raise RegistryError(f"{p} is a SQLite database of something else, not an mbq registry")
        if before > SCHEMA_VERSION:
            raise RegistryError(f"registry {p} was written by a newer mbq (schema v{before}; this mbq knows up to "
                                f"v{SCHEMA_VERSION}); upgrade mbq to use it")
        if before == SCHEMA_VERSION:
            return before, before, [], None
        backup = p.with_name(f"{p.name}.v{before}.bak")
        if backup.exists():
            raise RegistryError(f"{backup} exists already; move it away to keep it, then run the upgrade again")
        dst = sqlite3.connect(str(backup))
        try:
            src.backup(dst)
        finally:
            dst.close()
    except sqlite3.Error as e:
        raise _translate(e, p) from e
    finally:
        src.close()
    store = Store(p)  # a writable open migrates, all pending migrations in one transaction
    try:
        after = store.schema_version()
    finally:
        store.close()
    return before, after, [name for v, name, _ in MIGRATIONS if before < v <= after], backup
