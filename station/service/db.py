"""The metadata database: engine, sessions and migrations, for SQLite and PostgreSQL alike.

SQLite (the embedded default) is opened in WAL mode with foreign keys on and a 30 s busy
timeout, and the driver's own transaction handling is replaced by explicit ``BEGIN`` statements:
:meth:`Database.write` opens ``BEGIN IMMEDIATE`` transactions (the write lock is taken at the
start, so two processes never deadlock upgrading a read lock), :meth:`Database.read` plain
deferred ones.  On PostgreSQL both are ordinary transactions; the job queue's claims are single
conditional ``UPDATE`` statements, atomic on both.

An SQLite file is its user's alone (0600, its folder 0700 when this makes it; SQLite gives its
``-wal`` and ``-shm`` files the database's mode), whatever the umask.

Migrations are Alembic's (``station/service/migrations``), run by :func:`migrate` from the
daemon and the workers at start: serialised by an advisory lock on PostgreSQL and by a lock
file beside the SQLite database, so several processes starting at once migrate once.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import functools
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS_DIR = Path(__file__).with_name("migrations")
_PG_MIGRATION_LOCK = 0x4C534341  # 'LSCA'


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(sa.types.TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive, as UTC)."""

    impl = sa.DateTime
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use timezone-aware UTC (station.service.db.utcnow)")
        return value.astimezone(dt.timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=dt.timezone.utc)


def _private_file(path: Path) -> None:
    """Create ``path`` (and a missing folder, 0700) as 0600 before SQLite opens it, and take
    group and other access from one made before (by an older version, under a looser umask)."""
    import os

    if not path.parent.is_dir():
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.close(os.open(path, os.O_CREAT | os.O_WRONLY, 0o600))
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        with contextlib.suppress(FileNotFoundError):
            if p.stat().st_mode & 0o077:
                os.chmod(p, 0o600)


def create_engine(url: str, echo: bool = False) -> sa.Engine:
    """An engine for ``url``; SQLite files get WAL, foreign keys, a busy timeout and explicit BEGINs."""
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            _private_file(Path(u.database))
        engine = sa.create_engine(
            url, echo=echo, connect_args={"timeout": 30, "check_same_thread": False}, pool_size=20, max_overflow=20
        )

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn, _record):
            dbapi_conn.isolation_level = None  # we emit BEGIN ourselves
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn):
            conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("layerscan_write") else "BEGIN")

        return engine
    return sa.create_engine(url, echo=echo, pool_pre_ping=True, pool_size=5, max_overflow=10)


class Database:
    """The engine and two session factories: ``read()`` and ``write()`` context managers.

    Both commit when the block ends normally and roll back on an exception.
    """

    def __init__(self, url: str):
        self.url = url
        self.engine = create_engine(url)
        self.is_sqlite = self.engine.dialect.name == "sqlite"
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(self.engine.execution_options(layerscan_write=True), expire_on_commit=False)

    @contextlib.contextmanager
    def read(self) -> Iterator[Session]:
        with self._read() as s, s.begin():
            yield s

    @contextlib.contextmanager
    def write(self) -> Iterator[Session]:
        with self._write() as s, s.begin():
            yield s

    def ping(self) -> None:
        with self.engine.connect() as c:
            c.exec_driver_sql("SELECT 1")

    def dispose(self) -> None:
        self.engine.dispose()


def _alembic_config(connection):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["connection"] = connection
    return cfg


@functools.lru_cache(maxsize=1)
def head_revision() -> str:
    from alembic.script import ScriptDirectory

    cfg = _alembic_config(None)
    return ScriptDirectory.from_config(cfg).get_current_head()


def current_revision(db: Database) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with db.engine.connect() as c:
        return MigrationContext.configure(c).get_current_revision()


@contextlib.contextmanager
def _migration_lock(db: Database) -> Iterator[None]:
    if db.is_sqlite:
        path = Path(make_url(db.url).database or "station.db")
        lock = path.with_name(path.name + ".migrate.lock")
        import os

        with open(os.open(lock, os.O_CREAT | os.O_WRONLY, 0o600), "w") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
    else:
        with db.engine.connect() as c:
            c.exec_driver_sql(f"SELECT pg_advisory_lock({_PG_MIGRATION_LOCK})")
            c.commit()
            try:
                yield
            finally:
                c.exec_driver_sql(f"SELECT pg_advisory_unlock({_PG_MIGRATION_LOCK})")
                c.commit()


def migrate(db: Database, revision: str = "head") -> tuple[str | None, str]:
    """Bring the schema to ``revision`` (default the newest); returns (before, after)."""
    from alembic import command

    with _migration_lock(db):
        before = current_revision(db)
        with db.engine.begin() as conn:
            command.upgrade(_alembic_config(conn), revision)
        after = current_revision(db)
    return before, after or ""
