"""``clare demo``: the whole job end to end on the embedded default, driven only through the HTTP API.

It starts ``clare serve`` (API + embedded worker) on a free loopback port over a fresh data
directory, imports the shipped base checkpoint (pre-trained by ``clare pretrain`` on Meta-World tasks
outside CW10), uploads scripted demonstrations of three CW10 tasks, teaches one stage per task, and
after each stage rolls out every task learned so far in the simulator, which plays the robot by
calling the act endpoint. It prints the success matrix, AUC/FWT/NBT, the dashboard's URL and the wall
time, and stops the service whatever happens.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASE = REPO_ROOT / "assets" / "base-tiny-state"
DEFAULT_BASE_SHOWN = "assets/base-tiny-state"  # how --help and the log name it: in the repository
DEFAULT_TASKS = "faucet-close,handle-press-side,window-close"
POLICY = "demo-arm"
LOG_TAIL = 3000
STOP_TIMEOUT_S = 60.0


Log = Callable[[str], None]


class DemoError(Exception):
    """A step of the demo failed; the message says which and why."""


@dataclass
class DemoConfig:
    tasks: list[str]
    data_dir: Path
    base: Path
    episodes: int = 20
    adapter_steps: int = 300
    discriminator_steps: int = 100
    rollouts: int = 20
    max_steps: int = 150
    concurrency: int = 2
    threads: int = 1
    registry_eval: bool = True
    port: int = 0
    startup_timeout_s: float = 180.0
    stage_timeout_s: float = 1200.0
    seed: int = 0
    base_shown: str = ""  # how to name the base in messages: as the user gave it; default str(base)

    @property
    def shown_base(self) -> str:
        return self.base_shown or str(self.base)

    def check(self) -> None:
        from clare.sim.tasks import CW10, get_task

        problems = []
        for task in self.tasks:
            try:
                get_task(task)
            except ValueError as error:
                problems.append(str(error))
        names = [task.strip().removesuffix("-v3") for task in self.tasks]
        if not names or len(set(names)) != len(names):
            problems.append(f"--tasks must name distinct Meta-World tasks, got {','.join(self.tasks)!r}")
        outside = [name for name in names if name not in CW10]
        if outside and not problems:  # the base was pre-trained on tasks outside CW10
            problems.append(f"{outside} are not in the CW10 sequence ({', '.join(CW10)})")
        for name in (
            "episodes",
            "adapter_steps",
            "discriminator_steps",
            "rollouts",
            "concurrency",
            "threads",
        ):
            if getattr(self, name) < 1:
                problems.append(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not 1 <= self.max_steps <= 500:
            problems.append(f"--max-steps must be in [1, 500], got {self.max_steps}")
        if not (self.base / "config.json").is_file() or not (self.base / "model.safetensors").is_file():
            problems.append(
                f"--base {self.shown_base} is not a policy checkpoint (config.json + model.safetensors)"
            )
        if self.data_dir.exists() and (not self.data_dir.is_dir() or any(self.data_dir.iterdir())):
            problems.append(f"--data-dir {self.data_dir} exists and is not empty; the demo needs a fresh one")
        if problems:
            raise DemoError("; ".join(problems))
        self.tasks = names


@dataclass
class DemoResult:
    tasks: list[str]
    matrix: list[list[float | None]]
    metrics: dict[str, float | None]
    stage_seconds: list[float] = field(default_factory=list)
    eval_seconds: list[float] = field(default_factory=list)
    act_latency_ms: dict[str, float] = field(default_factory=dict)
    adapters: int = 0
    port: int = 0
    registry_matrix: list[list[float | None]] | None = None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def embedded_env(data_dir: Path, threads: int) -> dict[str, str]:
    """This process's environment with every CLARE_ setting removed but the data directory (the demo
    always runs on the embedded default, whatever the shell points at), and ``threads`` torch threads
    per process: on a small, shared machine two OpenMP threads per process fight over the cores and
    a training step gets 10x slower than with one."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    env.update(CLARE_DATA_DIR=str(data_dir), CLARE_LOG_LEVEL="WARNING")
    env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    return env


