"""The station service's commands: ``station serve``, ``station worker``, ``station token ...``,
``station config``, ``station db upgrade``.

Registered in :mod:`station.cli.root`; also runnable alone as ``python -m station.cli.service ...``
(what the test harness starts: it loads the service's commands only).
Every option falls back to the ``LAYERSCAN_*`` environment variables and the TOML file named by
``--config`` or ``LAYERSCAN_CONFIG`` (see :mod:`station.service.settings`).
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from station.cli.errors import ExitCode, epilog, fail

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="TOML settings file (default: $LAYERSCAN_CONFIG).")]
DataDirOpt = Annotated[
    Optional[Path], typer.Option(help="Data directory: database, queue, artifacts (default: ./data).")
]
DbOpt = Annotated[
    Optional[str],
    typer.Option(
        help="Metadata database URL (default: sqlite:///DATA_DIR/station.db; postgresql://... for PostgreSQL)."
    ),
]
QueueOpt = Annotated[
    Optional[str],
    typer.Option(help="Job queue URL (default: sqlite:///DATA_DIR/queue.db; redis://HOST:6379/0 for Redis)."),
]


class Role(str, Enum):
    """The token roles (``station.service.models.ROLES``; a test keeps the two equal)."""

    asset = "asset"
    reviewer = "reviewer"
    operator = "operator"
    admin = "admin"


def _settings(config: Optional[Path], **overrides):
    from station.service.settings import load_settings

    try:
        return load_settings(config_file=config, **overrides)
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)


def serve(
    config: ConfigOpt = None,
    data_dir: DataDirOpt = None,
    database_url: DbOpt = None,
    queue_url: QueueOpt = None,
    host: Annotated[Optional[str], typer.Option(help="Address to listen on (default 127.0.0.1).")] = None,
    port: Annotated[Optional[int], typer.Option(help="Port to listen on (default 8470).")] = None,
    camera: Annotated[
        Optional[str], typer.Option(help="virtual, virtual:SUBJECT_DIR or oakd[:ID] (default virtual).")
    ] = None,
    turntable: Annotated[
        Optional[str], typer.Option(help="simulated or the controller's serial PORT (default simulated).")
    ] = None,
    time_scale: Annotated[
        Optional[float], typer.Option(help="Turntable seconds per host second (simulated turntable only).")
    ] = None,
    fps: Annotated[Optional[float], typer.Option(help="Camera frames per turntable second.")] = None,
    embedded_worker: Annotated[
        Optional[bool],
        typer.Option(
            "--embedded-worker/--no-embedded-worker", help="Start a worker process with the daemon (default on)."
        ),
    ] = None,
) -> None:
    """Run the station daemon: the booth's devices, the REST API, and an embedded worker."""
    from station.service.daemon import AlreadyRunning, Station, serve as run

    s = _settings(config, data_dir=data_dir, database_url=database_url, queue_url=queue_url, host=host, port=port, camera=camera,
                  turntable=turntable, time_scale=time_scale, fps=fps, embedded_worker=embedded_worker)  # fmt: skip
    try:
        run(s)
    except AlreadyRunning as e:
        fail(str(e), ExitCode.FAILED)
    except Exception as e:  # the database or queue cannot be reached: say which
        from sqlalchemy.exc import OperationalError

        if isinstance(e, OperationalError):
            fail(f"cannot use the database {s.public_dict()['database_url']}: {e.orig}", ExitCode.FAILED)
        raise
    _ = Station  # the daemon's class, for readers following serve -> Station


def worker(
    config: ConfigOpt = None,
    data_dir: DataDirOpt = None,
    database_url: DbOpt = None,
    queue_url: QueueOpt = None,
    threads: Annotated[Optional[int], typer.Option(help="Jobs run at once (default: worker_threads, 1).")] = None,
) -> None:
    """Run a worker: take jobs from the queue (fusion, ...) until stopped (Ctrl-C or SIGTERM)."""
    from sqlalchemy.exc import OperationalError

    from station.service.worker import run_worker

    s = _settings(config, data_dir=data_dir, database_url=database_url, queue_url=queue_url, worker_threads=threads)
    try:
        run_worker(s)
    except OperationalError as e:
        fail(f"cannot use the database {s.public_dict()['database_url']}: {e.orig}", ExitCode.FAILED)


