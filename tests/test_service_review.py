"""Segmentation review through a real `station serve` (uvicorn on a loopback port, SQLite, the
embedded worker, the virtual camera and the simulated turntable): a session with one garment is
captured, the garment layer is extracted and waits in review; a reviewer paints a correction
(a new garment version, the old one untouched), approves, and the dressed character is made and
announced.  Also the roles, the live previews, the clearance map and path checks.

The tests share one station and one session, in file order.  Everything after the capture
depends on the garment extraction (station.garments.extract_garment_files) working on the
virtual subject.
"""

from __future__ import annotations

import http.server
import io
import json
import threading

import httpx
import numpy as np
import pytest

from station.bench.harness import FAST, serve_for_tests, wait_for

STATE: dict = {}


class _Receiver(http.server.BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self):
        self.received.append(json.loads(self.rfile.read(int(self.headers["content-length"]))))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *a):
        pass


@pytest.fixture(scope="module")
def receiver():
    _Receiver.received = []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv, _Receiver.received
    srv.shutdown()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("review-station")
    settings = {**FAST, "data_dir": d / "data", "job_lease_seconds": 20.0}
    yield from serve_for_tests(settings, d)


@pytest.fixture(scope="module")
def tokens(api) -> dict[str, str]:
    out = {}
    for role in ("asset", "reviewer", "operator"):
        r = api.post("/tokens", json={"name": f"the {role}", "role": role})
        assert r.status_code == 201, r.text
        out[role] = r.json()["token"]
    return out


def _wait_scan(api, scan_id: int, states: tuple[str, ...], timeout: float = 300.0) -> dict:
    return wait_for(
        lambda: (s := api.get(f"/scans/{scan_id}").json())["state"] in (*states, "failed") and s,
        timeout,
        f"scan {scan_id} to reach {states}",
    )


def _wait_job(api, job_id: int, timeout: float = 180.0) -> dict:
    return wait_for(
        lambda: (j := api.get(f"/jobs/{job_id}").json())["state"] in ("succeeded", "failed", "cancelled") and j,
        timeout,
        f"job {job_id}",
    )


def test_capture_a_garment_layer_into_review(station, api, receiver):
    """Layer 0 is fitted (ready); layer 1 is extracted and waits for review (in_review); the
    depth preview and the partial mesh answer while the platter turns, 204 (nothing to show) otherwise."""
    srv, _ = receiver
    assert (
        api.post(
            "/webhooks",
            json={
                "url": f"http://127.0.0.1:{srv.server_address[1]}/hook",
                "event_types": ["character.", "scan.approved"],
            },
        ).status_code
        == 201
    )
    assert api.get("/devices/preview/depth").status_code == 204
    sid = api.post("/sessions", json={"name": "review subject", "garments": ["tshirt"]}).json()["id"]
    STATE["sid"] = sid
    r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
    assert r.status_code == 202, r.text
    scan0 = r.json()["scan"]
    depth = mesh = None
    while api.get(f"/scans/{scan0['id']}").json()["state"] == "capturing" and (depth is None or mesh is None):
        d = api.get("/devices/preview/depth")
        if d.status_code == 200 and depth is None:
            depth = d
        m = api.get("/devices/preview/mesh")
        if m.status_code == 200 and mesh is None:
            mesh = m
    assert (
        depth is not None and depth.headers["content-type"] == "image/png" and depth.content[:8] == b"\x89PNG\r\n\x1a\n"
    )
    assert mesh is not None and mesh.content.startswith(b"ply") and mesh.headers["etag"]
    import trimesh

    partial = trimesh.load(io.BytesIO(mesh.content), file_type="ply", process=False)
    assert len(partial.faces) > 100 and 0.5 < np.ptp(partial.vertices[:, 1]) < 2.3  # part of a standing person, metres
    assert _wait_scan(api, scan0["id"], ("ready",))["state"] == "ready"

    r = api.post(f"/sessions/{sid}/captures", json={"layer": 1})
    assert r.status_code == 202, r.text
    scan1 = _wait_scan(api, r.json()["scan"]["id"], ("in_review",))
    assert scan1["state"] == "in_review", scan1
    layers = api.get(f"/sessions/{sid}").json()["layers"]
    assert [(x["layer"], x["state"]) for x in layers] == [(0, "ready"), (1, "in_review")]
    garment = layers[1]["artifacts"]["garment"]
    assert (
        garment["version"] == 1
        and garment["meta"]["garment"] == "tshirt"
        and garment["meta"]["files"]["mesh"] == "garment.ply"
    )
    assert layers[1]["artifacts"]["segmentation"]["id"] == garment["id"]
    STATE["garment_v1"] = garment
    assert api.get("/devices/preview/mesh").status_code == 204  # nothing is turning now


