"""The review and the roles as their users live them (issue 21, items 2, 3, 6, 7, 8, 10), in
Debian's Chromium against a real station (the fixtures of ``test_web_e2e.py``: the built front
end, the browser; a station of this module's own, which the outage test stops and starts again).

One subject is scanned through the API (naked, then a t-shirt) and its t-shirt layer reviewed in
the browser as a reviewer would: a refused token, the reviewer's role on the controls, a piece
painted apart from the garment (it was silently dropped), leaving with unsaved paint, an
approved layer read-only then reopened, the figures on screen, and the station going away and
coming back.  Every page is checked for console errors; the only ones let through are the
browser's own lines for the requests a test makes fail on purpose (401 for a refused token,
connection refused while the station is stopped).  Screenshots go to ``out/web-review-ux/``.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from station.bench.harness import FAST, StationProcess, admin_token, wait_for
from tests.test_web_e2e import ROOT, assert_accessible, browser_page, dist, pytestmark, static_server, wait_js  # noqa: F401  (fixtures and marks)

SHOTS = Path(os.environ.get("LAYERSCAN_WEB_SCREENSHOTS_UX", ROOT / "out" / "web-review-ux"))
TABLET = {"width": 1024, "height": 768}
DESKTOP = {"width": 1440, "height": 900}


@pytest.fixture(scope="module")
def station(tmp_path_factory, static_server):  # noqa: F811
    """A station of this module (it serves web/dist itself); stopped and started again by the outage test."""
    d = tmp_path_factory.mktemp("ux-station")
    # FAST with fewer frames per turn: the scans here only need a garment to review.
    settings = {
        **FAST,
        "data_dir": d / "data",
        "fps": 3.0,
        "job_lease_seconds": 30.0,
        "cors_origins": json.dumps([static_server]),
    }
    token = admin_token(settings)
    st = StationProcess(settings, d / "station.log").start()
    yield st, token
    code = st.stop()
    log = st.log()
    assert code == 0, log[-3000:]
    assert "Traceback" not in log, log[-5000:]


@pytest.fixture(scope="module")
def ui(station) -> str:
    st, _ = station
    origin = st.base.rsplit("/api/v1", 1)[0]
    assert "Layerscan station" in httpx.get(origin + "/", timeout=10).text, (
        "the station does not serve the built front end"
    )
    return origin + "/"


@pytest.fixture(scope="module")
def tokens(station, api) -> dict[str, str]:
    """A reviewer's and an asset system's token (the admin's is the station fixture's)."""
    return {
        role: api.post("/tokens", json={"name": f"ux {role}", "role": role}).json()["token"]
        for role in ("reviewer", "asset")
    }


@pytest.fixture(scope="module")
def subject(api) -> int:
    """A session scanned naked and in a t-shirt; its layer 1 waits for review."""
    wait_for(lambda: api.get("/devices").json()["camera"].get("subject_ready"), 120, "the virtual subject")
    sid = api.post("/sessions", json={"name": "ux subject", "subject_ref": "UX-1", "garments": ["tshirt"]}).json()["id"]
    for layer, done in ((0, "ready"), (1, "in_review")):
        scan = api.post(f"/sessions/{sid}/captures", json={"layer": layer}).json()["scan"]["id"]
        wait_for(
            lambda: (s := api.get(f"/scans/{scan}").json()["state"]) in (done, "failed") and s,
            240,
            f"layer {layer} to be {done}",
            interval=0.5,
        )
        assert api.get(f"/scans/{scan}").json()["state"] == done
    return sid


@pytest.fixture
def page(browser_page, ui, tokens):  # noqa: F811
    """The shared page, signed in as the reviewer whichever test ran before (a test may sign in as
    someone else); a test leaves it without console errors but those it expects (``page._allow``)."""
    origin = ui.rstrip("/")
    if not browser_page.url.startswith(origin):
        browser_page.goto(ui + "#/login")
    key = f"layerscan.token@{origin}"
    if browser_page.evaluate("k => localStorage.getItem(k)", key) != tokens["reviewer"]:
        browser_page.evaluate("([k, t]) => localStorage.setItem(k, t)", [key, tokens["reviewer"]])
        browser_page.reload()
    errors = browser_page._layerscan_errors
    errors.clear()
    browser_page._allow = []
    yield browser_page
    left = [e for e in errors if not any(re.search(a, e) for a in browser_page._allow)]
    assert not left, "console errors:\n" + "\n".join(left)


def shot(page, name: str, size: dict | None = None) -> None:
    """A screenshot at the desktop size, and at the tablet size too when ``size`` is TABLET."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))
    if size is not None:
        page.set_viewport_size(size)
        page.wait_for_timeout(300)
        page.screenshot(path=str(SHOTS / f"{name}-{size['width']}.png"))
        page.set_viewport_size(DESKTOP)


