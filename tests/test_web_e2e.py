"""The web front end end to end: Debian's Chromium (headless, driven by Playwright) against a real
station (`station serve` in a child process on a loopback port, with the virtual camera, the
simulated turntable on a pseudo-terminal, a real SQLite file and the embedded worker).

The tests run in file order and share one browser page and one station: sign in, create a
session, scan the naked layer and one garment while the progress arrives, look at them in 3D
(and measure the orbit frame rate), abort a capture, review and correct a segmentation, plots,
calibration, browsing, deleting a subject.  Parts whose station route does not exist yet skip,
naming the route.  Every page must render with no console error.  Screenshots of every page go
to ``out/web-e2e/`` (``LAYERSCAN_WEB_SCREENSHOTS`` overrides), with ``results.json`` (the frame
rate, timings).
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest

from station.bench.harness import FAST, free_port, serve_for_tests, wait_for

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "web"
CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         # WebGL on the CPU (SwiftShader): with --disable-gpu, Chromium gives WebGL only with these.
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # fmt: skip
SHOTS = Path(os.environ.get("LAYERSCAN_WEB_SCREENSHOTS", ROOT / "out" / "web-e2e"))
VIEWPORT = {"width": 1366, "height": 768}

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="Debian's chromium is not installed (apt-get install -y chromium)"
    ),
    pytest.mark.skipif(
        shutil.which("npm") is None,
        reason="node and npm are needed to build the front end (apt-get install -y nodejs npm)",
    ),
]

from playwright import sync_api  # noqa: E402  (declared in the test extra; only Chromium may be absent)

RESULTS: dict = {}


# --- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dist() -> Path:
    subprocess.run([str(WEB / "build.sh")], check=True, cwd=WEB, timeout=600)
    assert (WEB / "dist" / "index.html").exists()
    return WEB / "dist"


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *a):
        pass


@pytest.fixture(scope="module")
def static_server(dist):
    """web/dist on its own loopback port, for as long as the station does not serve it itself."""
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), functools.partial(_Quiet, directory=str(dist)))
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()


@pytest.fixture(scope="module")
def station(tmp_path_factory, static_server):
    d = tmp_path_factory.mktemp("web-station")
    settings = {
        **FAST,
        "data_dir": d / "data",
        # A scan of about 30k vertices (5 mm voxels, decimated to 30,000) for the frame-rate
        # measurement; fewer frames than FAST to keep the fusion short.
        "fps": 4.0,
        "fusion_voxel_size": 0.005,
        "fusion_target_vertices": 30000,
        # FAST's 5 s lease is too short for a 30k-vertex fusion on a busy two-core machine (the
        # job is taken over and restarted); the default is 30 s.
        "job_lease_seconds": 30.0,
        "cors_origins": json.dumps([static_server]),
    }
    yield from serve_for_tests(settings, d)


@pytest.fixture(scope="module")
def openapi(station) -> dict:
    st, _ = station
    return httpx.get(f"{st.base}/openapi.json", timeout=10).json()


def _has(openapi: dict, method: str, template: str) -> bool:
    shape = re.sub(r"\{[^}]*\}", "{}", "/api/v1" + template)
    return any(
        re.sub(r"\{[^}]*\}", "{}", p) == shape and method.lower() in ops for p, ops in openapi.get("paths", {}).items()
    )


def _need(openapi: dict, *routes: str) -> None:
    """The routes a page uses must be in the station's OpenAPI schema: a missing one is a failure
    (the page would break), never a skip."""
    missing = [r for r in routes if not _has(openapi, *r.split(" ", 1))]
    assert not missing, "the station does not offer " + ", ".join(
        f"{r.split(' ', 1)[0]} /api/v1{r.split(' ', 1)[1]}" for r in missing
    )


@pytest.fixture(scope="module")
def ui_url(station, static_server) -> str:
    """The station's own root when it serves the front end, else the static copy pointed at it."""
    st, _ = station
    origin = st.base.rsplit("/api/v1", 1)[0]
    try:
        r = httpx.get(origin + "/", timeout=5)
        if r.status_code == 200 and "Layerscan station" in r.text:
            RESULTS["served_by"] = "station"
            return origin + "/"
    except httpx.HTTPError:
        pass
    RESULTS["served_by"] = "static server (the station does not serve web/dist yet)"
    return f"{static_server}/?station={origin}"


