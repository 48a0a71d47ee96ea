"""A policy's dashboard page after many stages: one page of stages and what they added, in as many
registry queries whatever the stage count (issue 29; the timings are benchmarks/long_life.py's)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event
from sqlalchemy.orm import Session

from clare.continual import ClarePolicy, LayerRecord, StageRecord
from service.app import create_app
from service.core.config import Settings
from service.dashboard import view
from service.registry import datasets, evaluations, migrate, policies, stages
from service.registry.modules import record_stage_modules
from service.registry.session import session_scope
from tests.test_continual_support import small_config, synthesize_stage, tiny_base


def record_of(model: ClarePolicy, n: int) -> StageRecord:
    sizes = model.stage_parameters(n)
    layers = [
        LayerRecord(
            name=layer.name,
            z_scores=[3.0 + j for j in range(n - 1)],
            mean_errors=[1.0] * (n - 1),
            expanded=bool(layer.adapters_of_stage(n)),
            reason="synthetic",
            adapter=layer.link_of(n),
            discriminator=n - 1,
            links=list(layer.links[:n]),
            adapter_parameters=sizes[layer.name][0],
            discriminator_parameters=sizes[layer.name][1],
            discriminator_loss=0.5,
            error_mean=1.0,
            error_std=0.5,
        )
        for layer in model.expandable()
    ]
    return StageRecord(n, [f"task {n}"], 10, layers, {"total": 1.0}, 0.1, "absolute")


def registry_with(data_dir: Path, count: int) -> Settings:
    """A registry holding policy "life" with ``count`` ready stages (synthetic), an evaluation each."""
    settings = Settings(data_dir=data_dir)
    settings.ensure_dirs()
    migrate.upgrade(settings.database_url)
    model = ClarePolicy(tiny_base(), small_config())
    generator = torch.Generator().manual_seed(count)
    with session_scope(settings.database_url) as session:
        policy = policies.create(session, "life", "", model, "base", count)
        fields = dict(format="hdf5", filename="d.hdf5", tasks=["t"], num_episodes=1, num_frames=10)
        dataset = datasets.create(
            session,
            policy.id,
            sha256="d",
            size_bytes=1,
            fps=10,
            artifact_key="d",
            ignored_features={},
            **fields,
        )
        for n in range(1, count + 1):
            synthesize_stage(model, {model.layer_names[n % len(model.layer_names)]: True}, generator)
            record = record_of(model, n)
            stage = stages.create_imported(
                session,
                policy_id=policy.id,
                index=n,
                dataset_id=dataset.id,
                hyperparameters={},
                config=model.config,
                record=record.to_dict(),
                timings=record.timings,
                artifact_key=f"stage-{n}",
            )
            session.flush()
            record_stage_modules(session, stage, record)
            evaluations.record(session, policy.id, n, n, f"task {n}", 0.5, 10)
        session.commit()
    return settings


@contextmanager
def counted_page(settings: Settings, page: int | None) -> Iterator[tuple[view.PolicyPage, list[str]]]:
    engine = create_engine(settings.database_url)
    statements: list[str] = []
    event.listen(engine, "before_cursor_execute", lambda *args: statements.append(args[2]))
    with Session(engine) as session:
        row = policies.by_name(session, "life")
        statements.clear()
        yield view.policy_page(session, row, page), statements
    engine.dispose()


@pytest.fixture(scope="module")
def registries(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Settings]:
    root = tmp_path_factory.mktemp("long-life")
    return {count: registry_with(root / str(count), count) for count in (3, view.STAGE_PAGE + 20, 130)}


def test_the_page_holds_one_page_of_stages_and_what_they_added(registries: dict[int, Settings]) -> None:
    settings = registries[130]
    with counted_page(settings, None) as (page, _):  # the newest stages by default
        assert (page.page, page.pages, page.total_stages, page.ready_stages) == (3, 3, 130, 130)
        assert [s.index for s in page.stages] == list(range(101, 131))
        assert {d.index for d in page.decisions} == set(range(101, 131))
        assert {a.stage for a in page.adapters} <= set(range(101, 131)) and page.adapters
        assert {link.stage for link in page.links} == set(range(101, 131))
        assert page.total_adapters > len(page.adapters)
        newest = 131 - view.HEATMAP
        assert page.heatmap.first == newest and page.heatmap.cells.keys() == {
            (n, n) for n in range(newest, 131)
        }
        assert page.matrix.cells.keys() == {(n, n) for n in range(1, 131)}  # the metrics see them all
    with counted_page(settings, 1) as (page, _):
        assert [s.index for s in page.stages] == list(range(1, view.STAGE_PAGE + 1))
        # every discriminator that routes to an adapter of these stages, on any page
        routed = [stage for pairs in page.routed_by.values() for stage, _ in pairs]
        assert max(routed) > view.STAGE_PAGE


def test_the_queries_do_not_grow_with_the_stages(registries: dict[int, Settings]) -> None:
    counts = {}
    for count, settings in registries.items():
        for page in (None, 1):
            with counted_page(settings, page) as (_, statements):
                counts[(count, page)] = len(statements)
                # records grow with the stages (z-scores against every earlier discriminator): the page
                # reads their summaries
                assert not [s for s in statements if "stages.record" in s]
    assert len(set(counts.values())) == 1, counts


def test_a_summary_keeps_the_decisions_and_the_lowest_z_scores() -> None:
    model = ClarePolicy(tiny_base(), small_config())
    generator = torch.Generator().manual_seed(0)
    for _ in range(20):
        synthesize_stage(model, {model.layer_names[0]: True}, generator)
    record = record_of(model, 20).to_dict()
    record["layers"][0]["z_scores"] = [float(z) for z in torch.randn(19, generator=generator)]
    summary = stages.summarize(record)
    layer, z = summary["layers"][0], record["layers"][0]["z_scores"]
    assert layer["earlier"] == 19 and len(layer["lowest"]) == stages.SUMMARY_Z
    assert [pair[1] for pair in layer["lowest"]] == sorted(z)[: stages.SUMMARY_Z]
    assert all(z[j - 1] == value for j, value in layer["lowest"])
    assert summary["adapter_parameters"] == sum(lay["adapter_parameters"] for lay in record["layers"])
    assert [lay["expanded"] for lay in summary["layers"]] == [lay["expanded"] for lay in record["layers"]]


def test_the_dashboard_draws_one_page_and_links_the_others(registries: dict[int, Settings]) -> None:
    settings = registries[130]
    app = create_app(settings.model_copy(update={"dev_no_auth": True}))
    with TestClient(app) as client:
        html = client.get("/dashboard/policies/life").text
        assert len(re.findall(r'class="stage-row"', html)) == 30 and 'href="?page=1"' in html
        assert html.count('class="stage-decisions"') == 30
        # a stage after Z_COLUMNS earlier ones lists each layer's lowest z-scores, not one column each
        assert "lowest z-scores of 129" in html and "z vs D129" not in html
        first = client.get("/dashboard/policies/life?page=1").text
        assert len(re.findall(r'class="stage-row"', first)) == view.STAGE_PAGE
        live = client.get("/dashboard/policies/life/live?page=2").json()
        assert [s["index"] for s in live["stages"]] == list(
            range(view.STAGE_PAGE + 1, 2 * view.STAGE_PAGE + 1)
        )
        for bad in ("0", "x", "-1"):
            assert client.get(f"/dashboard/policies/life?page={bad}").status_code == 422
            assert client.get(f"/dashboard/policies/life/live?page={bad}").status_code == 422
        assert client.get("/dashboard/policies/life?page=99").status_code == 200  # the newest page
