"""Engine, sessions and migrations.

SQLite (the embedded default) is opened in WAL mode with a busy timeout, and write transactions start with
``BEGIN IMMEDIATE``: the write lock is taken up front, so two writers queue on the busy timeout instead of one
failing with "database is locked" when it upgrades a read lock (which no timeout resolves). Reads run without an
explicit transaction (each statement is atomic) and never wait for writers in WAL mode. PostgreSQL needs none of
this.

Faults (docs/RELIABILITY.md). A SQLite file is opened in ``mode=rw``, so a deleted database is never silently
recreated empty; the file's identity (device, inode) is checked before every session, so connections still open on a
deleted file cannot write into it unseen (the write would be lost). A missing file is
:class:`~service.errors.DatabaseUnavailableError` (503) until it is back; a file put back (a restored backup) is
adopted when it holds the service's schema. :meth:`Database.on_fault` drops the pooled connections after a fault, so
that the fault clearing (a read-only database writable again) is seen by the next request without a restart.
``/readyz`` asks whether it can take a write now (the API process's upload heartbeat, an ``UPDATE``).
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, event, text
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("calibbev.service.db")

SERVICE_DIR = Path(__file__).resolve().parent.parent
ALEMBIC_INI = SERVICE_DIR / "alembic.ini"
MIGRATIONS_DIR = SERVICE_DIR / "migrations"
_PG_MIGRATION_LOCK = 0x43424556  # advisory lock id ("CBEV") so concurrent replicas migrate one at a time


def _sqlite_setup(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # let SQLAlchemy's "begin" event below emit BEGIN itself
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        # Writes take the write lock up front. Reads run in autocommit: each SELECT is its own consistent snapshot,
        # which is all the service's reads need (and saves a BEGIN/ROLLBACK round per status poll).
        if conn.get_execution_options().get("sqlite_immediate", False):
            conn.exec_driver_sql("BEGIN IMMEDIATE")


class Database:
    """One engine with a read and a write session factory. Sessions are short: one per operation."""

    def __init__(self, url: str, *, echo: bool = False, busy_timeout_ms: int = 30_000) -> None:
        self.url = make_url(url)
        self.is_sqlite = self.url.get_backend_name() == "sqlite"
        kw: dict[str, Any] = {"echo": echo, "future": True}
        if self.is_sqlite:
            db = self.url.database
            if db and db != ":memory:":
                Path(db).parent.mkdir(parents=True, exist_ok=True)
            kw["connect_args"] = {"check_same_thread": False, "timeout": busy_timeout_ms / 1000}
            kw["pool_size"] = 16
            kw["max_overflow"] = 16
        else:
            kw["pool_pre_ping"] = True
            kw["pool_size"] = 10
            kw["max_overflow"] = 20
        self.sqlite_path: Path | None = None
        self._identity: tuple[int, int] | None = None
        self._identity_lock = threading.Lock()
        if self.is_sqlite and self.url.database and self.url.database != ":memory:" and \
                not self.url.database.startswith("file:"):
            path = Path(self.url.database).resolve()
            self.sqlite_path = path
            if not path.exists():
                sqlite3.connect(path).close()  # create it once; every later connection requires it to exist
            timeout = busy_timeout_ms / 1000
            uri = f"file:{path}?mode=rw"
            kw.pop("connect_args")
            kw["creator"] = lambda: sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=timeout)
            self._identity = _file_identity(path)
        self.engine = create_engine(self.url, **kw)
        if self.is_sqlite:
            _sqlite_setup(self.engine, busy_timeout_ms)
        write_engine = self.engine.execution_options(sqlite_immediate=True) if self.is_sqlite else self.engine
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(write_engine, expire_on_commit=False)

    @contextmanager
    def read(self) -> Iterator[Session]:
        self.check_file()
        with self._read() as s, s.begin():
            yield s

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A session in a write transaction, committed on exit (rolled back on an exception)."""
        self.check_file()
        with self._write() as s, s.begin():
            yield s

    @contextmanager
    def connect(self) -> Iterator[Any]:
        """A Core connection (the status poll's fast path), after the same file check as the sessions."""
        self.check_file()
        with self.engine.connect() as c:
            yield c

    # -- faults --------------------------------------------------------------------------------------------------------

    def check_file(self) -> None:
        """Raise :class:`DatabaseUnavailableError` when the SQLite file is gone; adopt a file put back in its place
        (a restored backup) when it holds the service's schema. A no-op for other databases."""
        if self.sqlite_path is None:
            return
        try:
            ident = _file_identity(self.sqlite_path)
        except FileNotFoundError:
            if self._identity is not None:
                log.error("the database file %s is missing: refusing reads and writes until it is back",
                          self.sqlite_path)
                with self._identity_lock:
                    self._identity = None
                    self.engine.dispose()  # connections on the deleted file would write into nothing
            raise _unavailable("the database file is missing; nothing can be read or stored until it is "
                               "restored") from None
        if ident == self._identity:
            return
        with self._identity_lock:
            if ident == self._identity:
                return
            self.engine.dispose()
            if not self._has_schema():
                raise _unavailable("the database file was replaced by one without the service's tables")
            if self._identity is not None:
                log.warning("the database file %s was replaced; using the new file", self.sqlite_path)
            else:
                log.warning("the database file %s is back", self.sqlite_path)
            self._identity = ident

    def _has_schema(self) -> bool:
        try:
            with self.engine.connect() as c:
                return c.execute(text("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = "
                                      "'alembic_version'")).scalar() == 1
        except Exception:  # unreadable: not ours (yet)
            return False

    def adopt_file(self) -> None:
        """Take the SQLite file as it is now (after the migrations created its tables)."""
        if self.sqlite_path is not None:
            with self._identity_lock:
                self._identity = _file_identity(self.sqlite_path)

    def on_fault(self, fault: Any = None) -> None:
        """After a database fault: drop the pooled connections, so that the next request opens fresh ones and sees
        the fault clear (a read-only or replaced database) without a restart."""
        try:
            self.engine.dispose()
        except Exception as exc:  # disposing is best effort
            log.debug("dispose after a fault failed: %s", exc)

    def ping(self) -> bool:
        try:
            with self.connect() as c:
                c.execute(text("SELECT 1"))
            return True
        except Exception as exc:  # readiness probe: any failure means "not ready"
            log.warning("database ping failed: %s", exc)
            return False

    def dispose(self) -> None:
        self.engine.dispose()

    # -- migrations ----------------------------------------------------------------------------------------------------

    def alembic_config(self) -> Any:
        from alembic.config import Config

        cfg = Config(str(ALEMBIC_INI))
        cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
        cfg.set_main_option("sqlalchemy.url", self.url.render_as_string(hide_password=False).replace("%", "%%"))
        return cfg

    def migrate(self, revision: str = "head") -> None:
        """``alembic upgrade <revision>`` on this database (serialised by an advisory lock on PostgreSQL)."""
        from alembic import command

        cfg = self.alembic_config()
        with self.engine.connect() as conn:
            if not self.is_sqlite:
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
                conn.commit()
            try:
                with conn.begin():
                    cfg.attributes["connection"] = conn
                    command.upgrade(cfg, revision)
            finally:
                if not self.is_sqlite:
                    conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_MIGRATION_LOCK})
                    conn.commit()
        self.adopt_file()


def _file_identity(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


def _unavailable(message: str) -> Exception:
    from service.errors import DatabaseUnavailableError

    return DatabaseUnavailableError(message)
