"""``clare demo``: the end-to-end job on the embedded default."""

from __future__ import annotations

import typer

PLAN = """\
clare demo will, on the embedded default (SQLite registry, SQLite broker, local artifacts):
  1. start the service and a worker beside it;
  2. create a policy from a base checkpoint pre-trained on Meta-World tasks outside the sequence;
  3. upload demonstrations of three tasks and teach one stage each through the HTTP API;
  4. after each stage, evaluate every task seen so far in simulation through the act endpoint;
  5. print the success matrix, AUC / FWT / NBT and the dashboard's URL.
"""


def demo() -> None:
    """Run the end-to-end demo on the embedded default."""
    typer.echo(PLAN)
    typer.echo("The demo pipeline is not built yet (issue: make demo end to end); nothing was run.", err=True)
    raise typer.Exit(code=2)
