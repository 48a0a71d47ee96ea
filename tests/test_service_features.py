"""Real LeRobot data through the API: video cameras, a state split over several keys, and the features
an upload ignores, reported in its response."""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np

from clare.data import FeatureSchema
from tests.lerobot_video import camera_dataset, video_dataset
from tests.test_data_video import add_state_key
from tests.test_service_support import STATE_SCHEMA, TINY, Api, api_fixture  # noqa: F401  (fixture)
from tests.test_worker_support import submit_stage
from worker.pipeline import run_stage_job

ENV = "observation.environment_state"
TWO_KEYS = FeatureSchema(
    state_dim=6, action_dim=2, cameras={"front": (16, 16)}, state_keys=(("observation.state", 4), (ENV, 2))
)


def _video_archive(tmp_path: Path, codec: str = "h264") -> Path:
    """A LeRobot dataset with a video camera and an environment state, as .tar.gz."""
    root = video_dataset(
        camera_dataset((5, 6), {"front": (16, 16)}, state_dim=4), tmp_path / "data", codec=codec
    )
    add_state_key(root, ENV, np.linspace(0, 1, 22, dtype=np.float32).reshape(11, 2))
    archive = tmp_path / "video.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(root, arcname="data")
    return archive


def test_a_state_only_policy_takes_a_video_dataset_and_names_what_it_ignores(
    api: Api, tmp_path: Path
) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    archive = _video_archive(tmp_path, codec="av1")
    response = api.upload("arm", archive)
    assert response.status_code == 201, response.text
    ignored = response.json()["ignored_features"]
    assert set(ignored) == {ENV, "observation.images.front"}
    assert "state keys" in ignored[ENV] and "camera" in ignored["observation.images.front"]
    again = api.upload("arm", archive)
    assert again.status_code == 200 and again.json()["ignored_features"] == ignored


def test_a_policy_declares_its_state_keys_learns_from_them_and_acts_on_them(api: Api, tmp_path: Path) -> None:
    created = api.create_policy("two", TWO_KEYS)
    assert FeatureSchema.from_dict(created["feature_schema"]) == TWO_KEYS
    response = api.upload("two", _video_archive(tmp_path))
    assert response.status_code == 201, response.text
    assert response.json()["ignored_features"] == {}
    # The worker decodes the video again and learns a stage from both state keys and the camera.
    stage = submit_stage(api, "two", response.json()["id"])
    assert run_stage_job(stage["id"], api.settings, store=api.store).finished == {stage["id"]: "ready"}
    api.wait_served("two", 1)

    observation = {
        "observation.state": [0.1, 0.2, 0.3, 0.4],
        ENV: [0.5, 0.6],
        "observation.images.front": np.zeros((16, 16, 3), dtype=np.uint8).tolist(),
    }
    acted = api.request(
        "POST", "/v1/policies/two/act", role="robot", json={"observation": observation, "task": "t"}
    )
    assert acted.status_code == 200, acted.text
    assert acted.json()["model_version"] == 1 and np.asarray(acted.json()["actions"]).shape[1] == 2

    del observation[ENV]
    missing = api.request(
        "POST", "/v1/policies/two/act", role="robot", json={"observation": observation, "task": "t"}
    )
    assert missing.status_code == 422 and missing.json()["error"]["code"] == "missing_feature"
    assert ENV in missing.json()["error"]["message"]


def test_a_state_key_the_dataset_lacks_is_a_422_that_says_what_it_has(api: Api, tmp_path: Path) -> None:
    wants = FeatureSchema(7, 2, state_keys=(("observation.state", 4), ("observation.joint_velocity", 3)))
    api.create_policy("joints", wants)
    response = api.upload("joints", _video_archive(tmp_path))
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] == "schema_mismatch"
    assert "observation.joint_velocity" in error["message"] and ENV in error["message"]
    assert str(tmp_path) not in error["message"]


def test_state_keys_that_do_not_add_up_are_a_422(api: Api) -> None:
    body = {
        "name": "bad",
        "feature_schema": {"state_dim": 5, "action_dim": 2, "state_keys": [["observation.state", 4]]},
        "preset": "tiny",
    }
    response = api.request("POST", "/v1/policies", json=body)
    assert response.status_code == 422 and "add up" in response.json()["error"]["message"]
