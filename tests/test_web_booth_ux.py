"""The booth as its operator lives it (issue 21, items 1, 4, 9 and 11, and the closing "progress
with an estimate" and "a booth touch screen"), in Debian's Chromium against a
real station (the browser set-up, the build and the console-error check are test_web_e2e's):

- a plan the virtual subject cannot wear is refused when it is made, with the reason;
- the capture's progress is one figure: sampled every 40 ms through a scan, the dial's angle and
  the bar only move forward, agree at every sample, and reach 360 degrees and 100 % together, when
  the last frame is in; the busy line never says 100 % and the job row never says "starting the
  turntable" while frames still arrive, and the job row's bar is the capture bar;
- the fit that follows (a worker's job) shows its percentage and the time left in its job row;
- on a touch screen (1280x800 and turned, 800x1280), tapped, not clicked: the capture's progress,
  Abort and the job queue in view with nothing overflowing, on the review page a finger paints at
  the brush's size and a second finger pinches instead of painting;
- at 1024x768 (a tablet) and 1440x900, after pressing Scan the capture progress and the job queue
  are on screen without scrolling, the nav holds on one line, "Sign out" too, and the events table
  does not overflow sideways;
- the layer list in 3D comes in layer order on every load;
- re-scanning a layer under an approved one asks first; once it is done the console says why the
  approved layer went back to review, the dressed character is marked out of date (the API refuses
  it as the session's character, with the reason), and after the approval it is made again.

Screenshots go to ``out/web-e2e/`` beside test_web_e2e's (``40-`` onwards).
"""

from __future__ import annotations

import json
import re
import time

import pytest

from station.bench.harness import FAST, serve_for_tests, wait_for
from test_web_e2e import CHROMIUM, FLAGS, SHOTS, assert_accessible, browser_page, dist, page, pytestmark, shot, static_server, ui_url, wait_js  # fmt: skip  # noqa: F401 (fixtures and the skips)

STATE: dict = {}
TABLET = {"width": 1024, "height": 768}
DESKTOP = {"width": 1440, "height": 900}
TOUCH_LANDSCAPE = {"width": 1280, "height": 800}  # a booth's touch screen, as it stands
TOUCH_PORTRAIT = {"width": 800, "height": 1280}  # and turned

SAMPLER = """() => {
  window.__samples = [];
  const q = (s) => document.querySelector(s);
  window.__sampler = setInterval(() => {
    const c = q('[data-testid=capture]');
    const row = q('[data-testid=jobs] li[data-kind=capture][data-state=running]');
    const busy = q('[data-testid=busy]');
    window.__samples.push({
      t: performance.now(), state: c.dataset.state, job: c.dataset.job,
      angle: Number(q('[data-testid=capture-angle]').textContent), bar: Number(q('[data-testid=capture-progress]').value),
      frames: Number(q('[data-testid=capture-frames]').textContent), phase: q('[data-testid=capture-phase]').textContent,
      busy: busy ? busy.textContent : null, row: row ? row.dataset.testid : null,
      rowBar: row && row.querySelector('progress') ? Number(row.querySelector('progress').value) : null,
      rowMsg: row && row.querySelector('.job-message') ? row.querySelector('.job-message').textContent : null,
    });
  }, 40);
}"""


@pytest.fixture(scope="module")
def station(tmp_path_factory, static_server):
    """FAST's station (a virtual subject wearing a t-shirt, 12 s turns of 48 frames at 4 frames/s as test_web_e2e), at 5x rather
    than 20x: the platter turns for 2.4 s (long enough to see it turn), then stops while the virtual
    camera still renders the frames it took; and a late status report on a loaded host (the suite
    shares two cores) bends the recorded angles 4x less than at 20x."""
    d = tmp_path_factory.mktemp("web-booth-station")
    settings = {
        **FAST,
        "time_scale": 5.0,
        "fps": 4.0,
        "data_dir": d / "data",
        "job_lease_seconds": 30.0,
        "cors_origins": json.dumps([static_server]),
    }
    yield from serve_for_tests(settings, d)