@pytest.fixture(scope="module")
def browser_page(tmp_path_factory, station):
    # Depends on the station so that the browser (and its event stream) closes before the station stops.
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(CHROMIUM), headless=True,
                                                   args=FLAGS, viewport=VIEWPORT, device_scale_factor=1)  # fmt: skip
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.set_default_timeout(30_000)
        errors: list[str] = []
        page.on(
            "console",
            lambda m: (
                errors.append(f"console.{m.type}: {m.text[:500]} ({m.location.get('url', '')})")
                if m.type == "error"
                else None
            ),
        )
        page.on("pageerror", lambda e: errors.append(f"page error: {str(e)[:500]}"))
        page._layerscan_errors = errors  # type: ignore[attr-defined]
        page._layerscan_playwright = p  # type: ignore[attr-defined]  (a test may open a browser of its own: a touch screen)
        yield page
        ctx.close()


@pytest.fixture
def page(browser_page):
    """The shared page; every test must leave it without console errors."""
    errors = browser_page._layerscan_errors
    errors.clear()
    yield browser_page
    assert not errors, "console errors:\n" + "\n".join(errors)


@pytest.fixture(scope="module", autouse=True)
def _results():
    yield
    SHOTS.mkdir(parents=True, exist_ok=True)
    (SHOTS / "results.json").write_text(json.dumps(RESULTS, indent=1) + "\n")


def shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def assert_accessible(page) -> None:
    """Every button, link, field and select on the page has an accessible name; fields have labels."""
    nameless = page.evaluate(
        """() => {
          const out = [];
          const name = (el) => (el.getAttribute('aria-label') || el.getAttribute('aria-labelledby') && document.getElementById(el.getAttribute('aria-labelledby'))?.textContent
                                || (el.labels && el.labels.length && el.labels[0].textContent) || el.getAttribute('title') || el.textContent || el.getAttribute('alt') || el.getAttribute('placeholder') || '').trim();
          for (const el of document.querySelectorAll('button, a[href], input:not([type=hidden]), select, textarea, [role=tab], canvas, img')) {
            if (el.closest('[hidden]') || el.offsetParent === null && el.tagName !== 'CANVAS') continue;
            if (['INPUT', 'SELECT', 'TEXTAREA'].includes(el.tagName) && !(el.labels && el.labels.length) && !el.getAttribute('aria-label')) out.push(el.outerHTML.slice(0, 120));
            else if (!name(el)) out.push(el.outerHTML.slice(0, 120));
          }
          return out;
        }"""
    )
    assert not nameless, f"elements without an accessible name or label: {nameless}"


def wait_js(page, expr: str, timeout: float = 60.0, what: str | None = None):
    return wait_for(lambda: page.evaluate(expr), timeout, what or expr, interval=0.25)


# --- the tests -----------------------------------------------------------------------------------


def test_sign_in(page, ui_url, station):
    """The login page refuses a malformed token, accepts the admin token and opens the console."""
    _, token = station
    page.goto(ui_url)
    page.get_by_label("API token").wait_for()
    assert_accessible(page)
    shot(page, "01-login")
    page.get_by_label("API token").fill("not a token")
    page.get_by_test_id("sign-in").click()
    page.get_by_role("alert").filter(has_text="A token reads lsk_").wait_for()
    page.get_by_label("API token").fill(token)
    page.get_by_test_id("sign-in").click()
    page.get_by_role("heading", name="Devices").wait_for()
    page.locator("#station-state[data-state=live]").wait_for()
    assert_accessible(page)


