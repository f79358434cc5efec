"""The live page in a real browser: headless Chromium (Debian's chromium + chromium-driver) driven
by selenium, on the emulated rig of ``needlerig rig --emulated`` (two real processes).

The page shows the state change after ``ctl trigger``, fires a trigger from its button with the
token, aborts an insertion (the emulated drives stop: read from the emulator's truth, which only
the test reads), and a screenshot of it is not blank. Skipped, with the reason in the summary,
where Chromium, its driver or selenium is missing (``.ci/run`` installs them).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.hil.test_rig_command import REPO, RigRun

pytestmark = pytest.mark.hil

#: Debian's paths; NEEDLERIG_CHROMIUM / NEEDLERIG_CHROMEDRIVER point elsewhere
CHROMIUM = os.environ.get("NEEDLERIG_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = (os.environ.get("NEEDLERIG_CHROMEDRIVER") or shutil.which("chromedriver")
                or "/usr/bin/chromedriver")


def _browser_missing() -> str | None:
    for path, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not os.access(path, os.X_OK):
            return f"browser test did not run: {path} not found (apt-get install {package})"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "browser test did not run: selenium is not installed (pip install -e '.[test]')"
    return None


@pytest.fixture
def browser():
    why = _browser_missing()
    if why:
        pytest.skip(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="nrchrome")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={profile}", "--window-size=1280,1400"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _wait(predicate, timeout_s: float = 30.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what} (last: {last!r})")


def _ctl(socket_path: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "needlerig", "ctl", "--socket", socket_path, *args],
                          cwd=REPO, capture_output=True, text=True, timeout=60)


def _truth(camera: str) -> dict:
    with urllib.request.urlopen(f"{camera}/truth", timeout=5.0) as r:
        return json.loads(r.read())


def test_the_page_shows_fires_aborts_and_renders(browser, short_dir: Path) -> None:
    from selenium.webdriver.common.by import By

    rig_dir = short_dir / "rig"
    run = RigRun(rig_dir, short_dir)
    try:
        camera = json.loads((rig_dir / "emulator.json").read_text())["camera"]
        browser.get(run.page)
        state = lambda: browser.find_element(By.ID, "state").text  # noqa: E731
        _wait(lambda: state() == "disconnected", what="the page's first state")

        # a trigger from another client: the page follows (pushed, not polled)
        r = _ctl(run.socket, "trigger", "connect")
        assert r.returncode == 0, r.stderr
        _wait(lambda: state() == "idle", what="idle after ctl trigger connect")

        # a trigger from a button: refused without the token, fired with it
        def button(name: str):
            found = browser.find_elements(By.CSS_SELECTOR, f'#triggers button[data-trigger="{name}"]')
            return found[0] if found else None

        def click(name: str, timeout_s: float = 30.0) -> None:
            """Click the trigger's button (the list is redrawn on every pushed update: a button
            found just before a redraw is stale, so find it again)."""
            from selenium.common.exceptions import StaleElementReferenceException

            def attempt():
                b = button(name)
                if b is None:
                    return None
                try:
                    b.click()
                except StaleElementReferenceException:
                    return None
                return True

            _wait(attempt, timeout_s=timeout_s, what=f"a click on the {name} button")

        click("setup")
        _wait(lambda: "token" in browser.find_element(By.ID, "message").text, what="the token refusal")
        assert state() == "idle"
        token = (rig_dir / "token").read_text().strip()
        box = browser.find_element(By.ID, "token")
        box.send_keys(token)
        click("setup")
        _wait(lambda: state() == "ready", what="ready after the setup button")

        # the camera measured from the board (the emulated rig's realistic camera), from its button
        click("calibrate_camera")
        # an insertion (calibrate: allowed once the camera is measured), aborted from the page
        click("calibrate", timeout_s=60.0)
        depth = lambda: browser.find_element(By.ID, "depth").text  # noqa: E731
        _wait(lambda: state() == "calibrating" and depth() not in ("-", "") and float(depth()) > 3.0,
              what="an insertion under way")
        browser.find_element(By.ID, "abort").click()
        _wait(lambda: state() == "stopping", what="stopping after the abort button")
        axes = lambda: {a["address"]: a for a in _truth(camera)["axes"]}  # noqa: E731
        def at_rest():
            a = axes()
            return a if all(x["speed_usteps_s"] == 0.0 for x in a.values()) else None

        first = _wait(at_rest, timeout_s=5.0, what="both drives at rest")
        time.sleep(0.5)
        again = axes()
        for address, a in first.items():
            assert again[address]["physical_usteps"] == a["physical_usteps"], (address, a, again[address])
        # it had moved in, and stopped part way short of its target
        ins = first[1]
        assert 0 < ins["physical_usteps"] < 1152000  # calibration_depth_mm 45 mm = 1152000 usteps

        # the camera streams; the page renders (a screenshot that is not blank)
        img = browser.find_element(By.ID, "camera")
        _wait(lambda: browser.execute_script("return arguments[0].naturalWidth", img) > 0, what="a frame")
        shot = short_dir / "page.png"
        assert browser.save_screenshot(str(shot))
        import cv2

        pixels = cv2.imread(str(shot))
        assert pixels is not None and pixels.shape[0] > 200 and pixels.shape[1] > 200
        assert float(pixels.std()) > 20.0
        assert len(np.unique(pixels.reshape(-1, 3)[::97], axis=0)) > 50  # camera, text, buttons
        from selenium.common.exceptions import StaleElementReferenceException

        def journal_shown() -> bool:
            """The journal's list shows a transition or a command (it is redrawn on every pushed
            update: rows found just before a redraw are stale, so find them again)."""
            try:
                rows = browser.find_elements(By.CSS_SELECTOR, "#journal li")
                return bool(rows) and any("transition" in r.text or "commanded" in r.text for r in rows)
            except StaleElementReferenceException:
                return False

        _wait(journal_shown, timeout_s=10.0, what="the journal's rows")
        if os.environ.get("NEEDLERIG_SCREENSHOT"):
            shutil.copy(shot, os.environ["NEEDLERIG_SCREENSHOT"])
    finally:
        assert run.stop(signal.SIGTERM) == 0


def _aborts(rig_dir: Path) -> int:
    """Abort transitions in the daemon's journal."""
    records = [json.loads(ln) for ln in (rig_dir / "journal.jsonl").read_text().splitlines() if ln.strip()]
    return sum(1 for r in records if r.get("type") == "transition" and r.get("trigger") == "abort")


