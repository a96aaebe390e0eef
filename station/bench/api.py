"""``station bench api``: the REST API's speed on a real `station serve` (uvicorn, SQLite file).

Everything goes over loopback to a daemon started for the benchmark in a temporary data
directory (no devices, no worker), with bounded request loops:

- latency (median and 95th percentile), one client, of an authenticated read (``GET
  /sessions/{id}``), a page of 50 sessions, a write (``POST /sessions``, one SQLite transaction
  each, audited), and the peer: ``GET /health`` (no token, two pings), so the ratio shows what
  auth and the ORM cost;
- 100 concurrent clients (one kept-alive connection each, a plain asyncio socket client) on the
  status endpoint (``GET /devices``) and a list endpoint (``GET /sessions?limit=20``): first open
  loop, 1,200 requests a second offered in all for 5 s (each client on its own schedule, latency
  counted from when a request was due; the rate is what was answered, from the first request due
  to the last answer), giving ``p50_ms`` / ``p99_ms`` / ``requests_per_s`` per endpoint;
  then closed loop (``saturation``: 20 requests each, back to back: the most the station answers,
  ``max_requests_per_s``); ``errors`` is anything but 200, or no answer (it must be 0);
- download speed of a 16 MB artifact file, whole and by 1 MB ranges;
- event latency: a write's ``session.created`` event arriving on an SSE stream (which polls the
  events table every 0.1 s).

Targets (the JSON says whether each is met): at 100 concurrent clients p99 <= 50 ms and >= 1,000
requests a second (the last line's ``p99_ms`` is the larger of the two endpoints' open-loop p99,
``concurrent_requests_per_s`` the smaller of their rates), no errors, reads under 20 ms p95 (one
client), writes under 50 ms p95, downloads over 100 MB/s, events under 1 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import io
import json
import statistics
import tempfile
import threading
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np


OFFERED = 1200.0  # requests a second over the 100 clients of the open-loop run


def _lat(fn, n: int) -> dict:
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1000)
    return {"n": n, "p50_ms": round(statistics.median(ts), 2), "p95_ms": round(float(np.percentile(ts, 95)), 2)}


async def _http_get(reader, writer, request: bytes) -> int:
    """One request on a kept-alive HTTP/1.1 connection; the answer's status (its body read and dropped)."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    length = 0
    for line in head.split(b"\r\n"):
        if line[:15].lower() == b"content-length:":
            length = int(line[15:])
    await reader.readexactly(length)
    return int(head[9:12])


async def _concurrent(
    base: str, token: str, path: str, clients: int, rate: float | None, seconds: float, each: int = 20
) -> dict:
    """``clients`` kept-alive connections at once, requesting ``path``.

    ``rate`` (requests per second over all clients): open loop, each client sending on its own
    fixed schedule (``rate / clients`` a second, the clients' schedules staggered) for ``seconds``;
    a request's latency runs from when it was due, so one that waits behind a slow answer counts
    that wait (no coordinated omission).  ``rate`` None: closed loop, each client sending its
    ``each`` requests back to back (the most the station answers; latency is then clients /
    throughput by Little's law).  The client is plain asyncio on sockets, so that the figures are
    the station's, not an HTTP library's.
    """
    host, port = base.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    request = f"GET /api/v1{path} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {token}\r\n\r\n".encode()
    conns = []
    for _ in range(clients):
        conns.append(await asyncio.open_connection(host, int(port)))
    for r, w in conns:  # each connection answered once before the clock starts
        await _http_get(r, w, request)
    lat: list[float] = []
    errors = 0

    async def client(r, w, n: int, interval: float | None, t0: float) -> None:
        nonlocal errors
        for i in range(n):
            if interval is not None:
                due = t0 + i * interval
                wait = due - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
            else:
                due = time.perf_counter()
            try:
                ok = await asyncio.wait_for(_http_get(r, w, request), 30) == 200
            except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError, ValueError):
                ok = False
            if ok:
                lat.append((time.perf_counter() - due) * 1000)
            else:
                errors += 1

    start = time.perf_counter() + 0.05
    if rate:
        per_client = rate / clients
        interval, n = 1.0 / per_client, max(1, int(per_client * seconds))
        await asyncio.gather(
            *(client(r, w, n, interval, start + k * interval / clients) for k, (r, w) in enumerate(conns))
        )
    else:
        await asyncio.sleep(0.05)
        await asyncio.gather(*(client(r, w, each, None, 0.0) for r, w in conns))
    secs = time.perf_counter() - start  # from the first request due to the last answer
    for _, w in conns:
        w.close()
    done = len(lat) + errors
    return {"endpoint": f"GET {path}", "clients": clients, **({"offered_per_s": rate} if rate else {"each": each}), "requests": done,
            "requests_per_s": round(done / secs, 1), "p50_ms": round(float(np.percentile(lat, 50)), 1) if lat else None,
            "p99_ms": round(float(np.percentile(lat, 99)), 1) if lat else None, "errors": errors}  # fmt: skip


