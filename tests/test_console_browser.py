# SPDX-License-Identifier: MIT
"""The console in a real browser: Debian's chromium, headless, driven by Selenium.

A short live host run (synthetic packets of a moving simulated performer, paced in real time
through mem:// into `host.loop.run`) feeds a `StatusBoard`; a frame source draws the solved
avatar (the project's render worker, `host.space.worker`, when it is there; else a test
drawing); the console serves both. The browser loads the page and we check what an operator
would see: the image shows the avatar (not a blank frame) and moves, and the numbers change,
five times a second or more, without a reload.

Skips with a reason when chromium, its driver or selenium is absent. Selenium is pointed at
/usr/bin/chromedriver and /usr/bin/chromium explicitly, so Selenium Manager never looks for (or
downloads) anything; the browser's flags keep it off the network (this machine's is closed).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from console_helpers import AvatarFrames, LiveRun, draw_avatar
from helpers import wait_until

from host.body import BodyDims
from host.sinks import BackgroundSink
from host.space.console.view import scene_description
from host.space.scene import SceneConfig
from host.space.console import ConsoleConfig, ConsoleServer, StatusBoard

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")

pytestmark = pytest.mark.skipif(
    not (CHROMIUM.exists() or shutil.which("chromium")) or not (CHROMEDRIVER.exists() or shutil.which("chromedriver")),
    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")

# No GPU here: WebGL runs on SwiftShader, which Chromium now wants asked for by name.
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-dev-shm-usage", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1280,1100")


class _Counting:
    """A pose writer that only counts (the console shows what a sink wrote)."""

    def __init__(self):
        self.n = 0

    def write(self, pose):
        self.n += 1

    def flush(self):
        pass

    def close(self):
        pass


@contextlib.contextmanager
def avatar_view(board, rig):
    """The frame source, attached to `board`: yields its pose sink.

    The project's render worker (`host.space.worker`, its own process, at 640×360) when it is
    there, wired the way the host wires it; else a test drawing of the solved body."""
    try:
        from host.body import BodyDims
        from host.space.render import RenderConfig, ViewCamera
        from host.space.worker import WorkerConfig, rendering
    except ImportError:
        with AvatarFrames(fps=15, draw=lambda pose: draw_avatar(pose, (320, 240))) as frames:
            board.attach(frames=frames.latest_jpeg, scene=lambda: {"kicks": 0})
            yield frames.on_pose
        return
    # No HUD: its changing figures would make "the pixels change" true without the avatar moving.
    config = WorkerConfig(fps=15, render=RenderConfig(view=ViewCamera(size=(640, 360)), hud=False))
    with rendering(config, BodyDims.from_height(1.75), rig, board=board) as worker:
        yield worker.submit


@pytest.fixture
def browser(tmp_path, monkeypatch):
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install -e '.[test]')")
    from selenium.webdriver.chrome.service import Service

    monkeypatch.setenv("SE_OFFLINE", "true")          # Selenium Manager, should anything call it: no network
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM if CHROMIUM.exists() else shutil.which("chromium"))
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path / 'chromium-profile'}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=str(CHROMEDRIVER if CHROMEDRIVER.exists() else shutil.which("chromedriver")),
                      log_output=os.devnull)
    driver = webdriver.Chrome(options=options, service=service)
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()


# Polled every 0.1 s (helpers.wait_until's interval_s): each poll is a script call into the
# browser or a screenshot, not worth making a hundred times a second.
POLL_S = 0.1


def _shot(driver, element: str = "view") -> np.ndarray:
    png = driver.find_element("id", element).screenshot_as_png
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def test_the_page_shows_the_moving_avatar_and_live_numbers(browser):
    board = StatusBoard()
    live = LiveRun([], cameras=3, seconds=25, name="console-browser")
    counted = BackgroundSink(_Counting(), "CSV")          # a file out, as --csv runs it
    with avatar_view(board, live.rig) as view_sink:
        live.sinks[:] = [board.on_pose, view_sink, counted]
        board.attach(scene_info=scene_description(live.rig, BodyDims.from_height(1.75), SceneConfig()))
        with live, ConsoleServer(board, ConsoleConfig(port=0)).start() as server:
            board.attach(stats=live.receiver.stats, camera_names=live.rig.names, sinks=lambda: [counted.stats()])
            browser.get(server.url)
            assert browser.title == "blobcap console"

            # The tables are rebuilt ten times a second: read them in one script call, not by
            # holding element references that go stale.
            def text(id_: str) -> str:
                return browser.execute_script("return document.getElementById(arguments[0]).innerText;", id_)

            def rows(selector: str) -> list[str]:
                return browser.execute_script(
                    "return Array.from(document.querySelectorAll(arguments[0])).map(r => r.innerText);", selector)

            # The numbers: fetched and refreshed without a reload.
            wait_until(lambda: text("conn") == "live" and text("poses").isdigit() and int(text("poses")) > 0,
                       "the page to show poses", 15, POLL_S)
            poses_1, head_1 = int(text("poses")), text("blobs")
            cams = rows("#cams tr")
            assert len(cams) == 3 and all("alive" in row for row in cams), cams
            # The numbers keep changing without a reload (waited for, not timed: on a busy
            # machine the page and the run are slower, and that is not what is tested here).
            seen: set[str] = set()

            def refreshed() -> bool:
                seen.add(text("poses"))
                return len(seen) >= 5

            wait_until(refreshed, "the numbers to refresh 5 times", 15, POLL_S)
            wait_until(lambda: int(text("poses")) >= poses_1 + 15, "15 more poses", 15, POLL_S)
            wait_until(lambda: text("blobs") != head_1, "the blob positions to move", 15, POLL_S)
            assert text("kicks").isdigit() and text("p50") not in ("", "–")
            assert [r.split()[0] for r in rows("#stages tr")] == ["edge", "send", "network", "fuse", "ik"]
            # The streams and files out, with their counts.
            wait_until(lambda: any(r.split()[0] == "CSV" and int(r.split()[2]) > 0 for r in rows("#sinkrows tr")),
                       "the sinks table to count the CSV's poses", 15, POLL_S)

            # The 3-D view, drawn by the browser's WebGL from the pose events: a picture, and moving.
            wait_until(lambda: browser.execute_script("return V.ready && V.poses > 5 && viewMode === '3d';"),
                       "the 3-D view to draw poses", 20, POLL_S)
            assert server.fanout.counters().streams == 0           # no rendered stream was asked for
            first3d = _shot(browser, "view3d")
            shots3d = []

            def moved3d() -> bool:
                shots3d.append(_shot(browser, "view3d"))
                changed = np.abs(first3d.astype(np.int16) - shots3d[-1].astype(np.int16)).max(axis=2) > 40
                return changed.mean() > 0.002

            wait_until(moved3d, "the 3-D view to change", 15, POLL_S)
            events = server.events.counters()
            assert events.streams == 1 and events.bytes_sent / max(1, events.frames_sent) < 1024

            # The host's own rendering, on demand: the MJPEG stream opens only now.
            frame_0 = board.snapshot()["video"]["frame"] or 0
            browser.execute_script("setViewMode('rendered');")
            # The image: decoded, shown, not blank, and moving.
            wait_until(lambda: browser.execute_script(
                "const i = document.getElementById('view'); return i.complete && i.naturalWidth > 0;"),
                "the MJPEG stream to show a frame", 10, POLL_S)
            assert not browser.find_element("id", "noview").is_displayed()
            first = _shot(browser)
            shots = []

            def moved() -> bool:                                          # the avatar moves
                shots.append(_shot(browser))
                changed = np.abs(first.astype(np.int16) - shots[-1].astype(np.int16)).max(axis=2) > 40
                return changed.mean() > 0.002

            wait_until(moved, "the view to change", 15, POLL_S)
            second = shots[-1]
            # Watched, the host draws at the full rate again (the 3-D view left it at one a second).
            snap = wait_until(lambda: (x := board.snapshot())["video"]["frame"] >= frame_0 + 10 and x,
                              "ten more rendered frames", 15, POLL_S)
            # Read while the host still serves: after it stops, the page's next poll fails.
            severe = [e for e in browser.get_log("browser") if e.get("level") == "SEVERE"]
    assert first.shape[0] > 100 and first.shape[1] > 100
    for img in (first, second, first3d, shots3d[-1]):
        assert img.std() > 10, "the view is blank"                       # a picture, not a flat colour
        assert len(np.unique(img.reshape(-1, 3) // 32, axis=0)) >= 4
    assert isinstance(snap["scene"]["kicks"], int) and snap["kicks"] == snap["scene"]["kicks"]
    assert not live.errors
    counted.close()
    assert not severe, severe                                             # no script error, nothing blocked


@pytest.mark.parametrize("mark", ["drag", "click"])
def test_an_operator_teaches_a_running_edge_a_colour_class_by_drawing_on_its_preview(browser, tmp_path, mark):
    """The set-up panel in the browser, on a live edge process whose shirt class was learned from
    the wall (its torso lost): Look shows the edge's preview; a rectangle dragged over the shirt
    with the mouse (or one click on it: the patch of its colour around the click) and Learn class
    make the edge find the torso, with no restart."""
    from selenium.webdriver.common.action_chains import ActionChains
    from setup_helpers import live_edge

    with live_edge(tmp_path) as edge:
        _, tracked_before = edge.torso_error_px()
        assert tracked_before < 0.5
        browser.get(edge.url)
        wait_until(lambda: browser.find_element("id", "setup").is_displayed(), "the set-up panel", 15, POLL_S)
        browser.find_element("id", "setuplook").click()
        wait_until(lambda: browser.execute_script(
            "const i = document.getElementById('setupimg'); return i.complete && i.naturalWidth === 480;"),
            "the edge's preview on the page", 30, POLL_S)
        wait_until(lambda: browser.execute_script(
            "return (setup.cameras[0] || {}).status !== null && (setup.cameras[0] || {}).status !== undefined;"),
            "the edge's status (its calibrated size)", 15, POLL_S)
        # Drag over the torso where the simulator says it is in the frame shown (calibrated 640
        # px wide -> shown width): the page holds that preview still while regions are drawn.
        # (Look is turned off first, so the test knows which frame it draws on.)
        browser.find_element("id", "setuplook").click()
        seq = browser.execute_script("return setup.shownSeq;")
        x, y = edge.torso_box(seq)
        canvas = browser.find_element("id", "setupdraw")
        # Wholly in view: WebDriver's offsets are from the centre of the element's visible part.
        browser.execute_script("arguments[0].scrollIntoView({block: 'center'});", canvas)
        shown_w = canvas.size["width"]
        scale = shown_w / 640.0
        left, top = -canvas.size["width"] / 2, -canvas.size["height"] / 2      # offsets are from its centre
        if mark == "drag":
            (ActionChains(browser).move_to_element_with_offset(canvas, int(left + x * scale + 1), int(top + y * scale + 1))
             .click_and_hold().move_by_offset(int(20 * scale) - 2, int(20 * scale) - 2).release().perform())
        else:
            (ActionChains(browser).move_to_element_with_offset(canvas, int(left + (x + 10) * scale),
                                                               int(top + (y + 10) * scale)).click().perform())
        assert browser.find_element("id", "setupnreg").text.startswith("1 (on preview")
        name = browser.find_element("id", "setupclass")
        name.clear()
        name.send_keys("shirt")
        browser.find_element("css selector", ".setuprole[value='torso']").click()
        browser.find_element("id", "setuplearn").click()
        log = wait_until(lambda: (lambda t: t if "learn done" in t or "learn failed" in t else None)(
            browser.find_element("id", "setuplog").text), "the edge's answer on the page", 60, POLL_S)
        assert "learn done" in log and "shirt" in log, log
        after, tracked_after = edge.torso_error_px()
        # Measured: about 1 px median, tracked in every packet.
        assert tracked_after == 1.0 and after < 5.0
        wait_until(lambda: "not saved: colours" in browser.find_element("id", "setupunsaved").text,
                   "the page to say the model is not saved", 15, POLL_S)
    severe = [e for e in browser.get_log("browser") if e.get("level") == "SEVERE"]
    assert not severe, severe
