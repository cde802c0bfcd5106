"""Server commands of the `rtho` console script: `serve`, `db upgrade`, `token create|list|revoke`.

`rtho.cli` loads these lazily, so `rtho optimize` never imports FastAPI or SQLAlchemy.
"""

from __future__ import annotations

import os
from pathlib import Path

import click

from server.config import Settings

_URL_HELP = (
    "Database URL, e.g. sqlite:///rtho-data/rtho.db or "
    "postgresql+psycopg://user@host/db (default: RTHO_DATABASE_URL, else a SQLite file "
    "in the data directory)."
)
_DATA_HELP = "Directory for measured channels and the default SQLite file (RTHO_DATA_DIR)."


def _settings(database_url: str | None, data_dir: Path | None, **extra: object) -> Settings:
    return Settings.from_env(database_url=database_url, data_dir=data_dir, **extra)


@click.command()
@click.option(
    "--host",
    default=None,
    help="Address to listen on (RTHO_HOST, default 127.0.0.1; "
    "use 0.0.0.0 to accept rig agents from other machines).",
)
@click.option("--port", type=int, default=None, help="Port (RTHO_PORT, default 8000).")
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
@click.option(
    "--upgrade/--no-upgrade",
    default=False,
    help="Apply database migrations before starting (otherwise a stale schema stops "
    "the server with a message).",
)
@click.option(
    "--workers",
    type=click.IntRange(1, 64),
    default=1,
    envvar="RTHO_WORKERS",
    show_default=True,
    help="Server processes sharing the port (RTHO_WORKERS); studies are locked in the "
    "database, so any number is safe. About one per CPU core for many agents.",
)
def serve(
    host: str | None,
    port: int | None,
    database_url: str | None,
    data_dir: Path | None,
    upgrade: bool,
    workers: int,
) -> None:
    """Run the RTHO server: REST API under /api, dashboard at /, API docs at /docs.

    Rig agents connect to this server to pull tests. Create tokens first with
    `rtho token create --name NAME --role operator|agent|viewer|admin`.
    """
    import uvicorn

    from server.db import SchemaError, check_schema, make_engine
    from server.db import upgrade as do_upgrade

    settings = _settings(database_url, data_dir, host=host, port=port)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if upgrade:
        do_upgrade(settings.url)
    engine = make_engine(settings.url)
    try:
        check_schema(engine, settings.url)
    except SchemaError as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        engine.dispose()
    from server.app import create_app

    click.echo(
        f"RTHO server on http://{settings.host}:{settings.port} "
        f"(dashboard /, API docs /docs, data in {settings.data_dir}"
        + (f", {workers} worker processes)" if workers > 1 else ")")
    )
    if workers == 1:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
        return
    # each worker process builds its own app from the environment: hand it these settings
    os.environ["RTHO_DATABASE_URL"] = settings.url
    os.environ["RTHO_DATA_DIR"] = str(settings.data_dir.resolve())
    uvicorn.run(
        "server.app:create_app",
        factory=True,
        workers=workers,
        host=settings.host,
        port=settings.port,
        log_level="info",
    )


@click.group()
def db() -> None:
    """Database maintenance: create or migrate the schema that studies and results live in.

    Run `rtho db upgrade` once on a new database and after every RTHO upgrade; the server
    refuses to start on a stale schema and says so.
    """


@db.command("upgrade")
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def db_upgrade(database_url: str | None, data_dir: Path | None) -> None:
    """Create or migrate the database schema to this version of RTHO (safe to repeat)."""
    from server.db import head_revision, upgrade

    settings = _settings(database_url, data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.url)
    click.echo(f"database at revision {head_revision()}")


@click.group()
def token() -> None:
    """API tokens (each has a role: viewer, operator, admin or agent)."""


@token.command("create")
@click.option("--name", required=True, help="Who or what holds the token (e.g. 'rig-1', 'alice').")
@click.option(
    "--role",
    required=True,
    type=click.Choice(["viewer", "operator", "admin", "agent"]),
    help="viewer reads; operator also runs studies; admin also manages tokens; "
    "agent is for rig agents.",
)
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def token_create(name: str, role: str, database_url: str | None, data_dir: Path | None) -> None:
    """Create a token and print it once (it is stored only as a salted hash)."""
    from server.auth import create_token
    from server.db import Database, check_schema

    settings = _settings(database_url, data_dir)
    database = Database(settings.url)
    try:
        check_schema(database.engine, settings.url)
        with database.session() as session:
            secret = create_token(session, name, role)
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        database.dispose()
    click.echo(secret)