def test_roles_on_the_review_routes(station, api, tokens):
    """No token: 401 everywhere; an asset system reads the clearance and the character but may not
    review (403); a reviewer reviews but may not capture; GET /me says who is calling."""
    st, _ = station
    sid = STATE["sid"]
    seg = f"/sessions/{sid}/layers/1/segmentation"
    with httpx.Client(base_url=st.base, timeout=30) as anon:
        for method, path, body in (("GET", seg, None), ("POST", seg, {"base_version": 1, "labels": [0]}), ("POST", seg + "/approve", {"version": 1}),
                                   ("GET", f"/sessions/{sid}/layers/1/clearance", None), ("GET", f"/sessions/{sid}/layers/0/fit/residual", None), ("GET", "/me", None), ("GET", "/devices/preview/depth", None),
                                   ("GET", "/devices/preview/mesh", None), ("GET", f"/sessions/{sid}/character", None)):  # fmt: skip
            r = anon.request(method, path, json=body)
            assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer"), (
                method,
                path,
                r.status_code,
            )
    with st.client(tokens["asset"]) as a, st.client(tokens["reviewer"]) as rv:
        for method, path, body in (("GET", seg, None), ("POST", seg, {"base_version": 1, "labels": [0]}), ("POST", seg + "/approve", {"version": 1}),
                                   ("POST", seg + "/reopen", {"version": 1})):  # fmt: skip
            r = a.request(method, path, json=body)
            assert r.status_code == 403 and "reviewer" in r.json()["detail"], (method, path, r.text)
        assert a.get(f"/sessions/{sid}/layers/1/clearance").status_code == 200
        assert rv.get(seg).status_code == 200
        assert rv.post(f"/sessions/{sid}/captures", json={"layer": 1}).status_code == 403
        me = rv.get("/me").json()
        assert (
            me["name"] == "the reviewer"
            and me["role"] == "reviewer"
            and "review" in me["permissions"]
            and "operate" not in me["permissions"]
        )
    assert api.get("/me").json()["role"] == "admin"


