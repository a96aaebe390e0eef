"""The station under attack (issue 20), on a real `station serve` over loopback, on SQLite and (where
the local server runs) PostgreSQL: every hole and every server error the issue lists, each test
saying what it tried.  No devices and no worker: nothing here needs the booth."""

from __future__ import annotations

import functools
import io
import json
import re
import socket
import threading
import time
import zipfile
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest

from station.bench.harness import FAST, StationProcess, admin_token, drop_postgres, free_port, postgres_url, wait_for

MAX_UPLOAD = 40 * 1024 * 1024
MAX_UNPACKED = 20 * 1024 * 1024
RECEIVERS = [
    free_port() for _ in range(4)
]  # webhook receivers listen on the first three (allowed by port); nothing on the fourth


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def station(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"security-{request.param}")
    url = None
    if request.param == "postgres":
        url = postgres_url()
        if url is None:
            pytest.skip("no PostgreSQL server on 127.0.0.1:5432")
    settings = {
        **FAST, "data_dir": d / "data", "devices": False, "embedded_worker": False, "database_url": url,
        "max_upload_bytes": MAX_UPLOAD, "max_unpacked_bytes": MAX_UNPACKED, "max_concurrent_uploads": 1, "audit_window_seconds": 4.0,
        "webhook_allow": json.dumps([f"127.0.0.1:{p}" for p in RECEIVERS]), "webhook_timeout": 2.0,
    }  # fmt: skip
    token = admin_token(settings)
    st = StationProcess(settings, d / "station.log").start()
    st.backend = request.param
    yield st, token
    code = st.stop()
    log = st.log()
    if url:
        drop_postgres(url)
    assert code == 0, log[-3000:]
    assert "Traceback" not in log and " 500 " not in log, log[-5000:]


@pytest.fixture(scope="module")
def api(station):
    st, token = station
    with st.client(token) as c:
        yield c


def _role(api, role: str) -> str:
    r = api.post("/tokens", json={"name": f"a {role}", "role": role})
    assert r.status_code == 201, r.text
    return r.json()["token"]


def _raw(st, request: bytes, timeout: float = 10.0) -> bytes:
    """Send bytes as written; what came back within ``timeout`` (the head of the answer)."""
    port = int(st.base.split(":")[2].split("/")[0])
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(request)
        s.settimeout(timeout)
        out = b""
        try:
            while True:
                head, sep, body = out.partition(b"\r\n\r\n")
                if sep:
                    length = next(
                        (
                            int(x.split(b":")[1])
                            for x in head.lower().split(b"\r\n")
                            if x.startswith(b"content-length:")
                        ),
                        0,
                    )
                    if len(body) >= length:
                        break
                chunk = s.recv(65536)
                if not chunk:
                    break
                out += chunk
        except TimeoutError:
            pass
        return out


def _png16(w: int, h: int) -> bytes:
    import cv2

    return cv2.imencode(".png", np.zeros((h, w), np.uint16))[1].tobytes()


def _rotation_zip(intr: dict | None = None, depth=None, manifest: dict | None = None, n: int = 12) -> bytes:
    """A plain-folder rotation (or one with ``manifest``) as a zip."""
    intr = intr or {
        "width": 8,
        "height": 8,
        "fx": 5,
        "fy": 5,
        "cx": 4,
        "cy": 4,
        "camera_to_turntable": np.eye(4).tolist(),
    }
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        if manifest is not None:
            z.writestr("manifest.json", json.dumps(manifest))
        else:
            z.writestr("intrinsics.json", json.dumps(intr) if isinstance(intr, dict) else intr)
            z.writestr("angles.csv", "".join(f"depth/{i:03d}.png,{i * 30}\n" for i in range(n)))
        for i in range(n):
            z.writestr(f"depth/{i:03d}.png", _png16(8, 8) if depth is None else depth)
    return buf.getvalue()


# --- (5) limits before the body is read; refusals aggregated in the audit log --------------------


