"""The OpenAPI document tells the truth: the real error body and codes on every route, msgpack media
types with schemas, typed stage records and summaries, progress and routing, multipart examples; and a
client generated from /openapi.json alone (openapi-python-client) drives import, upload, stage (and its
list), act and an error against the running app."""

from __future__ import annotations

import ast
import importlib
import io
import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from openapi_spec_validator import validate

from clare_client.protocol import BY_CODE, CATALOGUE
from tests.test_service_api import _checkpoint_archive
from tests.test_service_support import STATE_SCHEMA, Api, api_fixture, episodes, hdf5_file  # noqa: F401
from tests.test_worker_support import QUICK
from worker.pipeline import run_stage_job

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("get", "post", "put", "delete", "patch")


@pytest.fixture
def spec(api: Api) -> dict[str, Any]:
    return api.client.get("/openapi.json").json()


def _operations(spec: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in spec["paths"].items():
        for method in METHODS:
            if method in item:
                yield path, method, item[method]


def test_the_document_is_valid_openapi(spec: dict[str, Any]) -> None:
    validate(spec)


def test_every_error_response_is_the_real_error_body_with_its_codes(spec: dict[str, Any]) -> None:
    text = json.dumps(spec)
    assert "HTTPValidationError" not in text and '"detail"' not in text
    for path, method, operation in _operations(spec):
        responses = operation["responses"]
        assert "500" in responses, (path, method)
        if "requestBody" in operation:
            assert {"400", "422"} <= set(responses), (path, method)
        if operation.get("security"):
            assert {"401", "403"} <= set(responses), (path, method)
        for status, response in responses.items():
            if status[0] in "45":
                schema = response["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/ErrorResponse"}, (path, method, status)
                for entry in CATALOGUE:  # a 422 lists the route's own codes (test below), others all
                    if str(entry.status) == status and (status != "422" or entry.code == "validation_error"):
                        assert f"`{entry.code}`" in response["description"], (path, status, entry.code)
    assert {e["code"] for e in spec["info"]["x-error-codes"]} == set(BY_CODE)
    ids = [operation["operationId"] for _, _, operation in _operations(spec)]
    assert len(ids) == len(set(ids)) and "upload_dataset" in ids and "act" in ids


def _raised_codes() -> set[tuple[int | None, str]]:
    """(status, code) of every error raised with a literal code in service/ and clare/data."""
    found: set[tuple[int | None, str]] = set()
    makers = {"ApiError": 1, "error_response": 1, "_invalid": 0, "DatasetError": 0, "EvaluationError": 0}
    for path in [*(ROOT / "service").rglob("*.py"), *(ROOT / "clare" / "data").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call):
                continue
            name = getattr(node.func, "id", getattr(node.func, "attr", None))
            if name not in makers or len(node.args) <= makers[name]:
                continue
            code = node.args[makers[name]]
            if isinstance(code, ast.Constant) and isinstance(code.value, str):
                status = (
                    node.args[0].value
                    if makers[name] == 1 and isinstance(node.args[0], ast.Constant)
                    else None
                )
                found.add((status, code.value))
    return found


def test_every_error_code_raised_is_in_the_catalogue() -> None:
    raised = _raised_codes()
    assert len(raised) > 20
    for status, code in raised:
        assert code in BY_CODE, f"{code} is raised but not in service.core.error_codes.CATALOGUE"
        if status is not None:
            assert BY_CODE[code].status == status, (code, status)


def test_typed_records_msgpack_and_multipart_examples(spec: dict[str, Any]) -> None:
    schemas = spec["components"]["schemas"]
    stage = schemas["StageOut"]["properties"]
    assert stage["progress"] == {"$ref": "#/components/schemas/ProgressOut"}
    assert {"$ref": "#/components/schemas/StageRecordOut"} in stage["record"]["anyOf"]
    assert schemas["StageRecordOut"]["properties"]["layers"]["items"] == {
        "$ref": "#/components/schemas/LayerRecordOut"
    }
    listed = spec["paths"]["/v1/policies/{policy}/stages"]["get"]
    rows = listed["responses"]["200"]["content"]["application/json"]["schema"]
    assert rows["items"] == {"$ref": "#/components/schemas/StageSummaryOut"}
    summary_row = schemas["StageSummaryOut"]
    assert {"$ref": "#/components/schemas/RecordSummaryOut"} in summary_row["properties"]["summary"]["anyOf"]
    assert "summary" in summary_row["required"] and "record" not in summary_row["required"]
    assert summary_row["description"] and summary_row["examples"][0]["summary"]["layers"]
    assert schemas["RecordSummaryOut"]["properties"]["layers"]["items"] == {
        "$ref": "#/components/schemas/LayerSummaryOut"
    }
    (include,) = [p for p in listed["parameters"] if p["name"] == "include"]
    assert include["description"] and {"const": "record", "type": "string"} in include["schema"]["anyOf"]
    routing = schemas["ActResponse"]["properties"]["routing"]
    assert routing["additionalProperties"] == {"$ref": "#/components/schemas/LayerRouting"}

    act = spec["paths"]["/v1/policies/{policy}/act"]["post"]
    content = act["requestBody"]["content"]
    assert content["application/json"]["schema"] == {"$ref": "#/components/schemas/ActRequest"}
    assert content["application/msgpack"]["schema"] == {"$ref": "#/components/schemas/ActRequestMsgpack"}
    assert schemas["ActRequestMsgpack"]["properties"]["task"]["type"] == "string"
    assert "__ndarray__" in schemas["MsgpackArray"]["properties"]
    answer = act["responses"]["200"]["content"]
    assert answer["application/msgpack"]["schema"] == {"$ref": "#/components/schemas/ActResponseMsgpack"}
    actions = schemas["ActResponseMsgpack"]["properties"]["actions"]
    assert actions["$ref"] == "#/components/schemas/MsgpackArray"

    for path, method, operation in _operations(spec):
        content = operation.get("requestBody", {}).get("content", {})
        if "multipart/form-data" in content:
            form = content["multipart/form-data"]
            name = form["schema"]["$ref"].rsplit("/", 1)[1]
            required = set(schemas[name].get("required", []))
            examples = form.get("examples")
            assert examples and all(required <= set(e["value"]) for e in examples.values()), (path, method)


# ------------------------------------------------------------------------------------ generated client


def _generate(spec: dict[str, Any], directory: Path) -> Any:
    """Generate a client package from the document alone and import it."""
    directory.mkdir(parents=True)
    document = directory / "openapi.json"
    document.write_text(json.dumps(spec))
    generator = shutil.which("openapi-python-client", path=str(Path(sys.executable).parent))
    assert generator, "openapi-python-client is in the dev extra"
    result = subprocess.run(
        [generator, "generate", "--path", str(document), "--output-path", str(directory / "clare_api"),
         "--meta", "none", "--overwrite"],
        capture_output=True, text=True, timeout=120,
        env={"PATH": str(Path(sys.executable).parent)},
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Unable to parse" not in result.stdout, result.stdout
    # the one warning left is the documented one: act's msgpack form, which generators cannot express
    # (the JSON form is the generated path; the msgpack, websocket and openpi clients are documented)
    said = result.stdout + result.stderr
    warnings = [line for line in said.splitlines() if line.startswith("WARNING parsing")]
    assert warnings == ["WARNING parsing POST /v1/policies/{policy}/act within act."], said
    assert "Unsupported content type application/msgpack" in said
    sys.path.insert(0, str(directory))
    try:
        return importlib.import_module("clare_api")
    finally:
        sys.path.remove(str(directory))


def test_a_generated_client_drives_import_upload_stage_act_and_an_error(
    api: Api, spec: dict[str, Any], tmp_path: Path
) -> None:
    package = _generate(spec, tmp_path / "generated")
    ops = {name: importlib.import_module(f"clare_api.api.{tag}.{name}") for tag, name in (
        ("policies", "import_policy"), ("policies", "get_policy"), ("datasets", "upload_dataset"),
        ("stages", "create_stage"), ("stages", "get_stage"), ("stages", "list_stages"), ("act", "act"),
        ("policies", "export_version"),
    )}  # fmt: skip
    models = importlib.import_module("clare_api.models")
    types = importlib.import_module("clare_api.types")
    client = package.AuthenticatedClient(base_url="http://localhost", token=api.keys["admin"])
    client.set_httpx_client(api.client)
    api.client.headers["Authorization"] = f"Bearer {api.keys['admin']}"

    archive, _ = _checkpoint_archive(tmp_path, clare_base=False)
    body = models.BodyImportPolicy(
        name="gen", file=types.File(payload=io.BytesIO(archive.read_bytes()), file_name=archive.name)
    )
    created = ops["import_policy"].sync(client=client, body=body)
    assert isinstance(created, models.PolicyOut) and created.current_version == 0

    data = hdf5_file(episodes(STATE_SCHEMA, count=2, length=20, task="push the block"), tmp_path)
    upload = models.BodyUploadDataset(
        file=types.File(payload=io.BytesIO(data.read_bytes()), file_name=data.name)
    )
    dataset = ops["upload_dataset"].sync(policy="gen", client=client, body=upload)
    assert isinstance(dataset, models.DatasetOut) and dataset.num_episodes == 2

    hyperparameters = models.StageCreateHyperparameters.from_dict(QUICK)
    stage = ops["create_stage"].sync(
        policy="gen",
        client=client,
        body=models.StageCreate(dataset_id=dataset.id, hyperparameters=hyperparameters),
    )
    assert isinstance(stage, models.StageOut) and stage.status == "queued"
    assert isinstance(stage.progress, models.ProgressOut)
    assert run_stage_job(stage.id, api.settings, store=api.store).finished == {stage.id: "ready"}
    ready = ops["get_stage"].sync(policy="gen", n=stage.index, client=client)
    assert isinstance(ready.record, models.StageRecordOut) and ready.record.stage == 1
    assert all(isinstance(layer, models.LayerRecordOut) for layer in ready.record.layers)
    (summary_row,) = ops["list_stages"].sync(policy="gen", client=client)
    assert isinstance(summary_row, models.StageSummaryOut) and isinstance(summary_row.record, types.Unset)
    assert isinstance(summary_row.summary, models.RecordSummaryOut)
    assert summary_row.summary.tasks == ["push the block"]
    (full_row,) = ops["list_stages"].sync(policy="gen", client=client, include="record")
    assert full_row.record.to_dict() == ready.record.to_dict()

    api.wait_served("gen", 1)
    observation = models.ActRequestObservation.from_dict({"observation.state": [0.1, -0.2, 0.05, 0.0]})
    acted = ops["act"].sync(
        policy="gen", client=client, body=models.ActRequest(observation=observation, task="push the block")
    )
    assert isinstance(acted, models.ActResponse) and acted.model_version == 1
    layers = acted.routing.additional_properties
    assert layers and all(isinstance(layer, models.LayerRouting) for layer in layers.values())

    exported = ops["export_version"].sync(policy="gen", version=1, client=client)
    assert isinstance(exported, types.File), exported  # a binary body, not None
    assert exported.payload.read(2) == b"\x1f\x8b"  # the gzip archive itself

    missing = ops["get_policy"].sync_detailed(policy="nope", client=client)
    assert missing.status_code == 404
    assert isinstance(missing.parsed, models.ErrorResponse) and missing.parsed.error.code == "unknown_policy"


def _codes_422(spec: dict[str, Any], path: str, method: str) -> set[str]:
    description = spec["paths"][path][method]["responses"]["422"]["description"]
    return {code for code in BY_CODE if f"`{code}`" in description}


def test_every_route_lists_its_own_422_codes(spec: dict[str, Any]) -> None:
    act = _codes_422(spec, "/v1/policies/{policy}/act", "post")
    assert {"bad_image", "non_finite", "missing_feature", "malformed_body", "validation_error"} <= act
    assert "invalid_policy_config" not in act and "schema_mismatch" not in act
    pretraining = _codes_422(spec, "/v1/pretraining", "post")
    assert "invalid_policy_config" in pretraining and "schema_mismatch" in pretraining
    assert not {"bad_image", "non_finite_actions", "missing_feature"} & pretraining
    assert _codes_422(spec, "/v1/policies/{policy}", "get") == {"validation_error"}
    assert "idempotency_key_reused" in _codes_422(spec, "/v1/policies/{policy}/stages", "post")
    described = spec["components"]["schemas"]["ActRequest"]["description"]
    assert "observation.environment_state" in described and "ignored_features" in described


def test_a_body_that_cannot_be_parsed_is_the_documented_400(api: Api, spec: dict[str, Any]) -> None:
    api.create_policy("arm")
    response = api.request(
        "POST",
        "/v1/policies/arm/datasets",
        role="operator",
        content=b'--x\r\nContent-Disposition: form-data; name="file"; filename="a.tar"\r\n\r\nabc',
        headers={"Content-Type": "multipart/form-data"},  # no boundary: not parseable at all
    )
    assert response.status_code == 400, response.text
    assert response.json() == {"error": {"code": "bad_request", "message": "Missing boundary in multipart."}}
    assert "400" in spec["paths"]["/v1/policies/{policy}/datasets"]["post"]["responses"]