def test_review_a_correction_makes_a_new_version(station, tokens):
    """The reviewer gets the quad mesh and labels, paints part of the garment as not garment and
    submits: a job re-extracts it into garment version 2; version 1's files are untouched.
    Stale or malformed submissions are refused."""
    st, _ = station
    sid = STATE["sid"]
    seg_path = f"/sessions/{sid}/layers/1/segmentation"
    with st.client(tokens["reviewer"]) as rv:
        seg = rv.get(seg_path).json()
        V, Q, L = np.asarray(seg["vertices"]), np.asarray(seg["quads"]), np.asarray(seg["labels"])
        assert (
            seg["state"] == "in_review"
            and seg["version"] == 1
            and seg["versions"] == [1]
            and seg["garment"] == "tshirt"
        )
        assert (
            V.shape[1] == 3
            and Q.shape[1] == 4
            and len(L) == len(V) > 1000
            and Q.max() < len(V)
            and set(L.tolist()) == {0, 1}
        )
        assert seg["garment_artifact_id"] == STATE["garment_v1"]["id"] and seg["garment_vertices"] == int(L.sum())
        v1_files = {f["path"]: f for f in rv.get(f"/artifacts/{seg['garment_artifact_id']}").json()["files"]}
        assert {"layer.json", "garment.ply", "labels.npy", "layer.npz", "paint.npz"} <= set(v1_files)

        # The lower half of the shirt is painted "not garment".
        garment = np.flatnonzero(L == 1)
        cut = np.median(V[garment, 1])
        painted = L.copy()
        painted[garment[V[garment, 1] < cut]] = 0
        assert rv.post(seg_path, json={"base_version": 2, "labels": painted.tolist()}).status_code == 409
        assert rv.post(seg_path, json={"base_version": 1, "labels": painted.tolist()[:-1]}).status_code == 422
        assert rv.post(seg_path, json={"base_version": 1, "labels": [2] * len(painted)}).status_code == 422
        r = rv.post(seg_path, json={"base_version": 1, "labels": painted.tolist()})
        assert r.status_code == 202, r.text
        out = r.json()
        assert (
            out["job"]["kind"] == "correct" and out["base_version"] == 1 and out["correction"]["kind"] == "correction"
        )
        assert rv.get(seg_path).json()["state"] in ("extracting", "in_review")
        busy = rv.post(seg_path + "/approve", json={"version": 1})
        assert busy.status_code == 409, "approved while the correction was running"
        job = _wait_job(rv, out["job"]["id"])
        assert job["state"] == "succeeded", job

        seg2 = rv.get(seg_path).json()
        L2 = np.asarray(seg2["labels"])
        assert (
            seg2["version"] == 2
            and seg2["versions"] == [1, 2]
            and seg2["garment_artifact_id"] == job["artifact_id"] != seg["garment_artifact_id"]
        )
        assert len(L2) == len(L) and L2.sum() < L.sum()
        flipped = (painted == 0) & (L == 1)
        assert (L2[flipped] == 0).mean() > 0.9, "the painted region is no longer garment"
        # The new version says what it kept of the painting, counted on the same paint mesh.
        o = seg2["correction"]
        assert (o["base_version"], o["removed"], o["added"]) == (1, int(flipped.sum()), 0) and o["removed_kept"] == int(
            (L2[flipped] == 0).sum()
        ), o
        # Version 1 is still there, byte for byte.
        still = {f["path"]: f for f in rv.get(f"/artifacts/{seg['garment_artifact_id']}").json()["files"]}
        assert still == v1_files
        v2 = rv.get(f"/artifacts/{seg2['garment_artifact_id']}").json()
        assert (
            v2["version"] == 2
            and v2["meta"]["root_artifact_id"] == seg["garment_artifact_id"]
            and "painted.npy" in {f["path"] for f in v2["files"]}
        )
        layer_doc = rv.get(f"/artifacts/{v2['id']}/files/layer.json").json()
        assert layer_doc["corrected_from"]["version"] == 1
        # The same painting on version 1 again is stale now.
        assert rv.post(seg_path, json={"base_version": 1, "labels": painted.tolist()}).status_code == 409
        STATE["v2"] = v2


def test_clearance_and_fit_residual_maps(api):
    """Per vertex of the garment (current version), the signed distance to the body below, mm;
    per vertex of the fitted body, the distance to the naked scan."""
    sid = STATE["sid"]
    c = api.get(f"/sessions/{sid}/layers/1/clearance").json()
    assert c["below"] == "body" and c["unit"] == "mm" and c["version"] == 2
    assert len(c["values"]) == len(c["vertices"]) > 100 and np.asarray(c["faces"]).max() < len(c["vertices"])
    assert -20 < np.median(c["values"]) < 60, c["summary"]  # a t-shirt lies on the body, within centimetres
    assert api.get(f"/sessions/{sid}/layers/0/clearance").status_code == 404
    r = api.get(f"/sessions/{sid}/layers/0/fit/residual").json()
    assert (
        r["unit"] == "mm" and len(r["values"]) == len(r["vertices"]) > 1000 and 0 <= r["summary"]["median_mm"] < 15
    ), r["summary"]
    assert api.get(f"/sessions/{sid}/layers/1/fit/residual").status_code == 404
    assert api.get(f"/sessions/{sid}/layers/5/clearance").status_code == 404


