"""``station bench api``: the REST API's speed on a real `station serve` (uvicorn, SQLite file).

Everything goes over loopback to a daemon started for the benchmark in a temporary data
directory (no devices, no worker), with bounded request loops:

- latency (median and 95th percentile) of an authenticated read (``GET /sessions/{id}``), a page
  of 50 sessions, a write (``POST /sessions``, one SQLite transaction each, audited), and the
  peer: ``GET /health`` (no token, two pings), so the ratio shows what auth and the ORM cost;
- under 100 concurrent clients (asyncio, one connection each, 10 requests each): ``p50_ms`` and
  ``p99_ms`` of the status endpoint (``GET /devices``) and a list endpoint (``GET /sessions``),
  requests per second, and ``errors`` (anything but 200, or no answer: it must be 0);
- download speed of a 16 MB artifact file, whole and by 1 MB ranges;
- event latency: a write's ``session.created`` event arriving on an SSE stream (which polls the
  events table every 0.1 s).

Targets (the JSON says whether each is met): no errors under 100 clients, reads under 20 ms p95
(one client), writes under 50 ms p95, downloads over 100 MB/s, events under 1 s.  The last line's
``p50_ms`` / ``p99_ms`` are the list endpoint's under 100 clients; ``status`` and ``list`` hold both.
"""

from __future__ import annotations

import asyncio
import contextlib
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


def _lat(fn, n: int) -> dict:
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1000)
    return {"n": n, "p50_ms": round(statistics.median(ts), 2), "p95_ms": round(float(np.percentile(ts, 95)), 2)}


async def _concurrent(base: str, token: str, path: str, params, clients: int, each: int) -> tuple[list[float], int, float]:
    """``clients`` connections at once, ``each`` requests each; (latencies ms, errors, seconds)."""
    lat: list[float] = []
    errors = 0

    async def one() -> None:
        nonlocal errors
        async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
            for _ in range(each):
                t = time.perf_counter()
                try:
                    r = await c.get(path, params=params)
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                if ok:
                    lat.append((time.perf_counter() - t) * 1000)
                else:
                    errors += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(one() for _ in range(clients)))
    return lat, errors, time.perf_counter() - t0


def api(requests: int = 300) -> dict:
    from station.service.harness import StationProcess, admin_token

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
                    "list_sessions_50": _lat(lambda: c.get("/sessions", params={"limit": 50}).raise_for_status(), requests // 2),
                    "create_session": _lat(lambda: c.post("/sessions", json={"name": "w"}).raise_for_status(), requests // 2),
                }
                for k, v in out.items():
                    print(f"  {k:18s} p50 {v['p50_ms']:7.2f} ms   p95 {v['p95_ms']:7.2f} ms")

                concurrent = {}
                errors = 0
                for label, path, params in (("status", "/devices", None), ("list", "/sessions", {"limit": 20})):
                    lat, errs, secs = asyncio.run(_concurrent(st.base, token, path, params, clients=100, each=10))
                    errors += errs
                    concurrent[label] = {"endpoint": f"GET {path}", "p50_ms": round(float(np.percentile(lat, 50)), 1), "p99_ms": round(float(np.percentile(lat, 99)), 1),
                                         "requests": len(lat) + errs, "requests_per_s": round((len(lat) + errs) / secs, 1), "errors": errs}  # fmt: skip
                    c_ = concurrent[label]
                    print(f"  100 clients, {c_['endpoint']:14s} p50 {c_['p50_ms']:7.1f} ms  p99 {c_['p99_ms']:7.1f} ms  {c_['requests_per_s']:.0f} req/s  {errs} errors")
                rps = concurrent["status"]["requests_per_s"]

                # An artifact: a plain-folder rotation whose one big file is 16 MB of noise.
                rng = np.random.default_rng(0)
                big = rng.integers(0, 255, 16 * 1024 * 1024, dtype=np.uint8).tobytes()
                buf = io.BytesIO()
                with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
                    intr = {"width": 8, "height": 8, "fx": 5, "fy": 5, "cx": 4, "cy": 4, "camera_to_turntable": np.eye(4).tolist()}
                    z.writestr("intrinsics.json", json.dumps(intr))
                    z.writestr("angles.csv", "".join(f"depth/{i:03d}.png,{i * 30}\n" for i in range(12)))
                    import cv2

                    depth_png = cv2.imencode(".png", np.zeros((8, 8), np.uint16))[1].tobytes()  # checked at upload: a real 16-bit PNG header
                    for i in range(12):
                        z.writestr(f"depth/{i:03d}.png", depth_png)
                    z.writestr("blob.bin", big)
                t = time.perf_counter()
                r = c.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=buf.getvalue(), headers={"content-type": "application/zip"})
                r.raise_for_status()
                upload_mb_s = len(buf.getvalue()) / 1e6 / (time.perf_counter() - t)
                aid = r.json()["artifact"]["id"]
                t = time.perf_counter()
                for _ in range(10):
                    assert len(c.get(f"/artifacts/{aid}/files/blob.bin").content) == len(big)
                whole = 10 * len(big) / 1e6 / (time.perf_counter() - t)
                t = time.perf_counter()
                for k in range(16):
                    part = c.get(f"/artifacts/{aid}/files/blob.bin", headers={"Range": f"bytes={k << 20}-{((k + 1) << 20) - 1}"})
                    assert part.status_code == 206 and part.content == big[k << 20 : (k + 1) << 20]
                ranged = len(big) / 1e6 / (time.perf_counter() - t)
                print(f"  upload {upload_mb_s:.0f} MB/s; download {whole:.0f} MB/s whole, {ranged:.0f} MB/s in 1 MB ranges")

                # Event latency over SSE.
                lat = []
                got = threading.Event()
                arrived: dict = {}

                def follow():
                    with contextlib.suppress(httpx.HTTPError), httpx.Client(base_url=st.base, timeout=None) as sc:
                        with sc.stream("GET", "/events", params={"types": "session.created", "max_seconds": 60}, headers={"Authorization": f"Bearer {token}"}) as resp:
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
                ev = {"n": len(lat), "p50_ms": round(statistics.median(lat), 1) if lat else None, "max_ms": round(max(lat), 1) if lat else None}
                print(f"  event latency over SSE: p50 {ev['p50_ms']} ms, max {ev['max_ms']} ms ({len(lat)} of 20 arrived)")
        finally:
            st.stop()
    targets = {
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
        "p50_ms": concurrent["list"]["p50_ms"],
        "p99_ms": concurrent["list"]["p99_ms"],
        "errors": errors,
        "concurrent_requests_per_s": rps,
        "upload_MBps": round(upload_mb_s, 1),
        "download_MBps": round(whole, 1),
        "range_download_MBps": round(ranged, 1),
        "sse_event_latency": ev,
        "targets_met": targets,
    }
