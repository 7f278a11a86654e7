"""``ftc db``: bring the policy library's database to the schema the code needs (Alembic, explicit step)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

import typer

app = typer.Typer(no_args_is_help=True, help="Database schema migrations of the policy library.")

DatabaseUrlOpt = Annotated[
    str | None, typer.Option("--database-url", help="SQLAlchemy URL (default: FTC_DATABASE_URL or SQLite).")
]


def _url(url: str | None) -> str:
    from library_store.database import default_url

    return url or default_url()


@contextmanager
def _reported(url: str) -> Iterator[None]:
    """A database that cannot be reached or migrated ends the command with one line and exit code 1."""
    from sqlalchemy.exc import SQLAlchemyError

    try:
        yield
    except SQLAlchemyError as exc:
        reason = " ".join(str(getattr(exc, "orig", None) or exc).split())
        typer.echo(f"error: {_shown(url)}: {reason}", err=True)
        raise typer.Exit(code=1) from exc


def _shown(url: str) -> str:
    from library_store.database import redacted

    return redacted(url)


@app.command()
def upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision.")] = "head",
    database_url: DatabaseUrlOpt = None,
) -> None:
    """Upgrade the database to REVISION (default: head); a no-op when it is there already."""
    from library_store import migrate

    url = _url(database_url)
    with _reported(url):
        migrate.upgrade(url, revision)
        revision_now = migrate.current(url)
    typer.echo(f"{_shown(url)}: at revision {revision_now or '(empty)'}")


@app.command()
def current(database_url: DatabaseUrlOpt = None) -> None:
    """Show the database's revision and whether it is at head."""
    from library_store import migrate

    url = _url(database_url)
    with _reported(url):
        revision = migrate.current(url)
    head = migrate.head_revision()
    state = "at head" if revision == head else f"not at head {head}: run `ftc db upgrade`"
    typer.echo(f"{_shown(url)}: revision {revision or '(empty)'} ({state})")


@app.command()
def downgrade(
    revision: Annotated[
        str, typer.Argument(help='Target revision: "-1" for one step, "base" for an empty schema.')
    ],
    database_url: DatabaseUrlOpt = None,
) -> None:
    """Downgrade the database to REVISION ("base" drops every table of the library)."""
    from library_store import migrate

    url = _url(database_url)
    with _reported(url):
        migrate.downgrade(url, revision)
        revision_now = migrate.current(url)
    typer.echo(f"{_shown(url)}: at revision {revision_now or '(empty)'}")
