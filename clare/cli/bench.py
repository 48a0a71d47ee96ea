"""``clare bench``: scripted demonstrations, continual-learning metrics and benchmark reports.

Heavy imports (the simulator, matplotlib) happen inside each command so ``clare --help`` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from clare.cli.bench_run import run as run_command

app = typer.Typer(
    help="Meta-World benchmark: demonstrations, metrics (AUC/FWT/NBT) and reports.", no_args_is_help=True
)


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=1)


# The camera LeRobot's Meta-World environment renders, and so the one its Meta-World data
# (lerobot/metaworld_mt50) was recorded from.
LEROBOT_CAMERA = "corner2"


def parse_state_keys(text: str) -> tuple[tuple[str, int], ...]:
    """``observation.state:4,observation.environment_state:35`` -> ((key, size), ...); a key without
    the ``observation.`` prefix gets it. Empty text: the default, ``observation.state`` alone."""
    keys = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, colon, size = part.rpartition(":")
        if not colon or not name.strip() or not size.strip().isdigit():
            raise ValueError(f"--state-keys takes NAME:SIZE pairs, e.g. observation.state:4; got {part!r}")
        name = name.strip()
        keys.append((name if name.startswith("observation.") else f"observation.{name}", int(size)))
    return tuple(keys)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        _fail(f"{path} does not exist")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        _fail(f"{path} is not readable JSON: {error}")


@app.command()
def demos(
    task: str = typer.Option(..., help="Meta-World task, e.g. hammer (see clare.sim.tasks)"),
    episodes: int = typer.Option(50, min=1, help="successful episodes to keep"),
    obs: str = typer.Option("state", help="observation mode: state or rgb"),
    out: Path = typer.Option(..., help="output directory (LeRobot v3 layout); must not exist or be empty"),
    seed: int = typer.Option(0, min=0, max=999, help="demonstration seed (evaluation seeds never overlap)"),
    action_noise: float = typer.Option(0.1, min=0.0, help="std of the noise on executed actions"),
    cameras: str = typer.Option(
        LEROBOT_CAMERA,
        help="rgb mode: comma-separated Meta-World camera names; the default, corner2, is the camera "
        "LeRobot's Meta-World environment and data use (clare bench run defaults to corner3)",
    ),
    image_size: int = typer.Option(64, min=8, help="rgb mode: square image size in pixels"),
    goal: str = typer.Option("visible", help="visible, or hidden: the state's goal position zeroed"),
    state_keys: str = typer.Option(
        "",
        "--state-keys",
        help="split the state into LeRobot keys, NAME:SIZE in order, e.g. "
        "observation.state:4,observation.environment_state:35 (sizes add up to the state's); "
        "default: observation.state alone",
    ),
) -> None:
    """Generate successful scripted demonstrations of one task and write them as a LeRobot v3 dataset."""
    from dataclasses import replace

    from clare.data.lerobot import write_lerobot
    from clare.sim.demos import generate_demos
    from clare.sim.tasks import ObsConfig

    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        _fail(f"{out} exists and is not an empty directory")
    try:
        obs_config = ObsConfig(
            mode=obs,  # type: ignore[arg-type]
            cameras=tuple(c.strip() for c in cameras.split(",") if c.strip()),
            image_size=(image_size, image_size),
            goal=goal,  # type: ignore[arg-type]
        )
        split = parse_state_keys(state_keys)
        schema = replace(obs_config.schema, state_keys=split) if split else obs_config.schema
        dataset = generate_demos(task, episodes, obs_config, seed=seed, action_noise=action_noise)
        dataset = replace(dataset, schema=schema)
    except ValueError as error:
        _fail(str(error))
    path = write_lerobot(dataset, out, progress=True)
    lengths = [episode.length for episode in dataset.episodes]
    typer.echo(
        json.dumps(
            {
                "path": str(path),
                "task": dataset.episodes[0].task,
                "episodes": len(lengths),
                "frames": sum(lengths),
                "schema": dataset.schema.to_dict(),
            }
        )
    )


@app.command()
def metrics(
    matrix: Path = typer.Argument(..., help="JSON file: a matrix r[n][m] or a results file with a 'matrix'"),
) -> None:
    """Print AUC, FWT and NBT (paper Sec. V-A.3) of a success matrix as JSON."""
    from clare.bench.metrics import MatrixError, compute

    data = _read_json(matrix)
    if isinstance(data, dict):
        if "matrix" not in data:
            _fail(f"{matrix} is a JSON object without a 'matrix' field")
        data = data["matrix"]
    try:
        result = compute(data)
    except MatrixError as error:
        _fail(f"{matrix}: {error}")
    typer.echo(json.dumps(result.to_dict()))


@app.command()
def report(
    results: list[Path] = typer.Argument(..., help="results JSON files (one per method and seed)"),
    out: Path = typer.Option(..., help="directory for report.md and the PNG plots"),
) -> None:
    """Write a Table II-style Markdown report (mean ± std over seeds) and PNG plots of results files."""
    from clare.bench.report import ReportError, write_report

    try:
        path = write_report(results, out)
    except ReportError as error:
        _fail(str(error))
    typer.echo(str(path))


@app.command()
def novelty(
    state: Path = typer.Option(..., help="NAME.state/ of a `clare bench run --method clare --keep-state`"),
    out: Path = typer.Option(..., help="results JSON file to write"),
    unseen: str = typer.Option(
        "", help="comma-separated never-taught tasks (default: CW10's unlearned, then others)"
    ),
    episodes: int = typer.Option(5, min=1, help="fresh scripted episodes per task and instruction"),
    seed: int = typer.Option(900, min=0, max=999, help="demonstration seed of the fresh episodes"),
    std_floor_ratio: float | None = typer.Option(
        None, min=0.0, help="score with this std floor instead of the model's own (to choose one)"
    ),
    novelty_z: float | None = typer.Option(
        None, min=0.1, help="the z of novelty 0.5 instead of the model's own (to calibrate one)"
    ),
    instruction_distance: float | None = typer.Option(
        None,
        min=0.0,
        help="the instruction distance of novelty 0.5 instead of the model's own (to calibrate)",
    ),
) -> None:
    """Novelty AUROC of learned against never-taught tasks, and how reworded instructions fare."""
    from clare.bench.novelty import default_unseen, load_run_model, measure
    from clare.bench.runner import write_results
    from clare.sim.tasks import ObsConfig

    try:
        model, run = load_run_model(state)
        if std_floor_ratio is not None:
            model.config.std_floor_ratio = std_floor_ratio  # shared by every layer of the model
        if novelty_z is not None:
            model.config.novelty_z = novelty_z
        if instruction_distance is not None:
            model.config.instruction_distance = instruction_distance
        learned = run["tasks"][: run["stages_done"]]
        never = [t.strip() for t in unseen.split(",") if t.strip()] or default_unseen(learned)
        result = measure(model, learned, never, ObsConfig(mode=run["obs"]), episodes=episodes, seed=seed)
    except (ValueError, FileNotFoundError) as error:
        _fail(str(error))
    result["state"] = str(state)
    result["std_floor_ratio"] = model.config.std_floor_ratio
    result["novelty_z"] = model.config.novelty_z
    result["instruction_distance"] = model.config.instruction_distance
    write_results(result, out)
    shares = {
        name: result[name]["flagged"]
        for name in ("seen", "unseen", "reworded", "new_instruction")
        if result[name]
    }
    typer.echo(
        json.dumps(
            {**{k: result[k] for k in ("auroc", "threshold", "reworded_routed_alike")}, "flagged": shares}
        )
    )


app.command("run")(run_command)