def test_bodies_are_refused_before_they_are_read(station, api):
    """A 200 MB body declared without a token is answered 401 before a byte of it is sent; with a
    token but over the limit, 413 at once; a chunked body over max_body_bytes is cut off (413)."""
    st, token = station
    head = b"POST /api/v1/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 209715200\r\n"
    t = time.monotonic()
    got = _raw(st, head + b"\r\n")
    assert got.startswith(b"HTTP/1.1 401"), got[:200]
    got = _raw(st, head + f"Authorization: Bearer {token}\r\n\r\n".encode())
    assert got.startswith(b"HTTP/1.1 413") and time.monotonic() - t < 10, got[:300]
    got = _raw(
        st,
        b"POST /api/v1/sessions/1/rotations?layer=0 HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 209715200\r\n"
        + f"Authorization: Bearer {token}\r\n\r\n".encode(),
    )
    assert got.startswith(b"HTTP/1.1 413") and b"max_upload_bytes" in got, got[:300]

    def chunks():
        for _ in range(10):
            yield b" " * (1 << 20)

    r = api.post("/sessions", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.json()["detail"]
    me = api.get("/me")
    assert me.status_code == 200
    # every answer, refusals included, says: no sniffing, no framing, no referrer
    for r in (me, r, httpx.get(st.base.rsplit("/api/v1", 1)[0] + "/", timeout=10)):
        assert (
            r.headers["x-content-type-options"] == "nosniff"
            and r.headers["x-frame-options"] == "DENY"
            and r.headers["referrer-policy"] == "no-referrer"
        )


# --- DNS rebinding: the Host header ------------------------------------------------------------


def test_a_loopback_station_answers_only_to_loopback_names(station):
    """DNS rebinding: a page on evil.example whose name its owner made resolve to 127.0.0.1 sends
    ``Host: evil.example`` (with the port or without) to the station from the operator's browser.
    A station on loopback refuses every such name -- also ones that look local (127.0.0.1.evil.example,
    localhost.evil.example, 0x7f000001) or a LAN address -- with 421 and the setting that allows a
    name, on the API (with a valid token too: the check comes first) and on the console's pages; a
    request without a Host header is 400; localhost, 127.0.0.x and [::1], any case, with a port or
    a trailing dot, are answered."""
    st, token = station
    port = int(st.base.split(":")[2].split("/")[0])
    wrong = []
    for host in (
        "evil.example",
        f"evil.example:{port}",
        "127.0.0.1.evil.example",
        "localhost.evil.example",
        "0x7f000001",
        "192.168.1.20",
        "[fd00::1]:80",
        "",
    ):
        for target, auth in (
            ("/api/v1/health", ""),
            ("/api/v1/sessions", f"Authorization: Bearer {token}\r\n"),
            ("/", ""),
        ):
            got = _raw(st, f"GET {target} HTTP/1.1\r\nHost: {host}\r\n{auth}\r\n".encode())
            if not (got.startswith(b"HTTP/1.1 421") and b"allowed_hosts" in got):
                wrong.append((host, target, got[:200]))
    assert not wrong, wrong
    got = _raw(st, b"GET /api/v1/health HTTP/1.0\r\n\r\n")
    assert got.startswith(b"HTTP/1.1 400") and b"Host header" in got, got[:200]
    for host in (f"localhost:{port}", "LocalHost", "localhost.", f"127.0.0.1:{port}", "127.0.0.2", f"[::1]:{port}"):
        got = _raw(st, f"GET /api/v1/health HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        assert got.startswith(b"HTTP/1.1 200"), (host, got[:200])
    got = _raw(
        st,
        f"GET /api/v1/sessions?limit=1 HTTP/1.1\r\nHost: localhost:{port}\r\nAuthorization: Bearer {token}\r\n\r\n".encode(),
    )
    assert got.startswith(b"HTTP/1.1 200"), got[:200]


def test_allowed_hosts_setting_names_the_other_hosts():
    """The allow-list: entries normalised (case, trailing dot, brackets) and checked (a URL or a
    port is refused, naming the setting); a listed name and subdomains of a *. entry are answered
    (not the bare domain, not a longer name that only ends alike); a station listening on all
    addresses answers any name with no list, and only loopback and listed names with one; * turns
    the check off."""
    from station.service.api.gate import HostCheck
    from station.service.settings import load_settings

    s = load_settings(allowed_hosts=["Booth.Studio.example.", "*.scan.example", "[fd00::5]"])
    assert s.allowed_hosts == ["booth.studio.example", "*.scan.example", "fd00::5"]
    for bad in ("http://booth.example", "booth.example:8470", "a b", "", ".example"):
        with pytest.raises(ValueError, match="allowed_hosts"):
            load_settings(allowed_hosts=[bad])
    check = HostCheck("127.0.0.1", s.allowed_hosts)
    answered = [
        b"booth.studio.example:8470",
        b"BOOTH.studio.example",
        b"a.scan.example",
        b"x.y.scan.example:1",
        b"[fd00::5]:8470",
        b"localhost",
        b"127.3.4.5:9",
    ]
    refused = [
        b"scan.example",
        b"evilscan.example",
        b"booth.studio.example.evil",
        b"fd00::6",
        b"studio.example",
        b"[::2]",
    ]
    assert [h for h in answered if check.refusal(h) is not None] == []
    assert [h for h in refused if (check.refusal(h) or (0,))[0] != 421] == []
    assert check.refusal(None)[0] == 400
    assert HostCheck("0.0.0.0", []).refusal(b"anything.example") is None
    listed = HostCheck("0.0.0.0", ["booth.studio.example"])
    assert (
        listed.refusal(b"anything.example")[0] == 421
        and listed.refusal(b"booth.studio.example") is None
        and listed.refusal(b"127.0.0.1:8470") is None
    )
    assert (
        HostCheck("::1", []).refusal(b"evil.example")[0] == 421
        and HostCheck("localhost", []).refusal(b"evil.example")[0] == 421
    )
    assert HostCheck("127.0.0.1", load_settings(allowed_hosts=["*"]).allowed_hosts).refusal(b"evil.example") is None


def test_refusals_are_aggregated_and_audit_writes_stay_off_the_request_path(station, api):
    """300 requests with a made-up token from one client make a couple of audit rows (the first,
    then one with the count), not 300; an operator's PATCH meanwhile is answered and audited."""
    st, _ = station
    sid = api.post("/sessions", json={"name": "audit subject"}).json()["id"]
    operator = _role(api, "operator")
    bad = {"Authorization": "Bearer lsk_ZZZZZZZZ_" + "Q" * 32}
    flood_done = threading.Event()

    def flood():
        with httpx.Client(base_url=st.base, headers=bad, timeout=30) as c:
            for _ in range(300):
                assert c.get(f"/sessions/{sid}").status_code == 401
        flood_done.set()

    th = threading.Thread(target=flood)
    th.start()
    with st.client(operator) as o:
        r = o.patch(f"/sessions/{sid}", json={"notes": "patched during a flood of refusals"})
        assert r.status_code == 200, r.text
    th.join(120)
    assert flood_done.is_set()

    def rows():
        items = api.get("/audit", params={"actor": "anonymous", "limit": 500}).json()["items"]
        mine = [a for a in items if a["target"] == f"/api/v1/sessions/{sid}" and a["status"] == 401]
        return (
            mine if sum(a["detail"].get("repeats", 1) for a in mine) == 300 else None
        )  # a row with repeats counts them

    mine = wait_for(rows, 30, "the refusals' count in the audit log")
    assert len(mine) <= 8, mine  # per 4 s window: the first row, then one with the count
    patched = [
        a
        for a in api.get("/audit", params={"limit": 500}).json()["items"]
        if a["action"] == "PATCH" and a["target"] == f"/api/v1/sessions/{sid}"
    ]
    assert patched and patched[0]["status"] == 200 and patched[0]["actor"].startswith("a operator")


def test_the_audit_log_records_the_peer_and_never_a_token(station, api):
    """X-Forwarded-For from loopback is not believed (no proxy is configured): the audit log has
    the peer's address.  A wrong access_token (and a right one) are stored masked, never verbatim;
    reads of lists, previews and the event stream are audited."""
    st, token = station
    wrong = "lsk_ABCDEFGH_" + "w" * 32
    with httpx.Client(base_url=st.base, timeout=10) as c:
        assert (
            c.get(
                "/events", params={"access_token": wrong, "max_seconds": 0.2}, headers={"X-Forwarded-For": "6.6.6.6"}
            ).status_code
            == 401
        )
        with c.stream("GET", "/events", params={"access_token": token, "max_seconds": 0.3}) as r:
            assert r.status_code == 200
            r.read()
    assert api.get("/sessions", params={"limit": 3}).status_code == 200
    assert api.get("/devices/preview/depth").status_code in (204, 503)
    items = api.get("/audit", params={"limit": 200}).json()["items"]
    text = json.dumps(items)
    assert wrong not in text and token not in text and "w" * 32 not in text and token.split("_")[2] not in text
    ev = [a for a in items if a["target"] == "/api/v1/events"]
    assert {a["status"] for a in ev} >= {200, 401}
    assert all(a["client"].startswith("127.0.0.1:") and "6.6.6.6" not in json.dumps(a) for a in ev)
    assert any("access_token=lsk_ABCDEFGH***" in a["detail"].get("query", "") for a in ev)
    targets = {a["target"] for a in items}
    assert {"/api/v1/sessions", "/api/v1/devices/preview/depth"} <= targets
    # % and _ in the actor filter are letters, not wildcards
    assert api.get("/audit", params={"actor": "%"}).json()["items"] == []
    assert api.get("/audit", params={"actor": "_"}).json()["items"] == []


# --- (3) (4) (7) webhooks ------------------------------------------------------------------------


HOSTILE_TARGETS = [
    "http://127.0.0.1:9/x", "http://localhost:8470/", "http://LOCALHOST./", "http://0x7f000001/", "http://2130706433/", "http://0177.0.0.1/",
    "http://127.1/", "http://[::1]/", "http://[::ffff:127.0.0.1]/", "http://0.0.0.0/", "http://10.0.0.1/", "http://172.16.0.1/",
    "http://192.168.1.1/", "http://100.64.0.1/", "http://169.254.169.254/latest/meta-data/", "http://metadata.google.internal/",
    "http://metadata/", "http://instance-data/", "http://db.internal/", "http://printer.local/", "http://[fe80::1]/", "http://224.0.0.1/",
    "file:///etc/passwd", "gopher://127.0.0.1/", f"http://127.0.0.1:{RECEIVERS[0] + 1 if RECEIVERS[0] < 65535 else 1}/",
]  # fmt: skip


def test_webhook_targets_follow_the_policy_and_only_admins_register(station, api):
    """Every internal target, however spelt, is refused (422) unless webhook_allow names it; the
    asset role may neither register webhooks nor list their URLs; URLs are shown with their
    password and query values masked."""
    st, _ = station
    refused = []
    for url in HOSTILE_TARGETS:
        r = api.post("/webhooks", json={"url": url})
        if r.status_code != 422:
            refused.append((url, r.status_code, r.text[:200]))
    assert not refused, refused
    asset = _role(api, "asset")
    with st.client(asset) as a:
        assert a.post("/webhooks", json={"url": f"http://127.0.0.1:{RECEIVERS[0]}/"}).status_code == 403
        assert a.get("/webhooks").status_code == 403
    r = api.post(
        "/webhooks",
        json={"url": f"http://studio:s3cret@127.0.0.1:{RECEIVERS[0]}/hook?key=abc", "event_types": ["nothing."]},
    )
    assert r.status_code == 201, r.text
    assert r.json()["url"] == f"http://studio:***@127.0.0.1:{RECEIVERS[0]}/hook?key=***"
    listed = json.dumps(api.get("/webhooks").json())
    assert "s3cret" not in listed and "abc" not in listed
    assert api.delete(f"/webhooks/{r.json()['id']}").status_code == 200


class _Receivers:
    """A receiver that answers 204, one that accepts connections and never answers, one that
    answers 500; a closed port is the fourth target."""

    def __init__(self):
        import http.server

        got = self.got = []
        raw = self.raw = []  # (headers, body) as they came

        class Ok(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["content-length"]))
                raw.append(({k.lower(): v for k, v in self.headers.items()}, body))
                got.append((time.monotonic(), json.loads(body)))
                self.send_response(204)
                self.end_headers()

            def log_message(self, *a):
                pass

        class Fail(Ok):
            def do_POST(self):
                self.rfile.read(int(self.headers["content-length"]))
                self.send_response(500)
                self.end_headers()

        self.ok = http.server.ThreadingHTTPServer(("127.0.0.1", RECEIVERS[0]), Ok)
        self.fail = http.server.ThreadingHTTPServer(("127.0.0.1", RECEIVERS[2]), Fail)
        self.hole = socket.socket()
        self.hole.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.hole.bind(("127.0.0.1", RECEIVERS[1]))
        self.hole.listen(64)  # accepted by the kernel, never read or answered
        for srv in (self.ok, self.fail):
            threading.Thread(target=srv.serve_forever, daemon=True).start()

    def close(self):
        self.ok.shutdown()
        self.fail.shutdown()
        self.hole.close()


def test_a_dead_receiver_delays_no_other_and_failures_look_alike(station, api):
    """With a receiver that never answers registered first, a healthy one still gets each event
    within seconds (each target has its own queue; 2 s time-outs); a refused connection, a
    time-out and an HTTP 500 are reported to the API the same way (no port scanning)."""
    st, _ = station
    rx = _Receivers()
    try:
        closed = free_port()
        hooks = {}
        for name, port in (
            ("hole", RECEIVERS[1]),
            ("fail", RECEIVERS[2]),
            ("refused", RECEIVERS[3]),
            ("ok", RECEIVERS[0]),
        ):
            r = api.post("/webhooks", json={"url": f"http://127.0.0.1:{port}/hook", "event_types": ["session.created"]})
            assert r.status_code == 201, r.text
            hooks[name] = r.json()["id"]
        # A closed port is refused by the policy unless allowed: the same answer as an internal target.
        assert api.post("/webhooks", json={"url": f"http://127.0.0.1:{closed}/hook"}).status_code == 422
        sent = {}
        for i in range(6):
            name = f"webhook subject {st.backend} {i}"
            sent[name] = time.monotonic()
            assert api.post("/sessions", json={"name": name}).status_code == 201
            time.sleep(0.3)
        wait_for(lambda: {e["data"]["name"] for _, e in rx.got} >= set(sent), 20, "the healthy receiver's deliveries")
        lag = max(t - sent[e["data"]["name"]] for t, e in rx.got if e["data"]["name"] in sent)
        assert lag < 10.0, lag  # serialised behind a 2 s time-out per delivery it would be 12 s and more

        def tried(wid):
            items = api.get(f"/webhooks/{wid}/deliveries").json()["items"]
            return items if items and all(d["attempts"] >= 1 for d in items[-1:]) else None

        seen = [
            [d for d in wait_for(lambda w=hooks[k]: tried(w), 30, f"a try at the {k} receiver") if d["attempts"]][0]
            for k in ("hole", "fail", "refused")
        ]
        assert [d["last_status"] for d in seen] == [None, None, None], seen
        assert len({d["last_error"] for d in seen}) == 1, (
            seen
        )  # a time-out, an HTTP 500 and a refused connection look alike
        assert not any(w in seen[0]["last_error"] for w in ("500", "Timeout", "refused", "Connect")), seen
    finally:
        for wid in hooks.values():
            api.delete(f"/webhooks/{wid}")
        rx.close()


def _stored_secrets(st) -> dict[int, str]:
    """The webhooks' secret column as the database holds it."""
    import sqlalchemy as sa

    from station.service.db import Database
    from station.service.settings import load_settings

    db = Database(
        load_settings(
            data_dir=st.settings["data_dir"], database_url=st.settings.get("database_url")
        ).resolved_database_url
    )
    try:
        with db.read() as s:
            return dict(s.execute(sa.text("SELECT id, secret FROM webhooks")).all())
    finally:
        db.dispose()


def test_webhook_secrets_are_sealed_and_shown_only_at_registration(station, api):
    """A webhook registered with a known secret: the registration's answer has it and nothing after
    does (the list, its deliveries, /system, the audit log, its deletion's answer); the database
    holds it sealed (v1:..., opened by the station key beside it, which is 0600; on SQLite the
    secret is nowhere in station.db or its WAL); a delivery is still signed with it (the receiver's
    HMAC-SHA256 of the body matches)."""
    import hashlib
    import hmac
    import secrets
    import stat

    from station.service.webhooks import SecretBox

    st, _ = station
    rx = _Receivers()
    secret = "sealed-" + secrets.token_hex(20)
    try:
        r = api.post(
            "/webhooks",
            json={
                "url": f"http://127.0.0.1:{RECEIVERS[0]}/signed",
                "secret": secret,
                "event_types": ["session.created"],
            },
        )
        assert r.status_code == 201 and r.json()["secret"] == secret, r.text
        wid = r.json()["id"]
        name = f"signed delivery {st.backend}"
        assert api.post("/sessions", json={"name": name}).status_code == 201
        got = wait_for(
            lambda: [x for x in rx.raw if json.loads(x[1])["data"].get("name") == name] or None,
            20,
            "the signed delivery",
        )
        headers, body = got[0]
        assert (
            headers["x-layerscan-signature"] == "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()
        )
        shown = json.dumps([api.get("/webhooks", params={"limit": 500}).json(), api.get(f"/webhooks/{wid}/deliveries").json(), api.get("/system").json(),
                            api.get("/audit", params={"limit": 500}).json()])  # fmt: skip
        assert secret not in shown and secret[7:23] not in shown
        stored = _stored_secrets(st)[wid]
        assert stored.startswith("v1:") and secret not in stored and secret[7:23] not in stored
        key = st.settings["data_dir"] / "station.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600 and SecretBox(key).unseal(stored) == secret
        if st.backend == "sqlite":
            for f in st.settings["data_dir"].glob("station.db*"):
                assert secret.encode() not in f.read_bytes(), f
        gone = api.delete(f"/webhooks/{wid}")
        assert gone.status_code == 200 and secret not in gone.text
    finally:
        rx.close()


def test_secrets_stored_in_the_clear_are_sealed_and_a_wrong_key_opens_nothing(tmp_path):
    """A secret an earlier version stored as it was is sealed when the dispatcher starts (and still
    signs until then); a sealed value altered by one character, or opened with another station's
    key, is refused (SecretUnreadable), never read as some other secret; two boxes on one key file
    share its key (the first makes it, 0600)."""
    import sqlalchemy as sa

    from station.service.db import Database, migrate
    from station.service.models import Webhook
    from station.service.webhooks import SecretBox, SecretUnreadable, seal_stored_secrets

    db = Database(f"sqlite:///{tmp_path / 'station.db'}")
    migrate(db)
    with db.write() as s:
        s.add_all(
            [
                Webhook(url="http://receiver.example/a", secret="k" * 32),
                Webhook(url="http://receiver.example/b", secret="é" * 128),
            ]
        )
    box, again = SecretBox(tmp_path / "station.key"), SecretBox(tmp_path / "station.key")
    assert oct((tmp_path / "station.key").stat().st_mode & 0o777) == "0o600"
    assert seal_stored_secrets(db, box) == 2 and seal_stored_secrets(db, box) == 0
    with db.read() as s:
        sealed = [w.secret for w in s.scalars(sa.select(Webhook).order_by(Webhook.id))]
    assert [again.unseal(x) for x in sealed] == ["k" * 32, "é" * 128] and all(
        "kkkk" not in x and "é" not in x for x in sealed
    )
    other = SecretBox(tmp_path / "other.key")
    mid = len(sealed[0]) // 2  # inside the ciphertext: still valid base64, the tag no longer matches
    for bad in (
        sealed[0][:mid] + ("A" if sealed[0][mid] != "A" else "B") + sealed[0][mid + 1 :],
        sealed[0][:20],
        "v1:",
        "v1:!!!!",
        "k" * 32,
    ):
        with pytest.raises(SecretUnreadable):
            box.unseal(bad)
    with pytest.raises(SecretUnreadable):
        other.unseal(sealed[0])
    assert box.seal("same") != box.seal("same")  # a fresh nonce each time
    db.dispose()


# --- (2) Rotation manifests: frame paths ---------------------------------------------------------


def _manifest(frames: list[dict]) -> dict:
    from pipeline.formats.rotation import ROTATION_KIND

    return {"kind": ROTATION_KIND, "version": 1, "intrinsics": {"width": 8, "height": 8, "fx": 5, "fy": 5, "cx": 4, "cy": 4},
            "camera_to_turntable": np.eye(4).tolist(), "axis": None, "frames": frames}  # fmt: skip


def test_a_manifest_cannot_name_files_outside_its_upload(station, api):
    """Frame paths in manifest.json naming /etc/passwd, a file that does not exist, another
    session's stored depth frames (by absolute path and by '..'), or a file missing from the
    upload: all 422, with the same answer whether the file exists or not; nothing is stored."""
    st, _ = station
    a = api.post("/sessions", json={"name": "first subject"}).json()["id"]
    r = api.post(f"/sessions/{a}/rotations", params={"layer": 0}, content=_rotation_zip())
    assert r.status_code == 201, r.text
    h = r.json()["artifact"]["content_hash"]
    other = st.settings["data_dir"] / "artifacts" / "rotation" / h[:2] / h / "depth" / "000.png"
    assert other.is_file()
    b = api.post("/sessions", json={"name": "second subject"}).json()["id"]
    names = {
        "etc_passwd": "/etc/passwd", "missing_abs": "/etc/no-such-file-here", "other_abs": str(other),
        "other_dotdot": f"../../../rotation/{h[:2]}/{h}/depth/000.png", "missing_dotdot": "../../../no/such/file.png",
        "hidden_dotdot": "depth/../../x.png", "not_in_upload": "depth/999.png",
    }  # fmt: skip
    answers = {}
    for label, name in names.items():
        frames = [
            {
                "index": i,
                "t": i * 0.1,
                "angle_deg": i * 30.0,
                "depth": name if i == 3 else f"depth/{i:03d}.png",
                "color": None,
            }
            for i in range(12)
        ]
        r = api.post(f"/sessions/{b}/rotations", params={"layer": 0}, content=_rotation_zip(manifest=_manifest(frames)))
        assert r.status_code == 422, (label, r.status_code, r.text)
        answers[label] = r.json()["detail"].replace(name, "NAME")
        assert "root:" not in r.text  # nothing of the file comes back
    assert answers["etc_passwd"] == answers["missing_abs"] == answers["other_abs"], answers
    assert answers["other_dotdot"] == answers["missing_dotdot"], answers
    assert api.get(f"/sessions/{b}").json()["layers"] == []
    assert api.delete(f"/sessions/{a}").status_code == 200 and not other.exists()


# --- (6) bombs, and frames the fusion could not read (refused at upload) ---------------------------


@functools.lru_cache(maxsize=2)
def _huge_png(w: int, h: int) -> bytes:
    """A real PNG of w x h 16-bit grey zeros, compressed row by row (a few hundred KB on the wire)."""
    import struct

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\0" + b"\0" * (2 * w)
    body = b"".join(comp.compress(row) for _ in range(h)) + comp.flush()
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
        + chunk(b"IDAT", body)
        + chunk(b"IEND", b"")
    )


