"""The OpenAPI document's integer bounds are the validation's: written as integers, and exactly
representable as the doubles many clients and validators read JSON numbers as (a seed maximum of
2**63 - 1 became 9.223372036854776e+18, so a seed past it was schema-valid but refused)."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from service.schemas.act import ActRequest
from service.schemas.common import SEED_MAX
from service.schemas.evaluations import EvaluationCreate
from tests.test_service_support import (
    Api,
    api_fixture,  # noqa: F401  (fixture)
)


def _integer_bounds(node: Any, path: str = "") -> list[tuple[str, Any]]:
    found = []
    if isinstance(node, dict):
        if node.get("type") == "integer":
            found += [(f"{path}/{key}", node[key]) for key in ("minimum", "maximum") if key in node]
        for key, value in node.items():
            found += _integer_bounds(value, f"{path}/{key}")
    elif isinstance(node, list):
        for index, value in enumerate(node):
            found += _integer_bounds(value, f"{path}[{index}]")
    return found


def test_integer_bounds_are_exact_integers(api: Api) -> None:
    document = api.request("GET", "/openapi.json").json()
    bounds = _integer_bounds(document)
    assert len(bounds) > 20
    wrong = [(where, value) for where, value in bounds if not isinstance(value, int) or abs(value) > 2**53]
    assert not wrong, wrong


def test_the_documented_seed_maximum_is_the_validated_one(api: Api) -> None:
    document = api.request("GET", "/openapi.json").json()
    seeds = [v for where, v in _integer_bounds(document) if "/seed/" in where and where.endswith("/maximum")]
    assert len(seeds) >= 3 and set(seeds) == {SEED_MAX}, seeds
    assert float(SEED_MAX) == SEED_MAX and float(SEED_MAX + 1) > SEED_MAX  # read as a double, the same bound
    assert EvaluationCreate(seed=SEED_MAX).seed == SEED_MAX
    with pytest.raises(ValidationError):
        EvaluationCreate(seed=SEED_MAX + 1)
    with pytest.raises(ValidationError):
        ActRequest.model_validate({"observation": {}, "task": "t", "seed": SEED_MAX + 1})
