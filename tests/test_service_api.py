"""The station service end to end: a real `station serve` (uvicorn on a loopback port, a real
SQLite file, the Huey SQLite queue, its embedded worker process, the virtual camera and the
simulated turntable on a pseudo-terminal), driven only through HTTP."""

from __future__ import annotations

import hashlib
import hmac
import http.server
import io
import json
import threading
import zipfile

import httpx
import numpy as np
import pytest

from station.bench.harness import FAST, serve_for_tests, wait_for

UPLOAD_LIMIT = 40 * 1024 * 1024


class _Receiver(http.server.BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["content-length"]))
        self.received.append((dict(self.headers), body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *a):
        pass


@pytest.fixture(scope="module")
def receiver():
    _Receiver.received = []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv, _Receiver.received
    srv.shutdown()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("station")
    settings = {**FAST, "data_dir": d / "data", "max_upload_bytes": UPLOAD_LIMIT}
    yield from serve_for_tests(settings, d)


def _role_token(api, role: str) -> str:
    r = api.post("/tokens", json={"name": f"a {role}", "role": role})
    assert r.status_code == 201, r.text
    return r.json()["token"]


def _wait_scan(api, scan_id: int, timeout: float = 300.0) -> dict:
    def done():
        s = api.get(f"/scans/{scan_id}").json()
        return s if s["state"] in ("ready", "in_review", "failed") else None

    return wait_for(done, timeout, f"scan {scan_id} to finish")


def test_tokens_roles_and_the_audit_log(station, api):
    """No token, a malformed, an unknown or a revoked token: 401 with WWW-Authenticate; every role
    reads; only operators (and admins) run sessions, only admins manage webhooks and tokens (403
    otherwise, naming the roles); refusals are audited."""
    st, _ = station
    with httpx.Client(base_url=st.base, timeout=10) as anon:
        r = anon.get("/sessions")
        assert (
            r.status_code == 401
            and r.headers["www-authenticate"].startswith("Bearer")
            and "missing bearer token" in r.json()["detail"]
        )
        assert anon.get("/sessions", headers={"Authorization": "Bearer nonsense"}).status_code == 401
        assert (
            anon.get("/sessions", headers={"Authorization": "Bearer lsk_AAAAAAAA_" + "B" * 32}).json()["detail"]
            == "unknown token"
        )
        assert anon.get("/health").status_code == 200  # the only open route
        assert anon.delete("/sessions/1").status_code == 401
    asset, reviewer, operator = _role_token(api, "asset"), _role_token(api, "reviewer"), _role_token(api, "operator")
    hook = {"url": "http://127.0.0.1:9/none", "event_types": ["scan.ready"]}
    with st.client(asset) as a, st.client(reviewer) as rv, st.client(operator) as o:
        for c in (a, rv, o):
            assert c.get("/sessions").status_code == 200 and c.get("/jobs").status_code == 200
        r = a.post("/sessions", json={"name": "x"})
        assert (
            r.status_code == 403
            and r.json()["detail"] == "this needs the operator or admin role; token 'a asset' has asset"
        )
        assert rv.post("/sessions", json={"name": "x"}).status_code == 403
        assert o.post("/webhooks", json=hook).status_code == 403
        assert a.post("/webhooks", json=hook).status_code == 403  # an asset system asks an admin
        w = api.post("/webhooks", json=hook)
        assert w.status_code == 201, w.text
        assert a.delete(f"/webhooks/{w.json()['id']}").status_code == 403
        assert api.delete(f"/webhooks/{w.json()['id']}").status_code == 200
        assert o.post("/tokens", json={"name": "y", "role": "admin"}).status_code == 403
        assert o.get("/audit").status_code == 403
        assert o.post("/sessions", json={"name": "by an operator"}).status_code == 201
        ids = [t["id"] for t in api.get("/tokens").json()["items"] if t["name"] == "a asset"]
        assert api.delete(f"/tokens/{ids[0]}").status_code == 200
        r = a.get("/sessions")
        assert r.status_code == 401 and "revoked" in r.json()["detail"]
    audit = api.get("/audit", params={"limit": 100}).json()["items"]
    refused = {(a["action"], a["target"], a["status"]) for a in audit}
    assert ("POST", "/api/v1/sessions", 403) in refused
    assert ("GET", "/api/v1/sessions", 401) in refused
    assert ("DELETE", "/api/v1/sessions/1", 401) in refused
    assert any(a["action"] == "DELETE" and a["status"] == 200 and a["actor"].startswith("test (token") for a in audit)


def test_a_session_through_the_api(station, api, receiver, tmp_path):
    """Create a session, capture it naked and in one garment through the booth, follow the events
    live, and download the fused meshes (whole and by range) and the rotation; re-running a scan
    gives the same artifact version; webhooks receive the events, signed."""
    st, _ = station
    srv, received = receiver
    r = api.post("/webhooks", json={"url": f"http://127.0.0.1:{srv.server_address[1]}/hook", "event_types": ["scan."]})
    assert r.status_code == 201, r.text
    hook_secret = r.json()["secret"]

    s = api.post("/sessions", json={"name": "subject 1", "garments": ["tshirt"]})
    assert s.status_code == 201, s.text
    sid = s.json()["id"]
    assert api.post("/sessions", json={"name": "bad", "garments": ["cape"]}).status_code == 422

    # Follow the session's events while it is captured.
    seen: list[dict] = []
    after = api.get("/events/log", params={"limit": 1}).json()["items"]
    start = after[0]["id"] if after else 0

    def follow():
        with httpx.Client(base_url=st.base, timeout=None) as c:
            with c.stream(
                "GET",
                "/events",
                params={
                    "session_id": sid,
                    "after": start,
                    "max_seconds": 240,
                    "access_token": api.headers["authorization"].split()[1],
                },
            ) as resp:
                for line in resp.iter_lines():
                    if line.startswith("data: "):
                        ev = json.loads(line[6:])
                        seen.append(ev)
                        if ev["type"] == "scan.in_review" and ev["data"]["layer"] == 1:
                            return

    follower = threading.Thread(target=follow, daemon=True)
    follower.start()

    # Layers come in order, and one capture at a time.
    r = api.post(f"/sessions/{sid}/captures", json={"layer": 1})
    assert r.status_code == 409 and "capture layer 0 first" in r.json()["detail"]
    r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
    assert r.status_code == 202, r.text
    scan0 = r.json()["scan"]
    assert scan0["state"] == "capturing" and scan0["version"] == 1
    busy = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
    assert busy.status_code == 409 and "is running" in busy.json()["detail"]
    dev = api.get("/devices").json()
    assert dev["busy"] and dev["current"]["scan_id"] == scan0["id"]

    scan0 = _wait_scan(api, scan0["id"])
    assert scan0["state"] == "ready", scan0
    r = api.post(f"/sessions/{sid}/captures", json={"layer": 1})
    assert r.status_code == 202, r.text
    scan1 = _wait_scan(api, r.json()["scan"]["id"])
    # A garment layer is extracted, then waits for its review (tests/test_service_review.py).
    assert scan1["state"] == "in_review" and scan1["garment"] == "tshirt", scan1
    follower.join(timeout=30)

    # The events came live, in order, with the capture's progress.
    types = [e["type"] for e in seen]
    assert (
        types.index("scan.capturing")
        < types.index("scan.processing")
        < types.index("scan.ready")
        < types.index("scan.in_review")
    )
    # ... and each scan's steps while it was processing.
    for scan, last in ((scan0, "fitted"), (scan1, "extracted")):
        steps = [
            e["type"]
            for e in seen
            if e["type"] in ("scan.captured", "scan.fused", "scan.fitted", "scan.extracted")
            and e["data"]["id"] == scan["id"]
        ]
        assert steps == ["scan.captured", "scan.fused", f"scan.{last}"] and scan["step"] == last, (steps, scan)
    for scan_id in (scan0["id"], scan1["id"]):
        progress = [
            e["data"]["fraction"] for e in seen if e["type"] == "capture.progress" and e["data"]["scan_id"] == scan_id
        ]
        assert progress and progress == sorted(progress) and progress[-1] == 1.0
    assert any(e["type"] == "job.progress" and e["data"]["kind"] == "fuse" for e in seen)
    # The booth fused each rotation while capturing it (station.live_fusion): the fuse job is the
    # booth's, and the Scan says how many frames went in during the turn.
    for scan_id in (scan0["id"], scan1["id"]):
        (fuse,) = api.get("/jobs", params={"scan_id": scan_id, "kind": "fuse"}).json()["items"]
        assert fuse["state"] == "succeeded" and "fused live" in fuse["message"], fuse
        scan_art = api.get(f"/artifacts/{fuse['artifact_id']}").json()
        live = scan_art["meta"]["live"]
        # Provisional angles (from the reports as they came) within 0.5 degree of the final fit, and
        # the frames re-integrated exactly when they moved over 0.02 degree. (At FAST's 20x the
        # platter turns 600 degrees a second: 0.02 degree is 33 us of report timing; CI once saw
        # 0.029, re-integrated as it should be.)
        assert live["frames_fused_during_turn"] > 0 and live["provisional_angle_error_max_deg"] < 0.5, live
        assert live["reintegrated_for_angles"] == (live["provisional_angle_error_max_deg"] > 0.02), live
    assert [e["id"] for e in seen] == sorted(e["id"] for e in seen)

    # The session shows both layers with their rotation and scan.
    detail = api.get(f"/sessions/{sid}").json()
    assert [l["layer"] for l in detail["layers"]] == [0, 1]
    for layer in detail["layers"]:
        # The naked layer is also fitted and rigged; a garment layer's garment is extracted (and is what the review shows).
        want = {"rotation", "scan", "body"} if layer["layer"] == 0 else {"rotation", "scan", "garment", "segmentation"}
        assert (
            layer["state"] == ("ready" if layer["layer"] == 0 else "in_review") and set(layer["artifacts"]) == want
        ), layer
    body = detail["layers"][0]["artifacts"]["body"]
    assert body["meta"]["residuals"]["scan_to_model_mean_mm"] < 5.0, body["meta"]
    fit_doc = api.get(f"/artifacts/{body['id']}/files/fit.json").json()
    assert len(fit_doc["betas"]) == 15 and 1.4 < fit_doc["measurements"]["stature_mm"] / 1000 < 2.1
    glb = api.get(f"/artifacts/{body['id']}/files/rigged.glb")
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    mesh = detail["layers"][1]["artifacts"]["scan"]
    rotation = detail["layers"][1]["artifacts"]["rotation"]
    assert rotation["meta"]["stats"]["angle_span_deg"] > 355

    # Download the mesh: whole, then by ranges.
    r = api.get(f"/artifacts/{mesh['id']}/files/scan.ply")
    assert r.status_code == 200 and r.headers["accept-ranges"] == "bytes"
    ply = r.content
    import trimesh

    m = trimesh.load(io.BytesIO(ply), file_type="ply", process=False)
    assert len(m.vertices) == mesh["meta"]["vertices"] and len(m.vertices) > 3000
    assert 1.2 < np.ptp(m.vertices[:, 1]) < 2.2  # a standing person, metres, +Y up
    r = api.get(f"/artifacts/{mesh['id']}/files/scan.ply", headers={"Range": "bytes=100-199"})
    assert (
        r.status_code == 206 and r.content == ply[100:200] and r.headers["content-range"] == f"bytes 100-199/{len(ply)}"
    )
    r = api.get(f"/artifacts/{mesh['id']}/files/scan.ply", headers={"Range": "bytes=-64"})
    assert r.status_code == 206 and r.content == ply[-64:]
    assert (
        api.get(f"/artifacts/{mesh['id']}/files/scan.ply", headers={"Range": f"bytes={len(ply) + 10}-"}).status_code
        == 416
    )
    meta = api.get(f"/artifacts/{mesh['id']}/files/scan.json").json()
    assert meta["kind"] == "layerscan.scan" and meta["rotation"]["id"] == rotation["id"]
    by_addr = api.get(f"/sessions/{sid}/layers/1/artifacts/scan/latest").json()
    assert by_addr["id"] == mesh["id"] and {f["path"] for f in by_addr["files"]} == {"scan.ply", "scan.json"}
    assert api.get(f"/artifacts/by-hash/{mesh['content_hash']}").json()["items"][0]["id"] == mesh["id"]

    # The whole rotation as a zip, readable by the fusion's reader.
    r = api.get(f"/artifacts/{rotation['id']}/archive")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    z = zipfile.ZipFile(io.BytesIO(r.content))
    assert "manifest.json" in z.namelist() and len(z.namelist()) == rotation["file_count"]
    (tmp_path / "rotation.zip").write_bytes(r.content)

    # Re-running the scan: the same inputs give the same artifact, not a duplicate.
    before = api.get("/artifacts", params={"session_id": sid, "kind": "scan"}).json()["items"]
    r = api.post(f"/scans/{scan1['id']}/reprocess")
    assert r.status_code == 202 and sorted(j["kind"] for j in r.json()["jobs"]) == ["extract", "fuse"], r.text
    garment = detail["layers"][1]["artifacts"]["garment"]
    for planned in r.json()["jobs"]:
        job = wait_for(
            lambda: (j := api.get(f"/jobs/{planned['id']}").json())["state"] == "succeeded" and j, 60, "the re-run"
        )
        assert job["reused"] and job["artifact_id"] == (mesh["id"] if job["kind"] == "fuse" else garment["id"])
    after = api.get("/artifacts", params={"session_id": sid, "kind": "scan"}).json()["items"]
    assert [a["id"] for a in after] == [a["id"] for a in before]

    # Uploading the same rotation again as a new version of layer 1 reuses the fused scan too.
    r = api.post(
        f"/sessions/{sid}/rotations",
        params={"layer": 1},
        content=(tmp_path / "rotation.zip").read_bytes(),
        headers={"content-type": "application/zip"},
    )
    assert r.status_code == 201, r.text
    up = r.json()
    assert (
        up["scan"]["version"] == 2 and up["artifact"]["content_hash"] == rotation["content_hash"] and up["jobs"] == []
    )
    again = api.get(f"/scans/{up['scan']['id']}").json()
    assert again["state"] == "in_review" and again["artifacts"]["scan"]["id"] == mesh["id"]

    # A job cancelled while it is queued or running makes nothing, and its scan says so.
    other = api.post("/sessions", json={"name": "cancelled"}).json()["id"]
    r = api.post(f"/sessions/{other}/rotations", params={"layer": 0}, content=(tmp_path / "rotation.zip").read_bytes())
    assert r.status_code == 201 and len(r.json()["jobs"]) == 1, r.text
    fuse_id = r.json()["jobs"][0]["id"]
    assert api.post(f"/jobs/{fuse_id}/cancel").json()["state"] == "cancelled"
    assert api.post(f"/jobs/{fuse_id}/cancel").status_code == 409
    s_other = api.get(f"/scans/{r.json()['scan']['id']}").json()
    assert s_other["state"] == "failed" and s_other["failure_reason"].startswith("fuse cancelled by test")
    outcome = wait_for(
        lambda: next((w for w in ("aborted", "not claimed") if f"job {fuse_id}: {w}" in st.log()), None),
        60,
        "the worker to let go of the job",
    )
    assert outcome in ("aborted", "not claimed")
    assert api.get("/artifacts", params={"session_id": other, "kind": "scan"}).json()["items"] == []
    assert api.get(f"/jobs/{fuse_id}").json()["state"] == "cancelled"

    # Deleting that subject removes its rows; the rotation's folder is shared with this session's
    # identical rotation, so it stays, and this session's files still download.
    gone = api.delete(f"/sessions/{other}")
    assert (
        gone.status_code == 200 and gone.json()["folders_kept_shared"] == 1 and gone.json()["folders_removed"] == 0
    ), gone.text
    assert api.get(f"/sessions/{other}").status_code == 404 and api.get(f"/jobs/{fuse_id}").status_code == 404
    assert api.get("/events/log", params={"session_id": other}).json()["items"] == []
    assert api.get(f"/artifacts/{rotation['id']}/files/manifest.json").status_code == 200
    # The download is in the audit log (walked whole: lists, events and previews are audited too,
    # so a busy module has more than one page of it by now).
    downloads, cursor = [], None
    while True:
        page = api.get("/audit", params={"limit": 500, **({"cursor": cursor} if cursor else {})}).json()
        downloads += page["items"]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert any(
        a["action"] == "GET" and a["target"] == f"/api/v1/artifacts/{mesh['id']}/files/scan.ply" and a["status"] == 200
        for a in downloads
    )

    # Pagination walks every job once.
    ids, cursor = [], None
    while True:
        page = api.get("/jobs", params={"session_id": sid, "limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        ids += [j["id"] for j in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    all_ids = [j["id"] for j in api.get("/jobs", params={"session_id": sid, "limit": 500}).json()["items"]]
    assert ids == all_ids and len(ids) == len(set(ids)) >= 5

    # The webhook got the scan events, each signed with its secret.
    def got_ready():
        return [json.loads(b) for h, b in received if json.loads(b)["type"] in ("scan.ready", "scan.in_review")]

    wait_for(lambda: len(got_ready()) >= 2, 30, "webhook deliveries")
    for headers, body in received:
        h = {k.lower(): v for k, v in headers.items()}
        assert (
            h["x-layerscan-signature"] == "sha256=" + hmac.new(hook_secret.encode(), body, hashlib.sha256).hexdigest()
        )
        assert json.loads(body)["type"].startswith("scan.")


def _job_events(api, session_id: int) -> list[dict]:
    """Every job.* event of a session, oldest first."""
    out, cursor = [], None
    while True:
        page = api.get(
            "/events/log",
            params={"session_id": session_id, "type": "job.", "limit": 500, **({"cursor": cursor} if cursor else {})},
        ).json()
        out += page["items"]
        cursor = page["next_cursor"]
        if cursor is None:
            return sorted(out, key=lambda e: e["id"])


def test_fuse_and_fit_jobs_report_progress_with_an_estimate(station, api):
    """A layer-0 rotation uploaded (so a worker fuses it, then fits the body): each job's progress,
    as its events and its row in the API say while it runs, only moves forward and ends at 1.0,
    and the time left is there while it runs, counting down in the API between two reports."""
    rotations = [
        a for a in api.get("/artifacts", params={"kind": "rotation", "limit": 100}).json()["items"] if a["layer"] == 0
    ]
    if not rotations:  # this test alone: capture one first
        sid0 = api.post("/sessions", json={"name": "progress source"}).json()["id"]
        scan = api.post(f"/sessions/{sid0}/captures", json={"layer": 0}).json()["scan"]["id"]
        _wait_scan(api, scan)
        rotations = api.get("/artifacts", params={"kind": "rotation", "session_id": sid0}).json()["items"]
    archive = api.get(f"/artifacts/{rotations[0]['id']}/archive").content
    sid = api.post("/sessions", json={"name": "progress"}).json()["id"]
    r = api.post(
        f"/sessions/{sid}/rotations", params={"layer": 0}, content=archive, headers={"content-type": "application/zip"}
    )
    assert r.status_code == 201, r.text
    scan_id = r.json()["scan"]["id"]
    polled: dict[int, list[dict]] = {}

    def poll():
        for j in api.get("/jobs", params={"session_id": sid}).json()["items"]:
            polled.setdefault(j["id"], []).append(j)
        s = api.get(f"/scans/{scan_id}").json()
        return s if s["state"] in ("ready", "failed") else None

    assert wait_for(poll, 300, "the fuse and the fit", interval=0.2)["state"] == "ready"
    jobs = {j["kind"]: j for j in api.get("/jobs", params={"session_id": sid}).json()["items"]}
    assert set(jobs) == {"fuse", "fit"} and all(
        j["state"] == "succeeded" and j["progress"] == 1.0 for j in jobs.values()
    ), jobs
    ev = _job_events(api, sid)
    figures = {}
    for kind, job in jobs.items():
        mine = [e["data"] for e in ev if e["data"].get("job_id", e["data"].get("id")) == job["id"]]
        reports = [d for d in mine if "job_id" in d]  # job.progress: {job_id, progress, seconds_left, message}
        fractions = [
            d["progress"] for d in mine if "progress" in d and (d.get("state") in (None, "running", "succeeded"))
        ]
        assert len(reports) >= 3, (kind, mine)
        assert fractions == sorted(fractions) and fractions[-1] == 1.0, (kind, fractions)
        assert any(d["seconds_left"] is not None and d["seconds_left"] > 0 for d in reports), (kind, reports)
        assert all(d["seconds_left"] is None for d in reports[:1]), (
            kind,
            reports[:2],
        )  # no pace yet at the first report
        # The job's row while it ran: forward only, with the estimate once known; none once done.
        rows = [j for j in polled.get(job["id"], []) if j["state"] == "running"]
        assert [j["progress"] for j in rows] == sorted(j["progress"] for j in rows), (
            kind,
            [j["progress"] for j in rows],
        )
        assert any(j["seconds_left"] is not None for j in rows), (kind, rows[-3:])
        assert jobs[kind]["seconds_left"] is None
        figures[kind] = {"reports": len(reports), "with_estimate": sum(d["seconds_left"] is not None for d in reports),
                         "polled_running": len(rows)}  # fmt: skip
    print("job progress:", json.dumps(figures))


def test_uploads_are_limited_and_checked(station, api, tmp_path):
    """Over the size limit: 413, by Content-Length or while streaming; archives that would write
    outside, hold links, or are not rotations: 422 naming the problem; a rotation whose depth is
    corrupt fails its fusion for good (no retries), and the scan says why."""
    sid = api.post("/sessions", json={"name": "uploads"}).json()["id"]
    url = f"/sessions/{sid}/rotations"
    r = api.post(url, params={"layer": 0}, content=b"x" * (UPLOAD_LIMIT + 1))
    assert r.status_code == 413 and "at most" in r.json()["detail"]

    def chunks():
        for _ in range(UPLOAD_LIMIT // (1 << 20) + 2):
            yield b"\0" * (1 << 20)

    r = api.post(url, params={"layer": 0}, content=chunks())  # chunked: no Content-Length
    assert r.status_code == 413

    def zip_of(members: dict[str, bytes], symlink: str | None = None) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for name, data in members.items():
                z.writestr(name, data)
            if symlink:
                info = zipfile.ZipInfo(symlink)
                info.external_attr = 0o120777 << 16
                z.writestr(info, "/etc/passwd")
        return buf.getvalue()

    r = api.post(url, params={"layer": 0}, content=zip_of({"../../evil.txt": b"x"}))
    assert r.status_code == 422 and "unsafe archive member" in r.json()["detail"]
    r = api.post(url, params={"layer": 0}, content=zip_of({"/abs/evil.txt": b"x"}))
    assert r.status_code == 422
    r = api.post(url, params={"layer": 0}, content=zip_of({"a.txt": b"x"}, symlink="link"))
    assert r.status_code == 422 and "no links" in r.json()["detail"]
    r = api.post(url, params={"layer": 0}, content=b"not an archive at all")
    assert r.status_code == 422 and "neither a zip nor a tar" in r.json()["detail"]
    r = api.post(url, params={"layer": 0}, content=zip_of({"notes.txt": b"hello"}))
    assert r.status_code == 422 and "not a readable rotation" in r.json()["detail"]
    assert api.post(url, params={"layer": 3}, content=zip_of({"a": b"b"})).status_code == 409

    # A plain-folder rotation whose depth images are not PNGs: refused at once, naming the frame.
    intr = {
        "width": 64,
        "height": 48,
        "fx": 50,
        "fy": 50,
        "cx": 32,
        "cy": 24,
        "camera_to_turntable": np.eye(4).tolist(),
    }
    members = {
        "rot/intrinsics.json": json.dumps(intr).encode(),
        "rot/angles.csv": "".join(f"depth/{i:03d}.png,{i * 10}\n" for i in range(12)).encode(),
    }
    r = api.post(
        url,
        params={"layer": 0},
        content=zip_of(members | {f"rot/depth/{i:03d}.png": b"this is not a png" for i in range(12)}),
    )
    assert r.status_code == 422 and "frame 0: depth image depth/000.png is not a PNG" in r.json()["detail"], r.text
    # One whose depth PNGs have a right header but are cut short after it (what a header check
    # cannot see): accepted, then the fusion fails for good, and the scan says why.
    import cv2

    cut = cv2.imencode(".png", np.zeros((48, 64), np.uint16))[1].tobytes()[:40]
    members |= {f"rot/depth/{i:03d}.png": cut for i in range(12)}
    r = api.post(url, params={"layer": 0}, content=zip_of(members))
    assert r.status_code == 201, r.text
    job_id = r.json()["jobs"][0]["id"]
    job = wait_for(
        lambda: (j := api.get(f"/jobs/{job_id}").json())["state"] in ("failed", "succeeded") and j,
        60,
        "the fusion of a corrupt rotation",
    )
    assert job["state"] == "failed" and job["attempts"] == 1 and "cannot work on these inputs" in job["message"]
    scan = api.get(f"/scans/{r.json()['scan']['id']}").json()
    assert scan["state"] == "failed" and "depth" in scan["failure_reason"] and "rotation" in scan["failure_reason"]
    assert api.post(f"/jobs/{job_id}/cancel").status_code == 409  # failed already
    r2 = api.post(f"/jobs/{job_id}/retry")  # an operator insists: fresh attempts, same verdict
    assert r2.status_code == 202 and r2.json()["state"] == "queued" and r2.json()["attempts"] == 0
    again = wait_for(
        lambda: (j := api.get(f"/jobs/{job_id}").json())["state"] == "failed" and j["attempts"] == 1 and j,
        60,
        "the retried job",
    )
    assert (
        "cannot work on these inputs" in again["message"]
        and api.get(f"/scans/{scan['id']}").json()["state"] == "failed"
    )
    # nothing of it escaped into the store or beside it
    assert not list((station[0].settings["data_dir"]).glob("**/evil.txt"))

    # Deleting the subject removes its rotation from the disk.
    rot = api.get("/artifacts", params={"session_id": sid, "kind": "rotation"}).json()["items"][0]
    folder = station[0].settings["data_dir"] / "artifacts" / "rotation" / rot["content_hash"][:2] / rot["content_hash"]
    assert folder.is_dir()
    r = api.delete(f"/sessions/{sid}")
    assert r.status_code == 200 and r.json() == {
        "deleted": sid,
        "artifacts": 1,
        "folders_removed": 1,
        "folders_kept_shared": 0,
    }
    assert not folder.exists() and api.get(f"/artifacts/{rot['id']}").status_code == 404
    assert api.delete(f"/sessions/{sid}").status_code == 404


def test_paths_from_requests_never_leave_the_artifact(station, api):
    """Traversal in every spelling is refused (400) or not found (404); never a file outside."""
    st, token = station
    sid = api.post("/sessions", json={"name": "paths"}).json()["id"]
    intr = {"width": 8, "height": 8, "fx": 5, "fy": 5, "cx": 4, "cy": 4, "camera_to_turntable": np.eye(4).tolist()}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("intrinsics.json", json.dumps(intr))
        z.writestr("angles.csv", "".join(f"depth/{i:03d}.png,{i * 30}\n" for i in range(12)))
        import cv2

        for i in range(12):
            z.writestr(
                f"depth/{i:03d}.png", cv2.imencode(".png", np.zeros((8, 8), np.uint16))[1].tobytes()[:40]
            )  # a header, cut short
    r = api.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=buf.getvalue())
    assert r.status_code == 201, r.text
    aid = r.json()["artifact"]["id"]
    first = api.get(f"/artifacts/{aid}").json()["files"][0]["path"]
    import http.client
    import urllib.parse

    port = urllib.parse.urlsplit(st.base).port
    attempts = [
        "../../station.db",
        "..%2F..%2Fstation.db",
        "%2e%2e/%2e%2e/station.db",
        "..%5C..%5Cstation.db",
        "%2Fetc%2Fpasswd",
        "scan.ply%00.json",
        ".hidden",
        "a/../../scan.ply",
        "....//....//station.db",
        "../../../../../../etc/passwd",
        "..%252F..%252Fstation.db",
        "%c0%ae%c0%ae/station.db",
    ]
    for name in attempts:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request(
            "GET", f"/api/v1/artifacts/{aid}/files/{name}", headers={"Authorization": f"Bearer {token}"}
        )  # sent as written
        r = conn.getresponse()
        body = r.read()
        conn.close()
        assert r.status in (400, 404), (name, r.status, body[:200])
        assert b"SQLite format" not in body and b"root:" not in body
    assert api.get(f"/artifacts/{aid}/files/{first}").status_code == 200


def test_calibration_upload_and_validation(api):
    doc = {"kind": "layerscan.axis_calibration", "direction": [0.0, -1.0, 0.0], "centre_m": [0.0, 0.3, 1.7], "residual_mm": 0.7, "views": 13,
           "angles_deg": [float(a) for a in range(0, 130, 10)]}  # fmt: skip
    r = api.post("/calibrations", json=doc)
    assert r.status_code == 201, r.text
    cur = api.get("/calibrations/current").json()
    assert cur["id"] == r.json()["id"] and cur["active"] and cur["doc"]["residual_mm"] == 0.7
    assert api.post("/calibrations", json={**doc, "kind": "something else"}).status_code == 422
    assert api.post("/calibrations", json={**doc, "views": 1}).status_code == 422


def test_calibration_run_on_the_booth(api):
    """The virtual ChArUco board on the simulated platter: the axis comes out within a degree of
    the virtual rig's and becomes the active calibration."""
    r = api.post("/calibrations/run")
    assert r.status_code == 202, r.text
    jid = r.json()["job"]["id"]
    assert api.post("/calibrations/run").status_code == 409  # the booth is busy
    job = wait_for(
        lambda: (j := api.get(f"/jobs/{jid}").json())["state"] in ("succeeded", "failed") and j, 120, "the calibration"
    )
    assert job["state"] == "succeeded", job
    cur = api.get("/calibrations/current").json()
    assert cur["id"] == job["params"]["calibration_id"] and cur["source"] == "run" and cur["views"] >= 10
    import numpy as np

    from drivers.camera.virtual import default_rig

    _, pose = default_rig()
    truth = pose[:3, :3].T @ np.array([0.0, 1.0, 0.0])  # the turntable axis in the camera frame
    d = np.asarray(cur["doc"]["direction"], dtype=float)
    assert np.degrees(np.arccos(np.clip(d @ truth / np.linalg.norm(d), -1, 1))) < 0.5