def test_create_session_and_scan_two_layers(page, station, api):
    """Create a session from the form, scan layer 0 (with the "s" shortcut) and layer 1 (the
    t-shirt) from the console, watch the progress arrive (angle, frames, progress bar), and see
    each fused layer in the job queue, the layer plan and the 3D view."""
    page.get_by_test_id("new-session-name").fill("e2e subject")
    page.locator("#new-ref").fill("E2E-1")
    page.get_by_test_id("plan-tshirt").check()
    page.get_by_test_id("create-session").click()
    page.get_by_role("heading", name=re.compile(r"Session #\d+: e2e subject")).wait_for()
    sid = int(re.search(r"#/session/(\d+)", page.url).group(1))
    RESULTS["session_id"] = sid
    plan = page.get_by_test_id("layer-plan")
    assert plan.locator("tr[data-layer='1'] td").first.inner_text() == "T-shirt"
    # The virtual subject is built in the background: the scan button waits for the booth.
    wait_js(page, "!document.querySelector('[data-testid=scan-next]').disabled", 180, "the booth to be ready")
    assert_accessible(page)
    shot(page, "02-console-new-session")

    t0 = time.monotonic()
    before = page.evaluate("window.layerscan.stats.progressEvents")
    page.evaluate("document.activeElement && document.activeElement.blur()")
    page.keyboard.press("s")  # the shortcut shown on the button
    wait_js(
        page, "document.querySelector('[data-testid=capture]').dataset.state === 'running'", 30, "the capture to start"
    )
    wait_js(page, f"window.layerscan.stats.progressEvents > {before}", 60, "capture.progress events")
    wait_js(
        page,
        "Number(document.querySelector('[data-testid=capture-frames]').textContent) > 0",
        30,
        "frames in the capture panel",
    )
    angle = float(page.get_by_test_id("capture-angle").inner_text())
    shot(page, "03-console-capturing")
    plan.locator("tr[data-layer='0'][data-state='ready']").wait_for(timeout=180_000)
    RESULTS["layer0_seconds"] = round(time.monotonic() - t0, 1)
    seen = page.evaluate("window.layerscan.stats")
    assert seen["progressEvents"] > before and seen["lastProgress"]["frames"] > 0, seen
    assert 0.0 <= angle <= 370.0
    wait_js(page, "Number(document.querySelector('.layers-3d').dataset.meshes || 0) >= 1", 60, "layer 0 in the 3D view")

    t0 = time.monotonic()
    assert page.get_by_test_id("scan-garment").input_value() == "tshirt"
    wait_js(page, "!document.querySelector('[data-testid=scan-next]').disabled", 60, "the booth to be free")
    assert "Scan layer 1 (T-shirt)" in page.get_by_test_id("scan-next").inner_text()
    page.get_by_test_id("scan-next").click()
    plan.locator("tr[data-layer='1'][data-state='in_review']").wait_for(timeout=180_000)
    RESULTS["layer1_seconds"] = round(time.monotonic() - t0, 1)
    wait_js(page, "Number(document.querySelector('.layers-3d').dataset.meshes || 0) >= 2", 60, "layer 1 in the 3D view")
    jobs = page.get_by_test_id("jobs")
    assert jobs.locator("li[data-kind='fuse'][data-state='succeeded']").count() >= 2
    assert jobs.locator("li[data-kind='capture'][data-state='succeeded']").count() >= 2
    page.wait_for_timeout(500)
    shot(page, "04-console-two-layers")
    layers = api.get(f"/sessions/{sid}").json()["layers"]
    assert [(x["layer"], x["state"], x["garment"]) for x in layers] == [(0, "ready", None), (1, "in_review", "tshirt")]