def _session_id(page) -> int:
    return int(re.search(r"#/session/(\d+)", page.url).group(1))


def _settled(api, sid: int) -> bool:
    jobs = api.get("/jobs", params={"session_id": sid}).json()["items"]
    return not [j for j in jobs if j["state"] in ("queued", "running")]


def test_a_plan_the_subject_cannot_wear_is_refused(page, ui_url, station, api):
    """Sign in; plan a t-shirt and a coat on a booth whose virtual subject wears a t-shirt only:
    refused when the session is made, saying why (by the console before it asks, and by the
    station to an API client); the t-shirt alone is accepted."""
    _, token = station
    wait_for(lambda: api.get("/devices").json()["camera"]["subject_garments"], 180, "the virtual subject", interval=0.5)
    for plan, why in ((["tshirt", "coat"], "layer 2 (coat): the virtual subject cannot wear it"), (["coat"], "wears a tshirt as layer 1"),
                      (["coat", "tshirt"], "cannot go over a coat")):  # fmt: skip
        r = api.post("/sessions", json={"name": "unwearable", "garments": plan})
        assert r.status_code == 422 and why in r.text, (plan, r.text)
    assert (
        api.patch("/sessions/999999", json={"garments": ["tshirt", "coat"]}).status_code == 422
    )  # the plan first, then the session
    page.set_viewport_size(TABLET)
    page.goto(ui_url)
    page.get_by_label("API token").fill(token)
    page.get_by_test_id("sign-in").click()
    page.get_by_role("heading", name="Devices").wait_for()
    wait_js(
        page,
        "document.querySelector('[data-testid=devices]').textContent.includes('subject ready')",
        180,
        "the virtual subject",
    )
    page.get_by_test_id("new-session-name").fill("booth ux subject")
    page.get_by_test_id("plan-tshirt").check()
    page.get_by_test_id("plan-coat").check()
    page.get_by_test_id("create-session").click()
    err = (
        page.get_by_test_id("errors").get_by_role("alert").filter(has_text="cannot wear")
    )  # said before asking: no refused request
    err.wait_for()
    assert (
        "layer 2 (coat)" in err.inner_text()
        and "tshirt" in err.inner_text()
        and "Not wearable on this booth" in err.inner_text()
    ), err.inner_text()
    assert "#/session/" not in page.url
    shot(page, "40-plan-refused-1024")
    page.get_by_test_id("plan-coat").uncheck()
    page.get_by_test_id("create-session").click()
    page.get_by_role("heading", name=re.compile(r"Session #\d+: booth ux subject")).wait_for()
    STATE["sid"] = _session_id(page)


def _samples_of(page, job: str) -> list[dict]:
    page.evaluate("clearInterval(window.__sampler)")
    return [s for s in page.evaluate("window.__samples") if s["job"] == job]


