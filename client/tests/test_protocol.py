"""What a robot's computer needs of the client: importing it loads nothing of the server (no torch,
SQLAlchemy, FastAPI, Starlette or pydantic), and the act body's encoding round-trips arrays and
refuses anything that could carry code."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from clare_client import msgpack_numpy
from clare_client.protocol import BY_CODE, CATALOGUE, FINAL, LIVE, PENDING, JobStatus, Role, StageStatus

SERVER_SIDE = (
    "torch",
    "sqlalchemy",
    "fastapi",
    "starlette",
    "pydantic",
    "celery",
    "service",
    "clare",
    "worker",
)


def test_importing_the_client_loads_nothing_of_the_server() -> None:
    code = (
        "import json, sys\n"
        "import clare_client, clare_client.sim, clare_client.models, clare_client.protocol\n"
        "print(json.dumps(sorted({name.split('.')[0] for name in sys.modules})))"
    )
    loaded = set(
        json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, check=True).stdout)
    )
    assert {"clare_client", "httpx", "numpy"} <= loaded
    assert loaded.isdisjoint(SERVER_SIDE), sorted(loaded & set(SERVER_SIDE))


def test_the_shared_states_and_codes() -> None:
    assert set(PENDING) | set(FINAL) == set(StageStatus) and set(PENDING) & set(FINAL) == set()
    assert set(LIVE) == {*PENDING, StageStatus.READY}
    assert [status.value for status in JobStatus] == ["queued", "running", "done", "failed"]
    assert {role.value for role in Role} == {"robot", "operator", "admin", "viewer"}
    assert len(BY_CODE) == len(CATALOGUE) and all(400 <= entry.status < 600 for entry in CATALOGUE)


def test_msgpack_numpy_round_trips_arrays_and_refuses_objects() -> None:
    body = {"state": np.arange(4, dtype=np.float32), "image": np.zeros((2, 3, 3), np.uint8), "n": np.int64(3)}
    back = msgpack_numpy.unpackb(msgpack_numpy.packb(body))
    np.testing.assert_array_equal(back["state"], body["state"])
    assert back["image"].dtype == np.uint8 and back["image"].shape == (2, 3, 3) and back["n"] == 3
    with pytest.raises(TypeError):
        msgpack_numpy.packb({"x": np.array([object()])})
    with pytest.raises(ValueError):
        msgpack_numpy.unpackb(b"\xc1 not msgpack")
