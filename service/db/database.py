"""Engine, sessions and migrations.

SQLite (the embedded default) is opened in WAL mode with a busy timeout, and write transactions start with
``BEGIN IMMEDIATE``: the write lock is taken up front, so two writers queue on the busy timeout instead of one
failing with "database is locked" when it upgrades a read lock (which no timeout resolves). Reads run without an
explicit transaction (each statement is atomic) and never wait for writers in WAL mode. PostgreSQL needs none of
this.
"""

from __future__ import annotations

import logging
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
        self.engine = create_engine(self.url, **kw)
        if self.is_sqlite:
            _sqlite_setup(self.engine, busy_timeout_ms)
        write_engine = self.engine.execution_options(sqlite_immediate=True) if self.is_sqlite else self.engine
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(write_engine, expire_on_commit=False)

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self._read() as s, s.begin():
            yield s

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A session in a write transaction, committed on exit (rolled back on an exception)."""
        with self._write() as s, s.begin():
            yield s

    def ping(self) -> bool:
        try:
            with self.engine.connect() as c:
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
