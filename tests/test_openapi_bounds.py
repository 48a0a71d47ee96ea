"""The OpenAPI document's integer bounds are the validation's, written as exact integers: FastAPI's
document models write bounds as doubles, so the seed maximum 2**63 - 1 became 9.223372036854776e+18
(2**63) and a seed past the maximum was schema-valid but refused."""

from __future__ import annotations

from typing import Any

import jsonschema
import pytest
from pydantic import ValidationError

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


def test_integer_bounds_are_integers(api: Api) -> None:
    document = api.request("GET", "/openapi.json").json()
    bounds = _integer_bounds(document)
    assert len(bounds) > 20
    assert not [(where, value) for where, value in bounds if not isinstance(value, int)]


def test_the_documented_seed_maximum_is_the_validated_one(api: Api) -> None:
    document = api.request("GET", "/openapi.json").json()
    seeds = [v for where, v in _integer_bounds(document) if "/seed/" in where and where.endswith("/maximum")]
    assert len(seeds) >= 3 and set(seeds) == {SEED_MAX}, seeds
    schema = document["components"]["schemas"]["EvaluationCreate"]
    jsonschema.validate({"seed": SEED_MAX}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"seed": SEED_MAX + 192}, schema)  # 9223372036854775999, the seed
    assert EvaluationCreate(seed=SEED_MAX).seed == SEED_MAX
    with pytest.raises(ValidationError):
        EvaluationCreate(seed=SEED_MAX + 192)