def test_layers_in_3d_show_hide_and_frame_rate(page):
    """Each finished layer is a check box in the 3D view; orbiting the ~30k-vertex scan is
    measured (frame rate in headless Chromium with software GL, recorded in results.json)."""
    view = page.locator(".layers-3d")
    assert view.get_attribute("data-visible") == "layer-1-scan"
    page.get_by_test_id("show-layer-0-scan").check()
    page.get_by_test_id("show-layer-1-scan").uncheck()
    wait_js(page, "document.querySelector('.layers-3d').dataset.visible === 'layer-0-scan'", 5)
    shot(page, "05-console-layer0")
    page.locator("#side-by-side").check()
    page.get_by_test_id("show-layer-1-scan").check()
    page.wait_for_timeout(300)
    shot(page, "05-console-side-by-side")
    page.locator("#side-by-side").uncheck()
    page.get_by_test_id("show-layer-0-scan").uncheck()
    # Orbit with the mouse and the keyboard: the view must keep answering.
    canvas = page.locator(".layers-3d canvas")
    box = canvas.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 120, box["y"] + box["height"] / 2 + 20, steps=8)
    page.mouse.up()
    canvas.focus()
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("+")
    bench = page.evaluate("window.layerscan.hooks.benchOrbit(3)")
    RESULTS["orbit"] = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in bench.items()}
    print("orbit frame rate:", json.dumps(RESULTS["orbit"]))
    assert bench["vertices"] >= 20000, bench  # the one visible layer, decimated to about 30,000
    assert bench["frames"] > 0 and bench["fps"] > 0
    assert bench["renderer"].strip(), bench  # WebGL came up and named its renderer (SwiftShader without a GPU)


def test_abort_a_capture_shows_what_to_do(page, api):
    """A long re-scan of layer 1, aborted with Escape: the platter stops, the capture fails with
    the reason, and the console says what to do next (scan again), with the button for it."""
    page.get_by_test_id("scan-seconds").fill("400")  # 20 s at the time scale of 20
    before = page.get_by_test_id("capture").get_attribute("data-job")
    page.get_by_test_id("rescan-1").click()
    wait_js(
        page,
        f"document.querySelector('[data-testid=capture]').dataset.job !== {json.dumps(before)}",
        30,
        "the new capture",
    )
    wait_js(
        page,
        "document.querySelector('[data-testid=capture]').dataset.state === 'running' && Number(document.querySelector('[data-testid=capture-progress]').value) > 0.01",
        60,
        "the platter to turn",
    )
    page.get_by_test_id("abort").wait_for(state="visible")
    wait_js(page, "!document.querySelector('[data-testid=abort]').disabled", 30, "the abort button")
    page.keyboard.press("Escape")
    err = page.get_by_test_id("errors").get_by_role("alert").filter(has_text="Capture aborted")
    err.wait_for(timeout=60_000)
    assert "aborted by" in err.inner_text()
    assert "What to do" in err.inner_text() and "scan the layer again" in err.inner_text().lower()
    assert err.get_by_role("button", name="Scan the layer again").is_visible()
    page.get_by_test_id("scan-seconds").fill("")
    sid = RESULTS["session_id"]
    scans = api.get(f"/sessions/{sid}/scans", params={"layer": 1}).json()["items"]
    assert scans[0]["state"] == "failed" and "aborted by" in scans[0]["failure_reason"]
    page.get_by_test_id("layer-plan").locator(
        "tr[data-layer='1'][data-state='in_review']"
    ).wait_for()  # the earlier version stays current
    shot(page, "06-console-aborted")


@pytest.fixture(scope="module")
def poller(station, api):
    """A client with a token of its own for the tests' polling, so that its audit entries do not
    crowd the browser's out of the audit page (test_browse_... filters by the browser's actor)."""
    st, _ = station
    token = api.post("/tokens", json={"name": "e2e poller", "role": "operator"}).json()["token"]
    with st.client(token) as c:
        yield c