def _check_progress(samples: list[dict]) -> dict:
    """The dial and the bar: forward only, the same figure, ending together when the frames end."""
    moving = [
        s for s in samples if s["state"] in ("running", "succeeded") and s["angle"] == s["angle"]
    ]  # NaN: no figure yet
    assert len(moving) > 10, samples[-5:]
    angles, bars, frames = [s["angle"] for s in moving], [s["bar"] for s in moving], [s["frames"] for s in moving]
    assert all(b >= a for a, b in zip(angles, angles[1:])), [a for a in angles]
    assert all(b >= a for a, b in zip(bars, bars[1:])), bars
    assert all(b >= a for a, b in zip(frames, frames[1:])), frames
    assert all(abs(s["bar"] * 360 - s["angle"]) < 0.2 for s in moving), [
        (s["bar"], s["angle"]) for s in moving if abs(s["bar"] * 360 - s["angle"]) >= 0.2
    ]
    assert len(set(bars)) >= 4, sorted(set(bars))  # it moved through the turn, not 0 then 1
    end = next(i for i, s in enumerate(moving) if s["bar"] >= 1.0)
    assert moving[end]["angle"] == 360.0 and moving[-1]["angle"] == 360.0 and moving[-1]["bar"] == 1.0
    # 100 % only once the last frame is in: no more frames after it, and the busy line agrees.
    final = moving[-1]["frames"]
    assert all(s["frames"] == final for s in moving[end:]), sorted(
        {(s["frames"], s["state"], s["phase"][:40]) for s in moving[end:]}
    )
    assert not [s for s in moving if s["busy"] and "100%" in s["busy"] and s["frames"] < final]
    # The job row shows the capture's figure, never "starting the turntable" once frames come.
    rows = [s for s in moving if s["row"] and s["rowBar"] is not None]
    assert rows and all(abs(s["rowBar"] - s["bar"]) < 1e-6 for s in rows), [
        (s["rowBar"], s["bar"]) for s in rows if abs(s["rowBar"] - s["bar"]) >= 1e-6
    ][:5]
    assert not [s for s in rows if s["frames"] > 0 and "starting the turntable" in (s["rowMsg"] or "")]
    stopped = [s for s in moving if s["phase"].startswith("Platter stopped")]
    return {
        "samples": len(moving),
        "distinct_bar_values": len(set(bars)),
        "frames": final,
        "samples_after_platter_stopped": len(stopped),
    }


def _above_fold(page, testid: str) -> bool:
    return page.evaluate(
        f"(() => {{ const r = document.querySelector('[data-testid={testid}]').closest('section').getBoundingClientRect(); return r.top >= 0 && r.top + 60 <= window.innerHeight && r.left >= 0 && r.right <= window.innerWidth; }})()"
    )


def _one_line(page) -> dict:
    """The top bar: its nav links in one row and "Sign out" on one line, nothing wider than the
    window, and the links not running under what follows them (px of overlap: 0)."""
    return page.evaluate("""() => {
      const links = [...document.querySelectorAll('#nav a')];
      const tops = links.map((a) => Math.round(a.getBoundingClientRect().top));
      const out = document.getElementById('signout-button');
      const lh = parseFloat(getComputedStyle(out).lineHeight) || 20;
      const nav = document.getElementById('nav');
      const next = [...document.querySelectorAll('.topbar > *')].filter((e) => e.offsetParent !== null && e.getBoundingClientRect().left > nav.getBoundingClientRect().left && e !== nav && e.getBoundingClientRect().width > 0);
      // The last link's right edge past the next item's left: drawn under it, or scrolled out of the bar.
      const last = links.length ? links[links.length - 1].getBoundingClientRect().right : 0;
      return {navRows: new Set(tops).size, signOutLines: Math.round((out.getBoundingClientRect().height - 10) / lh),
              overflow: document.documentElement.scrollWidth - window.innerWidth,
              overlap: Math.max(0, Math.round(last - Math.min(...next.map((e) => e.getBoundingClientRect().left), 1e9)))};
    }""")


