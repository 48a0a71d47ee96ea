"""``clare keys``: API keys for the service."""

from __future__ import annotations

import typer

from service.core.config import get_settings

app = typer.Typer(help="API keys (stored hashed; the secret is printed once).", no_args_is_help=True)


@app.command()
def create(
    role: str = typer.Option(..., "--role", help="robot, operator, admin or viewer."),
    name: str = typer.Option("", "--name", help="Who or what the key is for."),
) -> None:
    """Create a key; the secret is the last line of the output."""
    from clare_client.protocol import Role
    from service.registry import keys, migrate
    from service.registry.session import session_scope

    try:
        role_value = Role(role)
    except ValueError:
        raise typer.BadParameter(f"role must be one of {[r.value for r in Role]}, not {role!r}") from None
    url = get_settings().database_url
    migrate.upgrade(url)
    with session_scope(url) as session:
        row, plaintext = keys.create_api_key(session, role_value, name)
        typer.echo(f"created {row.role} key {row.id} ({row.prefix}...){' for ' + name if name else ''}")
    typer.echo(plaintext)


@app.command("list")
def list_keys() -> None:
    """Print every key's id, prefix, role, name and whether it is revoked."""
    from service.registry import keys
    from service.registry.session import session_scope

    with session_scope(get_settings().database_url) as session:
        for row in keys.listed(session):
            state = f"revoked {row.revoked_at:%Y-%m-%d}" if row.revoked_at else "active"
            typer.echo(f"{row.id}\t{row.prefix}\t{row.role}\t{row.name}\t{state}")


@app.command()
def revoke(key_id: int = typer.Argument(..., help="The key's id (see `clare keys list`).")) -> None:
    """Revoke a key; running servers stop accepting it within seconds."""
    from service.registry import keys
    from service.registry.session import session_scope

    with session_scope(get_settings().database_url) as session:
        if keys.revoke(session, key_id) is None:
            typer.echo(f"no API key {key_id}", err=True)
            raise typer.Exit(code=1)
    typer.echo(f"revoked key {key_id}")