def _layer_settled(poller, layer: int) -> dict | None:
    """The layer's newest scan once it waits for review and none of the session's jobs runs."""
    sid = RESULTS["session_id"]
    newest = poller.get(f"/sessions/{sid}/scans", params={"layer": layer}).json()["items"][0]
    busy = [
        j
        for j in poller.get("/jobs", params={"session_id": sid}).json()["items"]
        if j["state"] in ("queued", "running")
    ]
    return newest if newest["state"] == "in_review" and not busy else None


def test_live_depth_preview_and_growing_mesh(page, poller, openapi):
    """During a capture the console shows the live depth image and the growing fused mesh."""
    _need(openapi, "GET /devices/preview/depth", "GET /devices/preview/mesh")
    before = poller.get(f"/sessions/{RESULTS['session_id']}/scans", params={"layer": 1}).json()["items"][0]["id"]
    page.get_by_test_id("rescan-1").click()
    page.get_by_test_id("depth-preview").wait_for(state="visible", timeout=60_000)
    wait_js(page, "document.querySelector('.layers-3d').dataset.visible.includes('live')", 60, "the growing mesh")
    # The re-scan is a new version of layer 1: wait for *its* extraction (the row of the layer plan
    # may still show the earlier version's state for a moment), so the review sees the newest garment.
    wait_for(
        lambda: (s := _layer_settled(poller, 1)) and s["id"] != before and s,
        240,
        "the re-scanned layer 1 to wait for review",
        interval=1.0,
    )
    page.get_by_test_id("layer-plan").locator("tr[data-layer='1'][data-state='in_review']").wait_for(timeout=60_000)


def test_shortcuts_dialog(page):
    page.evaluate(
        "document.activeElement && document.activeElement.blur()"
    )  # single keys do not fire while typing in a field
    page.keyboard.press("?")
    dlg = page.get_by_role("dialog", name="Keyboard shortcuts")
    dlg.wait_for()
    text = dlg.inner_text()
    for needle in ("Scan the next layer", "Abort the running capture", "New session", "Go to Review"):
        assert needle in text
    shot(page, "07-shortcuts")
    page.keyboard.press("Escape")
    dlg.wait_for(state="hidden")


def test_segmentation_review(page, api, poller, openapi):
    """Open the review of layer 1, paint a region of the garment as "not garment" (undo, redo),
    submit: the station re-extracts and the new labels and garment show; approve."""
    _need(openapi, "GET /sessions/{session_id}/layers/{layer}/segmentation", "POST /sessions/{session_id}/layers/{layer}/segmentation",
          "POST /sessions/{session_id}/layers/{layer}/segmentation/approve")  # fmt: skip
    sid = RESULTS["session_id"]
    wait_for(lambda: _layer_settled(poller, 1), 240, "layer 1 to wait for review with no job running", interval=1.0)
    page.goto(page.url.split("#")[0] + f"#/review/{sid}/1")
    page.get_by_test_id("review-viewer").locator("canvas").wait_for()
    root = page.locator("main")
    wait_js(page, "document.querySelector('main').dataset.version !== undefined", 60)
    assert_accessible(page)
    shot(page, "08-review")
    v0 = int(root.get_attribute("data-version"))
    g0 = int(root.get_attribute("data-garment-count"))
    page.get_by_test_id("tool-not").click()
    target = page.evaluate("window.layerscan.hooks.reviewTarget(1)")
    assert target, "no visible garment vertex to paint"
    page.mouse.move(target["x"] - 15, target["y"])
    page.mouse.down()
    page.mouse.move(target["x"] + 15, target["y"] + 10, steps=10)
    page.mouse.up()
    g1 = int(root.get_attribute("data-garment-count"))
    assert g1 < g0, (g0, g1)
    page.keyboard.press("Control+z")
    assert int(root.get_attribute("data-garment-count")) == g0
    page.keyboard.press("Control+Shift+z")
    assert int(root.get_attribute("data-garment-count")) == g1
    painted = page.evaluate("window.layerscan.hooks.reviewLabels()")
    shot(page, "09-review-painted")
    page.get_by_test_id("submit").click()
    page.get_by_test_id("submit-result").wait_for(timeout=180_000)
    assert int(root.get_attribute("data-version")) > v0
    seg = api.get(f"/sessions/{sid}/layers/1/segmentation").json()
    flipped = [i for i, (a, b) in enumerate(zip(painted, seg["labels"])) if a == 0 and b == 0]
    assert flipped and int(root.get_attribute("data-garment-count")) < g0
    page.get_by_test_id("show-garment").wait_for()
    shot(page, "10-review-reextracted")
    page.get_by_test_id("approve").click()
    page.get_by_test_id("approve-result").wait_for(timeout=60_000)
    assert root.get_attribute("data-state") == "approved"
    shot(page, "11-review-approved")