def test_capture_progress_is_one_figure(page):
    """Scan layer 0 at 1024x768 and sample the console every 40 ms through it."""
    wait_js(page, "!document.querySelector('[data-testid=scan-next]').disabled", 120, "the booth to be ready")
    before = page.get_by_test_id("capture").get_attribute("data-job")
    page.evaluate(SAMPLER)
    t0 = time.monotonic()
    page.get_by_test_id("scan-next").click()
    wait_js(
        page,
        f"(document.querySelector('[data-testid=capture]').dataset.job || null) !== {json.dumps(before)}",
        30,
        "the capture to start",
    )
    job = page.get_by_test_id("capture").get_attribute("data-job")
    wait_js(
        page, "Number(document.querySelector('[data-testid=capture-frames]').textContent) > 0", 60, "the first frames"
    )
    # Pressing Scan on a tablet: the capture and the job queue are in view, nothing scrolled.
    assert page.evaluate("window.scrollY") == 0
    assert _above_fold(page, "capture") and _above_fold(page, "jobs"), page.evaluate(
        "[...document.querySelectorAll('.col-right section')].map((s) => JSON.stringify(s.getBoundingClientRect()))"
    )
    shot(page, "41-capturing-1024")
    page.locator(f"[data-testid=jobs] li[data-testid=job-{job}][data-state=succeeded]").wait_for(timeout=120_000)
    page.wait_for_timeout(300)
    STATE["capture"] = _check_progress(_samples_of(page, job)) | {"seconds": round(time.monotonic() - t0, 1)}
    print("capture progress:", json.dumps(STATE["capture"]))
    assert "Rotation captured" in page.get_by_test_id("capture-phase").inner_text()
    shot(page, "42-captured-1024")
    # The fit that follows (a worker's job): its row says how far it is and how long is left, from
    # the station's estimate of its pace.
    etas = "[...document.querySelectorAll('[data-testid=jobs] li[data-kind=fit][data-state=running] .job-eta')].map((e) => e.textContent)"
    left = r"/^\d{1,2} %, (about \d+ (s|min) left|a few seconds left)$/"
    wait_js(page, f"{etas}.some((t) => {left}.test(t))", 180, "the fit's percentage and time left in its row")
    STATE["fit_row"] = page.evaluate(etas)[0]
    print("fit job row:", STATE["fit_row"])
    shot(page, "42b-fit-progress-1024")
    page.get_by_test_id("layer-plan").locator("tr[data-layer='0'][data-state='ready']").wait_for(timeout=180_000)


def test_desktop_layout_and_the_garment_layer(page):
    """Scan layer 1 at 1440x900: the capture and the job queue in view, the top bar on one line;
    the same top bar at 1024x768."""
    page.set_viewport_size(TABLET)
    assert _one_line(page) == {"navRows": 1, "signOutLines": 1, "overflow": 0, "overlap": 0}, _one_line(page)
    page.set_viewport_size(DESKTOP)
    wait_js(page, "!document.querySelector('[data-testid=scan-next]').disabled", 120, "the booth to be free")
    assert "Scan layer 1 (T-shirt)" in page.get_by_test_id("scan-next").inner_text()
    page.get_by_test_id("scan-next").click()
    wait_js(
        page,
        "Number(document.querySelector('[data-testid=capture-frames]').textContent) > 0 && document.querySelector('[data-testid=capture]').dataset.state === 'running'",
        60,
        "layer 1's frames",
    )
    assert page.evaluate("window.scrollY") == 0 and _above_fold(page, "capture") and _above_fold(page, "jobs")
    assert _one_line(page) == {"navRows": 1, "signOutLines": 1, "overflow": 0, "overlap": 0}, _one_line(page)
    shot(page, "43-capturing-1440")
    page.get_by_test_id("layer-plan").locator("tr[data-layer='1'][data-state='in_review']").wait_for(timeout=240_000)


# --- a touch screen ------------------------------------------------------------------------------

IN_VIEW = """(sel) => [...document.querySelectorAll(sel)].filter((e) => e.offsetParent !== null).map((e) => {
  const r = e.getBoundingClientRect();
  return {sel, top: Math.round(r.top), bottom: Math.round(r.bottom), left: Math.round(r.left), right: Math.round(r.right),
          ok: r.top >= 0 && r.bottom <= window.innerHeight && r.left >= 0 && r.right <= window.innerWidth && r.height > 0};
})"""


def _out_of_view(page, selectors: list[str]) -> list[dict]:
    """The elements (of each selector, the first shown) not wholly in the window; a selector with none shown counts too."""
    out = []
    for sel in selectors:
        boxes = page.evaluate(IN_VIEW, sel)
        if not boxes or not boxes[0]["ok"]:
            out.append(boxes[0] if boxes else {"sel": sel, "shown": False})
    return out


def _sideways(page) -> int:
    """How far the page is wider than the window (px): 0 when nothing overflows sideways."""
    return page.evaluate("document.documentElement.scrollWidth - window.innerWidth")