def _peak_rss_kb(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return 0


def test_bombs_and_unreadable_frames_are_refused_at_upload(station, api):
    """A zip that unpacks past max_unpacked_bytes (its headers say so: refused before unpacking),
    a 20000x20000 depth PNG of ~0.8 MB (refused from its header: the station's peak memory does
    not grow by the 800 MB it would decode to), 8-bit or wrong-sized depth PNGs, a colour image of
    the wrong size, intrinsics of NaN or Infinity or 10^6 pixels a side: 422 each, naming why."""
    st, _ = station
    sid = api.post("/sessions", json={"name": "bomb subject"}).json()["id"]
    url = f"/sessions/{sid}/rotations"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("zeros.bin", b"\0" * (MAX_UNPACKED + 1))
    r = api.post(url, params={"layer": 0}, content=buf.getvalue())
    assert r.status_code == 422 and "max_unpacked_bytes" in r.json()["detail"], r.text

    before = _peak_rss_kb(st.pid)
    big = _huge_png(20000, 20000)
    assert len(big) < 2_000_000
    intr = {
        "width": 20000,
        "height": 20000,
        "fx": 5,
        "fy": 5,
        "cx": 4,
        "cy": 4,
        "camera_to_turntable": np.eye(4).tolist(),
    }
    r = api.post(url, params={"layer": 0}, content=_rotation_zip(intr=intr, depth=big))
    assert r.status_code == 422 and "at most 8192 a side" in r.json()["detail"], r.text
    r = api.post(url, params={"layer": 0}, content=_rotation_zip(depth=big))
    assert r.status_code == 422 and "is 20000x20000, the intrinsics say 8x8" in r.json()["detail"], r.text
    assert _peak_rss_kb(st.pid) - before < 300_000  # decoding it would take 800 MB

    import cv2

    cases = {
        "8-bit": (None, cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes(), "single-channel 16-bit"),
        "size": (None, _png16(9, 8), "is 9x8, the intrinsics say 8x8"),
        "jpeg": (None, cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes(), "is not a PNG"),
        "nan": ('{"width": 8, "height": 8, "fx": NaN, "fy": 5, "cx": 4, "cy": 4, "camera_to_turntable": ' + json.dumps(np.eye(4).tolist()) + "}", None, "intrinsics"),
        "inf": ('{"width": 8, "height": 8, "fx": Infinity, "fy": 5, "cx": 4, "cy": 4, "camera_to_turntable": ' + json.dumps(np.eye(4).tolist()) + "}", None, "finite"),
        "side": ({"width": 10**6, "height": 8, "fx": 5, "fy": 5, "cx": 4, "cy": 4, "camera_to_turntable": np.eye(4).tolist()}, None, "at most 8192"),
    }  # fmt: skip
    for label, (intr, depth, why) in cases.items():
        r = api.post(url, params={"layer": 0}, content=_rotation_zip(intr=intr, depth=depth))
        assert r.status_code == 422 and why in r.json()["detail"], (label, r.text)
    # A colour image of the wrong size beside good depth frames.
    good = io.BytesIO(_rotation_zip())
    with zipfile.ZipFile(good, "a") as z:
        z.writestr("color/000.png", cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    r = api.post(url, params={"layer": 0}, content=good.getvalue())
    assert r.status_code == 422 and "colour image color/000.png is 4x4" in r.json()["detail"], r.text
    assert api.get(f"/sessions/{sid}").json()["layers"] == []
    assert not list((st.settings["data_dir"] / "artifacts" / ".staging").glob("upload-*"))


# --- (8) files at rest ---------------------------------------------------------------------------


def test_files_at_rest_are_the_station_users_alone(station, api):
    """After a Rotation upload is stored, every folder under the data directory (it, artifacts/,
    staging, the stored rotation's folders) is 0700 and every file (station.db and its -wal and
    -shm on SQLite, the queue's file, the lock files, the rotation's frames and manifest) 0600:
    no group or other bit anywhere (os.stat), so another user of the booth PC reads no subject's
    scan and no token hash."""
    import stat

    st, _ = station
    sid = api.post("/sessions", json={"name": "files at rest"}).json()["id"]
    r = api.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=_rotation_zip())
    assert r.status_code == 201, r.text
    data = st.settings["data_dir"]
    seen, loose = {"dir": 0, "file": 0}, []
    for p in [data, *data.rglob("*")]:
        try:
            m = p.lstat()
        except FileNotFoundError:
            continue  # a staging folder or WAL file removed meanwhile
        if stat.S_ISLNK(m.st_mode):
            continue
        kind = "dir" if stat.S_ISDIR(m.st_mode) else "file"
        seen[kind] += 1
        if stat.S_IMODE(m.st_mode) != (0o700 if kind == "dir" else 0o600):
            loose.append(f"{p.relative_to(data)}: {stat.S_IMODE(m.st_mode):o}")
    assert not loose, loose
    names = {p.name for p in data.iterdir()}
    assert {"artifacts", "queue.db"} <= names and ("station.db" in names) == (st.backend == "sqlite"), names
    rotations = [p for p in (data / "artifacts").rglob("*.png")]
    assert rotations and seen["file"] >= 12 and seen["dir"] >= 5, (seen, rotations[:3])


# --- (8) the API docs on an offline booth --------------------------------------------------------


def _docs_page(st) -> tuple[str, list[str]]:
    """The docs page's HTML and the URLs of what it loads (scripts, style sheets, icons)."""

    r = httpx.get(f"{st.base}/docs", timeout=10)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html"), r.text[:300]
    return r.text, re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", r.text)


def test_api_docs_are_served_by_the_station(station):
    """/api/v1/docs with no token: Swagger UI's page, everything it loads on the station itself (no
    CDN, no validator badge from validator.swagger.io), each file answered 200 with its type and no
    token; the bundle is Swagger UI 5 (the schema is OpenAPI 3.1, which Swagger UI 4 cannot show);
    any other name under /docs needs a token and is not there."""
    st, token = station
    html, loads = _docs_page(st)
    assert loads and all(u.startswith("/api/v1/docs/") for u in loads), loads
    assert (
        "validatorUrl" in html and '"validatorUrl": null' in html and "https://" not in html and "http://" not in html
    )
    origin = st.base.rsplit("/api/v1", 1)[0]
    types = {}
    for u in loads:
        r = httpx.get(origin + u, timeout=10)
        assert r.status_code == 200, (u, r.status_code)
        types[u.rsplit("/", 1)[1]] = r.headers["content-type"].split(";")[0]
        if u.endswith(".js"):
            assert "SwaggerUIBundle" in r.text
            assert re.search(r'"5\.\d+\.\d+"', r.text), "not Swagger UI 5"
    assert types == {
        "swagger-ui-bundle.js": "text/javascript",
        "swagger-ui.css": "text/css",
        "favicon.png": "image/png",
    }, types
    assert httpx.get(f"{st.base}/openapi.json", timeout=10).json()["openapi"].startswith("3.1")
    for name in ("redoc.standalone.js", "..%2F..%2Fsettings.py", "nothing.js"):  # not public (401), and not there (404)
        assert httpx.get(f"{st.base}/docs/{name}", timeout=10).status_code == 401, name
        assert (
            httpx.get(f"{st.base}/docs/{name}", headers={"Authorization": f"Bearer {token}"}, timeout=10).status_code
            == 404
        ), name


@pytest.mark.skipif(
    not Path("/usr/bin/chromium").exists(),
    reason="Debian's chromium is not installed (apt-get install -y chromium)",
)
@pytest.mark.parametrize("station", ["sqlite"], indirect=True)  # the page does not depend on the database
def test_api_docs_render_in_a_browser_with_no_other_host(station, tmp_path):
    """Chromium opens /api/v1/docs with every request to another host refused (an offline booth):
    none is even tried, Swagger UI shows every operation of the schema (OpenAPI 3.1) and its
    Authorize button (for the bearer token), with no error in the console."""
    from playwright import sync_api

    st, _ = station
    origin = st.base.rsplit("/api/v1", 1)[0]
    elsewhere, errors = [], []
    paths = httpx.get(f"{st.base}/openapi.json", timeout=10).json()["paths"]
    ops = sum(
        max(1, len(op.get("tags", []))) for item in paths.values() for op in item.values()
    )  # shown once under each of its tags
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
    ]
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path="/usr/bin/chromium", headless=True, args=flags
        )
        try:
            page = ctx.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.route(
                "**/*",
                lambda route: (
                    route.continue_()
                    if route.request.url.startswith(origin + "/")
                    else (elsewhere.append(route.request.url), route.abort())
                ),
            )
            page.goto(f"{st.base}/docs")
            page.wait_for_selector(".opblock", timeout=30000)
            shown = page.locator(".opblock").count()
            assert page.locator("button.authorize").count() == 1
        finally:
            ctx.close()
    assert not elsewhere, elsewhere
    assert not errors, errors
    assert shown == ops and ops >= 25, (shown, ops)