def sign_in(page, token: str) -> None:
    page.get_by_label("API token").fill(token)
    page.get_by_test_id("sign-in").click()


def open_review(page, ui: str, sid: int) -> None:
    page.goto(f"{ui}#/review/{sid}/1")
    page.get_by_test_id("review-viewer").locator("canvas").wait_for()
    wait_js(page, "document.querySelector('main').dataset.version !== undefined", 60)
    # Two drawn frames: the view is framed on the mesh before a test picks a point on the screen.
    page.evaluate("new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")


def paint(page, target: dict, tool: str = "tool-garment") -> None:
    page.get_by_test_id(tool).click()
    page.mouse.move(target["x"] - 12, target["y"])
    page.mouse.down()
    page.mouse.move(target["x"] + 12, target["y"] + 8, steps=10)
    page.mouse.up()


# --- the tests -----------------------------------------------------------------------------------


def test_refused_token_goes_to_login_with_the_reason_then_to_the_page_asked_for(page, ui, subject, tokens):
    """Item 8: a saved token the station does not know opens the login page saying why; signing in
    lands on the page that was asked for, with the name and role in the top bar; the hint names
    the station's real roles (no "viewer")."""
    page.set_viewport_size(DESKTOP)
    page._allow = [r"status of 401"]  # the browser's own line for the refused token's requests
    origin = ui.rstrip("/")
    page.goto(ui + "#/login")
    page.evaluate("([k, t]) => localStorage.setItem(k, t)", [f"layerscan.token@{origin}", "lsk_AAAAAAAA_" + "B" * 32])
    page.goto(f"{ui}#/plots/{subject}")
    page.reload()
    reason = page.get_by_test_id("login-reason")
    reason.wait_for()
    assert "refused the saved token" in reason.inner_text() and "Sign in with a valid token" in reason.inner_text()
    assert f"#/plots/{subject}" in page.get_by_test_id("login-next").inner_text()
    hint = page.get_by_test_id("roles-hint").inner_text()
    assert all(r in hint for r in ("asset", "reviewer", "operator", "admin")) and "viewer" not in hint.replace(
        "reviewer", ""
    ), hint
    assert_accessible(page)
    shot(page, "01-login-refused", TABLET)
    sign_in(page, tokens["reviewer"])
    wait_js(page, f"location.hash === '#/plots/{subject}'", 30, "the page asked for")
    page.get_by_test_id("whoami").wait_for()
    assert page.get_by_test_id("whoami").inner_text() == "ux reviewer · reviewer"


def test_a_reviewer_sees_the_booth_controls_disabled_with_the_reason(page, ui, subject):
    """Item 8: the reviewer's console and calibration page: Create session, Scan, Re-scan and Run
    calibration are disabled before any click, and the page says why."""
    page.goto(f"{ui}#/session/{subject}")
    page.get_by_test_id("layer-plan").wait_for()
    wait_js(
        page,
        "document.querySelector('[data-testid=scan-next]') && document.querySelector('[data-testid=scan-next]').disabled",
        30,
    )
    for testid in ("create-session", "scan-next", "rescan-0", "rescan-1"):
        el = page.get_by_test_id(testid)
        assert el.is_disabled() and "reviewer" in el.get_attribute("title"), testid
    page.wait_for_timeout(
        2500
    )  # a devices poll later (the console re-enables its buttons as the booth frees): still disabled
    assert page.get_by_test_id("scan-next").is_disabled()
    assert "Signed in as ux reviewer (reviewer)" in page.get_by_test_id("role-note").inner_text()
    shot(page, "02-console-reviewer", TABLET)
    page.goto(f"{ui}#/calibration")
    page.get_by_test_id("run-calibration").wait_for()
    wait_js(page, "document.querySelector('[data-testid=run-calibration]').disabled", 10)