def admin_key(data_dir: Path) -> str:
    """Create the registry and an admin key for the demo, before the service starts."""
    from clare_client.protocol import Role
    from service.core.config import Settings
    from service.registry import migrate
    from service.registry.keys import create_api_key
    from service.registry.session import session_scope

    settings = Settings(
        data_dir=data_dir, database_url="", broker_url="", result_backend="", artifact_root=None
    )
    settings.ensure_dirs()
    migrate.upgrade(settings.database_url)
    with session_scope(settings.database_url) as session:
        return create_api_key(session, Role.admin, "clare demo")[1]


class EmbeddedService:
    """``clare serve`` (uvicorn + embedded worker) as a child process; ``stop`` always leaves it down."""

    def __init__(self, data_dir: Path, port: int, threads: int = 1) -> None:
        self.data_dir = data_dir
        self.port = port
        self.threads = threads
        self.url = f"http://127.0.0.1:{port}"
        self.log_path = data_dir / "serve.log"
        self.process: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float) -> None:
        import httpx

        command = [sys.executable, "-c", "from clare_cli import app; app()", "serve"]
        command += ["--host", "127.0.0.1", "--port", str(self.port)]
        with self.log_path.open("wb") as log:
            self.process = subprocess.Popen(
                command,
                env=embedded_env(self.data_dir, self.threads),
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise DemoError(f"the service exited with code {self.process.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:  # built, models warm
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise DemoError(f"the service did not answer within {timeout_s:.0f} s:\n{self.log_tail()}")

    def log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-LOG_TAIL:]
        except OSError:
            return "(no log)"

    def stop(self) -> None:
        """SIGTERM: uvicorn shuts down and ``clare serve`` stops its worker; SIGKILL after a minute."""
        process = self.process
        if process is None or process.poll() is not None:
            return
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def _lerobot_archive(dataset: Any, directory: Path) -> Path:
    from clare.data.lerobot import write_lerobot

    root = write_lerobot(dataset, directory / "lerobot")
    path = directory / "demos.tar.gz"
    with tarfile.open(path, "w:gz") as archive:
        archive.add(root, arcname="lerobot")
    return path


class StageBar:
    """Follows a stage's polled progress through clare.progress.TqdmProgress: a bar per training phase
    on a terminal, a line every few seconds in a log; a phase without steps is named once."""

    def __init__(self, label: str) -> None:
        from clare.progress import TqdmProgress

        self.progress = TqdmProgress(label)
        self.phase = ""

    def __call__(self, stage: Any) -> None:
        progress = stage.progress
        phase = str(progress.phase or stage.status)
        changed, self.phase = phase != self.phase, phase
        if progress.total > 0:
            loss = math.nan if progress.loss is None else progress.loss
            self.progress(phase, min(progress.step, progress.total), progress.total, loss)
        elif changed:
            self.progress(phase, 1, 1, math.nan)

    def close(self) -> None:
        self.progress.close()


def _upload_demos(client: Any, config: DemoConfig, log: Log) -> list[int]:
    """Scripted demonstrations of every task, written as LeRobot v3 and uploaded; the dataset ids."""
    from clare.sim.demos import generate_demos

    ids = []
    for task in config.tasks:
        dataset = generate_demos(task, config.episodes, "state", seed=config.seed)
        with tempfile.TemporaryDirectory(dir=config.data_dir) as scratch:
            uploaded = client.upload_dataset(POLICY, _lerobot_archive(dataset, Path(scratch)))
        log(f"uploaded {uploaded.num_episodes} demonstrations of {task}: {uploaded.num_frames} frames")
        ids.append(uploaded.id)
    return ids


def _teach(client: Any, config: DemoConfig, task: str, dataset_id: int) -> Any:
    """One stage through the API, its progress followed until it is ready."""
    hyper = {"adapter_steps": config.adapter_steps, "discriminator_steps": config.discriminator_steps}
    stage = client.create_stage(POLICY, dataset_id, hyper)
    bar = StageBar(f"stage {stage.index} ({task})")
    try:
        return client.wait_for_stage(
            POLICY, stage.index, poll=1.0, timeout=config.stage_timeout_s, on_progress=bar
        )
    finally:
        bar.close()


def _registry_matrix(client: Any, n: int, timeout_s: float) -> list[list[float | None]]:
    """Wait for the worker's own evaluations (what the dashboard shows) of every stage; r[n][m]."""
    from clare.progress import TqdmProgress

    expected = n * (n + 1) // 2
    deadline = time.monotonic() + timeout_s
    progress = TqdmProgress("worker")
    while True:
        rows = client.list_evaluations(POLICY)
        progress("evaluations", min(len(rows), expected), expected, math.nan)
        if len(rows) >= expected:
            break
        if time.monotonic() >= deadline:
            progress.close()
            raise DemoError(f"the worker stored {len(rows)} of {expected} evaluations in {timeout_s:.0f} s")
        time.sleep(1.0)
    matrix: list[list[float | None]] = [[None] * n for _ in range(n)]
    for row in rows:
        matrix[row.task_index - 1][row.stage_index - 1] = row.success_rate
    return matrix


def run_demo(config: DemoConfig, log: Log = typer.echo) -> DemoResult:
    """Everything between starting and stopping the service; raises DemoError on any failure."""
    import numpy as np

    from clare.sim.rollout import Evaluator
    from clare_client import ClareClient, ClientError
    from clare_client.sim import ActChunks
    from service.dashboard.continual_metrics import continual_metrics

    config.data_dir.mkdir(parents=True, exist_ok=True)
    key = admin_key(config.data_dir)
    service = EmbeddedService(config.data_dir, config.port or free_port(), config.threads)
    log(f"starting the service on {service.url} (data in {config.data_dir}, log {service.log_path})")
    n = len(config.tasks)
    result = DemoResult(config.tasks, [[None] * n for _ in range(n)], {}, port=service.port)
    latencies: list[float] = []
    try:
        service.start(config.startup_timeout_s)
        with ClareClient(service.url, key, timeout=120) as client:
            policy = client.import_policy(
                POLICY, config.base, description=f"clare demo: {', '.join(config.tasks)}"
            )
            log(f"policy {policy.name!r} imported from {config.shown_base}")
            dataset_ids = _upload_demos(client, config, log)
            with Evaluator("state", max_steps=config.max_steps) as evaluator:
                for m, (task, dataset_id) in enumerate(zip(config.tasks, dataset_ids, strict=True), start=1):
                    began = time.perf_counter()
                    stage = _teach(client, config, task, dataset_id)
                    result.stage_seconds.append(time.perf_counter() - began)
                    added = stage.record.adapters_added if stage.record is not None else "?"
                    log(f"stage {m} ({task}) ready in {result.stage_seconds[-1]:.0f} s, {added} new adapters")
                    began = time.perf_counter()
                    with ActChunks(client, POLICY, version=m, concurrency=config.concurrency) as provider:
                        scores = evaluator.evaluate(
                            provider, config.tasks[:m], n_rollouts=config.rollouts, seed=config.seed
                        )
                    if provider.versions != {m}:
                        raise DemoError(f"act served versions {sorted(provider.versions)}, not {m}")
                    latencies += provider.latencies_ms
                    result.eval_seconds.append(time.perf_counter() - began)
                    for row, name in enumerate(config.tasks[:m]):
                        result.matrix[row][m - 1] = scores[name].success_rate
                    rates = ", ".join(f"{name} {scores[name].success_rate:.0%}" for name in config.tasks[:m])
                    log(f"after stage {m}: {rates} ({result.eval_seconds[-1]:.0f} s)")
                    if config.registry_eval:
                        client.create_evaluation(
                            POLICY, version=m, rollouts=config.rollouts, max_steps=config.max_steps
                        )
            if config.registry_eval:
                result.registry_matrix = _registry_matrix(client, n, config.stage_timeout_s)
            result.adapters = len(client.list_adapters(POLICY))
    except ClientError as error:
        raise DemoError(f"the service refused a request: {error}\n{service.log_tail()}") from error
    except (TimeoutError, OSError, ValueError) as error:
        raise DemoError(f"{type(error).__name__}: {error}") from error
    finally:
        service.stop()
    result.metrics = continual_metrics(result.matrix).to_dict()
    result.act_latency_ms = {
        "p50": float(np.percentile(latencies, 50)),
        "p99": float(np.percentile(latencies, 99)),
        "requests": float(len(latencies)),
    }
    return result


def format_result(result: DemoResult) -> str:
    """The success matrix r[n][m] (rows: tasks in learning order, columns: after stage m) and metrics."""
    from service.dashboard.continual_metrics import continual_metrics, format_nbt

    width = max(len(task) for task in result.tasks) + 2
    header = "task".ljust(width) + "".join(f"stage {m:<4d}" for m in range(1, len(result.tasks) + 1))
    lines = ["success rate r[n][m] (after stage m, through the act endpoint):", header]
    for task, row in zip(result.tasks, result.matrix, strict=True):
        cells = "".join(("-" if v is None else f"{v:.0%}").ljust(10) for v in row)
        lines.append(task.ljust(width) + cells)
    metrics = result.metrics
    lines.append(f"AUC {metrics['auc']:.3f}   FWT {metrics['fwt']:.3f}   NBT {format_nbt(metrics['nbt'])}")
    if result.registry_matrix is not None:
        registry = continual_metrics(result.registry_matrix)
        lines.append(
            f"the worker's own evaluation (in the registry, on the dashboard): AUC {registry.auc:.3f}   "
            f"FWT {registry.fwt:.3f}   NBT {format_nbt(registry.nbt)}"
        )
    latency = result.act_latency_ms
    if latency:
        lines.append(
            f"act round trip p50 {latency['p50']:.1f} ms, p99 {latency['p99']:.1f} ms "
            f"over {int(latency['requests'])} requests; {result.adapters} adapters in the policy"
        )
    return "\n".join(lines)


def _terminated(signum: int, _frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C, so the service is stopped on the way out."""
    raise DemoError(f"interrupted by signal {signum}")


def demo(
    data_dir: Path | None = typer.Option(
        None, help="Fresh (empty or new) directory for all the demo's state; default: a new temp dir."
    ),
    tasks: str = typer.Option(
        DEFAULT_TASKS, help="CW10 tasks, comma-separated, in learning order (one stage each)."
    ),
    base: Path | None = typer.Option(
        None,
        help="Base policy checkpoint (what `clare pretrain` wrote).",
        show_default=f"{DEFAULT_BASE_SHOWN}, the shipped base",
    ),
    episodes: int = typer.Option(20, help="Scripted demonstrations per task."),
    adapter_steps: int = typer.Option(300, help="Adapter training steps per stage."),
    discriminator_steps: int = typer.Option(100, help="Discriminator training steps per stage."),
    rollouts: int = typer.Option(20, help="Evaluation episodes per task and stage."),
    max_steps: int = typer.Option(
        150, help="Simulator steps per evaluation episode (the experts need 50-90)."
    ),
    concurrency: int = typer.Option(2, help="act requests in flight at once during evaluation."),
    threads: int = typer.Option(1, help="torch threads of the service's processes (API and worker)."),
    registry_eval: bool = typer.Option(
        True, help="Also have the worker evaluate each stage, so the dashboard shows the matrix."
    ),
    port: int = typer.Option(0, help="Loopback port of the service; 0 picks a free one."),
) -> None:
    """Run the end-to-end demo on the embedded default: serve, teach three stages, evaluate, report."""
    began = time.perf_counter()
    directory = data_dir if data_dir is not None else Path(tempfile.mkdtemp(prefix="clare-demo-"))
    config = DemoConfig(
        tasks=[t for t in (p.strip() for p in tasks.split(",")) if t],
        data_dir=directory.expanduser().resolve(),
        base=(base or DEFAULT_BASE).expanduser().resolve(),
        base_shown=DEFAULT_BASE_SHOWN if base is None else str(base),
        episodes=episodes,
        adapter_steps=adapter_steps,
        discriminator_steps=discriminator_steps,
        rollouts=rollouts,
        max_steps=max_steps,
        concurrency=concurrency,
        threads=threads,
        registry_eval=registry_eval,
        port=port,
    )
    signal.signal(signal.SIGTERM, _terminated)
    try:
        config.check()
        result = run_demo(config)
    except DemoError as error:
        typer.echo(f"demo failed: {error}", err=True)
        typer.echo("the service is stopped", err=True)
        raise typer.Exit(code=1) from None
    typer.echo("")
    typer.echo(format_result(result))
    typer.echo(f"dashboard: http://127.0.0.1:{result.port}/dashboard")
    typer.echo(
        f"  (the service is stopped now; to browse it again: "
        f"CLARE_DATA_DIR={config.data_dir} clare serve --port {result.port})"
    )
    typer.echo(f"wall time: {time.perf_counter() - began:.0f} s")
