"""The ``clare`` command line, and the composition root of the project: the one package that imports
the library (``clare``), the API (``service``) and the worker (``worker``) and puts them together,
so that ``service`` never needs to know about ``worker``. Each command group lives in its own module
and imports heavy dependencies (torch, the web stack) inside its commands, so ``clare --help`` stays
fast."""

from __future__ import annotations

import typer

from clare.cli import bench, pretrain
from clare_cli import db, demo, healthcheck, keys, serve, worker

app = typer.Typer(
    name="clare",
    help="CLARE: a robot policy that keeps learning new tasks without forgetting old ones.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(db.app, name="db")
app.command("demo")(demo.demo)
app.command("worker")(worker.worker)
app.command("serve")(serve.serve)
app.add_typer(keys.app, name="keys")
app.command("healthcheck")(healthcheck.healthcheck)
app.add_typer(bench.app, name="bench")
app.command("pretrain")(pretrain.pretrain)