def test_a_piece_painted_apart_from_the_garment_is_kept_and_the_result_says_what_was_kept(page, ui, subject, api):
    """Item 2: 25-odd vertices painted as garment well away from the t-shirt (they were all
    reverted: the re-extraction kept only the largest piece of the labels); the new version keeps
    them, and the success box says how many were kept and why the rest went."""
    open_review(page, ui, subject)
    before = api.get(f"/sessions/{subject}/layers/1/segmentation").json()
    # 20 cm: the 6 cm brush dragged 24 px across (3-4 cm at this zoom) must stay 5 cm clear of the garment
    target = page.evaluate("window.layerscan.hooks.reviewTargetApart(0, 0.2)")
    assert target, "no visible spot 20 cm from the garment"
    page.keyboard.press("]")
    page.keyboard.press("]")  # a 6 cm brush: the stroke is larger than a slip of the brush (40 cm²)
    paint(page, target)
    painted = np.array(page.evaluate("window.layerscan.hooks.reviewLabels()"))
    base = np.array(before["labels"])
    added = np.flatnonzero((painted == 1) & (base == 0))
    assert len(added), f"the stroke at {target} painted nothing"
    V = np.array(before["vertices"])
    gap = np.min(np.linalg.norm(V[added][:, None] - V[base == 1][None], axis=2))
    assert len(added) >= 15 and gap > 0.05, (len(added), gap)  # a piece of its own, apart from the garment
    page.get_by_test_id("submit").click()
    box = page.get_by_test_id("submit-result")
    box.wait_for(timeout=120_000)
    after = api.get(f"/sessions/{subject}/layers/1/segmentation").json()
    kept = int(np.array(after["labels"])[added].sum())
    assert after["version"] == before["version"] + 1 and kept >= 0.8 * len(added), (kept, len(added))
    o = after["correction"]
    assert (o["added"], o["added_kept"]) == (len(added), kept) and o["base_version"] == before["version"], o
    assert f"{kept} of {len(added)} vertices painted garment kept" in box.inner_text()
    if kept < len(added):
        assert "Not kept, and why" in box.inner_text() and "hem is smoothed" in box.inner_text()
    shot(page, "03-review-piece-kept", TABLET)


def test_leaving_with_unsaved_paint_asks_first(page, ui, subject):
    """Item 3: "← Session" and the nav bar ask before discarding unsubmitted paint; staying keeps it."""
    open_review(page, ui, subject)
    paint(page, page.evaluate("window.layerscan.hooks.reviewTarget(1)"), "tool-not")
    changed = page.locator("main").get_attribute("data-changed")
    assert int(changed) > 0
    page.get_by_role("link", name="← Session").click()
    dlg = page.get_by_role("dialog", name="Leave without submitting?")
    dlg.wait_for()
    assert f"{changed} painted vertices" in dlg.inner_text()
    shot(page, "04-leave-asks")
    dlg.get_by_test_id("confirm-cancel").click()
    assert page.url.endswith(f"#/review/{subject}/1") and page.locator("main").get_attribute("data-changed") == changed
    page.get_by_role("navigation", name="Pages").get_by_role("link", name=re.compile("^Plots")).click()
    dlg.wait_for()
    dlg.get_by_test_id("confirm-ok").click()
    page.get_by_test_id("plot-drift").wait_for()
    assert "#/plots" in page.url


def test_an_approved_layer_is_read_only_and_reopens_for_review(page, ui, subject, api, tokens, station):
    """Item 7: once approved, the painting tools are off with a notice; Reopen (a reviewer may,
    an asset system may not) puts the same version back in review, audited and in the event log."""
    open_review(page, ui, subject)
    page.get_by_test_id("approve").click()
    page.get_by_test_id("approve-result").wait_for(timeout=60_000)
    note = page.get_by_test_id("read-only")
    note.wait_for()
    assert "read-only" in note.inner_text()
    assert (
        page.get_by_test_id("tool-garment").is_disabled()
        and page.get_by_test_id("tool-not").is_disabled()
        and page.get_by_test_id("submit").is_disabled()
    )
    shot(page, "05-review-approved-read-only", TABLET)
    version = int(page.locator("main").get_attribute("data-version"))
    st, _ = station
    with st.client(tokens["asset"]) as asset:
        r = asset.post(f"/sessions/{subject}/layers/1/segmentation/reopen", json={"version": version})
        assert r.status_code == 403, r.text
    page.get_by_test_id("reopen").click()
    page.get_by_role("dialog").get_by_test_id("confirm-ok").click()
    page.get_by_test_id("reopen-result").wait_for()
    assert (
        page.locator("main").get_attribute("data-state") == "in_review"
        and not page.get_by_test_id("tool-garment").is_disabled()
    )
    assert int(page.locator("main").get_attribute("data-version")) == version
    ev = api.get("/events/log", params={"session_id": subject, "type": "scan.reopened"}).json()["items"]
    assert ev and ev[0]["data"]["by"].startswith("ux reviewer") and ev[0]["data"]["garment_version"] == version, ev
    wait_for(
        lambda: [
            a
            for a in api.get("/audit", params={"actor": "ux reviewer"}).json()["items"]
            if a["target"].endswith("/segmentation/reopen")
        ],
        10,
        "the reopen in the audit log",
    )
    shot(page, "06-review-reopened")