def api(requests: int = 300) -> dict:
    from station.service.processes import StationProcess, admin_token

    with tempfile.TemporaryDirectory(prefix="layerscan-bench-api-") as d:
        d = Path(d)
        settings = {"data_dir": d / "data", "devices": False, "embedded_worker": False, "log_level": "warning"}
        token = admin_token(settings)
        st = StationProcess(settings, d / "station.log").start()
        try:
            with st.client(token) as c, httpx.Client(base_url=st.base, timeout=30) as anon:
                sid = c.post("/sessions", json={"name": "bench"}).json()["id"]
                for i in range(60):
                    c.post("/sessions", json={"name": f"s{i}"})
                print(f"station on {st.base}; measuring {requests} requests per figure")
                out = {
                    "health_peer": _lat(lambda: anon.get("/health").raise_for_status(), requests),
                    "get_session": _lat(lambda: c.get(f"/sessions/{sid}").raise_for_status(), requests),
                    "list_sessions_50": _lat(
                        lambda: c.get("/sessions", params={"limit": 50}).raise_for_status(), requests // 2
                    ),
                    "create_session": _lat(
                        lambda: c.post("/sessions", json={"name": "w"}).raise_for_status(), requests // 2
                    ),
                }
                for k, v in out.items():
                    print(f"  {k:18s} p50 {v['p50_ms']:7.2f} ms   p95 {v['p95_ms']:7.2f} ms")

                # 100 clients at once, as 100 consoles polling: open loop at OFFERED requests a
                # second in all (the target, 1,000, and a fifth more), then closed loop (as fast
                # as they are answered).
                concurrent, saturation = {}, {}
                errors = 0
                # The client's own garbage collection is kept out of the figures: a full pass over
                # this process's heap (the libraries the bench imports) would be counted as the
                # station's latency for every request due meanwhile.
                gc.collect()
                gc.freeze()
                gc.disable()
                for label, path in (("status", "/devices"), ("list", "/sessions?limit=20")):
                    c_ = concurrent[label] = asyncio.run(
                        _concurrent(st.base, token, path, clients=100, rate=OFFERED, seconds=5.0)
                    )
                    s_ = saturation[label] = asyncio.run(
                        _concurrent(st.base, token, path, clients=100, rate=None, seconds=0, each=20)
                    )
                    errors += c_["errors"] + s_["errors"]
                    print(
                        f"  100 clients at {OFFERED:.0f}/s, {c_['endpoint']:24s} p50 {c_['p50_ms']} ms  p99 {c_['p99_ms']} ms  {c_['requests_per_s']:.0f} req/s  {c_['errors']} errors"
                    )
                    print(
                        f"  100 clients flat out,  {s_['endpoint']:24s} p50 {s_['p50_ms']} ms  p99 {s_['p99_ms']} ms  {s_['requests_per_s']:.0f} req/s  {s_['errors']} errors"
                    )
                gc.enable()
                rps = min(concurrent["status"]["requests_per_s"], concurrent["list"]["requests_per_s"])
                p99 = max(concurrent["status"]["p99_ms"] or 1e9, concurrent["list"]["p99_ms"] or 1e9)
                p50 = max(concurrent["status"]["p50_ms"] or 1e9, concurrent["list"]["p50_ms"] or 1e9)

                # An artifact: a plain-folder rotation whose one big file is 16 MB of noise.
                rng = np.random.default_rng(0)
                big = rng.integers(0, 255, 16 * 1024 * 1024, dtype=np.uint8).tobytes()
                buf = io.BytesIO()
                with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
                    intr = {
                        "width": 8,
                        "height": 8,
                        "fx": 5,
                        "fy": 5,
                        "cx": 4,
                        "cy": 4,
                        "camera_to_turntable": np.eye(4).tolist(),
                    }
                    z.writestr("intrinsics.json", json.dumps(intr))
                    z.writestr("angles.csv", "".join(f"depth/{i:03d}.png,{i * 30}\n" for i in range(12)))
                    import cv2

                    depth_png = cv2.imencode(".png", np.zeros((8, 8), np.uint16))[
                        1
                    ].tobytes()  # checked at upload: a real 16-bit PNG header
                    for i in range(12):
                        z.writestr(f"depth/{i:03d}.png", depth_png)
                    z.writestr("blob.bin", big)
                t = time.perf_counter()
                r = c.post(
                    f"/sessions/{sid}/rotations",
                    params={"layer": 0},
                    content=buf.getvalue(),
                    headers={"content-type": "application/zip"},
                )
                r.raise_for_status()
                upload_mb_s = len(buf.getvalue()) / 1e6 / (time.perf_counter() - t)
                aid = r.json()["artifact"]["id"]
                t = time.perf_counter()
                for _ in range(10):
                    assert len(c.get(f"/artifacts/{aid}/files/blob.bin").content) == len(big)
                whole = 10 * len(big) / 1e6 / (time.perf_counter() - t)
                t = time.perf_counter()
                for k in range(16):
                    part = c.get(
                        f"/artifacts/{aid}/files/blob.bin", headers={"Range": f"bytes={k << 20}-{((k + 1) << 20) - 1}"}
                    )
                    assert part.status_code == 206 and part.content == big[k << 20 : (k + 1) << 20]
                ranged = len(big) / 1e6 / (time.perf_counter() - t)
                print(
                    f"  upload {upload_mb_s:.0f} MB/s; download {whole:.0f} MB/s whole, {ranged:.0f} MB/s in 1 MB ranges"
                )

                # Event latency over SSE.
                lat = []
                got = threading.Event()
                arrived: dict = {}

                def follow():
                    with contextlib.suppress(httpx.HTTPError), httpx.Client(base_url=st.base, timeout=None) as sc:
                        with sc.stream(
                            "GET",
                            "/events",
                            params={"types": "session.created", "max_seconds": 60},
                            headers={"Authorization": f"Bearer {token}"},
                        ) as resp:
                            for line in resp.iter_lines():
                                if line.startswith("data: "):
                                    arrived[json.loads(line[6:])["data"]["name"]] = time.perf_counter()
                                    got.set()

                th = threading.Thread(target=follow, daemon=True)
                th.start()
                time.sleep(1.0)
                jitter = np.random.default_rng(1).uniform(0.0, 0.2, 20)  # not in step with the stream's polling
                for i in range(20):
                    time.sleep(float(jitter[i]))
                    got.clear()
                    t = time.perf_counter()
                    c.post("/sessions", json={"name": f"ev{i}"}).raise_for_status()
                    got.wait(5)
                    if f"ev{i}" in arrived:
                        lat.append((arrived[f"ev{i}"] - t) * 1000)
                ev = {
                    "n": len(lat),
                    "p50_ms": round(statistics.median(lat), 1) if lat else None,
                    "max_ms": round(max(lat), 1) if lat else None,
                }
                print(
                    f"  event latency over SSE: p50 {ev['p50_ms']} ms, max {ev['max_ms']} ms ({len(lat)} of 20 arrived)"
                )
        finally:
            st.stop()
    targets = {
        "concurrent_p99_under_50ms": p99 <= 50,
        "concurrent_over_1000_per_s": rps >= 1000,
        "no_errors_under_100_clients": errors == 0,
        "read_p95_under_20ms": out["get_session"]["p95_ms"] < 20,
        "write_p95_under_50ms": out["create_session"]["p95_ms"] < 50,
        "download_over_100MBps": whole > 100,
        "events_under_1s": bool(lat) and max(lat) < 1000,
    }
    return {
        "benchmark": "api",
        **out,
        "read_over_peer": round(out["get_session"]["p50_ms"] / out["health_peer"]["p50_ms"], 2),
        "concurrent_clients": 100,
        "status": concurrent["status"],
        "list": concurrent["list"],
        "saturation": saturation,
        "p50_ms": p50,
        "p99_ms": p99,
        "errors": errors,
        "concurrent_requests_per_s": rps,
        "max_requests_per_s": min(saturation["status"]["requests_per_s"], saturation["list"]["requests_per_s"]),
        "upload_MBps": round(upload_mb_s, 1),
        "download_MBps": round(whole, 1),
        "range_download_MBps": round(ranged, 1),
        "sse_event_latency": ev,
        "targets_met": targets,
    }
