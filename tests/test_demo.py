"""`clare demo`: its checks refuse bad settings before anything starts, its report prints the matrix
and metrics, and (slow) the whole orchestration runs on a tiny base with the service stopped after."""

from __future__ import annotations

import socket
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from clare.policy import FlowMatchingPolicy, PolicyConfig
from clare.sim.tasks import ObsConfig
from clare_cli import app
from clare_cli.demo import (
    DEFAULT_BASE,
    DemoConfig,
    DemoError,
    DemoResult,
    EmbeddedService,
    format_result,
    run_demo,
)

TINY_BASE = {
    "dim": 32,
    "num_layers": 1,
    "num_heads": 2,
    "text_encoder": "hashed",
    "text_dim": 16,
    "num_inference_steps": 2,
}


@pytest.fixture
def tiny_base(tmp_path: Path) -> Path:
    config = PolicyConfig.preset("tiny", ObsConfig("state").schema, **TINY_BASE)
    FlowMatchingPolicy(config).save_pretrained(tmp_path / "base")
    return tmp_path / "base"


def _config(tmp_path: Path, tiny_base: Path, **changes: object) -> DemoConfig:
    values: dict = {"tasks": ["faucet-close"], "data_dir": tmp_path / "demo", "base": tiny_base}
    return DemoConfig(**{**values, **changes})


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"tasks": ["hammer", "hammer"]}, "distinct"),
        ({"tasks": ["hamer"]}, "did you mean hammer"),
        ({"tasks": ["reach"]}, "not in the CW10 sequence"),
        ({"rollouts": 0}, "--rollouts must be at least 1"),
        ({"max_steps": 501}, "--max-steps"),
        ({"base": Path("/nonexistent")}, "is not a policy checkpoint"),
    ],
)
def test_bad_settings_are_refused_with_the_reason(
    tmp_path: Path, tiny_base: Path, changes: dict, message: str
) -> None:
    with pytest.raises(DemoError, match=message):
        _config(tmp_path, tiny_base, **changes).check()


def test_a_used_data_directory_is_refused(tmp_path: Path, tiny_base: Path) -> None:
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "registry.db").write_text("")
    with pytest.raises(DemoError, match="not empty"):
        _config(tmp_path, tiny_base).check()
    _config(tmp_path, tiny_base, data_dir=tmp_path / "new").check()


def test_the_shipped_base_is_a_checkpoint_of_the_sim_schema() -> None:
    policy = FlowMatchingPolicy.from_pretrained(DEFAULT_BASE)
    assert policy.config.schema == ObsConfig("state").schema


def test_the_command_exits_non_zero_with_the_problem(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["demo", "--tasks", "reach", "--data-dir", str(tmp_path / "d")])
    assert result.exit_code == 1
    assert "demo failed" in result.output and "CW10" in result.output
    assert not (tmp_path / "d").exists()  # nothing was started or written


def test_the_report_shows_the_matrix_and_metrics() -> None:
    result = DemoResult(
        tasks=["faucet-close", "push-back"],
        matrix=[[0.8, 0.6], [None, 0.4]],
        metrics={"auc": 0.5, "fwt": 0.6, "nbt": 0.2},
        act_latency_ms={"p50": 12.0, "p99": 30.0, "requests": 40.0},
        adapters=9,
    )
    lines = format_result(result).splitlines()
    assert lines[2].split() == ["faucet-close", "80%", "60%"]
    assert lines[3].split() == ["push-back", "-", "40%"]
    assert "AUC 0.500" in lines[4] and "FWT 0.600" in lines[4] and "NBT 0.200" in lines[4]
    assert "p50 12.0 ms" in lines[5] and "40 requests" in lines[5] and "9 adapters" in lines[5]
    result.registry_matrix = [[1.0, 0.5], [None, 1.0]]
    assert "the worker's own evaluation" in format_result(result).splitlines()[5]
    assert "AUC 0.875" in format_result(result).splitlines()[5] and "NBT 0.500" in format_result(result)


def _port_open(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(1)
        return sock.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.celery
def test_the_demo_end_to_end_on_a_tiny_base(tmp_path: Path, tiny_base: Path) -> None:
    config = _config(
        tmp_path,
        tiny_base,
        episodes=1,
        adapter_steps=2,
        discriminator_steps=2,
        rollouts=1,
        max_steps=16,
        startup_timeout_s=240.0,
        stage_timeout_s=300.0,
    )
    config.check()
    log: list[str] = []
    result = run_demo(config, log=log.append)
    assert result.matrix == [[result.matrix[0][0]]] and 0.0 <= result.matrix[0][0] <= 1.0
    assert set(result.metrics) == {"auc", "fwt", "nbt"}
    assert result.adapters > 0 and result.act_latency_ms["requests"] >= 2  # 16 steps: two chunks
    assert result.registry_matrix is not None and len(result.registry_matrix) == 1
    assert 0.0 <= result.registry_matrix[0][0] <= 1.0  # the worker's own evaluation, for the dashboard
    assert any("stage 1 (faucet-close) ready" in line for line in log)
    assert not _port_open(result.port)  # the service is stopped
    with sqlite3.connect(config.data_dir / "registry.db") as registry:
        assert registry.execute("select status from stages").fetchall() == [("ready",)]


@pytest.mark.slow
@pytest.mark.celery
def test_a_service_that_cannot_start_is_reported_with_its_log(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        service = EmbeddedService(tmp_path, taken.getsockname()[1])
        try:
            with pytest.raises(DemoError, match="the service exited") as failed:
                service.start(timeout_s=240)
        finally:
            service.stop()
    assert "address already in use" in str(failed.value).lower()
    assert service.process is not None and service.process.poll() is not None
