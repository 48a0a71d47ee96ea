"""The ``clare`` command line. Each command group lives in its own module and imports heavy
dependencies (torch, the web stack) inside its commands, so ``clare --help`` stays fast."""

from __future__ import annotations

import typer

from clare.cli import bench
from service.cli import db, demo, worker

app = typer.Typer(
    name="clare",
    help="CLARE: a robot policy that keeps learning new tasks without forgetting old ones.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(db.app, name="db")
app.command("demo")(demo.demo)
app.command("worker")(worker.worker)
app.add_typer(bench.app, name="bench")
