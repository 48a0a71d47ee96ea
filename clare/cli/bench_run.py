"""``clare bench run``: one method on one task sequence, stage by stage, into a results JSON file.

After each stage but the last, ``NAME.partial.json`` beside ``--out`` holds the stages done so far (a
valid results file of that shorter sequence), and ``NAME.state/`` what the method has learned: the
same command run again continues after the last finished stage and gives the numbers an
uninterrupted run gives (the results list the stages it resumed at). The state is removed when the
run completes, unless ``--keep-state``.

Heavy imports happen inside the command so ``clare --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path

import typer


def run(
    method: str = typer.Option(
        ...,
        help="clare, seqfft, seqlora, er, er_bounded, packnet, ewc, per_task_ref (the base fine-tuned on "
        "each task alone) or zero_shot (the base unchanged)",
    ),
    sequence: str = typer.Option("cw10", help="a named sequence (cw10, twins) or comma-separated task names"),
    obs: str = typer.Option("state", help="observation mode: state or rgb"),
    goal: str = typer.Option("visible", help="visible, or hidden: the state's goal position zeroed"),
    cameras: str = typer.Option("corner3", help="rgb mode: comma-separated Meta-World camera names"),
    image_size: int = typer.Option(64, min=8, help="rgb mode: square image size in pixels"),
    replay_episodes: int | None = typer.Option(
        None, min=1, help="er_bounded only: demonstrations kept per earlier task (default 5)"
    ),
    config: str = typer.Option("small", help="policy preset of the base: tiny, small or paper"),
    stages: int | None = typer.Option(None, min=1, help="learn only the first N tasks of the sequence"),
    steps: int = typer.Option(300, min=1, help="optimisation steps per stage"),
    rollouts: int = typer.Option(20, min=1, help="evaluation rollouts per task and stage"),
    seed: int = typer.Option(0, min=0, max=999, help="seed of demonstrations, pre-training and training"),
    episodes: int = typer.Option(20, min=1, help="demonstrations per sequence task"),
    pretrain_steps: int = typer.Option(2000, min=1, help="pre-training steps (ignored with --base)"),
    pretrain_episodes: int = typer.Option(10, min=1, help="demonstrations per pre-training task"),
    pretrain_tasks: str = typer.Option("pretrain", help="pre-training tasks: a named list or task names"),
    base: Path | None = typer.Option(None, help="a saved base policy directory instead of pre-training"),
    batch_size: int = typer.Option(32, min=1, help="training batch per step, for every method"),
    max_steps: int = typer.Option(500, min=1, help="evaluation episode length in environment steps"),
    workers: int = typer.Option(1, min=0, help="simulator processes for the rollouts (0: one per CPU core)"),
    text_encoder: str = typer.Option("auto", help="text encoder of a newly pre-trained base"),
    cache: Path = typer.Option(Path(".clare/bench"), help="cache of demonstrations and pre-trained bases"),
    out: Path = typer.Option(..., help="results JSON file to write"),
    oracle: bool = typer.Option(
        False, help="CLARE only: also evaluate with oracle routing (diagnosis; doubles evaluation time)"
    ),
    clare_config: str = typer.Option(
        "{}",
        help='CLARE only: JSON object of ClareConfig fields to change, e.g. {"layer_kind": "projections"}',
    ),
    device: str = typer.Option("cpu", help="where training and inference run: cpu or cuda"),
    keep_state: bool = typer.Option(
        False, help="keep NAME.state/ (the learned model) after the run completes"
    ),
) -> None:
    """Learn a task sequence with one method, evaluate after every stage, and write AUC/FWT/NBT and more."""
    import json
    import shutil

    from clare.bench.runner import RunConfig, run_benchmark, write_results

    if out.exists() and out.is_dir():
        typer.echo(f"error: --out {out} is a directory; give a file name", err=True)
        raise typer.Exit(code=1)
    try:
        overrides = json.loads(clare_config)
    except json.JSONDecodeError as error:
        typer.echo(f"error: --clare-config is not JSON: {error}", err=True)
        raise typer.Exit(code=1) from None
    if not isinstance(overrides, dict):
        typer.echo("error: --clare-config must be a JSON object of ClareConfig fields", err=True)
        raise typer.Exit(code=1)
    try:
        run_config = RunConfig(
            method=method,
            sequence=sequence,
            obs=obs,
            goal=goal,
            cameras=[c.strip() for c in cameras.split(",") if c.strip()],
            image_size=image_size,
            replay_episodes=replay_episodes,
            config=config,
            stages=stages,
            steps=steps,
            rollouts=rollouts,
            seed=seed,
            episodes=episodes,
            pretrain_tasks=pretrain_tasks,
            pretrain_episodes=pretrain_episodes,
            pretrain_steps=pretrain_steps,
            batch_size=batch_size,
            base=None if base is None else str(base),
            max_steps=max_steps,
            workers=workers,
            text_encoder=text_encoder,
            cache=str(cache),
            oracle=oracle,
            clare=overrides,
            device=device,
        )
        partial = out.with_name(f"{out.stem}.partial{out.suffix}")
        state_dir = out.with_name(f"{out.stem}.state")
        results = run_benchmark(
            run_config,
            log=lambda line: typer.echo(line, err=True),
            on_stage=lambda so_far: None if so_far["complete"] else write_results(so_far, partial),
            state_dir=state_dir,
        )
    except (ValueError, FileNotFoundError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=1) from None
    write_results(results, out)
    partial.unlink(missing_ok=True)
    if not keep_state:
        shutil.rmtree(state_dir, ignore_errors=True)
    summary = {
        key: results[key]
        for key in ("label", "seed", "tasks", "auc", "fwt", "nbt", "forgetting", "routing_accuracy")
    }
    typer.echo(json.dumps({"out": str(out), **summary}))
