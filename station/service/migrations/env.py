"""Alembic environment of the station service.

Run programmatically by :func:`station.service.db.migrate` (the daemon and workers do it at start),
which hands over an open connection in ``config.attributes["connection"]``.  From a shell::

    alembic -c station/service/migrations/alembic.ini -x url=sqlite:///data/station.db upgrade head

SQLite migrations use batch mode (a table is copied to change it), PostgreSQL plain ALTERs.
"""

from __future__ import annotations

from alembic import context

from station.service.models import Base

config = context.config
target_metadata = Base.metadata


def _configure(connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    if not url:
        raise SystemExit("give the database: alembic -x url=sqlite:///data/station.db ...")
    from station.service.db import create_engine

    engine = create_engine(
        url if not url.startswith("postgresql://") else "postgresql+psycopg://" + url.split("://", 1)[1]
    )
    with engine.connect() as conn:
        _configure(conn)
        with context.begin_transaction():
            context.run_migrations()
        conn.commit()


run()
