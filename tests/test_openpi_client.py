"""Robots that run openpi's client connect unchanged: the real ``openpi-client`` from PyPI, in a
virtual environment of its own (it pins numpy < 2, and needs ``typing_extensions``, which it does not
declare), drives /v1/policies/{policy}/openpi of a running server as a subprocess.

It installs from the package registries, as CI can; about a minute."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.test_service_support import (
    CAMERA_SCHEMA,
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)
from tests.test_worker_serve import on_loopback

# The robot's side, run with the venv's python: everything a robot integrator writes.
ROBOT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy

    base, key = sys.argv[1], sys.argv[2]
    out = {}
    arm = websocket_client_policy.WebsocketClientPolicy(host=f"{base}/v1/policies/arm/openpi", api_key=key)
    meta = arm.get_server_metadata()
    out["metadata"] = {k: meta[k] for k in ("policy", "model_version", "action_horizon")}
    state = np.array([0.1, -0.2, 0.3, 0.0], dtype=np.float32)
    reply = arm.infer({"observation/state": state, "prompt": "push the puck", "seed": 5})
    out["state_only"] = {
        "shape": list(reply["actions"].shape), "dtype": str(reply["actions"].dtype),
        "finite": bool(np.isfinite(reply["actions"]).all()), "actions": reply["actions"].tolist(),
        "model_version": int(reply["model_version"]), "novel": reply["novel"],
    }
    try:
        arm.infer({"observation/state": state[:2], "prompt": "push the puck"})
        out["malformed"] = None
    except RuntimeError as error:
        out["malformed"] = str(error)
    cam = websocket_client_policy.WebsocketClientPolicy(host=f"{base}/v1/policies/cam/openpi", api_key=key)
    image = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    reply = cam.infer({
        "observation/state": state, "observation/front": image,
        "observation/wrist_image": image, "prompt": "open the drawer",
    })
    out["with_image"] = {
        "shape": list(reply["actions"].shape), "finite": bool(np.isfinite(reply["actions"]).all()),
        "ignored": list(reply["ignored_features"]),
    }
    print(json.dumps(out))
    """
)


def _run(command: list[str], env: dict[str, str], cwd: Path) -> str:
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{' '.join(command)}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.fixture(name="openpi_python", scope="module")
def openpi_python_fixture(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, str]]:
    root = tmp_path_factory.mktemp("openpi")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    base = getattr(sys, "_base_executable", sys.executable)
    _run([base, "-m", "venv", str(root / "robot")], env, root)
    python = str(root / "robot" / "bin" / "python")
    _run([python, "-m", "pip", "install", "--quiet", "openpi-client", "typing_extensions"], env, root)
    return python, env


@pytest.fixture(name="served")
def served_fixture(api: Api) -> Iterator[str]:
    with on_loopback(api.app) as port:
        yield f"ws://127.0.0.1:{port}"


@pytest.mark.slow
def test_the_real_openpi_client_drives_the_endpoint(
    api: Api, served: str, openpi_python: tuple[str, dict[str, str]], tmp_path: Path
) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    api.create_policy("cam", CAMERA_SCHEMA)
    python, env = openpi_python
    script = tmp_path / "robot.py"
    script.write_text(ROBOT)
    out = json.loads(_run([python, str(script), served, api.keys["robot"]], env, tmp_path).splitlines()[-1])
    assert out["metadata"] == {"policy": "arm", "model_version": 0, "action_horizon": 16}
    state_only = out["state_only"]
    assert state_only["shape"] == [16, 2] and state_only["dtype"] == "float32" and state_only["finite"]
    assert state_only["model_version"] == 0 and state_only["novel"] is None
    expected = api.request(
        "POST",
        "/v1/policies/arm/act",
        role="robot",
        json={
            "observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]},
            "task": "push the puck",
            "seed": 5,
        },
    ).json()["actions"]
    np.testing.assert_allclose(state_only["actions"], expected, atol=1e-6)  # the same chunk as the POST's
    assert out["malformed"] is not None and "bad_shape: observation.state has shape (2,)" in out["malformed"]
    assert out["with_image"]["shape"] == [16, 2] and out["with_image"]["finite"]
    assert out["with_image"]["ignored"] == ["observation/wrist_image"]
