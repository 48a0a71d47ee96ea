"""Schemathesis against the service's own /openapi.json: for every operation a bounded number of
generated requests (valid and invalid, with an admin key), none of which may get a server error or a
body that is not strict JSON.

The operations are driven with hypothesis directly (``operation.as_strategy()``): schemathesis's
pytest plugin does not run under pytest 9."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from service.core.config import Settings
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    make_api,
)

MAX_EXAMPLES = 50  # enough to find a 64-bit id reaching the database (the old code fails at 60)


def _refuse_constant(constant: str) -> None:
    raise AssertionError(f"the response holds {constant}")


@pytest.fixture(name="api")
def api_fixture(settings: Settings) -> Iterator[Api]:
    """The app as the other tests have it, also answering schemathesis's test client, which names the
    host "testserver" (the default trusted hosts are the local names alone)."""
    yield from make_api(settings.model_copy(update={"trusted_hosts": "localhost,testserver"}))


@pytest.mark.slow
def test_no_generated_request_gets_a_server_error(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) > 20
    headers = api.auth("admin")
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        def check(case: schemathesis.Case) -> None:
            response = case.call(headers=headers, timeout=120)  # a shared CPU may be slow; never a hang
            where = (case.method, case.formatted_path, response.status_code, response.text[:300])
            assert response.status_code < 500, where
            content_type = response.headers.get("content-type") or [""]
            if content_type[0].startswith("application/json"):
                json.loads(response.text, parse_constant=_refuse_constant)

        check()
