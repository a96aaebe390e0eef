"""The OpenAPI document is complete: every operation answers with a typed 2xx body (a model with
properties, or a binary/stream content type with a string schema), and every request body is typed."""

from __future__ import annotations

import types

import pytest

from station.service.api import create_app


@pytest.fixture(scope="module")
def spec():
    station = types.SimpleNamespace(settings=types.SimpleNamespace(cors_origins=[]))
    return create_app(station).openapi()


def _resolve(spec, schema: dict) -> dict:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][name]
    return schema


def _typed(spec, media: str, schema: dict | None) -> bool:
    if not schema:
        return False  # {} or no schema: anything goes
    s = _resolve(spec, schema)
    if s.get("type") == "string" and s.get("format") == "binary":
        return True  # a file, whatever its media type (an artifact's .json or .gltf too)
    if media.endswith("json"):
        if s.get("type") == "array":
            return _typed(spec, media, s.get("items"))
        return s.get("type") == "object" and bool(s.get("properties"))
    return s.get("type") == "string"  # event streams


def _operations(spec):
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield f"{method.upper()} {path}", op


def test_every_operation_has_a_typed_success_response(spec):
    problems = []
    ops = list(_operations(spec))
    assert len(ops) >= 40
    for where, op in ops:
        ok = {code: r for code, r in op["responses"].items() if code.startswith("2")}
        bodies = {code: r["content"] for code, r in ok.items() if r.get("content")}
        if not bodies:
            problems.append(f"{where}: no 2xx response with a body")
        for code, content in bodies.items():
            for media, m in content.items():
                if not _typed(spec, media, m.get("schema")):
                    problems.append(f"{where} {code} {media}: untyped schema {m.get('schema')!r}")
    assert not problems, "\n".join(problems)


def test_every_request_body_is_typed(spec):
    problems = []
    for where, op in _operations(spec):
        body = op.get("requestBody")
        if body is None:
            continue
        for media, m in body.get("content", {}).items():
            if not _typed(spec, media, m.get("schema")):
                problems.append(f"{where} {media}: untyped request body {m.get('schema')!r}")
        if not body.get("content"):
            problems.append(f"{where}: a request body without content types")
    assert not problems, "\n".join(problems)


def test_lists_are_pages_of_typed_items(spec):
    """Every list answers ``{"items": [...], "next_cursor": ...}`` with typed items."""
    for where, op in _operations(spec):
        for code, r in op["responses"].items():
            if not code.startswith("2"):
                continue
            schema = (r.get("content") or {}).get("application/json", {}).get("schema")
            if not schema:
                continue
            s = _resolve(spec, schema)
            props = s.get("properties") or {}
            if "items" in props and "next_cursor" in props:
                assert _typed(spec, "application/json", props["items"].get("items")), f"{where}: untyped page items"


def test_refusals_are_typed(spec):
    """Every operation but health documents its refusals (401, 403, 404, 409, ...) with the one
    error body, ``{"detail": str}``; health needs no token, so it documents no 401."""
    error = spec["components"]["schemas"]["ErrorOut"]
    assert error["properties"]["detail"]["type"] == "string" and error["required"] == ["detail"]
    for where, op in _operations(spec):
        if where.endswith("/health"):
            assert "401" not in op["responses"], where
            continue
        for code in ("401", "403", "404", "409"):
            r = op["responses"].get(code)
            assert r is not None, f"{where}: {code} not documented"
            assert r["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorOut"}, (
                f"{where} {code}"
            )