def test_approve_moves_the_session_on_and_dresses_the_character(station, api, tokens, receiver):
    """A stale version is not approved; approving the current one makes the layer approved, which
    (the last planned layer) makes the dressed character; character.ready fires and is delivered
    to the webhook; an approved layer takes no more corrections."""
    st, _ = station
    _, received = receiver
    sid = STATE["sid"]
    seg_path = f"/sessions/{sid}/layers/1/segmentation"
    assert api.get(f"/sessions/{sid}/character").status_code == 404
    with st.client(tokens["reviewer"]) as rv:
        assert rv.post(seg_path + "/approve", json={"version": 1}).status_code == 409
        r = rv.post(seg_path + "/approve", json={"version": 2})
        assert r.status_code == 200, r.text
        out = r.json()
        assert (
            out["scan"]["state"] == "approved"
            and out["scan"]["approved_artifact_id"] == STATE["v2"]["id"]
            and out["layers_to_approve"] == []
        )
        assert [j["kind"] for j in out["jobs"]] == ["dress"]
        assert rv.post(seg_path + "/approve", json={"version": 2}).status_code == 200  # idempotent
        seg = rv.get(seg_path).json()
        assert seg["state"] == "approved" and seg["approved_version"] == 2
        assert rv.post(seg_path, json={"base_version": 2, "labels": seg["labels"]}).status_code == 409
    job = _wait_job(api, out["jobs"][0]["id"])
    assert job["state"] == "succeeded", job
    layers = api.get(f"/sessions/{sid}").json()["layers"]
    assert [(x["layer"], x["state"]) for x in layers] == [(0, "ready"), (1, "approved")]
    ch = api.get(f"/sessions/{sid}/character").json()
    assert (
        ch["kind"] == "character"
        and ch["id"] == job["artifact_id"]
        and {"character.json", "body.npz", "body.ply", "layer_1.npz", "layer_1_tshirt.ply"}
        <= {f["path"] for f in ch["files"]}
    )
    assert ch["meta"]["layers"] == [{"index": 1, "type": "tshirt", "artifact_id": STATE["v2"]["id"]}]
    from pipeline.formats.character import FORMAT_KIND

    doc = api.get(f"/artifacts/{ch['id']}/files/character.json").json()  # the layer keeps its skin weights
    assert doc["kind"] == FORMAT_KIND and [(L["type"], L["skinned"]) for L in doc["layers"]] == [("tshirt", True)]
    r = api.get(f"/artifacts/{ch['id']}/archive")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    ready = api.get("/events/log", params={"session_id": sid, "type": "character.ready"}).json()["items"]
    assert len(ready) == 1 and ready[0]["data"]["id"] == ch["id"]
    got = wait_for(lambda: [e for e in received if e["type"] == "character.ready"], 30, "the character.ready webhook")
    assert got[0]["data"]["id"] == ch["id"] and any(e["type"] == "scan.approved" for e in received)
    STATE["character"] = ch


def test_paths_from_requests_are_refused(station, api):
    """Traversal in the new artifacts' file routes and odd layer or session ids never reach the disk."""
    st, _ = station
    sid = STATE["sid"]
    for aid in (STATE["v2"]["id"], STATE["character"]["id"]):
        for name in (
            "../../../etc/passwd",
            "..%2f..%2fsecrets",
            "%2e%2e/%2e%2e/x",
            "/etc/passwd",
            "layer.json/../../x",
        ):
            r = httpx.get(f"{st.base}/artifacts/{aid}/files/{name}", headers=api.headers, timeout=10)
            assert r.status_code in (400, 404), (name, r.status_code)
            assert b"root:" not in r.content
    for path in (f"/sessions/{sid}/layers/..%2f..%2f/segmentation", f"/sessions/{sid}/layers/-1/segmentation", f"/sessions/{sid}/layers/1%2f..%2f0/clearance",
                 "/sessions/0/layers/1/segmentation", f"/sessions/{sid}/layers/99999/clearance"):  # fmt: skip
        r = httpx.get(f"{st.base}{path}", headers=api.headers, timeout=10)
        assert r.status_code in (404, 422), (path, r.status_code)
