"""Property-based tests of the API from its own OpenAPI document (schemathesis): whatever the
generated parameters and bodies, no route answers with a server error, and every answer is the
JSON the route declares or a documented error.

Run against a real `station serve` (no devices, no worker: the routes that start the booth, send
webhooks out or revoke tokens are left out -- a fuzzer must not turn the platter, call arbitrary
URLs or lock itself out)."""

from __future__ import annotations

import pytest

import schemathesis  # noqa: E402  (declared in the test extra: missing means a broken install, not a skip)

from hypothesis import HealthCheck, settings  # noqa: E402

from station.bench.harness import FAST, StationProcess, admin_token  # noqa: E402


@schemathesis.serializer("application/zip", "application/x-tar")
def _archive_body(ctx, value):
    """Generated upload bodies go out as raw bytes (the route checks them as archives)."""
    if value is None:
        return None
    return value if isinstance(value, bytes) else str(value).encode()


EXCLUDED = [
    ("POST", "/api/v1/sessions/{session_id}/captures"),
    ("POST", "/api/v1/calibrations/run"),
    ("POST", "/api/v1/devices/abort"),
    ("POST", "/api/v1/webhooks"),
    ("DELETE", "/api/v1/tokens/{token_id}"),
    ("GET", "/api/v1/events"),  # an endless stream
]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    d = tmp_path_factory.mktemp("schema")
    s = {**FAST, "data_dir": d / "data", "devices": False, "embedded_worker": False, "max_upload_bytes": 1 << 20}
    token = admin_token(s)
    st = StationProcess(s, d / "station.log").start()
    with st.client(token) as api:  # something to find: a session
        api.post("/sessions", json={"name": "fuzz target", "garments": ["tshirt"]})
    yield st, token
    assert st.stop() == 0
    assert "Traceback" not in st.log(), st.log()[-4000:]


def test_no_route_fails_on_generated_input(live):
    """Every included operation, 12 generated cases each (derandomised: the same cases every run)."""
    from hypothesis import given

    st, token = live
    schema = schemathesis.openapi.from_url(f"{st.base}/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    ops = [op for op in ops if (op.method.upper(), op.path) not in EXCLUDED]
    assert len(ops) >= 25, [f"{o.method} {o.path}" for o in ops]
    problems: list[str] = []
    calls = {"n": 0}
    for op in ops:

        @given(case=op.as_strategy())
        @settings(
            max_examples=12, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None
        )
        def run(case):
            calls["n"] += 1
            response = case.call(headers={"Authorization": f"Bearer {token}"}, timeout=20)
            where = f"{case.method} {case.formatted_path} -> {response.status_code}"
            if response.status_code >= 500:
                problems.append(f"{where}: {response.text[:300]}")
                return
            binary = case.path.endswith("/files/{name}") or case.path.endswith("/archive")
            if response.status_code in (200, 201, 202) and binary:
                return
            if response.status_code == 204:  # no body, so no content type (the previews between captures)
                if str(response.status_code) not in case.operation.definition.raw["responses"]:
                    problems.append(f"{where}: an undocumented 204")
                return
            ctype = (response.headers.get("content-type") or [""])[0]  # schemathesis: name -> list of values
            if not ctype.startswith("application/json"):
                problems.append(f"{where}: content-type {ctype}")
            elif response.status_code >= 400 and "detail" not in response.json():
                problems.append(f"{where}: error without detail: {response.text[:200]}")

        run()
    assert not problems, "\n".join(problems[:20])
    assert calls["n"] >= 5 * len(ops)