def _touch(cdp, kind: str, points: list[tuple[float, float]], force: float = 0.5) -> None:
    """One touch event through the browser's input pipeline (Chromium makes pointerType 'touch' of it)."""
    cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [
        {"x": x, "y": y, "radiusX": 6, "radiusY": 6, "force": force, "id": i} for i, (x, y) in enumerate(points)]})  # fmt: skip


def _touch_stroke(page, cdp, x0, y0, x1, y1, steps=10, force=0.5) -> None:
    _touch(cdp, "touchStart", [(x0, y0)], force)
    for k in range(1, steps + 1):
        _touch(cdp, "touchMove", [(x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps)], force)
        page.wait_for_timeout(16)
    _touch(cdp, "touchEnd", [])
    page.wait_for_timeout(100)


def _changed(page) -> int:
    return int(page.locator("main").get_attribute("data-changed"))


def test_a_touch_screen_in_landscape_and_portrait(browser_page, ui_url, station, api):
    """A booth touch screen (Chromium with touch, 1280x800 and 800x1280): sign in, make a session
    and start a scan by tapping; the capture's progress, its Abort button and the job queue are
    in view in both orientations, nothing overflows sideways; abort by a tap.  On the review page
    a finger paints at the brush's set size whatever pressure the screen reports (a pen's scales
    it), a drag paints a stroke, and a second finger turns the stroke into a pinch: the view
    zooms, the half-painted stroke is taken back.  The animation page's transport and views are
    in view too.  No console errors throughout."""
    _, token = station
    pw = browser_page._layerscan_playwright
    browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
    ctx = browser.new_context(viewport=TOUCH_LANDSCAPE, has_touch=True, device_scale_factor=1)
    tp = ctx.new_page()
    tp.set_default_timeout(30_000)
    errors: list[str] = []
    tp.on("console", lambda m: errors.append(f"console.{m.type}: {m.text[:300]}") if m.type == "error" else None)
    tp.on("pageerror", lambda e: errors.append(f"page error: {str(e)[:300]}"))
    figures: dict = {}
    SHOTS.mkdir(parents=True, exist_ok=True)
    try:
        tp.goto(ui_url)
        tp.get_by_label("API token").fill(token)
        tp.get_by_test_id("sign-in").tap()
        tp.get_by_role("heading", name="Devices").wait_for()
        tp.get_by_test_id("new-session-name").fill("touch subject")
        tp.get_by_test_id("create-session").tap()
        tp.get_by_role("heading", name=re.compile(r"Session #\d+: touch subject")).wait_for()
        touch_sid = _session_id(tp)
        wait_js(tp, "!document.querySelector('[data-testid=scan-next]').disabled", 120, "the booth to be free")
        tp.get_by_test_id("scan-next").tap()
        wait_js(
            tp, "Number(document.querySelector('[data-testid=capture-frames]').textContent) > 0", 60, "the first frames"
        )
        essential = [
            "[data-testid=capture-progress]",
            "[data-testid=capture-phase]",
            "[data-testid=abort]",
            "[data-testid=jobs] li",
        ]
        assert tp.evaluate("window.scrollY") == 0
        assert _out_of_view(tp, essential) == [] and _sideways(tp) == 0, (_out_of_view(tp, essential), _sideways(tp))
        assert _one_line(tp) == {"navRows": 1, "signOutLines": 1, "overflow": 0, "overlap": 0}, _one_line(tp)
        tp.screenshot(path=str(SHOTS / "49-touch-capturing-1280x800.png"))
        tp.set_viewport_size(TOUCH_PORTRAIT)
        tp.wait_for_timeout(300)
        assert _out_of_view(tp, essential) == [] and _sideways(tp) == 0, (_out_of_view(tp, essential), _sideways(tp))
        assert _one_line(tp) == {"navRows": 1, "signOutLines": 1, "overflow": 0, "overlap": 0}, _one_line(tp)
        tp.screenshot(path=str(SHOTS / "50-touch-capturing-800x1280.png"))
        tp.get_by_test_id("abort").tap()
        wait_for(lambda: api.get("/devices").json()["busy"] is False, 60, "the aborted capture to end", interval=0.3)
        (cap,) = api.get("/jobs", params={"session_id": touch_sid, "kind": "capture"}).json()["items"]
        assert cap["state"] == "failed" and "aborted" in cap["error"], cap

        # The review page, painted with a finger (layer 1 of the booth's session waits for review).
        sid = STATE["sid"]
        tp.set_viewport_size(TOUCH_LANDSCAPE)
        tp.goto(f"{ui_url.split('#')[0]}#/review/{sid}/1")
        tp.get_by_test_id("review-viewer").locator("canvas").wait_for()
        wait_js(tp, "document.querySelector('main').dataset.version !== undefined", 60)
        tp.evaluate("new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
        tp.evaluate("""() => { window.__pointers = [];
          document.querySelector('[data-testid=review-viewer] canvas').addEventListener('pointerdown', (e) => window.__pointers.push([e.pointerType, e.pressure]), true); }""")
        tp.get_by_test_id("tool-not").tap()
        target = tp.evaluate("window.layerscan.hooks.reviewTarget(1)")
        assert target, "no visible garment vertex to paint on"
        cdp = ctx.new_cdp_session(tp)
        counts = {}
        for name, force in (("light touch", 0.05), ("firm touch", 1.0)):
            _touch(cdp, "touchStart", [(target["x"], target["y"])], force)
            _touch(cdp, "touchEnd", [])
            tp.wait_for_timeout(150)
            counts[name] = _changed(tp)
            tp.get_by_test_id("undo").tap()
            wait_js(tp, "document.querySelector('main').dataset.changed === '0'", 10)
        tp.mouse.click(target["x"], target["y"])
        tp.wait_for_timeout(150)
        counts["mouse"] = _changed(tp)
        tp.get_by_test_id("undo").tap()
        wait_js(tp, "document.querySelector('main').dataset.changed === '0'", 10)
        kinds = tp.evaluate("window.__pointers")
        assert [k[0] for k in kinds[:2]] == ["touch", "touch"], kinds
        assert counts["light touch"] == counts["firm touch"] == counts["mouse"] > 0, counts
        _touch_stroke(tp, cdp, target["x"] - 20, target["y"], target["x"] + 20, target["y"] + 10)
        stroke = _changed(tp)
        assert stroke > counts["mouse"], (stroke, counts)
        # A second finger: a pinch, not paint.
        before_zoom = tp.evaluate("window.layerscan.hooks.reviewCameraDistance()")
        x, y = target["x"], target["y"]
        _touch(cdp, "touchStart", [(x - 10, y)])
        _touch(cdp, "touchMove", [(x - 14, y)])
        _touch(cdp, "touchStart", [(x - 14, y), (x + 10, y)])
        for k in range(1, 11):
            _touch(cdp, "touchMove", [(x - 14 - 8 * k, y), (x + 10 + 8 * k, y)])
            tp.wait_for_timeout(16)
        _touch(cdp, "touchEnd", [])
        tp.wait_for_timeout(200)
        after_zoom = tp.evaluate("window.layerscan.hooks.reviewCameraDistance()")
        assert after_zoom < 0.95 * before_zoom, (before_zoom, after_zoom)  # fingers apart: closer
        assert _changed(tp) == stroke, (_changed(tp), stroke)  # the pinch painted nothing
        tp.get_by_test_id("undo").tap()  # the stroke: nothing is left to submit
        wait_js(tp, "document.querySelector('main').dataset.changed === '0'", 10)
        essential_review = [
            "[data-testid=submit]",
            "[data-testid=tool-garment]",
            "[data-testid=undo]",
            "[data-testid=review-viewer] canvas",
        ]
        assert _out_of_view(tp, essential_review) == [] and _sideways(tp) == 0, _out_of_view(tp, essential_review)
        tp.screenshot(path=str(SHOTS / "51-touch-review-1280x800.png"))
        tp.set_viewport_size(TOUCH_PORTRAIT)
        tp.wait_for_timeout(300)
        assert _out_of_view(tp, essential_review) == [] and _sideways(tp) == 0, _out_of_view(tp, essential_review)
        tp.screenshot(path=str(SHOTS / "52-touch-review-800x1280.png"))
        figures["review"] = {"touch_tap": counts["light touch"], "mouse_click": counts["mouse"], "stroke": stroke,
                             "pinch_zoom": round(before_zoom / after_zoom, 2)}  # fmt: skip

        # The animation page (no animation of this session yet: its views come with one; the
        # animation tests look at them): the transport and the Animate button in view.
        tp.goto(f"{ui_url.split('#')[0]}#/animation/{sid}")
        tp.locator(".transport").wait_for()
        for size, name in ((TOUCH_PORTRAIT, "800x1280"), (TOUCH_LANDSCAPE, "1280x800")):
            tp.set_viewport_size(size)
            tp.wait_for_timeout(300)
            essential_anim = [".transport", "[data-testid=animate]"]
            assert _out_of_view(tp, essential_anim) == [] and _sideways(tp) == 0, (
                name,
                _out_of_view(tp, essential_anim),
            )
            tp.screenshot(path=str(SHOTS / f"53-touch-animation-{name}.png"))
        assert not errors, "console errors:\n" + "\n".join(errors)
        print("touch:", json.dumps(figures))
    finally:
        ctx.close()
        browser.close()


def test_layer_list_in_layer_order(page):
    """The 3D view's list of meshes is in layer order on every load, whichever file arrives first."""
    orders = []
    for _ in range(2):
        page.reload()
        wait_js(page, "Number(document.querySelector('.layers-3d')?.dataset.meshes || 0) >= 3", 60, "the layers in 3D")
        page.wait_for_timeout(300)
        orders.append(page.evaluate("[...document.querySelectorAll('.layer-list input')].map((i) => i.dataset.testid)"))
    rank = {"scan": 0, "garment": 1, "body": 2}
    key = lambda t: (int(t.split("-")[2]), rank[t.split("-")[3]])  # noqa: E731  show-layer-K-kind
    assert orders[0] == orders[1] == sorted(orders[0], key=key), orders
    assert orders[0][:2] == ["show-layer-0-scan", "show-layer-0-body"], orders[0]


def test_rescan_under_an_approved_layer_asks_and_the_character_follows(page, api):
    """Approve layer 1 (the character is made); re-scanning layer 0 asks first (cancel: nothing
    starts); once done, layer 1 says why it is back in review, the character is out of date (the
    API refuses it as the session's, with the reason); approving layer 1 makes it again."""
    sid = STATE["sid"]
    wait_for(lambda: _settled(api, sid), 120, "layer 1's jobs", interval=0.5)
    seg = api.get(f"/sessions/{sid}/layers/1/segmentation").json()
    assert (
        api.post(f"/sessions/{sid}/layers/1/segmentation/approve", json={"version": seg["version"]}).status_code == 200
    )
    v1 = wait_for(
        lambda: (r := api.get(f"/sessions/{sid}/character")).status_code == 200 and r.json(),
        240,
        "the dressed character",
        interval=0.5,
    )
    status = page.get_by_test_id("character-status")
    page.locator("[data-testid=character-status][data-state=current]").wait_for(timeout=30_000)
    assert f"v{v1['version']}" in status.inner_text()
    captures = len(api.get("/jobs", params={"session_id": sid, "kind": "capture"}).json()["items"])

    page.get_by_test_id("rescan-0").click()
    dlg = page.get_by_role("dialog", name="Re-scan layer 0?")
    dlg.wait_for()
    assert (
        "Approved layer 1 above is extracted again" in dlg.inner_text()
        and "dressed character is out of date" in dlg.inner_text()
    )
    shot(page, "44-rescan-confirm-1440")
    dlg.get_by_test_id("confirm-cancel").click()
    dlg.wait_for(state="detached")
    page.wait_for_timeout(500)
    assert (
        len(api.get("/jobs", params={"session_id": sid, "kind": "capture"}).json()["items"]) == captures
    )  # cancelled: nothing started

    page.get_by_test_id("rescan-0").click()
    page.get_by_role("dialog", name="Re-scan layer 0?").get_by_test_id("confirm-ok").click()
    wait_for(
        lambda: len(api.get("/jobs", params={"session_id": sid, "kind": "capture"}).json()["items"]) == captures + 1,
        30,
        "the re-scan",
        interval=0.3,
    )
    note = page.get_by_test_id("reopened-1")
    note.wait_for(timeout=300_000)
    page.get_by_test_id("layer-plan").locator("tr[data-layer='1'][data-state='in_review']").wait_for(timeout=300_000)
    assert "layer 0 (naked) below it was scanned again (v2)" in note.inner_text(), note.inner_text()
    stale = page.locator("[data-testid=character-status][data-state=stale]")
    stale.wait_for(timeout=30_000)
    assert f"v{v1['version']} is out of date" in stale.inner_text() and "approve layer 1" in stale.inner_text(), (
        stale.inner_text()
    )
    shot(page, "45-character-stale-1440")
    page.set_viewport_size(TABLET)
    shot(page, "46-character-stale-1024")
    r = api.get(f"/sessions/{sid}/character")
    assert r.status_code == 409 and "out of date" in r.json()["detail"] and "approve layer 1" in r.json()["detail"], (
        r.text
    )
    detail = api.get(f"/sessions/{sid}").json()
    assert (
        detail["character"] is None
        and detail["character_status"]["state"] == "stale"
        and detail["character_status"]["artifact"]["id"] == v1["id"]
    )
    # The animation page offers nothing to animate, and says why (not "no dressed character yet").
    console_url = page.url
    page.goto(console_url.split("#")[0] + f"#/animation/{sid}")
    notice = page.get_by_test_id("no-character")
    notice.wait_for(timeout=30_000)
    assert (
        f"v{v1['version']} of session #{sid} is out of date" in notice.inner_text()
        and "approve layer 1" in notice.inner_text()
    ), notice.inner_text()
    assert page.get_by_test_id("animate").is_disabled()
    page.goto(console_url)

    seg = api.get(f"/sessions/{sid}/layers/1/segmentation").json()
    assert (
        api.post(f"/sessions/{sid}/layers/1/segmentation/approve", json={"version": seg["version"]}).status_code == 200
    )
    v2 = wait_for(
        lambda: (r := api.get(f"/sessions/{sid}/character")).status_code == 200 and r.json(),
        240,
        "the character made again",
        interval=0.5,
    )
    assert v2["id"] != v1["id"] and v2["version"] == v1["version"] + 1
    page.locator("[data-testid=character-status][data-state=current]").wait_for(timeout=30_000)
    assert f"v{v2['version']}" in status.inner_text()
    page.get_by_test_id("reopened-1").wait_for(state="detached")


def test_events_table_fits_a_tablet(page):
    """The events table at 1024x768 scrolls inside its panel; the page does not widen."""
    page.set_viewport_size(TABLET)
    page.goto(page.url.split("#")[0] + "#/browse/events")
    page.get_by_test_id("events-table").get_by_role("cell", name=re.compile(r"^scan\.")).first.wait_for()
    assert page.evaluate("document.documentElement.scrollWidth - window.innerWidth") == 0
    assert _one_line(page)["navRows"] == 1
    shot(page, "47-events-1024")
    page.set_viewport_size(DESKTOP)
    assert page.evaluate("document.documentElement.scrollWidth - window.innerWidth") == 0
    shot(page, "48-events-1440")