def test_an_abort_posted_by_another_sites_page_is_refused_and_the_pages_own_works(
        browser, short_dir: Path) -> None:
    """Any page open in the operator's browser can post to the live page's abort: one from another
    origin is refused (its Origin is not the page's), the page's own button still stops the rig."""
    import http.server
    import threading

    from selenium.webdriver.common.by import By

    rig_dir = short_dir / "rig"
    run = RigRun(rig_dir, short_dir)
    hits: list[str] = []

    class Evil(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            return

        def do_GET(self):  # noqa: N802 - http.server's name
            hits.append(self.path)
            body = ("<html><body><script>fetch(%s, {method: 'POST', mode: 'no-cors'})"
                    ".then(() => { document.title = 'posted'; })"
                    ".catch(() => { document.title = 'failed'; });</script></body></html>"
                    % json.dumps(run.page + "api/abort")).encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        assert _ctl(run.socket, "trigger", "connect").returncode == 0
        before = _aborts(rig_dir)
        # another site (another origin: another port) open in the same browser posts an abort
        browser.get(f"http://127.0.0.1:{evil.server_address[1]}/")
        _wait(lambda: browser.title in ("posted", "failed"), what="the foreign page's post")
        assert hits and browser.title == "posted"  # the request went out (no-cors: its answer is opaque)
        time.sleep(0.5)
        assert _aborts(rig_dir) == before  # refused: the rig did not stop
        # the page's own abort button works
        browser.get(run.page)
        state = lambda: browser.find_element(By.ID, "state").text  # noqa: E731
        _wait(lambda: state() == "idle", what="the page's first state")
        browser.find_element(By.ID, "abort").click()
        _wait(lambda: _aborts(rig_dir) == before + 1, what="the page's own abort in the journal")
    finally:
        evil.shutdown()
        evil.server_close()
        assert run.stop(signal.SIGTERM) == 0


def test_the_pages_guide_line_shows_the_angle_to_set_before_align(browser, short_dir: Path) -> None:
    """At planned, the live view's guide line (drawn on the camera's frames, as the page shows them)
    lies at status align_angle_deg, the correction's aim, not at the plan's own angle."""
    import base64

    import cv2

    from needlerig.clients.connection import ControlClient
    from needlerig.vision.calibrate import needle_plane
    from needlerig.vision.lens import CameraModel
    from tests.hil.test_daemon_process import fire
    from tests.unit.test_view_server import _guide_angle_deg

    rig_dir = short_dir / "rig"
    run = RigRun(rig_dir, short_dir)
    try:
        with ControlClient(run.socket, timeout_s=30.0) as c:
            c.request("subscribe")
            for name in ("connect", "setup", "calibrate_camera", "calibrate"):
                st = fire(c, name, timeout_s=120.0)
                assert st["state"] != "fault", st["fault_reason"]
            beads = c.request("detect_targets")["beads"]
            fire(c, "set_targets", targets_px=[b["px"] for b in beads])
            st = fire(c, "plan")
        assert st["state"] == "planned"
        aim, planned = st["align_angle_deg"], st["plan"]["insertion_angle_deg"]
        assert aim is not None
        browser.get(run.page)
        _wait(lambda: "planned" == browser.find_element("id", "state").text, what="the page at planned")
        grab = ("const done = arguments[0]; fetch('/frame.jpg').then(r => r.blob())"
                ".then(b => createImageBitmap(b)).then(bm => { const c = document.createElement('canvas');"
                " c.width = bm.width; c.height = bm.height; c.getContext('2d').drawImage(bm, 0, 0);"
                " done(c.toDataURL('image/png')); }).catch(e => done('error: ' + e));")
        url = browser.execute_async_script(grab)
        assert url.startswith("data:image/png;base64,"), url[:80]
        img = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        written = __import__("yaml").safe_load((rig_dir / "rig.yaml").read_text())["camera"]["calibration"]
        cal = needle_plane(CameraModel.load_yaml(rig_dir / "camera.yaml"), written["needle_plane_depth_mm"],
                           written["refractive_index"])
        drawn = _guide_angle_deg(img, cal, st["plan"]["entry_mm"], jpeg=True)
        assert abs(drawn - aim) < 0.5, (drawn, aim, planned)
        if abs(aim - planned) > 1.0:
            assert abs(drawn - planned) > 0.5  # not the plan's own angle
    finally:
        assert run.stop(signal.SIGTERM) == 0