def test_the_figures_on_screen_say_what_they_are(page, ui, subject):
    """Item 6: plot summaries as labelled values with units (no raw keys); the hem list without
    specks or a repeated "open"; the calibration text with the step the station really takes."""
    from station.calibrate import ANGLES_DEG

    page.goto(f"{ui}#/plots/{subject}")
    page.get_by_test_id("plot-clearance").locator("canvas").wait_for(timeout=60_000)
    page.get_by_test_id("plot-residual").locator("canvas").wait_for(timeout=60_000)
    lines = page.get_by_test_id("plot-summary").all_inner_texts()
    text = " ".join(lines)
    assert re.search(r"Within 10 mm of the scan: [0-9.]+ % of the [0-9,]+ body vertices", text), lines
    assert re.search(r"Inside the layer below: [0-9,]+ of [0-9,]+ vertices \([0-9.]+ %\)", text), lines
    assert not re.search(r"inside vertices|within 10mm|_", text), lines
    shot(page, "07-plots-labelled", TABLET)
    open_review(page, ui, subject)
    hems = page.get_by_test_id("hem-list").inner_text()
    assert not re.search(r"\b0 cm|open \(at a hole\)", hems), hems
    assert page.get_by_test_id("hem-list").locator("li", has_text="runs into").count() == 0
    page.goto(f"{ui}#/calibration")
    step = ANGLES_DEG[1] - ANGLES_DEG[0]
    wait_js(page, "document.querySelector('[data-testid=calibration-plan]').textContent.includes('steps')", 10)
    assert (
        f"in {step:g}° steps" in page.get_by_test_id("calibration-plan").inner_text()
        and f"{len(ANGLES_DEG)} views" in page.get_by_test_id("calibration-plan").inner_text()
    )


def test_when_the_station_stops_answering_the_devices_go_grey_and_the_pages_recover(page, ui, subject, station):
    """Item 10: the station gone: a banner says since when, the Devices panel's dots go grey
    with "no answer since"; the review page, opened meanwhile, retries by itself and loads once
    the station is back."""
    # The browser's own lines for the requests that meet the station away (the event stream cut, then refused connections).
    page._allow = [r"net::ERR_(CONNECTION_REFUSED|EMPTY_RESPONSE|CONNECTION_RESET|INCOMPLETE_CHUNKED_ENCODING)"]
    st, _ = station
    page.goto(f"{ui}#/session/{subject}")
    page.get_by_test_id("devices").locator(".dot").first.wait_for()
    green = page.evaluate("getComputedStyle(document.querySelector('[data-testid=devices] .dot')).backgroundColor")
    st.kill()  # an outage: the station gone at once (power, cable), not a tidy stop
    page.get_by_test_id("outage").wait_for(timeout=30_000)
    page.get_by_test_id("devices-unknown").wait_for()
    assert "no answer from the station since" in page.get_by_test_id("devices-unknown").inner_text()
    grey = page.evaluate("getComputedStyle(document.querySelector('[data-testid=devices] .dot')).backgroundColor")
    assert grey != green and grey == "rgb(138, 143, 152)", (green, grey)
    shot(page, "08-outage-console", TABLET)
    page.evaluate(
        f"location.hash = '#/review/{subject}/1'"
    )  # in the page (a reload would need the station to serve it)
    page.get_by_test_id("retry-status").wait_for(timeout=30_000)
    assert (
        "What to do" in page.get_by_test_id("load-failed").inner_text()
        and page.get_by_test_id("load-retry").is_enabled()
    )
    shot(page, "09-outage-review")
    t0 = time.monotonic()
    st.start()
    page.get_by_test_id("review-viewer").locator("canvas").wait_for(timeout=30_000)
    page.get_by_test_id("outage").wait_for(state="detached")
    print(f"review page back {time.monotonic() - t0:.1f} s after the station was started")