def test_animate_the_scanned_character(page, poller, openapi):
    """The approval above made the dressed character from the scans: 1 s of a library clip in the
    three modes from the animation page (the full preview is tested on a virtual subject in
    test_web_animation_e2e.py); every view draws the scanned body, and scrubbing changes them all."""
    _need(
        openapi,
        "GET /sessions/{session_id}/clips",
        "POST /sessions/{session_id}/animations",
        "GET /sessions/{session_id}/animations",
    )
    sid = RESULTS["session_id"]
    wait_for(
        lambda: poller.get(f"/sessions/{sid}/character").status_code == 200, 240, "the dressed character", interval=1.0
    )
    clips = [c["id"] for c in poller.get(f"/sessions/{sid}/clips").json()["items"] if not c["error"]]
    if "games105_walk60.bvh" not in clips:
        pytest.skip("the shared motion clips are not in the station's mocap_dir")
    page.goto(page.url.split("#")[0] + f"#/session/{sid}")
    page.get_by_test_id("animation-link").click()
    wait_js(
        page,
        "!document.querySelector('[data-testid=animate]')?.disabled",
        60,
        "the animate button (the page sees the character and the clips)",
    )
    page.get_by_test_id("anim-clip").select_option("games105_walk60.bvh")
    page.get_by_test_id("anim-seconds").fill("1")
    t0 = time.monotonic()
    page.get_by_test_id("animate").click()
    page.locator("main[data-state=ready]").wait_for(timeout=300_000)
    RESULTS["animation_seconds"] = round(time.monotonic() - t0, 1)
    views = page.evaluate("window.layerscan.hooks.animationViews()")
    assert [v["mode"] for v in views] == ["lbs", "physics", "blend"] and all(v["drawn"] > 0.02 for v in views), views
    canvases = "[...document.querySelectorAll('.anim-view canvas')].map((c) => c.toDataURL())"
    before = page.evaluate(canvases)
    page.get_by_test_id("scrub").fill("25")
    assert page.locator("main").get_attribute("data-frame") == "25"
    assert all(a != b for a, b in zip(before, page.evaluate(canvases)))
    assert_accessible(page)
    shot(page, "11b-animation-scanned")


def test_plot_fusion_drift(page):
    """The plots page draws the fusion drift over the rotation of both layers (from scan.json)."""
    sid = RESULTS["session_id"]
    page.goto(page.url.split("#")[0] + f"#/plots/{sid}")
    drift = page.get_by_test_id("plot-drift")
    drift.locator("svg.chart polyline").first.wait_for(timeout=60_000)
    assert drift.get_attribute("data-series") == "2"
    assert "loop-closure drift" in drift.inner_text()
    assert_accessible(page)
    shot(page, "12-plots")


def test_plot_fit_residual(page, openapi):
    """The fit residual as a colour map on the body: the station's map when it offers one, else
    computed in the browser from the layer-0 artifacts (fitted.ply to scan.ply)."""
    panel = page.get_by_test_id("plot-residual")
    panel.locator("canvas").wait_for(timeout=60_000)
    assert panel.locator(".legend-bar").count() == 1
    source = panel.get_attribute("data-source")
    RESULTS["fit_residual_source"] = source
    if not _has(openapi, "GET", "/sessions/{session_id}/layers/{layer}/fit/residual"):
        assert source == "browser" and "fitted.ply" in panel.inner_text()
    stats = panel.locator("p.small").first.inner_text()
    median_mm = float(re.search(r"median ([0-9.]+) mm", stats).group(1))
    RESULTS["fit_residual_median_mm"] = median_mm
    assert 0 <= median_mm < 30, stats  # a fitted body lies within millimetres of its scan
    shot(page, "12b-plots-residual")


