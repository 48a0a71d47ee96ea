"""The README's new-robot walkthrough, run as written against the service (the worker's jobs run in
threads), with only its step counts and poll intervals shrunk so it takes seconds."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import clare_client
from clare_client import ClareClient
from service.core.config import Settings
from tests.pretraining_support import new_robot_dataset, threaded_api
from tests.test_service_support import Api
from tests.test_worker_support import QUICK

README = Path(__file__).resolve().parents[1] / "README.md"
SHRINK = {
    "steps=3000": "steps=6, batch_size=8",
    '{"adapter_steps": 2000}': repr(QUICK),
    "poll=5": "poll=0.1, timeout=120",
}


def walkthrough() -> str:
    text = README.read_text()
    match = re.search(
        r"<!-- walkthrough:start -->\n```python\n(.*?)```\n<!-- walkthrough:end -->", text, re.S
    )
    assert match, "README.md has no walkthrough block"
    code = match.group(1)
    for written, shrunk in SHRINK.items():
        assert written in code, f"the walkthrough no longer says {written}"
        code = code.replace(written, shrunk)
    return code


@pytest.fixture
def service_api(settings: Settings) -> Iterator[Api]:
    yield from threaded_api(settings)


def test_the_readme_walkthrough_runs(
    service_api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    for name, seed in (("arm-7-pick", 0), ("arm-7-place", 1), ("arm-7-stack", 2)):
        new_robot_dataset(Path("demos") / name, seed=seed)

    def client(base_url: str, api_key: str, **_: object) -> ClareClient:
        assert base_url == "http://127.0.0.1:8000"
        return ClareClient.from_httpx(service_api.client, api_key)

    monkeypatch.setattr(clare_client, "ClareClient", client)
    namespace = {
        "api_key": service_api.keys["admin"],
        "state": np.zeros(5, dtype=np.float32),
        "environment_state": np.zeros(3, dtype=np.float32),
    }
    exec(compile(walkthrough(), "README.md walkthrough", "exec"), namespace)  # noqa: S102

    out = capsys.readouterr().out
    assert "ignored: {'observation.images.front': 'a camera the policy does not use'}" in out
    assert namespace["job"].status == "done" and namespace["policy"].current_version == 0
    assert namespace["chunk"].model_version == 1 and namespace["chunk"].actions.shape[1] == 2
    assert Path("arm-7-v1.clare.tar.gz").stat().st_size > 0