@pytest.fixture
def fresh_station(tmp_path):
    """A station of its own (SQLite, max_concurrent_uploads = 1): the upload slots are one
    process's, and the module's station carries the state of the attacks before (in the whole
    suite a first upload there once never held its slot)."""
    settings = {**FAST, "data_dir": tmp_path / "data", "devices": False, "embedded_worker": False,
                "max_upload_bytes": MAX_UPLOAD, "max_unpacked_bytes": MAX_UNPACKED, "max_concurrent_uploads": 1}  # fmt: skip
    token = admin_token(settings)
    st = StationProcess(settings, tmp_path / "station.log").start()
    with st.client(token) as api:
        yield st, token, api
    assert st.stop() == 0, st.log()[-3000:]


def _early_answer(sock: socket.socket, wait: float) -> bytes:
    """What the station answered on ``sock`` within ``wait`` s (b"" for nothing yet)."""
    sock.settimeout(wait)
    try:
        return sock.recv(300)
    except socket.timeout:
        return b""


def test_concurrent_uploads_are_limited(fresh_station):
    """With max_concurrent_uploads = 1, a second upload while one is being received is refused
    with 429 and Retry-After before its body is read; once the first ends, uploads go again.

    The first upload is sent raw (headers and 100 bytes of its body) and left unanswered; only
    once it has held its slot unanswered for a moment is the second sent (sent at once, the two
    race for the slot: in the whole suite the second once won it and the first got the 429)."""
    st, token, api = fresh_station
    sid = api.post("/sessions", json={"name": "concurrent uploads"}).json()["id"]
    port = int(st.base.split(":")[2].split("/")[0])
    body = _rotation_zip()
    answers = []
    for attempt in range(5):
        slow = socket.create_connection(("127.0.0.1", port), timeout=30)
        try:
            slow.sendall(
                f"POST /api/v1/sessions/{sid}/rotations?layer=0 HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {token}\r\nContent-Length: {len(body)}\r\n\r\n".encode()
                + body[:100]
            )
            early = _early_answer(slow, 0.5 * (attempt + 1))
            assert early == b"", early[:300]  # the first upload is being received, not refused
            r = api.post(f"/sessions/{sid}/rotations", params={"layer": 5}, content=body)  # 409 if it got a slot
            answers.append((r.status_code, r.text[:120]))
            if r.status_code != 429:
                continue  # the first had not reached its slot yet: try again, waiting longer
            assert r.headers["retry-after"] == "5" and "max_concurrent_uploads" in r.json()["detail"]
            slow.sendall(body[100:])
            slow.settimeout(30)
            assert slow.recv(100).startswith(b"HTTP/1.1 201")
            break
        finally:
            slow.close()
    else:
        raise AssertionError(f"a second upload was never refused while the first was received: {answers}")
    assert api.post(f"/sessions/{sid}/rotations", params={"layer": 1}, content=body).status_code == 201