def test_plot_clearance(page, openapi):
    _need(openapi, "GET /sessions/{session_id}/layers/{layer}/clearance")
    panel = page.get_by_test_id("plot-clearance")
    panel.locator("canvas").wait_for()
    assert panel.locator(".legend-bar").count() == 1


def test_calibration_page(page):
    """Run the axis calibration from its page (the virtual booth renders the board) and see the
    recovered axis."""
    page.goto(page.url.split("#")[0] + "#/calibration")
    page.get_by_test_id("run-calibration").wait_for()
    assert_accessible(page)
    shot(page, "13-calibration-before")
    page.get_by_test_id("run-calibration").click()
    wait_js(
        page,
        "['succeeded', 'failed'].includes(document.querySelector('main').dataset.state)",
        240,
        "the calibration to finish",
    )
    assert page.locator("main").get_attribute("data-state") == "succeeded", page.locator("main").inner_text()
    residual = page.get_by_test_id("axis-residual").inner_text()
    assert residual.endswith("mm") and float(residual.split()[0]) < 5
    direction = [float(x) for x in page.get_by_test_id("axis-direction").inner_text().strip("()").split(",")]
    assert abs(sum(x * x for x in direction) - 1) < 1e-3
    page.wait_for_timeout(300)
    shot(page, "14-calibration-done")


def test_browse_sessions_subjects_audit_events(page):
    base = page.url.split("#")[0]
    page.goto(base + "#/browse/sessions")
    table = page.get_by_test_id("sessions-table")
    table.get_by_role("cell", name="e2e subject").wait_for()
    assert_accessible(page)
    shot(page, "15-browse-sessions")
    page.get_by_role("tab", name="Subjects").click()
    page.get_by_test_id("subject-list").get_by_text("E2E-1 (e2e subject)").wait_for()
    shot(page, "16-browse-subjects")
    page.get_by_role("tab", name="Audit log").click()
    page.locator("#audit-actor").fill("test (")  # the browser's token (admin_token's name), not the tests' poller
    page.get_by_role("button", name="Filter").click()
    audit = page.get_by_test_id("audit-table")
    # The page shows the newest entries: the session's creation may be far down by now, its reads are not.
    audit.get_by_role("cell", name=f"/api/v1/sessions/{RESULTS['session_id']}", exact=True).first.wait_for()
    assert audit.locator("tr", has_text="/captures").count() >= 2
    shot(page, "17-browse-audit")
    page.get_by_role("tab", name="Events").click()
    page.get_by_test_id("events-table").get_by_role(
        "cell", name=re.compile(r"^scan\.(ready|in_review|approved)$")
    ).first.wait_for()
    shot(page, "18-browse-events")


def test_delete_subject_with_confirmation(page, api, openapi):
    _need(openapi, "DELETE /sessions/{session_id}")
    s = api.post("/sessions", json={"name": "to delete", "subject_ref": "DEL-1"}).json()
    page.goto(page.url.split("#")[0] + "#/browse/subjects")
    item = page.get_by_test_id("subject-list").locator("li", has_text="DEL-1")
    item.get_by_role("button", name="Delete subject…").click()
    dlg = page.get_by_role("dialog")
    ok = dlg.get_by_test_id("confirm-ok")
    assert ok.is_disabled()
    dlg.get_by_test_id("confirm-input").fill("DEL-1")
    ok.click()
    item.wait_for(state="detached")
    assert api.get(f"/sessions/{s['id']}").status_code == 404