def config(
    config: ConfigOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of TOML-like lines.")] = False,
) -> None:
    """Print the effective settings (from options, LAYERSCAN_* variables, the TOML file, defaults); secrets masked."""
    s = _settings(config)
    d = s.public_dict()
    if as_json:
        typer.echo(json.dumps(d, indent=1))
        return
    for k, v in d.items():
        typer.echo(f"{k} = {json.dumps(v)}")


def db_upgrade(config: ConfigOpt = None, data_dir: DataDirOpt = None, database_url: DbOpt = None) -> None:
    """Bring the metadata database's schema to this version (the daemon and workers also do it at start)."""
    from station.service.db import Database, migrate

    s = _settings(config, data_dir=data_dir, database_url=database_url)
    db = Database(s.resolved_database_url)
    before, after = migrate(db)
    change = "already at" if before == after else f"{before or 'empty'} ->"
    typer.echo(f"{s.public_dict()['database_url']}: {change} {after}")


token_app = typer.Typer(help="API tokens: create, list, revoke.", no_args_is_help=True)


def _db(config, data_dir, database_url):
    from station.service.db import Database, migrate

    s = _settings(config, data_dir=data_dir, database_url=database_url)
    db = Database(s.resolved_database_url)
    migrate(db)
    return db


@token_app.command("create")
def token_create(
    name: Annotated[str, typer.Option(help="Who or what uses the token (e.g. 'booth console', 'asset sync').")],
    role: Annotated[
        Role,
        typer.Option(
            help="operator (booth console), reviewer (segmentation review), asset (asset systems: downloads) or admin."
        ),
    ] = Role.operator,
    expires_in_days: Annotated[
        Optional[float], typer.Option(help="Expire after this many days (default: never).")
    ] = None,
    config: ConfigOpt = None,
    data_dir: DataDirOpt = None,
    database_url: DbOpt = None,
) -> None:
    """Create an API token and print it (it is shown only once)."""
    import datetime as dt

    from station.service.auth import create_token

    # Everything checked before the database is opened (and, the first time, created).
    role = role.value
    if not name.strip():
        fail("--name is empty: say who or what uses the token (e.g. 'booth console')", ExitCode.USAGE)
    if expires_in_days is not None and expires_in_days <= 0:
        fail("--expires-in-days must be > 0", ExitCode.USAGE)
    db = _db(config, data_dir, database_url)
    try:
        with db.write() as s:
            row, token = create_token(
                s,
                name,
                role,
                dt.timedelta(days=expires_in_days) if expires_in_days else None,
                created_by="station token create",
            )
            tid = row.id
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)
    typer.echo(token)
    typer.secho(
        f"token {tid} ({role}, {name!r}) created; it is shown only now: send it as 'Authorization: Bearer <token>'",
        err=True,
    )


@token_app.command("list")
def token_list(config: ConfigOpt = None, data_dir: DataDirOpt = None, database_url: DbOpt = None) -> None:
    """List tokens (never their secrets)."""
    import sqlalchemy as sa

    from station.service.models import ApiToken

    db = _db(config, data_dir, database_url)
    with db.read() as s:
        for t in s.scalars(sa.select(ApiToken).order_by(ApiToken.id)):
            state = (
                "revoked"
                if t.revoked_at
                else ("expires " + t.expires_at.isoformat(timespec="minutes") if t.expires_at else "active")
            )
            typer.echo(f"{t.id:4d}  lsk_{t.prefix}_...  {t.role:8s}  {state:24s}  {t.name}")


@token_app.command("revoke")
def token_revoke(token_id: Annotated[int, typer.Argument(help="The token's id (station token list).")],
                 config: ConfigOpt = None, data_dir: DataDirOpt = None, database_url: DbOpt = None) -> None:  # fmt: skip
    """Revoke a token: it is refused from now on."""
    from station.service.auth import revoke

    db = _db(config, data_dir, database_url)
    try:
        with db.write() as s:
            revoke(s, token_id)
    except LookupError as e:
        fail(str(e), ExitCode.USAGE)
    typer.echo(f"token {token_id} revoked")


def register(app: typer.Typer) -> None:
    """Add the service commands to the ``station`` app."""
    app.command(name="serve")(serve)
    app.command(name="worker")(worker)
    app.command(name="config")(config)
    app.command(name="db-upgrade")(db_upgrade)
    app.add_typer(token_app, name="token")


app = typer.Typer(
    name="station",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    epilog=epilog(),
    context_settings={"help_option_names": ["-h", "--help"]},
)
register(app)

if __name__ == "__main__":
    app()
