"""``clare db``: registry schema migrations."""

from __future__ import annotations

import typer

from service.core.config import get_settings

app = typer.Typer(help="Registry database schema (Alembic).", no_args_is_help=True)


@app.command()
def upgrade(revision: str = typer.Argument("head", help="Target revision.")) -> None:
    """Migrate the registry database up to REVISION (default: the newest)."""
    from service.registry import migrate

    url = get_settings().database_url
    migrate.upgrade(url, revision)
    typer.echo(f"database at revision {migrate.current_revision(url)}")


@app.command()
def downgrade(revision: str = typer.Argument(..., help="Target revision, e.g. -1 or base.")) -> None:
    """Migrate the registry database down to REVISION."""
    from service.registry import migrate

    url = get_settings().database_url
    migrate.downgrade(url, revision)
    typer.echo(f"database at revision {migrate.current_revision(url)}")


@app.command()
def current() -> None:
    """Print the registry database's revision and the newest one available."""
    from service.registry import migrate

    url = get_settings().database_url
    typer.echo(f"current: {migrate.current_revision(url)}  head: {migrate.head_revision(url)}")
