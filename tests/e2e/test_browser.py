"""The viewer and the docs in a real browser: Debian's Chromium, headless, driven by Playwright, against a real
``grasp-service serve``, with every request that would leave the machine refused (so nothing comes from a CDN).

The viewer submits the demo sample, follows the job to "succeeded", shows the avatar (skin-coloured pixels that go
when the body is switched off), plays the reach and comes back to the grasp; three.js loads the 4-influence
``avatar.glb``; ``/viewer?job=<id>`` opens the job; uploaded meshes and the left hand work too; ``/docs`` and
``/redoc`` render the operations. A screenshot of
the viewer goes to ``$GRASP_SCREENSHOT_DIR/viewer.png`` (``GRASP_SCREENSHOT_DIR=docs`` refreshes docs/viewer.png),
else into the test's temporary folder."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from urllib.parse import urlparse

import pytest

from tests.e2e.conftest import needs_checkpoints
from tests.helpers.tools import CHROMIUM, require, require_chromium

pytestmark = [pytest.mark.e2e, needs_checkpoints]

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
LOCAL = {"127.0.0.1", "localhost"}
JOB_TIMEOUT_MS = 300_000

# skin-coloured pixels (the body, PALETTE["body"], lit): red over green over blue, well apart; not the blue object,
# the grey receptacle or the pale background
COUNT_SKIN = """() => {
  const c = document.getElementById("view");
  const t = document.createElement("canvas");
  t.width = c.width; t.height = c.height;
  const g = t.getContext("2d");
  g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, t.width, t.height).data;
  let skin = 0;
  for (let i = 0; i < d.length; i += 4) {
    const [r, gr, b] = [d[i], d[i + 1], d[i + 2]];
    if (r > 110 && r >= gr && gr >= b && r - b > 35 && r - b < 140) skin++;
  }
  return skin / (t.width * t.height);
}"""


@pytest.fixture(scope="module")
def browser():
    require_chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        require(False, "Playwright (the dev extra's playwright)", 'pip install -c constraints.txt -e ".[dev]"')
    blocked: list[str] = []

    def gate(route) -> None:
        if urlparse(route.request.url).hostname in LOCAL:
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort("internetdisconnected")

    with sync_playwright() as p, tempfile.TemporaryDirectory(prefix="grasp-chromium-") as profile:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=str(CHROMIUM), args=FLAGS, headless=True,
                                                   viewport={"width": 1280, "height": 860})
        ctx.route("**/*", gate)
        try:
            yield ctx, blocked
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def page(browser, served):
    ctx, _ = browser
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(f"{served.base_url}/viewer")
    pg.wait_for_function("document.getElementById('sample').options.length > 0")
    yield pg
    assert not errors, errors


@pytest.fixture(scope="module")
def finished(page):
    """The demo sample submitted from the viewer (right hand, fast profile) and followed to its end."""
    page.select_option("#sample", "mug_on_shelf")
    page.select_option("#hand", "right")
    page.click("#submit")
    page.wait_for_function("['succeeded', 'failed', 'cancelled', 'error'].includes(document.body.dataset.status)",
                           timeout=JOB_TIMEOUT_MS)
    assert page.evaluate("document.body.dataset.status") == "succeeded", page.inner_text("#status")
    page.wait_for_timeout(500)  # a few frames rendered
    return page.evaluate("window.graspViewer.state.job")


def test_the_viewer_runs_the_sample_and_shows_the_avatar(page, finished, served):
    assert "succeeded" in page.inner_text("#status")
    assert page.url.endswith(f"?job={finished}")
    model = page.evaluate("window.graspViewer.state.model")
    assert model["skinnedMeshes"] == 1 and model["bones"] == 55 and model["influences"] == 4
    assert {"body", "guide_hand", "object", "receptacle", "pelvis", "right_wrist"} <= set(model["nodes"])
    assert [a["name"] for a in model["animations"]] == ["reach"]
    with_body = page.evaluate(COUNT_SKIN)
    page.uncheck("#show-body")
    page.wait_for_timeout(400)
    without_body = page.evaluate(COUNT_SKIN)
    page.check("#show-body")
    page.wait_for_timeout(400)
    assert with_body > 0.02 and with_body - without_body > 0.015, (with_body, without_body)
    assert "contact ratio" in page.inner_text("#metrics")
    links = page.eval_on_selector_all("#links a", "as => as.map(a => a.getAttribute('href'))")
    assert any(h.endswith(f"/v1/jobs/{finished}") for h in links)
    assert any("avatar.glb" in h for h in links) and any("preview.png" in h for h in links)


def test_three_js_loads_the_four_influence_avatar(page, finished):
    summary = page.evaluate(f"window.graspViewer.inspect('/v1/jobs/{finished}/avatar.glb?influences=4')")
    assert summary["skinnedMeshes"] == 1 and summary["bones"] == 55 and summary["influences"] == 4
    assert summary["animations"][0]["name"] == "reach" and summary["animations"][0]["duration"] > 1.0
    assert {"object", "receptacle"} <= set(summary["nodes"]) and "guide_hand" not in summary["nodes"]


def test_the_reach_plays_and_ends_in_the_grasp(page, finished):
    wrist = "(() => { const p = window.graspViewer.view.wrist(); return [p.x, p.y, p.z]; })()"
    grasp = page.evaluate(wrist)
    page.click("#play")
    page.wait_for_function("window.graspViewer.view.playing")
    # the hand is elsewhere mid-clip: waited for by frames, not by a fixed time (a loaded machine renders slowly)
    away = ("(() => { const p = window.graspViewer.view.wrist(); const g = " + json.dumps(grasp) + "; "
            "return window.graspViewer.view.playing && "
            "Math.max(Math.abs(p.x - g[0]), Math.abs(p.y - g[1]), Math.abs(p.z - g[2])) > 0.01; })()")
    page.wait_for_function(away, timeout=15_000)
    page.wait_for_function("!window.graspViewer.view.playing", timeout=30_000)
    page.wait_for_timeout(300)
    end = page.evaluate(wrist)
    assert max(abs(a - b) for a, b in zip(end, grasp, strict=True)) < 1e-3  # back at the grasp
    page.click("#close-up")
    page.wait_for_timeout(300)
    assert page.evaluate(COUNT_SKIN) > 0.02  # the hand fills the close-up
    page.click("#overview")
    page.wait_for_timeout(600)
    out = Path(os.environ.get("GRASP_SCREENSHOT_DIR") or tempfile.mkdtemp(prefix="grasp-screens-"))
    out.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(out / "viewer.png"))


def test_a_job_link_opens_the_finished_job(browser, served, finished):
    ctx, _ = browser
    pg = ctx.new_page()
    pg.goto(f"{served.base_url}/viewer?job={finished}")
    pg.wait_for_function("document.body.dataset.status === 'succeeded'", timeout=60_000)
    assert finished in pg.inner_text("#status")
    assert pg.evaluate("window.graspViewer.state.model.skinnedMeshes") == 1
    pg.close()


def test_uploaded_meshes_and_the_left_hand(browser, served, tmp_path):
    """The upload path: the demo's meshes as PLY files, the left hand."""
    from service.procedural.scenes import sample_scene

    scene = sample_scene()
    scene.object.export(tmp_path / "mug.ply")
    scene.receptacle.export(tmp_path / "shelf.ply")
    ctx, _ = browser
    pg = ctx.new_page()
    pg.goto(f"{served.base_url}/viewer")
    pg.check("input[name=source][value=upload]")
    pg.set_input_files("#object-file", str(tmp_path / "mug.ply"))
    pg.set_input_files("#receptacle-file", str(tmp_path / "shelf.ply"))
    pg.select_option("#hand", "left")
    pg.click("#submit")
    pg.wait_for_function("['succeeded', 'failed', 'cancelled', 'error'].includes(document.body.dataset.status)",
                         timeout=JOB_TIMEOUT_MS)
    assert pg.evaluate("document.body.dataset.status") == "succeeded", pg.inner_text("#status")
    assert pg.evaluate("window.graspViewer.state.hand") == "left"
    assert pg.evaluate("window.graspViewer.state.model.skinnedMeshes") == 1
    pg.close()


