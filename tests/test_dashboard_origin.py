"""Where a policy's base came from, and pre-training that has not finished yet, on the dashboard: a
v0 policy says whether it was initialised here, imported from a checkpoint or pre-trained (and from
what), with the state keys it reads; a queued or running pre-training job is listed with its progress."""

from __future__ import annotations

import re
import tarfile
from pathlib import Path

from clare.continual import ClareConfig, ClarePolicy, save_base
from clare.policy import FlowMatchingPolicy, PolicyConfig
from service.registry import jobs
from service.registry.session import session_scope
from service.registry.transitions import Progress
from tests.pretraining_support import ENV, new_robot_dataset
from tests.test_pretraining import _start
from tests.test_service_support import STATE_SCHEMA, TINY, Api, api_fixture  # noqa: F401  (fixture)
from worker.pretraining import run_pretraining_job


def _tar(directory: Path, path: Path) -> Path:
    with tarfile.open(path, "w:gz") as archive:
        archive.add(directory, arcname=directory.name)
    return path


def _origin(api: Api, policy: str) -> str:
    html = api.request("GET", f"/dashboard/policies/{policy}", role="viewer").text
    return re.search(r'<p class="small" id="origin">Base \(version 0\): (.*?)</p>', html).group(1)


def _state_keys(api: Api, policy: str) -> str:
    html = api.request("GET", f"/dashboard/policies/{policy}", role="viewer").text
    return re.sub(r"<[^>]+>", "", re.search(r'<span id="state-keys">(.*?)</span>', html).group(1))


def test_a_running_pretraining_job_is_listed_and_its_policy_says_it_was_pretrained(
    api: Api, tmp_path: Path
) -> None:
    archives = [
        _tar(new_robot_dataset(tmp_path / f"data-{i}", seed=i), tmp_path / f"data-{i}.tar.gz")
        for i in range(2)
    ]
    response = _start(api, archives, state_keys=f"observation.state,{ENV}")
    assert response.status_code == 202, response.text
    job_id = response.json()["job_id"]

    index = api.request("GET", "/dashboard", role="viewer").text
    row = index.split(f'<tr class="pretraining-row" data-job="{job_id}" data-status="queued">')[1]
    row = row.split("</tr>")[0]
    assert "<strong>arm-7</strong>" in row and "data-0.tar.gz, data-1.tar.gz" in row
    assert '<meta http-equiv="refresh" content="10">' in index  # the list follows the job

    with session_scope(api.settings.database_url) as session:
        assert jobs.start(session, job_id)
        assert jobs.report_progress(session, job_id, Progress("pretrain", 2, 6, 0.5, 3.0))
    index = api.request("GET", "/dashboard", role="viewer").text
    row = index.split(f'<tr class="pretraining-row" data-job="{job_id}" data-status="running">')[1]
    row = row.split("</tr>")[0]
    assert 'value="0.333"' in row and ">2/6<" in row and "pretrain" in row and "3.0 s" in row

    assert run_pretraining_job(job_id, api.settings, store=api.store) == "arm-7"
    index = api.request("GET", "/dashboard", role="viewer").text
    assert 'class="pretraining-row"' not in index and 'data-policy="arm-7"' in index
    assert _origin(api, "arm-7") == (
        f"pre-trained by job {job_id} (tiny preset, 6 steps) from data-0.tar.gz, data-1.tar.gz"
    )
    assert _state_keys(api, "arm-7") == f"(observation.state 5 + {ENV} 3)"


def test_a_policy_says_whether_its_base_was_initialised_here_or_imported(api: Api, tmp_path: Path) -> None:
    api.create_policy("fresh", seed=4)
    assert _origin(api, "fresh") == "a freshly initialised tiny base (seed 4), not pre-trained"
    assert _state_keys(api, "fresh") == f"(observation.state {STATE_SCHEMA.state_dim})"

    directory = tmp_path / "my-base"
    save_base(
        ClarePolicy(FlowMatchingPolicy(PolicyConfig.preset("tiny", STATE_SCHEMA, **TINY)), ClareConfig()),
        directory,
    )
    archive = _tar(directory, tmp_path / "my-base.tar.gz")
    with archive.open("rb") as handle:
        response = api.request(
            "POST", "/v1/policies/import", data={"name": "imported"}, files={"file": (archive.name, handle)}
        )
    assert response.status_code == 201, response.text
    assert _origin(api, "imported") == "imported from the checkpoint my-base.tar.gz"
