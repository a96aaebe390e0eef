"""``station demo``: the main job on virtual devices, through the station service.

It starts ``station serve`` (a child process: uvicorn on a loopback port, the SQLite file and the
Huey queue under ``OUT_DIR/station``, the embedded worker, the virtual camera with a virtual
subject and the simulated turntable firmware on a pseudo-terminal), then drives it only over the
REST API, as the operator's browser would: a session with two garments planned; the naked layer
captured, fused, fitted and rigged; each garment captured, fused and extracted, its automatic
segmentation approved; the dressed character built (with ``--leave-in-review``, the top garment
layer then reopened for review, to try painting it).  It then leaves the station running with the
web UI on the loopback port until Ctrl-C (``--no-serve`` stops instead, for scripts).
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Annotated

import httpx
import typer
from station.cli.errors import ExitCode, fail


class DemoError(RuntimeError):
    """A step of the demo failed; the message says which and why (the station log has the rest)."""


def _wait(api: httpx.Client, scan_id: int, say, timeout: float) -> dict:
    """Follow a scan to the end of its processing, printing the capture and job progress."""
    deadline = time.monotonic() + timeout
    last, shown = "", 0.0
    while time.monotonic() < deadline:
        scan = api.get(f"/scans/{scan_id}").json()
        if scan["state"] in ("ready", "in_review", "approved"):
            return scan
        if scan["state"] == "failed":
            raise DemoError(f"scan {scan_id} (layer {scan['layer']}) failed: {scan.get('failure_reason')}")
        cur = api.get("/devices").json().get("current") or {}
        if scan["state"] == "capturing" and cur.get("scan_id") == scan_id:
            line = f"    capturing: {float(cur.get('angle_deg') or 0.0):5.0f} deg, {cur.get('frames', 0)} frames"
        else:
            jobs = [j for j in api.get("/jobs", params={"scan_id": scan_id}).json()["items"] if j["state"] == "running"]
            line = "    " + (
                "; ".join(
                    f"{j['kind']} {100 * (j['progress'] or 0):3.0f}% {j.get('message') or ''}".rstrip() for j in jobs
                )
                or scan["state"]
            )
        # A line when the step changes, else every few seconds: progress, not a flood.
        step = line.split(":")[0].split("%")[0].rstrip("0123456789 ")
        if step != last or time.monotonic() - shown > 5.0:
            say(line)
            last, shown = step, time.monotonic()
        time.sleep(0.5)
    raise DemoError(f"scan {scan_id} did not finish within {timeout:.0f} s")


def run_demo(
    api: httpx.Client, garments: list[str], say, timeout: float = 900.0, leave_in_review: bool = False
) -> dict:
    """Scan a subject layer by layer through the API; returns the session and its character.

    ``leave_in_review``: once the character is made, reopen the top garment layer for review
    (``POST .../segmentation/reopen``), so that a reviewer trying the demo finds a layer to paint.
    """
    deadline = time.monotonic() + timeout
    while not (dev := api.get("/devices").json())["camera"].get("subject_ready"):
        if dev["camera"].get("subject_error"):
            raise DemoError(f"the virtual subject could not be built: {dev['camera']['subject_error']}")
        if time.monotonic() > deadline:
            raise DemoError("the booth did not become ready")
        time.sleep(0.5)
    r = api.post("/sessions", json={"name": "demo subject", "subject_ref": "DEMO-1", "garments": garments})
    if r.status_code != 201:
        raise DemoError(f"creating the session failed: {r.status_code} {r.text}")
    sid = r.json()["id"]
    say(f"session {sid}: naked, then {', '.join(garments)}")
    for layer in range(len(garments) + 1):
        what = "naked" if layer == 0 else garments[layer - 1]
        say(
            f"\nlayer {layer} ({what}): one rotation of the simulated turntable, then fusion"
            + (", fit and rig" if layer == 0 else " and garment extraction")
        )
        r = api.post(f"/sessions/{sid}/captures", json={"layer": layer})
        if r.status_code != 202:
            raise DemoError(f"capturing layer {layer} was refused: {r.status_code} {r.json().get('detail', r.text)}")
        _wait(api, r.json()["scan"]["id"], say, max(60.0, deadline - time.monotonic()))
        if layer == 0:
            body = api.get(f"/sessions/{sid}").json()["layers"][0]["artifacts"]["body"]
            m = api.get(f"/artifacts/{body['id']}/files/fit.json").json().get("measurements", {})
            say(
                f"    fitted and rigged: stature {m.get('stature_mm', 0):.0f} mm, residual {body['meta']['residuals']['scan_to_model_mean_mm']:.1f} mm"
            )
            continue
        seg = api.get(f"/sessions/{sid}/layers/{layer}/segmentation").json()
        n = sum(1 for x in seg["labels"] if x)
        say(
            f"    extracted: {n} of {len(seg['labels'])} review-mesh vertices labelled {what}; approving version {seg['version']}"
        )
        r = api.post(f"/sessions/{sid}/layers/{layer}/segmentation/approve", json={"version": seg["version"]})
        if r.status_code != 200:
            raise DemoError(f"approving layer {layer} failed: {r.status_code} {r.json().get('detail', r.text)}")
    say("\nbuilding the dressed character")
    while (r := api.get(f"/sessions/{sid}/character")).status_code == 404:
        failed = [
            j
            for j in api.get("/jobs", params={"session_id": sid, "kind": "dress"}).json()["items"]
            if j["state"] == "failed"
        ]
        if failed:
            raise DemoError(f"the dressed character failed: {failed[0].get('error')}")
        if time.monotonic() > deadline:
            raise DemoError("the dressed character was not made in time")
        time.sleep(0.5)
    out = {"session_id": sid, "character": r.json(), "in_review": None}
    if leave_in_review and garments:
        top = len(garments)
        seg = api.get(f"/sessions/{sid}/layers/{top}/segmentation").json()
        r2 = api.post(
            f"/sessions/{sid}/layers/{top}/segmentation/reopen",
            json={"version": seg["version"], "reason": "left in review by the demo, for a reviewer to try painting"},
        )
        if r2.status_code != 200:
            raise DemoError(
                f"reopening layer {top} for review failed: {r2.status_code} {r2.json().get('detail', r2.text)}"
            )
        say(
            f"layer {top} ({garments[-1]}) reopened for review: paint it in the web UI's Review page (the character is out of date until it is approved again)"
        )
        out["in_review"] = top
    return out


def demo(
    out_dir: Annotated[
        Path, typer.Option(help="Where the station keeps its data (database, queue, artifacts) and its log.")
    ] = Path("out/demo"),
    port: Annotated[int, typer.Option(help="Loopback port of the station (REST API and web UI).")] = 8470,
    garments: Annotated[
        str, typer.Option(help="Garments of the virtual subject, innermost first.")
    ] = "tshirt,trousers",
    seed: Annotated[int, typer.Option(help="Seed of the virtual subject.")] = 1,
    time_scale: Annotated[
        float, typer.Option(help="Turntable seconds per host second (1 = a real 30-second rotation).")
    ] = 5.0,
    serve: Annotated[
        bool, typer.Option(help="Keep the station running with the web UI after the scans (until Ctrl-C).")
    ] = True,
    leave_in_review: Annotated[
        bool,
        typer.Option(
            help="Reopen the top garment layer for review once the character is made, to try painting it "
            "(the character is then out of date, and cannot be animated, until the layer is approved again)."
        ),
    ] = False,
) -> None:
    """The main job on virtual devices: start the station, scan a virtual subject naked and after each garment through its API (capture, fusion, fit, extraction, approval, dressed character), and leave the web UI on a loopback port."""
    from station.service.processes import StationProcess, admin_token

    names = [g.strip() for g in garments.split(",") if g.strip()]
    out_dir = out_dir.resolve()
    data = out_dir / "station"
    # 10 frames per turntable second (300 per rotation): what two cores render and fuse in a few
    # minutes; a real OAK-D streams 30.
    settings = {"data_dir": data, "host": "127.0.0.1", "port": port, "time_scale": time_scale, "fps": 10.0, "virtual_subject_seed": seed,
                "virtual_subject_layers": ",".join(names), "log_level": "warning"}  # fmt: skip
    say = typer.echo
    token = admin_token(settings, name="demo")
    (out_dir / "token.txt").write_text(token + "\n")
    say(f"starting the station on http://127.0.0.1:{port} (data in {data}, log in {out_dir / 'station.log'})")
    try:
        st = StationProcess(settings, out_dir / "station.log").start(timeout=120)
    except RuntimeError as e:
        fail(f"the station did not start: {e}", ExitCode.FAILED)
    origin = st.base.rsplit("/api/v1", 1)[0]
    code = 0
    try:
        with st.client(token, timeout=60) as api:
            t0 = time.monotonic()
            got = run_demo(api, names, say, leave_in_review=leave_in_review)
            ch = got["character"]
            say(
                f"\ndressed character: artifact {ch['id']} ({', '.join(f['path'] for f in ch.get('files', []))}) in {time.monotonic() - t0:.0f} s"
            )
            say(
                f"\nweb UI: {origin}/#/session/{got['session_id']}   (sign in with the token in {out_dir / 'token.txt'})"
            )
            if got["in_review"]:
                say(
                    f"review:  {origin}/#/review/{got['session_id']}/{got['in_review']}   (layer {got['in_review']} is in review)"
                )
            elif names:
                top = len(names)
                say(
                    f"review:  {origin}/#/review/{got['session_id']}/{top}   (approved: 'Reopen for review' there to try painting)"
                )
            say(f"REST API: {st.base} (OpenAPI at {st.base}/docs), token: {token}")
        if serve:
            say("the station keeps running; Ctrl-C stops it")
            signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
            try:
                st.proc.wait()
            except KeyboardInterrupt:
                pass
    except DemoError as e:
        typer.secho(f"error: {e}\n(station log: {out_dir / 'station.log'})", fg=typer.colors.RED, err=True)
        code = 1
    except httpx.HTTPError as e:
        typer.secho(
            f"error: the station stopped answering: {e}\n(station log: {out_dir / 'station.log'})",
            fg=typer.colors.RED,
            err=True,
        )
        code = 1
    finally:
        st.stop()
    raise typer.Exit(code)
