"""Every list route pages: a bounded default, ``limit`` and an opaque ``cursor``, the next page named
in ``X-Next-Cursor`` and ``Link``; a cursor the API did not hand out is a 422; the client reads all."""

from __future__ import annotations

from clare_client import ClareClient
from clare_client.protocol import Role
from service.registry.keys import create_api_key
from service.registry.session import session_scope
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

LIST_ROUTES = [
    "/v1/policies",
    "/v1/policies/{policy}/datasets",
    "/v1/policies/{policy}/stages",
    "/v1/policies/{policy}/adapters",
    "/v1/policies/{policy}/discriminators",
    "/v1/policies/{policy}/evaluations",
    "/v1/keys",
]


def test_every_list_route_takes_limit_and_cursor(api: Api) -> None:
    document = api.client.get("/openapi.json").json()
    for route in LIST_ROUTES:
        names = {p["name"] for p in document["paths"][route]["get"].get("parameters", [])}
        assert {"limit", "cursor"} <= names, route


def test_pages_follow_one_another_to_the_end(api: Api) -> None:
    names = [f"arm-{i}" for i in range(5)]
    for name in names:
        api.create_policy(name, STATE_SCHEMA)
    seen, url, pages = [], "/v1/policies?limit=2", 0
    while url:
        response = api.request("GET", url, role="viewer")
        assert response.status_code == 200 and len(response.json()) <= 2
        seen += [p["name"] for p in response.json()]
        pages += 1
        cursor = response.headers.get("X-Next-Cursor")
        if cursor:
            assert 'rel="next"' in response.headers["Link"]
        url = f"/v1/policies?limit=2&cursor={cursor}" if cursor else ""
    assert seen == names and pages == 3


def test_the_default_page_is_bounded_and_the_client_reads_every_page(api: Api) -> None:
    with session_scope(api.settings.database_url) as session:
        for i in range(101):
            create_api_key(session, Role.viewer, f"bulk-{i}")
    first = api.request("GET", "/v1/keys")
    assert len(first.json()) == 100 and first.headers["X-Next-Cursor"]
    client = ClareClient.from_httpx(api.client, api.keys["admin"])
    assert len(client.list_keys()) == 101 + len(api.keys)


def test_bad_limits_and_cursors_are_422(api: Api) -> None:
    for query in ("limit=0", "limit=1001", "cursor=not-ours", "cursor=" + "x" * 65, "limit=abc"):
        response = api.request("GET", f"/v1/policies?{query}", role="viewer")
        assert response.status_code == 422, query
        assert response.json()["error"]["code"] == "validation_error"
