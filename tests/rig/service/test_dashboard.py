"""The dashboard in a real headless chromium: controls, live preview, 3D view and plots from the event stream."""

from __future__ import annotations

import os
import shutil

import httpx
import pytest

from tests.rig.service.conftest import LiveServer
from tests.rig.service.fakes import FakeController

CHROMIUM = os.environ.get("FACETRACK_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]

playwright_sync = pytest.importorskip("playwright.sync_api", reason="python playwright is not installed")
if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)) and shutil.which("chromium") is None:
    pytest.skip(f"no chromium at {CHROMIUM} (set FACETRACK_CHROMIUM)", allow_module_level=True)

# Counts of canvas pixels by colour family, read in the page.
_PIXELS = """(id) => {
  const c = document.getElementById(id), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let mesh = 0, cloud = 0, lit = 0, sum = 0;
  for (let i = 0; i < d.length; i += 4) {
    const r = d[i], g = d[i + 1], b = d[i + 2];
    if (r + g + b > 60) lit++;
    if (r > g && g > b && r > 60) mesh++;          // the mesh's skin tone
    if (b > 200 && b > r + 60) cloud++;            // the cloud's blue
    sum = (sum * 31 + r + 7 * g + 13 * b) % 1000000007;
  }
  return {mesh, cloud, lit, hash: sum};
}"""


@pytest.fixture
def browser():
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def _data(page, selector: str, key: str) -> int:
    return int(page.get_attribute(selector, f"data-{key}"))


def test_start_stop_and_live_view(tmp_path, browser):
    with LiveServer(tmp_path / "data", controller=FakeController(rate_hz=20)) as live:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(live.url + "/")
        page.fill("#new-name", "smile-ui")
        page.click("#create")
        page.wait_for_selector("#sessions li[data-name='smile-ui'].selected")
        assert page.text_content("#session-state") == "created"
        assert page.is_enabled("#btn-track") and not page.is_enabled("#btn-stop")

        page.click("#btn-track")
        page.wait_for_function("document.getElementById('session-state').textContent === 'tracking'")
        # The stream updates the preview, the 3D view and the plots.
        page.wait_for_function("+document.getElementById('preview').dataset.updates >= 3", timeout=10000)
        first_preview = _data(page, "#preview", "frame")
        page.wait_for_function("+document.getElementById('view3d').dataset.meshFrame >= 4", timeout=10000)
        page.wait_for_function("+document.getElementById('plots').dataset.samples >= 5", timeout=10000)
        first_mesh = _data(page, "#view3d", "mesh-frame")
        # newer frames come (waited for, not assumed after a fixed time: a loaded machine renders late)
        page.wait_for_function(f"+document.getElementById('preview').dataset.frame > {first_preview}", timeout=10000)
        page.wait_for_function(f"+document.getElementById('view3d').dataset.meshFrame > {first_mesh}", timeout=10000)
        assert _data(page, "#view3d", "cloud-points") == 24 * 32
        front = page.evaluate(_PIXELS, "view3d")
        assert front["mesh"] > 5000 and front["cloud"] > 500, front  # a shaded mesh with the cloud's dots on it
        preview = page.evaluate(_PIXELS, "preview")
        assert preview["lit"] > 0.3 * 320 * 240, preview  # the fringe texture, not a blank canvas
        assert page.text_content("#f-latency") == "12 / 20 ms"

        # Drag to rotate: the view changes, the mesh stays in it.
        box = page.locator("#view3d").bounding_box()
        page.mouse.move(box["x"] + 240, box["y"] + 200)
        page.mouse.down()
        page.mouse.move(box["x"] + 340, box["y"] + 230, steps=5)
        page.mouse.up()
        page.wait_for_function(f"() => {{ const p = ({_PIXELS})('view3d'); return p.hash !== {front['hash']}; }}",
                               timeout=10000)  # the next animation frame drew the turned view
        turned = page.evaluate(_PIXELS, "view3d")
        assert turned["hash"] != front["hash"] and turned["mesh"] > 2000, turned
        page.screenshot(path=str(tmp_path / "dashboard.png"))  # to look at: pytest --basetemp=DIR

        page.click("#btn-stop")
        page.wait_for_function("document.getElementById('session-state').textContent === 'completed'", timeout=10000)
        assert not page.is_enabled("#btn-stop") and not page.is_enabled("#btn-track")
        links = page.eval_on_selector_all("#files a", "els => els.map(a => a.textContent)")
        assert "meshes_obj.zip" in links and "markers.csv" in links and any(t.startswith("recording.h5") for t in links)
        with httpx.Client(base_url=live.url) as client:
            s = client.get("/api/sessions/smile-ui").json()
        assert s["state"] == "completed" and s["results"]["n_frames"] >= 5
        assert errors == []


def test_with_a_token_the_page_works_from_the_cookie_and_its_url_loses_the_token(tmp_path, browser):
    token = "s3cret-token-for-the-dashboard"
    with LiveServer(tmp_path / "data", controller=FakeController(rate_hz=20), token=token) as live:
        with httpx.Client(base_url=live.url, headers={"Authorization": f"Bearer {token}"}) as client:
            client.post("/api/sessions", json={"name": "with-token"})
        page = browser.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{live.url}/?token={token}")
        assert page.url == live.url + "/"  # the token is out of the address bar and the history
        page.wait_for_selector("#sessions li[data-name='with-token'].selected")  # the API, by the cookie
        page.wait_for_function("document.getElementById('connection').textContent === 'live'")  # the events too
        page.click("#btn-track")
        page.wait_for_function("document.getElementById('session-state').textContent === 'tracking'")
        page.click("#btn-stop")
        page.wait_for_function("document.getElementById('session-state').textContent === 'completed'", timeout=10000)
        href = page.eval_on_selector("#files a", "a => a.href")
        assert token not in href and errors == []