def test_docs_and_redoc_render_the_operations_offline(browser, served):
    ctx, blocked = browser
    openapi = __import__("httpx").get(f"{served.base_url}/openapi.json").json()
    operations = {(method.upper(), path) for path, ops in openapi["paths"].items() for method in ops}
    pg = ctx.new_page()
    pg.goto(f"{served.base_url}/docs")
    pg.wait_for_selector(".opblock", timeout=30_000)
    shown = pg.eval_on_selector_all(".opblock", """bs => bs.map(b => [
        b.querySelector('.opblock-summary-method').textContent.trim(),
        b.querySelector('.opblock-summary-path').getAttribute('data-path')])""")
    assert {tuple(s) for s in shown} == operations  # every operation (some under two tags)
    assert "/v1/wholebody" in pg.inner_text("#swagger-ui")
    pg.goto(f"{served.base_url}/redoc")
    summaries = {op["summary"] for ops in openapi["paths"].values() for op in ops.values()}
    pg.wait_for_function(f"document.querySelectorAll('h2').length >= {len(summaries)}", timeout=30_000)
    titles = set(pg.eval_on_selector_all("h2", "hs => hs.map(h => h.textContent.trim())"))
    assert summaries <= titles, summaries - titles
    pg.close()
    assert blocked == [], f"requests that would have left the machine: {blocked}"