def test_free_space_is_kept():
    """An upload that would leave the store's file system with less than min_free_bytes is
    refused with 507 (checked in the route's own function, with the real statvfs)."""
    import types

    from fastapi import HTTPException

    from station.service.api.sessions import _check_free
    from station.service.storage import ArtifactStore
    from station.service.uploads import free_bytes

    import tempfile

    with tempfile.TemporaryDirectory() as d:
        store = ArtifactStore(d)
        free = free_bytes(store.staging_root)
        st = types.SimpleNamespace(store=store, settings=types.SimpleNamespace(min_free_bytes=1 << 30))
        _check_free(st, 0)
        with pytest.raises(HTTPException) as e:
            _check_free(st, free)
        assert e.value.status_code == 507 and "min_free_bytes" in e.value.detail


# --- every 500 of the issue ------------------------------------------------------------------------


def _bvh(depth: int = 3, frame_time: str = "0.0333333") -> str:
    lines = [
        "HIERARCHY",
        "ROOT Hips",
        "{",
        "  OFFSET 0 0 0",
        "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    ]
    for k in range(depth):
        lines += [f"JOINT j{k}", "{", "  OFFSET 0 1 0", "  CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "  OFFSET 0 1 0", "}"] + ["}"] * (depth + 1)
    n = 6 + 3 * depth
    lines += ["MOTION", "Frames: 2", f"Frame Time: {frame_time}", " ".join(["0"] * n), " ".join(["0"] * n)]
    return "\n".join(lines) + "\n"


