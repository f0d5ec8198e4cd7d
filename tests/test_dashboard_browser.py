"""The dashboard in real headless Chromium against router + sim + ik + dashboard processes on loopback.

Chromium is Debian's (``/usr/bin/chromium``), driven by Playwright's Python package (never ``playwright
install``). Set ``COBOTGUARD_DASHBOARD_SCREENSHOT=docs/dashboard.png`` to refresh the screenshot in the docs.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from cobotguard.bus import query_json
from conftest import free_port, put_json, wait_alive, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.serial]

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [  # docs/libraries.md: software WebGL in headless Chromium, running as root
    "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox", "--disable-gpu",
    "--disable-background-networking", "--disable-component-update", "--no-first-run",
]

if not Path(CHROMIUM).exists():
    pytest.skip(f"no chromium at {CHROMIUM} (Debian package `chromium`; `make system-deps` installs it)",
                allow_module_level=True)
sync_playwright = pytest.importorskip("playwright.sync_api", reason="playwright (Python) not installed").sync_playwright
PIL_Image = pytest.importorskip("PIL.Image", reason="Pillow needed to check screenshot pixels")
SCREENSHOT = os.environ.get("COBOTGUARD_DASHBOARD_SCREENSHOT")
"""where to write the docs' picture (set: refresh it, at 1600 x 1000 with the sim's camera on)"""


class Commands:
    """Every JSON command published on ``cmd/*`` and ``sim/scenario`` (what the dashboard sends)."""

    def __init__(self, session, keys):
        self.items: list[tuple[str, dict]] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(f"{keys.prefix}/cmd/*", self._on),
                      session.declare_subscriber(keys.scenario, self._on)]

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    def since(self, n: int, key: str) -> list[dict]:
        with self._lock:
            return [obj for k, obj in self.items[n:] if k == key]

    def __len__(self) -> int:
        return len(self.items)


@pytest.fixture(scope="module")
def dashboard_url(bus, session):
    port = free_port()
    # The docs' picture shows the depth points; the tests spare the shared CPUs the camera (about a core) for
    # Chromium's software WebGL, whose canvas shots take seconds, and far longer behind a busy renderer.
    bus.start("sim", *(() if SCREENSHOT else ("--no-camera",)))
    bus.start("ik")
    bus.start("dashboard", "--port", str(port))
    url = f"http://127.0.0.1:{port}"

    def http_ok():
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    try:
        wait_alive(session, bus.keys, ["sim", "ik", "dashboard"], timeout_s=90)
        wait_until(http_ok, 60, 0.3, "dashboard HTTP")
    except Exception:
        print(bus.log("dashboard"))
        raise
    yield url
    bus.stop("dashboard")
    assert "Traceback" not in bus.log("dashboard"), bus.log("dashboard")[-3000:]


@pytest.fixture(scope="module")
def page(dashboard_url):
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            # The docs' picture at 1600 x 1000; the tests at 1280 x 800, 0.6 of the pixels to draw in software
            w, h = (1600, 1000) if SCREENSHOT else (1280, 800)
            pg = browser.new_page(viewport={"width": w, "height": h})
            pg.set_default_timeout(120_000)  # software WebGL on a shared 2-core machine can take its time
            pg.goto(dashboard_url)
            pg.get_by_text("Send goal").wait_for(timeout=60_000)
            _show_scene(pg, False)
            yield pg
        finally:
            browser.close()


@pytest.fixture(scope="module")
def commands(session, bus):
    return Commands(session, bus.keys)


def _status(session, keys) -> dict:
    return query_json(session, keys.status, timeout_s=2.0) or {}


def _canvas_shot(page) -> bytes:
    """Screenshot of the three.js canvas: the largest one on the page (uPlot draws into a small canvas too).

    Clipped from a page screenshot: an element screenshot waits for the canvas to be "stable", which a
    continuously rendering WebGL view may never be."""
    rect = page.evaluate("""() => {
        let best = null, area = 0;
        document.querySelectorAll('canvas').forEach(c => {
            const r = c.getBoundingClientRect();
            if (r.width * r.height > area) { area = r.width * r.height; best = r; }
        });
        return best && {x: best.x, y: best.y, width: best.width, height: best.height};
    }""")
    assert rect, "no visible canvas on the page"
    return page.screenshot(clip=rect)


def _show_scene(page, on: bool) -> None:
    """Show or hide the 3D view: the largest box around three.js's canvas. Hidden, it costs the browser
    nothing: software WebGL drew 1-4 frames/s here and starved every other action (4 dropdown picks: 30-90 s
    drawn, 1-2 s hidden), so the tests of the panel keep it hidden and those that look at the scene show it."""
    found = page.evaluate("""(on) => {
        let el = document.querySelector('[data-cg-scene]');
        if (!el) {
            const c = document.querySelector('canvas[data-engine]');
            if (!c) return false;
            const r = c.getBoundingClientRect();
            el = c;
            while (el.parentElement) {
                const p = el.parentElement.getBoundingClientRect();
                if (p.width !== r.width || p.height !== r.height) break;
                el = el.parentElement;
            }
            el.dataset.cgScene = '1';
        }
        el.style.display = on ? '' : 'none';
        return true;
    }""", on)
    assert found, "no three.js canvas on the page"


@contextlib.contextmanager
def _scene_shown(page):
    _show_scene(page, True)
    try:
        yield
    finally:
        _show_scene(page, False)


def _poll_canvas(page, measure, ok, timeout_s: float, what: str):
    """Canvas screenshots until ``ok(measure(pixels))`` (each shot takes a rendered frame, so no sleep between);
    returns that measure, or fails with the last one after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        m = measure(_pixels(_canvas_shot(page)))
        if ok(m):
            return m
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s (last: {m})")


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(PIL_Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _non_background_fraction(img: np.ndarray) -> float:
    """Share of pixels that differ (> 24 in some channel) from the most common colour (the background)."""
    flat = img.reshape(-1, 3)
    colours, counts = np.unique(flat // 8, axis=0, return_counts=True)
    bg = colours[np.argmax(counts)] * 8 + 4
    return float((np.abs(flat - bg).max(axis=1) > 24).mean())


def _vector_inputs(page, label: str):
    row = page.locator("label", has_text=label).locator("xpath=ancestor::div[contains(@class,'mantine-Flex-root')][1]")
    inputs = row.locator("input")
    assert inputs.count() == 3, f"{label}: expected 3 inputs"
    return inputs


def _type_vector(page, label: str, values) -> None:
    inputs = _vector_inputs(page, label)
    for i, v in enumerate(values):
        inputs.nth(i).fill(str(v))
        inputs.nth(i).press("Tab")
    # viser's client sends GUI updates and button clicks through one 50 ms throttled sender that keeps only the
    # latest message (client/src/WebsocketUtils.ts, makeThrottledMessageSender): a click, or another field's
    # update, within 50 ms of this one replaces it and the server never sees the value. Let it go out first.
    page.wait_for_timeout(200)


def test_page_shows_robot_on_a_non_blank_canvas(page):
    page.get_by_text("sim: up").wait_for(timeout=30_000)
    # joint commands reach the page (hold: no goal yet)
    page.get_by_text(re.compile(r"IK \(nominal|hold \(stopped")).first.wait_for(timeout=30_000)
    page.get_by_text("joint state (sim/bridge)").wait_for(timeout=30_000)  # latency table
    with _scene_shown(page):
        shape, std, frac = _poll_canvas(page, lambda img: (img.shape, round(float(img.std()), 1),
                                                           round(_non_background_fraction(img), 3)),
                                        lambda m: m[1] > 15 and m[2] > 0.10, 60,
                                        "robot drawn on the canvas (shape, std, non-background share)")
    assert shape[0] > 400 and shape[1] > 600


def test_mode_dropdown_publishes_mode_command(page, commands, session, bus):
    keys = bus.keys
    n = len(commands)
    page.get_by_role("combobox", name="Mode", exact=True).click()
    page.get_by_role("option", name="Protective").click()
    got = wait_until(lambda: commands.since(n, keys.mode), 10, what="mode command")
    assert got == [{"mode": "protective"}]
    wait_until(lambda: _status(session, keys).get("mode") == "protective", 10, what="ik accepts the mode")
    page.get_by_text("Mode: Protective").wait_for(timeout=10_000)
    n = len(commands)
    page.get_by_role("combobox", name="Mode", exact=True).click()
    page.get_by_role("option", name="Engage").click()
    assert wait_until(lambda: commands.since(n, keys.mode), 10, what="mode command") == [{"mode": "engage"}]
    # settled before the next test's client sets the mode: ik may take this one after that client's
    wait_until(lambda: _status(session, keys).get("mode") == "engage", 10, what="ik accepts engage")


def test_mode_set_by_another_client_shows_in_the_dropdown(page, session, bus):
    keys = bus.keys
    mode_box = page.get_by_role("combobox", name="Mode", exact=True)
    session.put(keys.mode, json.dumps({"mode": "protective"}))
    wait_until(lambda: mode_box.input_value() == "Protective", 20, what="dropdown follows the system's mode")
    session.put(keys.mode, json.dumps({"mode": "engage"}))
    wait_until(lambda: mode_box.input_value() == "Engage", 20, what="dropdown back to Engage")


def test_send_goal_publishes_goal_and_ik_accepts_it(page, commands, session, bus):
    keys = bus.keys
    _type_vector(page, "Goal xyz (m)", (0.5, 0.1, 0.3))
    _type_vector(page, "Goal rpy (rad)", (3.1416, 0, 0))
    n = len(commands)
    page.get_by_role("button", name="Send goal").click()
    got = wait_until(lambda: commands.since(n, keys.goal), 10, what="goal command")
    assert got == [{"position": [0.5, 0.1, 0.3], "rpy": [3.1416, 0.0, 0.0]}]
    wait_until(lambda: (_status(session, keys).get("goal") or {}).get("position") == [0.5, 0.1, 0.3], 10,
               what="ik accepts the goal")
    page.get_by_text("Goal: (0.500, 0.100, 0.300) m").wait_for(timeout=10_000)
    page.get_by_text(re.compile(r"IK \(nominal")).first.wait_for(timeout=10_000)


def test_unreachable_goal_rejected_by_the_system_shows_on_the_page(page, commands, bus):
    keys = bus.keys
    _type_vector(page, "Goal xyz (m)", (0.9, 0.7, 0.95))  # inside the goal box, out of reach
    n = len(commands)
    page.get_by_role("button", name="Send goal").click()
    assert wait_until(lambda: commands.since(n, keys.goal), 10, what="goal command")[0]["position"] == [0.9, 0.7, 0.95]
    banner = page.get_by_text("rejected by ik: goal")
    banner.first.wait_for(timeout=10_000)
    assert "unreachable" in banner.first.inner_text()


def test_goal_outside_the_workspace_is_not_sent_and_says_why(page, commands, bus):
    _type_vector(page, "Goal xyz (m)", (1.5, 0.0, 0.3))
    n = len(commands)
    page.get_by_role("button", name="Send goal").click()
    page.get_by_text("not sent: goal: position x=1.500 m is outside the workspace").first.wait_for(timeout=10_000)
    # One sender thread publishes the commands in order: once a stop sent after it has arrived, a goal
    # queued by that click would have arrived first.
    page.get_by_role("button", name="Stop").click()
    wait_until(lambda: commands.since(n, bus.keys.stop), 10, what="the stop sent after it")
    assert commands.since(n, bus.keys.goal) == []


def _publish_perception(session, keys, stop: threading.Event) -> None:
    """Synthetic perception output until ``stop``: a voxel input grid, predicted occupancy, the critic."""
    from cobotguard.bus import stream_publisher
    from cobotguard.interface import messages as M
    from cobotguard.robot.table import INDY7

    ws = INDY7.workspace
    dims = ws.dims
    occ_in = np.zeros(dims, np.uint8)
    occ_in[5:8, 12:15, 0:6] = 255  # a 15 x 15 x 30 cm block left of the robot
    occ_pred = np.zeros(dims, np.uint8)
    occ_pred[4:9, 11:16, 0:7] = 200  # the prediction: a bit larger (occluded parts filled in)
    pubs = {name: stream_publisher(session, getattr(keys, name)) for name in ("voxels", "occupancy", "critic")}
    seq = 0
    while not stop.is_set():
        now = time.time_ns()
        origin = now - 30_000_000  # the depth frame these derive from: 30 ms ago
        for name, occ in (("voxels", occ_in), ("occupancy", occ_pred)):
            g = M.VoxelGrid(voxel_m=ws.voxel_m)
            g.dims[:] = list(dims)
            g.origin_m[:] = list(ws.lower_m)
            g.data = occ.tobytes()
            pubs[name].put(M.stamp(g, seq, origin_stamp_ns=origin, now_ns=now).SerializeToString())
        body = 0.45 + 0.4 * math.sin(seq / 15.0)
        c = M.Critic(body=body, tool=0.3 + 0.15 * math.cos(seq / 10.0))
        pubs["critic"].put(M.stamp(c, seq, origin_stamp_ns=origin, now_ns=now).SerializeToString())
        seq += 1
        stop.wait(0.05)


def test_perception_views_scenario_and_screenshot(page, commands, session, bus, tmp_path):
    keys = bus.keys
    _type_vector(page, "Goal xyz (m)", (0.4, -0.3, 0.35))  # typed, not sent: moves the gizmo back to the table
    page.get_by_role("combobox", name="Scenario", exact=True).click()
    page.get_by_role("option", name="static_center").click()
    n = len(commands)
    page.get_by_role("button", name="Load scenario").click()
    got = wait_until(lambda: commands.since(n, keys.scenario), 10, what="scenario command")
    assert got[0]["name"] == "static_center" and got[0]["obstacles"]
    with _scene_shown(page):  # the scenario's box is drawn (from the sim status the dashboard polls)
        red_before = _poll_canvas(page, lambda img: (int(_purple_mask(img).sum()), _red_pixels(img)),
                                  lambda m: m[0] > 400, 60, "static_center's obstacle drawn (purple px, red px)")[1]
    stop = threading.Event()
    t = threading.Thread(target=_publish_perception, args=(session, keys, stop), daemon=True)
    t.start()
    try:
        page.get_by_text("critic (perception)").wait_for(timeout=20_000)
        page.get_by_text("voxels (perception)").wait_for(timeout=20_000)
        page.get_by_text("Critic: body").wait_for(timeout=20_000)
        with _scene_shown(page):
            _poll_canvas(page, _red_pixels, lambda red: red > red_before + 500, 60,
                         f"predicted occupancy drawn (red px, {red_before} before)")
            if SCREENSHOT:
                time.sleep(4.0)  # the picture in the docs: let the critic plot scroll
            # Hide the software-WebGL and rejection toasts for the picture, then keep it. By a style sheet of
            # our own: toasts taken out of the DOM behind React's back made it unmount the whole page when they
            # timed out (no canvas, no panel for the next tests).
            toasts = page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
            page.evaluate("document.querySelectorAll('*').forEach(e => { if (e.scrollTop) e.scrollTop = 0; })")
            out = SCREENSHOT or str(tmp_path / "dashboard.png")
            page.screenshot(path=out)
            toasts.evaluate("e => e.remove()")
        assert _non_background_fraction(_pixels(Path(out).read_bytes())) > 0.10
    finally:
        stop.set()
        t.join(timeout=2)
    # Perception stopped: its last grids are not drawn on as if still seen (they hid what is behind them).
    with _scene_shown(page):
        _poll_canvas(page, _red_pixels, lambda red: red < red_before + 500, 30,
                     f"stale predicted occupancy hidden (red px, {red_before} before)")


def test_recording_from_the_dashboard(page, session, bus, tmp_path_factory):
    """Start / stop an MCAP recording from the page: the recorder's queryables answer, the file is complete."""
    from cobotguard.record.writer import has_summary

    out_dir = tmp_path_factory.mktemp("dash_rec")
    bus.start("recorder", "--recorder.out-dir", str(out_dir))
    wait_alive(session, bus.keys, ["recorder"], timeout_s=60)
    page.get_by_text("Recording", exact=True).first.click()  # expand the folder
    page.get_by_text("idle", exact=True).first.wait_for(timeout=30_000)
    row = page.locator("label", has_text="File name prefix").locator(
        "xpath=ancestor::div[contains(@class,'mantine-Flex-root')][1]")
    row.locator("input").first.fill("fromdash")
    row.locator("input").first.press("Tab")  # in order on the websocket, before the click
    page.get_by_role("button", name="Start recording").click()
    page.get_by_text("● recording").first.wait_for(timeout=30_000)
    wait_until(lambda: (query_json(session, bus.keys.recorder_status) or {}).get("messages", 0) > 0, 30,
               what="messages in the recording")
    page.get_by_role("button", name="Stop recording").click()
    page.get_by_text("last:").first.wait_for(timeout=30_000)
    files = list(out_dir.glob("fromdash*.mcap"))
    assert files and has_summary(files[0]), files
    bus.stop("recorder")


def _red_pixels(img: np.ndarray) -> int:
    """Pixels of the predicted-occupancy red (translucent over a light scene, so pink-ish too)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r > 190) & (g < 200) & (r - g > 35) & (r - b > 35)).sum())


def _purple_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the obstacles' purple (150, 95, 200), lit and shaded."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > 120) & (b - g > 50) & (r - g > 25)


def _purple_centroid(img: np.ndarray) -> tuple[float, float] | None:
    """Centre (x, y) [px] of the obstacles' purple, or None where less than a small box of it is drawn."""
    ys, xs = np.nonzero(_purple_mask(img))
    return (float(xs.mean()), float(ys.mean())) if len(xs) > 400 else None


def test_moving_obstacle_is_drawn_and_moves(page, session, bus):
    """A moving obstacle from the sim status (polled at 2 Hz) is drawn, stays drawn and moves (it was once
    re-added every frame, and once wiped by every late status answer: the browser drew it in neither case).
    At 2 cm/s it stays in view for the whole of both polls, however slowly the browser draws."""
    keys = bus.keys
    box = {"shape": "box", "size": [0.1, 0.1, 0.3], "position": [0.6, 0.4, 0.15], "velocity": [0.0, -0.02, 0.0]}
    put_json(session, keys.scenario, {"obstacles": [box]})
    try:
        wait_until(lambda: len((query_json(session, keys.sim_status) or {}).get("obstacles", [])) == 1, 10,
                   what="obstacle in the sim")
        with _scene_shown(page):
            first = _poll_canvas(page, _purple_centroid, lambda c: c is not None, 60,
                                 "obstacle drawn (purple centroid)")

            def moved_px(img):
                c = _purple_centroid(img)
                assert c is not None, "the drawn obstacle vanished"
                return round(float(np.hypot(c[0] - first[0], c[1] - first[1])), 1)

            _poll_canvas(page, moved_px, lambda d: d > 10, 60, f"drawn obstacle moving (px from {first})")
    finally:
        put_json(session, keys.scenario, {"obstacles": []})
    with _scene_shown(page):
        _poll_canvas(page, _purple_centroid, lambda c: c is None, 30, "obstacle removed (purple centroid)")


def test_robot_keeps_running_when_the_dashboard_dies(page, session, bus):
    keys = bus.keys
    bus.kill("dashboard")  # SIGKILL: no clean shutdown
    wait_until(lambda: _status(session, keys).get("services", {}).get("dashboard") is False, 20,
               what="dashboard token gone")
    t0 = _status(session, keys)["ticks"]
    # 30 ticks within 1 s (as asked before the last status query): the control loop keeps its rate
    st = wait_until(lambda: (lambda st: st if st["ticks"] - t0 >= 30 else None)(_status(session, keys)), 1.0,
                    interval_s=0.05, what="30 ik ticks within 1 s without the dashboard")
    assert st["controller"] in ("ik", "hold")
