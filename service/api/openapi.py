"""The OpenAPI document, made truthful in one place: every operation's error responses carry the real
body (``ErrorResponse``, never FastAPI's ``{"detail": ...}``) and the list of codes each status may
carry (service.core.error_codes), 400 and 500 everywhere, 401/403/503 wherever a key is needed;
operation ids are the route functions' names, so a generated client has ``create_policy``,
``upload_dataset``, ``act``.

Routes keep declaring their own statuses with ``error_responses(...)``; what every route shares is
added here, once, so a new status or error code reaches every route's documentation at the same time.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from pydantic import BaseModel

from clare_client.protocol import CATALOGUE, codes_for
from service.schemas.common import CODES_EXTENSION, EXACT_BOUNDS, ErrorResponse

_REF = "#/components/schemas/ErrorResponse"
_METHODS = ("get", "put", "post", "delete", "patch")
_REASONS = {
    400: "Bad request",
    401: "No valid API key",
    403: "The key's role may not do this",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    413: "Body too large",
    415: "Unsupported media type or file format",
    422: "Invalid input",
    500: "Internal error",
    503: "Unavailable",
}


def multipart_example(summary: str, **fields: Any) -> dict[str, Any]:
    """``openapi_extra`` of a multipart upload route: an example of its form fields (files as a name)."""
    return {
        "requestBody": {
            "content": {
                "multipart/form-data": {"examples": {"upload": {"summary": summary, "value": fields}}}
            }
        }
    }


def operation_id(route: APIRoute) -> str:
    """The route function's name: what a generated client calls the operation."""
    return route.name


def install_openapi(app: FastAPI, models: Sequence[type[BaseModel]] = ()) -> None:
    """Serve the corrected document at /openapi.json (and /docs); ``models`` are added to its
    components for routes that refer to them by hand (bodies FastAPI does not parse itself)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                description=app.description,
                routes=app.routes,
            )
            schemas = document.setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                generated = model.model_json_schema(ref_template="#/components/schemas/{model}")
                schemas.update(generated.pop("$defs", {}))
                schemas[model.__name__] = generated
            document_errors(document)
            integer_bounds(document)
            app.openapi_schema = document
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


_BOUNDS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum")
_EXACT = {float(bound): bound for bound in EXACT_BOUNDS}


def integer_bounds(node: Any) -> None:
    """Bounds of integer schemas written as the integers the validation uses: FastAPI's document
    models hold them as floats (``maximum: 2147483647.0``), and one past 2**53 loses its last digits
    (2**63 - 1 became 9.223372036854776e+18, so a seed past it was schema-valid yet refused)."""
    if isinstance(node, list):
        for item in node:
            integer_bounds(item)
        return
    if not isinstance(node, dict):
        return
    if node.get("type") == "integer":
        for key in _BOUNDS:
            value = node.get(key)
            if isinstance(value, float) and value in _EXACT:
                node[key] = _EXACT[value]
            elif isinstance(value, float) and value.is_integer() and abs(value) <= 2**53:
                node[key] = int(value)
    for value in node.values():
        integer_bounds(value)


def document_errors(document: dict[str, Any]) -> None:
    """Rewrite every operation's error responses in ``document`` (an OpenAPI dict) in place."""
    schemas = document.setdefault("components", {}).setdefault("schemas", {})
    generated = ErrorResponse.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(generated.pop("$defs", {}))
    schemas["ErrorResponse"] = generated
    for path in document.get("paths", {}).values():
        for method in _METHODS:
            operation = path.get(method)
            if operation is not None:
                _document_operation(operation)
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    document["info"]["x-error-codes"] = [
        {"code": entry.code, "status": entry.status, "meaning": entry.meaning} for entry in CATALOGUE
    ]


def _document_operation(operation: dict[str, Any]) -> None:
    responses = operation.setdefault("responses", {})
    statuses = {int(status) for status in responses if str(status)[0] in "45"}
    declared = responses.get("422", {}).get(CODES_EXTENSION) or ["validation_error"]
    # 400 everywhere: a Host outside CLARE_TRUSTED_HOSTS, or a body that cannot be parsed at all.
    statuses.add(400)
    if "requestBody" in operation or operation.get("parameters"):
        statuses.add(422)
    if operation.get("security"):
        statuses |= {401, 403, 503}  # 503: the key is looked up in a registry that may be down
    statuses.add(500)
    for status in sorted(statuses):
        entries = codes_for(status)
        if status == 422:  # each route lists its own: an act is not refused as a pre-training is
            entries = [entry for entry in entries if entry.code in declared]
        codes = ", ".join(f"`{entry.code}` ({entry.meaning})" for entry in entries)
        responses[str(status)] = {
            "description": f"{_REASONS.get(status, 'Error')}. Codes: {codes}.",
            "content": {"application/json": {"schema": {"$ref": _REF}}},
        }