SERVER_ERRORS = [  # (what, method, path, keyword arguments to httpx, expected status)
    ("lone surrogate in a JSON string", "POST", "/sessions", {"content": '{"name": "\\ud800"}'}, 422),
    ("NUL in a JSON string", "POST", "/sessions", {"content": '{"name": "a\\u0000b"}'}, 422),
    ("NaN in a number", "POST", "/sessions/{sid}/captures", {"content": '{"layer": 0, "seconds": NaN}'}, 422),
    ("Infinity in a number", "POST", "/sessions/{sid}/captures", {"content": '{"layer": 0, "seconds": Infinity}'}, 422),
    ("-Infinity in an extra key", "POST", "/calibrations", {"content": '{"kind": "layerscan.axis_calibration", "direction": [0, -1, 0], "centre_m": [0, 0.3, 1.7], "residual_mm": 0.5, "views": 13, "angles_deg": [0, 10], "junk": -Infinity}'}, 422),
    ("an integer beyond 2^63", "POST", "/calibrations", {"content": '{"kind": "layerscan.axis_calibration", "direction": [0, -1, 0], "centre_m": [0, 0.3, 1.7], "residual_mm": 0.5, "views": 9223372036854775808, "angles_deg": [0]}'}, 422),
    ("an integer beyond 2^31 (PostgreSQL's integer)", "POST", "/calibrations", {"content": '{"kind": "layerscan.axis_calibration", "direction": [0, -1, 0], "centre_m": [0, 0.3, 1.7], "residual_mm": 0.5, "views": 2147483648, "angles_deg": [0]}'}, 422),
    ("an absurd calibration (direction 1e308)", "POST", "/calibrations", {"content": '{"kind": "layerscan.axis_calibration", "direction": [0, -1e308, 0], "centre_m": [0, 0.3, 1.7], "residual_mm": 0.5, "views": 13, "angles_deg": [0]}'}, 422),
    ("a 5 MB junk key in a calibration", "POST", "/calibrations", {"json": {"kind": "layerscan.axis_calibration", "direction": [0, -1, 0], "centre_m": [0, 0.3, 1.7], "residual_mm": 0.5, "views": 13, "angles_deg": [0], "junk": "x" * 5_000_000}}, 422),
    ("a huge after", "GET", "/events", {"params": {"after": "9223372036854775808", "max_seconds": "0.2"}}, 422),
    ("a huge Last-Event-ID", "GET", "/events", {"params": {"max_seconds": "0.2"}, "headers": {"Last-Event-ID": "9" * 30}}, 400),
    ("a negative Last-Event-ID", "GET", "/events", {"params": {"max_seconds": "0.2"}, "headers": {"Last-Event-ID": "-1"}}, 400),
    ("a token name of spaces", "POST", "/tokens", {"json": {"name": "     ", "role": "asset"}}, 422),
    ("an artifact file name of 300 characters", "GET", "/artifacts/{aid}/files/" + "a" * 300, {}, 400),
    ("an artifact file name of 250 characters", "GET", "/artifacts/{aid}/files/" + "a" * 250, {}, 404),
    ("a path of 5,000 characters", "GET", "/artifacts/{aid}/files/" + "a/" * 2500, {}, 400),
    ("a BVH with 2,000 nested joints", "POST", "/sessions/{sid}/clips", {"content": _bvh(2000)}, 422),
    ("a BVH with Frame Time 5e-324", "POST", "/sessions/{sid}/clips", {"content": _bvh(2, "5e-324")}, 422),
    ("a BVH with Frame Time 1e308", "POST", "/sessions/{sid}/clips", {"content": _bvh(2, "1e308")}, 422),
    ("NUL in a text filter", "GET", "/jobs", {"params": {"kind": "fuse\x00"}}, 400),
    ("NUL in the audit filter", "GET", "/audit", {"params": {"actor": "a\x00"}}, 400),
    ("a control character in a filter", "GET", "/artifacts", {"params": {"kind": "a\x01b"}}, 422),
    ("NUL in a session's notes (PATCH)", "PATCH", "/sessions/{sid}", {"json": {"notes": "x\x00y"}}, 422),
    ("NUL in a garment (query)", "POST", "/sessions/{sid}/rotations", {"params": {"layer": "0", "garment": "t\x00"}, "content": b"PK"}, 400),
    ("a surrogate key", "POST", "/sessions", {"content": '{"\\udc00": 1, "name": "x"}'}, 422),
    ("JSON nested 10,000 deep", "POST", "/sessions", {"content": "[" * 10000 + "]" * 10000}, 400),
    ("JSON nested 40 deep", "POST", "/sessions", {"content": '{"name": "x", "notes": ' + "[" * 40 + "]" * 40 + "}"}, 422),
]  # fmt: skip


