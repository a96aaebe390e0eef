"""The animation preview end to end: Debian's Chromium (headless, Playwright) against a real
`station serve` (uvicorn on a loopback port, a real SQLite file, the embedded worker that runs the
animate job): from the console's link to the animation page, upload a real BVH clip, bake 1 s of
it in the three modes and follow the job (with its overall estimate of the time left), download
the three previews with progress (bytes received of the total, which is what the station served),
then the three three.js views side by side: each draws the character, all are posed from one clock, scrubbing shows another frame in all of them, the
frame keys step, hiding the garment layer changes every view, play and pause; no console error.

The character is a virtual subject's exact t-shirt and skirt (:func:`station.bench.harness.virtual_character`,
what ``station character`` writes) recorded as the session's dressed character, so this file does
not depend on scanning and approving layers (tests/test_web_e2e.py does that).  The browser set-up
(the build, Chromium's flags, the console-error check, the accessibility check) is test_web_e2e's.
Screenshots go to ``out/web-e2e/`` beside that file's.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from station.bench.harness import FAST, serve_for_tests, virtual_character, wait_for
from test_web_e2e import SHOTS, VIEWPORT, assert_accessible, browser_page, dist, page, pytestmark, shot, wait_js  # noqa: F401  (fixtures and the skips)

WALK = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "games105_walk60.bvh"
)  # a real clip, beside the checkout
CANVASES = "[...document.querySelectorAll('.anim-view canvas')].map((c) => c.toDataURL())"
STATE: dict = {}


@pytest.fixture(scope="module")
def station(tmp_path_factory, dist):
    """The station serving the built front end (``dist``), with no devices: nothing is captured."""
    if not WALK.exists():
        pytest.skip(f"the shared motion clips are not at {WALK.parent}")
    d = tmp_path_factory.mktemp("web-animation-station")
    settings = {**FAST, "data_dir": d / "data", "devices": False, "job_lease_seconds": 30.0}
    STATE.update(virtual_character(settings, name="dressed for the preview", layers=("tshirt", "skirt")))
    yield from serve_for_tests(settings, d)


def test_animation_preview(page, station):
    st, token = station
    origin = st.base.rsplit("/api/v1", 1)[0]
    page.goto(origin + "/")
    page.get_by_label("API token").fill(token)
    page.get_by_test_id("sign-in").click()
    page.get_by_role("heading", name="Devices").wait_for()
    sid = STATE["session_id"]
    page.goto(origin + f"/#/session/{sid}")
    page.get_by_test_id("animation-link").click()
    page.get_by_test_id("animate").wait_for()
    wait_js(
        page,
        "!document.querySelector('[data-testid=animate]').disabled",
        30,
        "the animate button (the page sees the character)",
    )
    library = page.evaluate("[...document.querySelectorAll('[data-testid=anim-clip] option')].map((o) => o.value)")
    assert "games105_walk60.bvh" in library, library
    assert_accessible(page)

    # An uploaded clip is offered and chosen.
    page.locator("#anim-upload").set_input_files(str(WALK))
    page.get_by_test_id("upload-clip").click()
    wait_js(
        page,
        "document.querySelector('[data-testid=anim-clip]').value.startsWith('upload:')",
        60,
        "the uploaded clip to be chosen",
    )

    page.get_by_test_id("anim-seconds").fill("1")
    # Main-thread blocks while the views load (reported, not asserted: timings are not tests here).
    page.evaluate(
        "window.__longTasks = []; new PerformanceObserver((l) => window.__longTasks.push(...l.getEntries().map((e) => e.duration))).observe({ type: 'longtask' })"
    )
    t0 = time.monotonic()
    page.get_by_test_id("animate").click()
    wait_js(
        page,
        "document.querySelector('[data-testid=anim-job]').dataset.state === 'running'",
        120,
        "the animate job to run",
    )
    # The bake says how far it is overall and, once it has seen the rate, about how long is left.
    wait_js(
        page,
        "document.querySelector('[data-testid=anim-eta]')?.dataset.secondsLeft !== undefined",
        240,
        "the estimate of the time left",
    )
    eta = page.get_by_test_id("anim-eta").inner_text()
    assert eta.startswith("overall ") and " left" in eta, eta
    shot(page, "30-animation-running")
    root = page.locator("main")
    page.locator("main[data-state=ready]").wait_for(timeout=300_000)
    seconds = round(time.monotonic() - t0, 1)
    assert page.get_by_test_id("anim-job").get_attribute("data-state") == "succeeded"
    # The download's progress ended at the whole of the three previews the station wrote.
    with st.client(token) as api:
        art = api.get(f"/artifacts/{root.get_attribute('data-animation')}").json()
    served = {m: art["meta"]["per_mode"][m]["preview"] for m in art["meta"]["modes"]}
    bar = page.get_by_test_id("anim-download")
    assert (
        int(bar.get_attribute("data-received"))
        == int(bar.get_attribute("data-total"))
        == sum(p["bytes"] for p in served.values())
    ), served
    assert all(p["within_budget"] and p["position_error_max_m"] <= 1e-3 for p in served.values()), served
    status = page.get_by_test_id("anim-status").inner_text()
    assert "Preview: every frame, garments within 1.0 mm of the bake" in status, status
    # The cloth's stretch as most of it has it (the median edge and the worst frame's 99th
    # percentile, as the station measured them), not a mean of ratios that a few short edges rule.
    for mode in ("lbs", "physics", "blend"):
        pm = art["meta"]["per_mode"][mode]
        assert 0 <= pm["edge_strain_median"] <= pm["edge_strain_p99_max"] <= pm["edge_strain_max"], pm
        text = page.get_by_test_id(f"figures-{mode}").inner_text()
        want = f"{_percent(pm['edge_strain_median'])} for the median edge, at most {_percent(pm['edge_strain_p99_max'])} for 99 % of them"
        assert want in text and "mean" not in text, text
    assert root.get_attribute("data-frames") == "31" and root.get_attribute("data-frame") == "0"
    assert page.locator(".anim-view canvas").count() == 3
    views = page.evaluate("window.layerscan.hooks.animationViews()")
    assert [v["mode"] for v in views] == ["lbs", "physics", "blend"], views
    assert all(v["drawn"] > 0.02 for v in views), views  # each view drew the character, not only the background
    layers = page.evaluate(
        "[...document.querySelectorAll('[data-testid=anim-layers] input')].map((i) => i.dataset.testid)"
    )
    assert layers == ["show-body", "show-layer_1_tshirt", "show-layer_2_skirt"], layers
    assert_accessible(page)
    shot(page, "31-animation-frame0")

    # Scrubbing poses every view at the one clock's time.
    before = page.evaluate(CANVASES)
    page.get_by_test_id("scrub").fill("25")
    assert root.get_attribute("data-frame") == "25"
    assert page.get_by_test_id("frame-counter").inner_text().startswith("frame 25 / 30")
    assert {round(v["time"], 6) for v in page.evaluate("window.layerscan.hooks.animationViews()")} == {
        round(25 / 30, 6)
    }
    scrubbed = page.evaluate(CANVASES)
    assert all(a != b for a, b in zip(before, scrubbed)), "scrubbing did not change every view"
    page.evaluate("document.activeElement && document.activeElement.blur()")
    page.keyboard.press("j")
    assert root.get_attribute("data-frame") == "24"
    page.keyboard.press("l")
    assert root.get_attribute("data-frame") == "25"
    shot(page, "32-animation-frame25")

    # A layer hidden in every view, and shown again.
    page.get_by_test_id("show-layer_2_skirt").uncheck()
    assert root.get_attribute("data-hidden") == "layer_2_skirt"
    assert all(a != b for a, b in zip(scrubbed, page.evaluate(CANVASES))), "hiding the skirt did not change every view"
    shot(page, "33-animation-skirt-hidden")
    page.get_by_test_id("show-layer_2_skirt").check()
    assert root.get_attribute("data-hidden") == ""
    assert page.evaluate(CANVASES) == scrubbed  # the same frame with every layer again: the same pictures

    page.get_by_test_id("play").click()
    wait_js(page, "document.querySelector('main').dataset.frame !== '25'", 30, "the playback to move on")
    page.get_by_test_id("play").click()
    assert root.get_attribute("data-playing") == "false"

    # A tablet, and a booth's touch screen as it stands and turned: the three views and the
    # transport in view without scrolling, nothing wider than the window.
    for w, h, name in (
        (1024, 768, "34-animation-1024"),
        (1280, 800, "35-animation-1280x800"),
        (800, 1280, "36-animation-800x1280"),
    ):
        page.set_viewport_size({"width": w, "height": h})
        page.evaluate("window.scrollTo(0, 0)")
        page.wait_for_timeout(200)
        for testid in ("view-lbs", "view-physics", "view-blend", "play", "scrub", "frame-counter", "anim-layers"):
            box = page.get_by_test_id(testid).bounding_box()
            assert box and box["x"] >= 0 and box["x"] + box["width"] <= w and box["y"] + box["height"] <= h, (
                name,
                testid,
                box,
            )
        assert page.evaluate("document.documentElement.scrollWidth") <= w, name
        shot(page, name)
    page.set_viewport_size(VIEWPORT)

    SHOTS.mkdir(parents=True, exist_ok=True)
    long_tasks = page.evaluate("window.__longTasks")
    results = {
        "animate_seconds": seconds,
        "views": views,
        "eta": eta,
        "preview": served,
        "longest_main_thread_task_ms": max(long_tasks, default=0),
    }
    (SHOTS / "animation-results.json").write_text(json.dumps(results, indent=1) + "\n")
    print(
        "animation: 1 s of the walk in three modes,",
        seconds,
        "s from the click to the views;",
        f"{sum(p['bytes'] for p in served.values()) / 1e6:.1f} MB of previews, longest main-thread task {max(long_tasks, default=0):.0f} ms",
    )


def test_no_character_says_what_to_do(page, station):
    """A session without a dressed character: the page says why and offers no animate button to press."""
    st, token = station
    origin = st.base.rsplit("/api/v1", 1)[0]
    with st.client(token) as api:
        bare = api.post("/sessions", json={"name": "not dressed yet", "garments": ["tshirt"]}).json()["id"]
    page.goto(origin + f"/#/animation/{bare}")
    page.get_by_test_id("no-character").wait_for()
    assert page.get_by_test_id("animate").is_disabled()
    wait_for(lambda: page.locator("[data-testid=anim-clip] option").count() >= 3, 30, "the clip list")
    assert_accessible(page)


def _percent(x: float) -> str:
    """web/src/clock.ts percent(): the page's way of writing a fraction."""
    p = 100 * x
    return f"{p:.2f}%" if p < 1 else f"{p:.1f}%" if p < 10 else f"{p:.0f}%"
