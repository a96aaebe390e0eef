"""The polling reads served from the gate's cache (``GET /devices``, ``GET /sessions``) never show
a client its own write stale, nor answer a token that is no longer good: a real `station serve`."""

from __future__ import annotations

import concurrent.futures

import httpx
import pytest

from station.bench.harness import FAST, serve_for_tests


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("read-cache")
    yield from serve_for_tests(
        {**FAST, "data_dir": d / "data", "devices": False, "embedded_worker": False, "read_cache_seconds": 30.0}, d
    )


def _names(api) -> list[str]:
    return [s["name"] for s in api.get("/sessions", params={"limit": 20}).json()["items"]]


def test_a_write_is_seen_by_the_next_read(station, api):
    """With answers kept up to 30 s, each create, rename and delete shows in the very next list,
    also while other clients keep the cache warm with the same read."""
    st, token = station
    assert _names(api) == []
    with (
        concurrent.futures.ThreadPoolExecutor(8) as pool,
        httpx.Client(base_url=st.base, headers={"Authorization": f"Bearer {token}"}) as other,
    ):
        for i in range(10):
            warm = [pool.submit(other.get, "/sessions", params={"limit": 20}) for _ in range(8)]
            sid = api.post("/sessions", json={"name": f"subject {i}"}).json()["id"]
            assert _names(api)[0] == f"subject {i}"
            assert api.patch(f"/sessions/{sid}", json={"name": f"renamed {i}"}).status_code == 200
            assert _names(api)[0] == f"renamed {i}"
            assert all(f.result().status_code == 200 for f in warm)
        assert api.delete(f"/sessions/{sid}").status_code == 200
        assert "renamed 9" not in _names(api) and "renamed 8" in _names(api)


def test_the_cache_is_behind_the_token_check(station, api):
    """A cached answer is not handed to a missing, wrong or revoked token."""
    st, _ = station
    r = api.post("/tokens", json={"name": "soon revoked", "role": "asset"}).json()
    with st.client(r["token"]) as c, httpx.Client(base_url=st.base) as anon:
        assert c.get("/sessions", params={"limit": 20}).status_code == 200
        assert c.get("/devices").status_code == 200
        assert anon.get("/sessions", params={"limit": 20}).status_code == 401
        assert anon.get("/devices", headers={"Authorization": "Bearer lsk_AAAAAAAA_" + "B" * 32}).status_code == 401
        assert api.delete(f"/tokens/{r['id']}").status_code == 200
        assert c.get("/sessions", params={"limit": 20}).status_code == 401
        assert c.get("/devices").status_code == 401
