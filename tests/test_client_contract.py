"""The client's dataclasses and the server's response schemas name the same fields, nested records
included, so every field the server answers with reaches a robot, and the client reads nothing the
server does not send."""

from __future__ import annotations

import dataclasses
import typing

import pytest
from pydantic import BaseModel

from clare_client import models
from clare_client.http import ActResult
from service.schemas import act, datasets, evaluations, keys, modules, policies, pretraining, records, stages

PAIRS: list[tuple[type, type[BaseModel]]] = [
    (models.Policy, policies.PolicyOut),
    (models.Dataset, datasets.DatasetOut),
    (models.Progress, records.ProgressOut),
    (models.LayerRecord, records.LayerRecordOut),
    (models.StageWarning, records.StageWarningOut),
    (models.StageRecord, records.StageRecordOut),
    (models.Stage, stages.StageOut),
    (models.LayerSummary, records.LayerSummaryOut),
    (models.RecordSummary, records.RecordSummaryOut),
    (models.StageSummary, stages.StageSummaryOut),
    (models.Adapter, modules.AdapterOut),
    (models.Discriminator, modules.DiscriminatorOut),
    (models.Evaluation, modules.EvaluationOut),
    (models.EvaluatedTask, evaluations.EvaluatedTask),
    (models.EvaluationJob, evaluations.EvaluationJobOut),
    (models.EvaluationJobState, evaluations.EvaluationJobStatus),
    (models.PretrainingDataset, pretraining.PretrainingDataset),
    (models.PretrainingJob, pretraining.PretrainingOut),
    (models.ApiKey, keys.KeyOut),
    (models.CreatedKey, keys.KeyCreated),
    (models.LayerRouting, records.LayerRouting),
    (models.Timing, act.Timing),
    (models.SocketMetadata, act.ActSocketMetadata),
]


@pytest.mark.parametrize(("client", "server"), PAIRS, ids=[client.__name__ for client, _ in PAIRS])
def test_the_client_reads_every_field_the_server_sends(client: type, server: type[BaseModel]) -> None:
    assert {f.name for f in dataclasses.fields(client)} == set(server.model_fields)


def test_every_nested_record_of_the_server_has_its_client_dataclass() -> None:
    paired = {server for _, server in PAIRS}
    for _, server in PAIRS:
        for name, info in server.model_fields.items():
            nested = [
                arg
                for arg in _flatten(info.annotation)
                if isinstance(arg, type) and issubclass(arg, BaseModel)
            ]
            assert set(nested) <= paired, f"{server.__name__}.{name}"


def test_an_act_answer_reaches_the_robot_whole() -> None:
    fields = {f.name for f in dataclasses.fields(ActResult)}
    assert fields == {"latency_ms", *act.ActResponse.model_fields}


def _flatten(annotation: object) -> list[object]:
    args = typing.get_args(annotation)
    return [annotation] if not args else [leaf for arg in args for leaf in _flatten(arg)]