def test_every_listed_server_error_is_a_refusal(station, api):
    """Each request of the issue's list of 500s (and a few of their kin) is answered with a 4xx
    naming the problem, as JSON, and the next request on the same connection is answered."""
    st, _ = station
    sid = api.post("/sessions", json={"name": "five hundred"}).json()["id"]
    aid = api.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=_rotation_zip()).json()["artifact"]["id"]
    wrong = []
    for what, method, path, kw, expected in SERVER_ERRORS:
        kw = dict(kw)
        if "content" in kw and isinstance(kw["content"], str):
            kw["content"] = kw["content"].encode()
            kw.setdefault("headers", {})["content-type"] = (
                "application/json" if not path.endswith("/clips") else "application/octet-stream"
            )
        r = api.request(method, path.format(sid=sid, aid=aid), **kw)
        ok = (
            r.status_code == expected
            and r.headers.get("content-type", "").startswith("application/json")
            and "detail" in r.json()
        )
        if not ok:
            wrong.append(f"{what}: {r.status_code} (expected {expected}) {r.text[:200]}")
        after = api.get("/me")  # the same client, the same connection: still answered
        if after.status_code != 200:
            wrong.append(f"after {what}: /me answered {after.status_code}")
    assert not wrong, "\n".join(wrong)
    assert api.get(f"/sessions/{sid}").json()["notes"] == ""


