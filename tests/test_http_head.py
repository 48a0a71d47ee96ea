"""HEAD is answered wherever GET is: the same status and headers, no body; where only other methods
are, 405 with an Allow header that does not list it."""

from __future__ import annotations

from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)


def test_head_answers_like_get_without_a_body(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    paths = ["/healthz", "/v1/policies", "/v1/policies/arm", "/metrics", "/openapi.json"]
    for path in paths:
        get = api.request("GET", path, role="admin")
        head = api.request("HEAD", path, role="admin")
        assert head.status_code == get.status_code == 200, (path, head.status_code, head.text)
        assert head.content == b""
        assert head.headers.get("content-type") == get.headers.get("content-type"), path


def test_every_get_route_takes_head(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    templates = [path for path, operations in api.app.openapi()["paths"].items() if "get" in operations]
    assert len(templates) > 10
    for template in templates:
        path = template.replace("{policy}", "arm")
        path = "/".join("1" if part.startswith("{") else part for part in path.split("/"))
        response = api.request("HEAD", path, role="admin")
        assert response.status_code != 405, (template, response.headers.get("allow"))


def test_head_where_there_is_no_get_is_405_without_head_in_allow(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    response = api.request("HEAD", "/v1/policies/arm/act", role="admin")
    assert response.status_code == 405
    assert "HEAD" not in response.headers["allow"] and "POST" in response.headers["allow"]