@token.command("revoke")
@click.option(
    "--id",
    "token_id",
    required=True,
    type=click.IntRange(min=1),
    help="Token id (see `rtho token list`).",
)
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def token_revoke(token_id: int, database_url: str | None, data_dir: Path | None) -> None:
    """Revoke a token; running servers refuse it within RTHO_AUTH_CACHE_SECONDS (5 s)."""
    from server.auth import revoke_token
    from server.db import Database, check_schema

    settings = _settings(database_url, data_dir)
    database = Database(settings.url)
    try:
        check_schema(database.engine, settings.url)
        with database.session() as session:
            found = revoke_token(session, token_id)
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        database.dispose()
    if not found:
        raise click.ClickException(f"no token with id {token_id} (see `rtho token list`)")
    click.echo(f"token {token_id} revoked")


@token.command("list")
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def token_list(database_url: str | None, data_dir: Path | None) -> None:
    """List token holders and roles (never the tokens)."""
    from server.auth import list_tokens
    from server.db import Database, check_schema

    settings = _settings(database_url, data_dir)
    database = Database(settings.url)
    try:
        check_schema(database.engine, settings.url)
        with database.read_session() as session:
            rows = list_tokens(session)
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        database.dispose()
    for row in rows:
        state = " (revoked)" if row["revoked"] else ""
        click.echo(f"{row['id']:>4}  {row['name']:<24} {row['role']:<9} {row['created_at']}{state}")


@click.command("export")
@click.option("--study", "study_id", required=True, type=click.IntRange(min=1), help="Study id.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["h5", "mat"]),
    default=None,
    help="h5 (HDF5) or mat (MATLAB 5); default: from the --out suffix, else h5.",
)
@click.option(
    "--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="File to write."
)
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def export(
    study_id: int, fmt: str | None, out: Path, database_url: str | None, data_dir: Path | None
) -> None:
    """Write a whole study (spec, history, every test's provenance, metrics and channels) as
    one HDF5 or MATLAB file; the layout is in docs/ARCHITECTURE.md."""
    from server.archive import export_study
    from server.blobs import BlobStore
    from server.db import Database, check_schema

    fmt = fmt or ("mat" if out.suffix.lower() == ".mat" else "h5")
    settings = _settings(database_url, data_dir)
    database = Database(settings.url)
    tmp = out.with_name(out.name + ".part")
    try:
        check_schema(database.engine, settings.url)
        n = export_study(database, BlobStore(settings.data_dir / "blobs"), study_id, fmt, tmp)
        tmp.replace(out)
    except (RuntimeError, LookupError) as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        tmp.unlink(missing_ok=True)
        database.dispose()
    click.echo(f"study {study_id}: {n} tests written to {out} ({fmt})")


@click.command("import")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--database-url", default=None, help=_URL_HELP)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help=_DATA_HELP)
def import_(file: Path, database_url: str | None, data_dir: Path | None) -> None:
    """Recreate a finished study from an HDF5 or MATLAB archive on this server, read-only,
    with every channel's checksum verified."""
    from rtho.archive import ArchiveError
    from server.archive import import_archive
    from server.blobs import BlobStore
    from server.db import Database, check_schema

    settings = _settings(database_url, data_dir)
    database = Database(settings.url)
    try:
        check_schema(database.engine, settings.url)
        out = import_archive(database, BlobStore(settings.data_dir / "blobs"), file)
    except (RuntimeError, ArchiveError) as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        database.dispose()
    click.echo(
        f"imported {file} as study {out['study_id']}: {out['tests']} tests, channels verified "
        f"({out['blobs_identical']} stored byte for byte as exported)"
        + (
            f"; records whose samples differ here: {out['records_differing']}"
            if out["records_differing"]
            else ""
        )
    )