# --- a bounded property-based run: non-finite numbers, lone surrogates, NUL ------------------------


def test_generated_hostile_input_never_makes_a_server_error(station):
    """Every operation of the OpenAPI document (but those that turn the platter, call out or lock
    the fuzzer out), its generated case mutated with one hostile value -- NaN, +-Infinity, 1e308,
    integers beyond 2^63, lone surrogates, NUL and other controls, 300-character names, deep
    nesting -- put in its JSON body or one query parameter: no answer is a 5xx (hypothesis,
    derandomised, 8 cases an operation)."""
    schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is not installed")
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as hs

    from urllib.parse import quote, urlencode

    @schemathesis.serializer("application/zip", "application/x-tar")
    def _archive(ctx, value):  # generated upload bodies go out as raw bytes
        return None if value is None else value if isinstance(value, bytes) else str(value).encode()

    st, token = station
    excluded = {("POST", "/api/v1/sessions/{session_id}/captures"), ("POST", "/api/v1/calibrations/run"), ("POST", "/api/v1/devices/abort"),
                ("DELETE", "/api/v1/tokens/{token_id}"), ("GET", "/api/v1/events")}  # fmt: skip
    schema = schemathesis.openapi.from_url(f"{st.base}/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    ops = [op for op in ops if (op.method.upper(), op.path) not in excluded]
    hostile_number = hs.sampled_from(
        [
            "NaN",
            "Infinity",
            "-Infinity",
            "1e308",
            "-1e400",
            "9223372036854775808",
            "-9223372036854775809",
            "1e-324",
            "2147483648",
        ]
    )
    hostile_text = hs.sampled_from(
        ["\ud800", "a\udfffb", "\x00", "x\x00y", "\x01\x02", "a" * 300, "%00", "\u202e", "\ufeff", "..", "/etc/passwd"]
    )
    problems: list[str] = []
    calls = {"n": 0}
    statuses: dict[int, int] = {}
    with httpx.Client(
        base_url=st.base.rsplit("/api/v1", 1)[0], headers={"Authorization": f"Bearer {token}"}, timeout=30
    ) as c:
        for op in ops:

            @given(
                case=op.as_strategy(),
                number=hostile_number,
                text=hostile_text,
                where=hs.integers(0, 1000),
                kind=hs.sampled_from(["number", "text", "nest"]),
            )
            @settings(
                max_examples=8, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None
            )
            def run(case, number, text, where, kind):
                calls["n"] += 1
                query = dict(case.query or {})
                extra = ""
                headers = {"content-type": "application/json"}
                body = case.body if isinstance(case.body, dict) else None
                if (
                    body is not None
                    or op.method.upper() in ("POST", "PATCH")
                    and "requestBody" in op.definition.raw
                    and "application/json" in op.definition.raw["requestBody"].get("content", {})
                ):
                    body = dict(body or {})
                    keys = list(body) or ["name"]
                    key = keys[where % len(keys)]
                    if kind == "nest":
                        value = "[" * 40 + number + "]" * 40
                    else:
                        value = (
                            number if kind == "number" else json.dumps(text)
                        )  # json.dumps escapes a surrogate as \\ud800
                    raw = json.dumps({k: v for k, v in body.items() if k != key}, default=str)[:-1]
                    raw = (raw + ", " if len(raw) > 1 else raw) + f"{json.dumps(key)}: {value}}}"
                    content = raw.encode()
                else:
                    params = [p["name"] for p in op.definition.raw.get("parameters", []) if p.get("in") == "query"]
                    if params:
                        name = params[where % len(params)]
                        query.pop(name, None)
                        extra = f"{name}={quote(number if kind == 'number' else text.encode('utf-8', 'surrogatepass'))}"  # a surrogate as its raw UTF-8 bytes
                    content = None
                    headers = {}
                url = case.formatted_path + "?" + "&".join(filter(None, [urlencode(query, doseq=True), extra]))
                try:
                    r = c.request(op.method.upper(), url, content=content, headers=headers)
                except httpx.HTTPError as e:
                    problems.append(f"{op.method} {case.formatted_path}: no answer ({e})")
                    return
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                if r.status_code >= 500:
                    problems.append(f"{op.method} {case.formatted_path} {kind} -> {r.status_code}: {r.text[:200]}")

            run()
    assert not problems, "\n".join(problems[:20])
    assert calls["n"] >= 4 * len(ops) and len(ops) >= 25
    assert statuses.get(422, 0) >= 40 and statuses.get(400, 0) >= 5, (
        statuses
    )  # the hostile values were refused, not ignored
