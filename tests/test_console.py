"""The operator's console at the gateway's `/`, end to end in a real headless browser (Debian's
chromium, driven by playwright) against `compvla up` with the scripted policy: log in with the
token, start erase, see it succeed with a camera frame and the force and stiffness plotted,
start a second task and stop it. The screenshot is kept under out/test-artifacts/ (printed)."""

import json
import os
import shutil
import time
import urllib.request
from pathlib import Path

import pytest
from compvla_test_support import ROOT, free_port, script, wait_until

TOKEN = "console-test-token"
CHROMIUM = os.environ.get("COMPVLA_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
# The network is closed and nothing may phone home.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ARTIFACTS = Path(os.environ.get("COMPVLA_TEST_ARTIFACTS", ROOT / "out" / "test-artifacts"))


def healthy(base):
    req = urllib.request.Request(f"{base}/v1/health", headers={"Authorization": f"Bearer {TOKEN}"})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            services = json.loads(r.read())["services"]
    except OSError:
        return False
    return {"controller", "policy", "gateway"} <= set(services)


def test_console_end_to_end_in_headless_chromium(procs):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (the dev extra) drives the browser")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium; .ci/run installs it)")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    procs.start(
        script("compvla"), "up", "--http-port", str(port), "--cameras", "front", env={"COMPVLA_GATEWAY_TOKEN": TOKEN}
    )
    assert wait_until(lambda: healthy(base), 120, step=0.5), "the stack did not come up"
    errors: list[str] = []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "console.png"
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(base + "/")
            # A wrong token is refused on the page.
            page.fill("#token", "wrong")
            page.click("#login")
            page.wait_for_selector("#login-message:has-text('wrong token')", timeout=10_000)
            page.fill("#token", TOKEN)
            page.click("#login")
            page.wait_for_selector("#controls", state="visible", timeout=10_000)
            assert page.input_value("#robot") == "fr3"
            options = page.eval_on_selector_all("#task option", "els => els.map(e => e.value)")
            assert options == ["cup_dispense", "erase", "pick_place", "pivot"], options  # the scene's own list
            page.select_option("#task", "erase")
            page.fill("#instruction", "erase the whiteboard")
            page.fill("#seed", "2")
            page.click("#start")
            page.wait_for_selector("#task-state.running", timeout=30_000)
            page.wait_for_function(
                "['succeeded', 'failed', 'stopped'].includes(document.getElementById('task-state').textContent)",
                timeout=120_000,
            )
            if page.inner_text("#task-state") != "succeeded":
                page.screenshot(path=str(ARTIFACTS / "console-failed.png"), full_page=True)
                pytest.fail(
                    f"the task did not succeed: {page.inner_text('#task-state')}: {page.inner_text('#task-reason')}"
                )
            assert page.inner_text("#task-metric") == "100 %"
            assert float(page.inner_text("#task-force").split()[0]) > 2.0
            # A live camera frame, and the force and stiffness plots drawn.
            page.wait_for_function("document.getElementById('camera-img').naturalWidth > 0", timeout=20_000)
            inked = """id => { const c = document.getElementById(id), g = c.getContext('2d');
                const px = g.getImageData(0, 0, c.width, c.height).data; let n = 0;
                for (let i = 3; i < px.length; i += 4) if (px[i] > 0) n++; return n; }"""
            assert page.evaluate(inked, "force-plot") > 500 and page.evaluate(inked, "stiffness-plot") > 500
            page.screenshot(path=str(shot), full_page=True)
            print(f"console screenshot: {shot}")
            # A second task, stopped from the console.
            page.select_option("#task", "erase")
            page.fill("#seed", "3")
            page.click("#start")
            page.wait_for_selector("#task-state.running", timeout=30_000)
            time.sleep(1.0)
            page.click("#stop")
            page.wait_for_selector("#task-state.stopped", timeout=10_000)
            assert page.inner_text("#task-reason") == "stopped by request"
            page.screenshot(path=str(ARTIFACTS / "console-stopped.png"), full_page=True)
        finally:
            browser.close()
    assert not errors, errors
    assert shot.stat().st_size > 10_000
