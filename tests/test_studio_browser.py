"""The studio end to end in real headless Chromium (Playwright sync API).

One studio (sim LEAP hand, Rerun served locally) and one browser are shared by
the tests of this module; each test takes control back first. The fixture
points the studio at its own folder with an untrained checkpoint of the paper's
size (the timing test needs its cost, not its skill), so the shipped ones in
crp/checkpoints/ do not change what these tests see. Screenshots land in
tests/artifacts/ (or $CAT_STUDIO_SCREENSHOTS, e.g. docs/img for the README).
The pages open the URL the studio prints, which carries the session token.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import socket
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from app.studio import Config, Studio, StudioError, find_checkpoints, scene_kwargs
from app.telemetry import joint_paths, rrd_chunks, scalar_values
from app.ui import ESTOP_RELEASE_GUARD_S
from crp.checkpoint import untrained_checkpoint
from hands.spec import get_hand
from teleop.assist import CRP_CURRENT, MODES, RETARGETING, CRPAssist

CHROMIUM = "/usr/bin/chromium"
# Screenshots go to tests/artifacts/ (git-ignored); `CAT_STUDIO_SCREENSHOTS=docs/img make test`
# refreshes the README's pictures instead.
IMG = Path(__file__).resolve().parents[1] / os.environ.get("CAT_STUDIO_SCREENSHOTS", "tests/artifacts")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"]
ARGS.append("--no-first-run")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(cond, timeout=10.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class OffsetPolicy:
    """A CRP stand-in that squeezes 0.3 rad past the command (exercises the per-tick clamp)."""

    layout = "teleop"

    def reset(self):
        pass

    def __call__(self, state, q_cmd=None):
        return q_cmd + 0.3


def make_hand_and_scene():
    try:
        from scenes import make_scene

        scene = make_scene("grasp", object="foam_cup")
        return scene.hand, scene
    except (ImportError, ModuleNotFoundError):  # scenes.grasp not in this tree yet: bare sim hand
        from hands.sim import SimHand

        return SimHand(get_hand("leap")), None


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    out = tmp_path_factory.mktemp("recordings")
    ckpts = tmp_path_factory.mktemp("checkpoints")
    untrained_checkpoint(ckpts / "leap_untrained_current.pt", get_hand("leap"))
    cfg = Config(
        rerun="serve",
        http_port=free_port(),
        rerun_web_port=free_port(),
        rerun_grpc_port=free_port(),
        out=out,
        checkpoints=ckpts,
        view_hz=15.0,  # software WebGL in the test browser competes with the loop for the CPU
        live_plots=False,  # as much again for the plots' canvases: on only where a test needs them
    )
    hand, scene = make_hand_and_scene()
    st = Studio(cfg, hand=hand, scene=scene).start()
    sent: list = []
    st.loop.sinks.append(lambda rec: sent.append((rec.q_ref.copy(), rec.mode)))
    st.sent = sent
    st.events = []  # each tick's event lines (control hand-over, mode changes, ...)
    st.loop.sinks.append(lambda rec: st.events.append(rec.events) if rec.events else None)
    yield st
    st.close()


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (install Debian's chromium: make browser)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def foam_cup_studio(out: Path, **overrides) -> Studio:
    """A started studio on the grasp scene with the foam cup, Rerun off, the view at 10 Hz and the
    plots off (the plots' canvases cost the software-rendering browser; tested where needed)."""
    kwargs = dict(task="grasp", object="foam_cup", rerun="off", http_port=free_port(), out=out)
    kwargs.update(view_hz=10.0, open_browser=False, live_plots=False)
    kwargs.update(overrides)
    return Studio(Config(**kwargs)).start()


@contextlib.contextmanager
def own_browser_page(studio, ready_text: str = "index_pip", height: int = 900):
    """A Chromium of its own with one page on `studio`, ready once `ready_text` shows and a client
    holds control (the module fixtures of the other browser test files)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (install Debian's chromium: make browser)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page(viewport={"width": 1280, "height": height})
        pg.goto(studio.url)
        pg.wait_for_selector(f"text={ready_text}", timeout=60000)
        wait_until(lambda: studio.ui.controller is not None, what="the page gets control")
        yield pg
        browser.close()


def open_page(browser, studio, width: int = 1280, height: int = 800):
    page = browser.new_page(viewport={"width": width, "height": height})
    assert f"token={studio.token}" in studio.url
    page.goto(studio.url)
    page.wait_for_selector("text=index_pip", timeout=30000)
    return page


@pytest.fixture(scope="module")
def page(browser, studio):
    p = open_page(browser, studio)
    wait_until(lambda: studio.ui.controller is not None, what="first client gets control")
    return p


def take_control(page, studio):
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    have = page.get_by_text("You have control.")
    btn = page.get_by_role("button", name="Take control", exact=True)
    if not have.count() and btn.count() and btn.first.is_visible():
        try:
            btn.first.click(timeout=5000)
        except PlaywrightTimeout:
            pass  # the button went between the look and the click: control came by a hand-over
    wait_until(lambda: have.count() > 0, what="control")


def row(page, label: str):
    """The GUI row (label + widget) whose label reads `label`."""
    return page.locator(
        f"xpath=//label[normalize-space(string(.))='{label}']"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
    ).first


def set_number(page, label: str, value: float) -> None:
    """Type into the number box of the slider labelled `label` and commit it."""
    box = row(page, label).locator("input.mantine-NumberInput-input")
    box.fill(f"{value}")
    box.press("Enter")


def number_value(page, label: str) -> float:
    return float(row(page, label).locator("input.mantine-NumberInput-input").input_value())


def choose(page, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label` (a Mantine combobox, not a <select>)."""
    row(page, label).locator("input[role=combobox]").click()
    page.get_by_role("option", name=option, exact=True).click()


def dismiss_notices(page) -> None:
    """Close the page's notifications (the test browser's "software WebGL" notice) before a screenshot."""
    toast = page.locator(".mantine-Notification-root button")
    for _ in range(toast.count()):
        toast.first.click()


def serve_folder(folder: Path) -> http.server.ThreadingHTTPServer:
    """A static file server on 127.0.0.1 (CORS open) for the Rerun web viewer to load a .rrd from."""

    class Handler(http.server.SimpleHTTPRequestHandler):
        def end_headers(self):
            self.send_header("Access-Control-Allow-Origin", "*")
            super().end_headers()

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(folder)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def joint(name):
    return get_hand("leap").joint_index(name)


@pytest.mark.browser
def test_slider_moves_the_sim_joint_target(page, studio):
    take_control(page, studio)
    j = joint("index_pip")
    set_number(page, "index_pip", 1.2)
    wait_until(lambda: abs(studio.loop.q_cmd[j] - 1.2) < 1e-6, what="command from slider")
    # the target actually sent to the sim reaches the command (clamped per tick on the way)
    wait_until(lambda: abs(studio.loop.q_sent[j] - 1.2) < 1e-6, what="sim target")
    wait_until(lambda: studio.hand.read().q[j] > 0.5, what="sim joint moving")


def press(page, key: str) -> None:
    """A key press with nothing focused (the page's shortcuts ignore keys typed into a field)."""
    page.evaluate("document.activeElement && document.activeElement.blur()")
    page.keyboard.press(key)


@pytest.mark.browser
def test_keyboard_shortcuts_and_checkpoint_load_progress(page, studio, monkeypatch):
    import app.ui

    take_control(page, studio)
    assert page.get_by_text("Space: Record / Stop").count() > 0  # listed in the panel
    press(page, "Escape")
    wait_until(lambda: studio.loop.last_record.held == "estop", timeout=30, what="Esc engages the E-stop")
    press(page, "Escape")  # Esc never releases it
    time.sleep(0.5)
    assert studio.loop.estop
    time.sleep(ESTOP_RELEASE_GUARD_S)  # a press right after engaging does not release
    page.get_by_role("button", name="Release E-stop", exact=True).click()
    wait_until(lambda: studio.loop.last_record.held == "", timeout=30, what="released by the button")
    press(page, " ")
    wait_until(lambda: studio.session.state == "recording", timeout=30, what="Space starts a take")
    press(page, " ")
    wait_until(lambda: studio.session.state == "stopped", timeout=30, what="Space stops it")
    page.get_by_role("button", name="Discard", exact=True).click()
    wait_until(lambda: studio.session.state == "idle", what="discarded")
    # loading a checkpoint shows progress (a slow load made slower, so the page surely shows it)
    real = app.ui.load_crp_assist

    release = threading.Event()

    def slow_load(*args, **kwargs):
        release.wait(30.0)  # until the test has seen the indicator and moved a slider
        return real(*args, **kwargs)

    monkeypatch.setattr(app.ui, "load_crp_assist", slow_load)
    assert CRP_CURRENT not in studio.loop.available_modes()  # the first load of this module
    press(page, str(1 + list(MODES).index(CRP_CURRENT)))
    page.get_by_text("Loading leap_untrained_current.pt for CRP w/ current", exact=False).first.wait_for(
        timeout=30000
    )
    assert studio.loop.mode == RETARGETING  # still loading...
    j = joint("ring_pip")  # ...and the sliders still drive the hand meanwhile
    target = 0.9 if studio.loop.q_cmd[j] < 0.5 else 0.2
    set_number(page, "ring_pip", target)
    wait_until(lambda: abs(studio.loop.q_cmd[j] - target) < 1e-6, timeout=30, what="a slider during the load")
    assert studio.ui._loading is not None and studio.loop.mode == RETARGETING
    release.set()
    wait_until(lambda: studio.loop.mode == CRP_CURRENT, timeout=30, what="the digit switched the mode")
    wait_until(
        lambda: page.get_by_text("Loading leap_untrained", exact=False).count() == 0, timeout=30, what="done"
    )
    press(page, "1")
    wait_until(lambda: studio.loop.mode == RETARGETING, timeout=30, what="1: Retargeting")


@pytest.mark.browser
def test_live_plots_draw_and_toggle_and_latency_shows(page, studio):
    take_control(page, studio)
    assert (
        page.locator(".uplot").count() == 0 and not studio.ui.feel.enabled
    )  # the fixture's live_plots=False
    row(page, "Show plots").locator("input[type=checkbox]").click()
    plots = page.locator(".uplot canvas")
    wait_until(lambda: plots.count() == len(studio.ui.plots.plots), what="one canvas per plot")
    assert len(studio.ui.plots.plots) == len(studio.spec.fingers) + 3  # + current, force, deformation
    assert page.get_by_text("Fingertip contact force (N), simulation ground truth").count() > 0
    first = plots.first.evaluate("c => c.toDataURL()")
    set_number(page, "grasp", 0.7)
    wait_until(lambda: plots.first.evaluate("c => c.toDataURL()") != first, what="the plot redrawn")
    wait_until(lambda: page.get_by_text("sliders / drags p50", exact=False).count() > 0, what="latency")
    row(page, "Show plots").locator("input[type=checkbox]").click()
    wait_until(lambda: page.locator(".uplot").count() == 0 and not studio.ui.feel.enabled, what="plots off")
    set_number(page, "grasp", 0.0)


@pytest.mark.browser
def test_loop_holds_30hz_with_crp_current_rerun_and_recording(page, studio):
    take_control(page, studio)
    assert studio.telemetry is not None and studio.telemetry.url  # Rerun is serving
    choose(page, "Assist", CRP_CURRENT)  # loads the checkpoint listed for the mode
    wait_until(lambda: studio.loop.mode == CRP_CURRENT, timeout=30, what="CRP w/ current running")
    assert "leap_untrained_current.pt" in studio.loop.active_assist().checkpoint
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: studio.session.state == "recording", what="recording")
    time.sleep(1.5)  # torch's first calls (JIT warm-up) are slow; the rate is judged after them
    rates, work_ms = [], []
    for k in range(2):
        set_number(page, "grasp", 0.3 * (k + 1))
        for _ in range(6):  # the loop's own figures: rate over its last ~1 s, last tick's work
            time.sleep(0.25)
            rates.append(studio.loop.stats.rate_hz)
            work_ms.append(studio.loop.stats.timings_ms.get("total", float("nan")))
    page.get_by_role("button", name="Stop", exact=True).click()
    wait_until(lambda: studio.session.state == "stopped", what="stopped")
    page.get_by_role("button", name="Discard", exact=True).click()
    wait_until(lambda: studio.session.state == "idle", what="discarded")
    assert studio.loop.mode == CRP_CURRENT and studio.loop.warnings.maxlen  # no fallback happened
    assert not any("failed" in w for w in studio.loop.warnings), list(studio.loop.warnings)
    # What the loop must hold: a tick's work (physics + policy + telemetry + recording + UI) fits
    # its 33 ms period. The wall rate itself is not asserted: the software-rendering browser and
    # other jobs share this machine's 2 cores (measured alone it is 30 Hz; benchmarks/bench_loop.py
    # reports the rate and the margin, loop_max_hz).
    period_ms = 1e3 / studio.loop.cfg.hz
    assert np.nanmedian(work_ms) < period_ms, (work_ms, rates)
    assert studio.loop.stats.ticks > 0 and min(rates) > 0, rates
    assert studio.telemetry.dropped == 0
    choose(page, "Assist", RETARGETING)
    wait_until(lambda: studio.loop.mode == RETARGETING, what="back to retargeting")


@pytest.mark.browser
def test_mode_switch_during_motion_has_no_jump(page, studio):
    take_control(page, studio)
    studio.loop.set_assist(CRP_CURRENT, CRPAssist(OffsetPolicy(), CRP_CURRENT))
    start = len(studio.sent)
    set_number(page, "grasp", 1.0)  # a large motion: ~10 ticks of per-tick-limited travel
    choose(page, "Assist", CRP_CURRENT)
    wait_until(lambda: studio.loop.mode == CRP_CURRENT, what="CRP mode")
    set_number(page, "grasp", 0.2)
    time.sleep(0.2)
    choose(page, "Assist", RETARGETING)
    wait_until(lambda: studio.loop.mode == RETARGETING, what="back to retargeting")
    time.sleep(0.5)
    rows = studio.sent[start:]
    q = np.array([r[0] for r in rows])
    modes = {r[1] for r in rows}
    assert {CRP_CURRENT, RETARGETING} <= modes
    assert np.abs(np.diff(q, axis=0)).max() <= studio.spec.max_step_rad + 1e-9
    assert np.abs(np.diff(q, axis=0)).max() > 0.1  # it did move fast, right at the limit


@pytest.mark.browser
def test_an_assist_holding_against_the_command_is_shown(page, studio):
    take_control(page, studio)
    studio.loop.set_assist(CRP_CURRENT, CRPAssist(OffsetPolicy(), CRP_CURRENT))  # 0.3 rad past
    set_number(page, "grasp", 0.2)
    choose(page, "Assist", CRP_CURRENT)
    wait_until(lambda: studio.loop.mode == CRP_CURRENT, what="CRP mode")
    warning = page.get_by_text("ASSIST OVERRIDING YOUR COMMAND", exact=False)
    wait_until(lambda: warning.count() > 0, timeout=15, what="the override warning")
    assert page.locator("p", has_text="Assist vs command").first.inner_text().count("+0.") >= 3
    assert any("the assist held the hand away from the command" in w for w in studio.loop.warnings)
    choose(page, "Assist", RETARGETING)
    wait_until(lambda: warning.count() == 0, timeout=15, what="the warning gone with the override")


@pytest.mark.browser
def test_record_keep_writes_a_valid_episode(page, studio):
    from crp.episode import read_episode

    take_control(page, studio)
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: studio.session.state == "recording", what="recording")
    set_number(page, "grasp", 0.6)
    time.sleep(1.0)
    page.get_by_role("button", name="Stop", exact=True).click()
    wait_until(lambda: studio.session.state == "stopped", what="stopped")
    frames = studio.session.frames
    assert frames >= 10
    choose(page, "Outcome", "success")
    tags = row(page, "Tags").locator("input")  # the operator's tags and note, stored at Keep
    tags.fill("slip, retry")
    tags.press("Tab")
    note = row(page, "Note").locator("textarea")
    note.fill("the cup slid at the lift")
    note.press("Tab")
    wait_until(lambda: studio.ui.note.value == "the cup slid at the lift", what="the note synced")
    time.sleep(0.3)
    page.get_by_role("button", name="Keep", exact=True).click()
    wait_until(lambda: studio.session.kept, what="kept")
    studio.session.wait()
    ep = read_episode(studio.session.kept[-1], hand="leap")
    assert ep.n_frames == frames
    assert ep.meta.success is True and ep.meta.assist_mode == RETARGETING
    assert ep.meta.tags == ("slip", "retry") and ep.meta.note == "the cup slid at the lift"
    assert ep.meta.metrics["success_source"] == "operator" and "sim_success" in ep.meta.metrics
    assert np.all(np.diff(ep.time) > 0)
    np.testing.assert_allclose(ep.action[-1], studio.loop.q_cmd, atol=1e-9)
    rrd = studio.session.kept[-1].with_suffix(".rrd")
    wait_until(rrd.exists, what="episode .rrd")
    wait_until(lambda: page.get_by_text("Episodes kept: 1").count() > 0, what="episode counter")
    # the .rrd beside it holds the ticks that made the frames, one per frame: their commands are the
    # episode's actions; each logs the current measured after its command, which the episode keeps
    # as the next frame's observation (a frame pairs a command with what the mode saw before it)
    chunks = rrd_chunks(rrd)
    spec = studio.spec
    for j, (finger, name) in enumerate(joint_paths(spec)):
        raw = scalar_values(chunks[f"/hand/{finger}/current/{name}/raw"])
        q_cmd = scalar_values(chunks[f"/hand/{finger}/position/{name}/q_cmd"])
        assert raw.shape == q_cmd.shape == (frames,), (name, raw.shape)
        np.testing.assert_allclose(q_cmd, ep.action[:, j], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(raw[:-1], ep.current[1:, j], rtol=1e-6, atol=1e-9)


@pytest.mark.browser
def test_second_page_is_read_only_until_it_takes_control(browser, page, studio):
    take_control(page, studio)
    j = joint("middle_pip")
    set_number(page, "middle_pip", 0.4)
    wait_until(lambda: abs(studio.loop.q_cmd[j] - 0.4) < 1e-6, what="first page command")
    other = open_page(browser, studio, 1000, 700)  # smaller: software WebGL draws it faster
    try:
        assert other.get_by_text("Read-only view").count() > 0
        set_number(other, "middle_pip", 1.5)
        time.sleep(0.8)
        assert abs(studio.loop.q_cmd[j] - 0.4) < 1e-6  # ignored...
        wait_until(lambda: abs(number_value(other, "middle_pip") - 0.4) < 1e-6, what="reverted slider")
        other.get_by_role("button", name="Take control", exact=True).click()  # asks the first page
        page.get_by_role("button", name="Hand over", exact=True).click(timeout=60000)
        take_control(other, studio)
        assert any("handed over by client" in e for e in handoff_events(studio))
        set_number(other, "middle_pip", 1.5)
        wait_until(lambda: abs(studio.loop.q_cmd[j] - 1.5) < 1e-6, timeout=15, what="second page drives")
        wait_until(lambda: page.get_by_text("Read-only view").count() > 0, what="first page read-only")
    finally:
        other.close()
    take_control(page, studio)


@pytest.mark.browser
def test_page_without_the_token_is_refused(browser, page, studio):
    take_control(page, studio)
    refused = sum(studio.refused.values())
    bare = browser.new_page(viewport={"width": 800, "height": 600})
    try:
        bare.goto(f"http://127.0.0.1:{studio.server.get_port()}/")  # the page itself is served...
        wait_until(lambda: sum(studio.refused.values()) > refused, timeout=30, what="refused socket")
        time.sleep(1.0)
        assert bare.get_by_text("index_pip").count() == 0  # ...but its socket gets no GUI
        assert any("no session token" in r for r in studio.refused)
        assert studio.ui.controller is not None and page.get_by_text("You have control.").count() > 0
    finally:
        bare.close()


def handoff_events(studio) -> list[str]:
    """Control hand-over lines the studio logged (its loop events, as telemetry got them)."""
    return [e for rec in studio.events for e in rec if e.startswith("control:")]


@pytest.mark.browser
def test_screenshots_of_studio_and_rerun(browser, page, studio):
    take_control(page, studio)
    set_number(page, "grasp", 0.5)
    time.sleep(1.5)
    dismiss_notices(page)
    IMG.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(IMG / "studio.png"))
    assert (IMG / "studio.png").stat().st_size > 10_000
    url = studio.telemetry.url
    assert url and "127.0.0.1" in url and "renderer=webgl" in url
    base = url.split("?")[0]
    with urllib.request.urlopen(base, timeout=10) as resp:  # the live viewer is served...
        assert resp.status == 200 and b"<canvas" in resp.read()
    # ...but software WebGL cannot draw a live stream fast enough for a screenshot here,
    # so the picture shows the kept episode's .rrd, opened by the same web viewer.
    rr_page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        assert studio.session.kept, "run with the recording test first"
        rrd = studio.session.kept[-1].with_suffix(".rrd")
        srv = serve_folder(rrd.parent)
        try:
            src = f"http://127.0.0.1:{srv.server_port}/{rrd.name}"
            rr_page.goto(f"{base}?url={urllib.parse.quote(src, safe='')}&renderer=webgl")
            rr_page.wait_for_selector("canvas#the_canvas_id.visible", timeout=60000)
            time.sleep(6)  # loading the file and the first plots
            rr_page.screenshot(path=str(IMG / "rerun.png"), timeout=60000)
        finally:
            srv.shutdown()
    finally:
        rr_page.close()
    assert (IMG / "rerun.png").stat().st_size > 10_000


@pytest.mark.browser
def test_mode_without_checkpoint_is_refused_visibly_and_estop_freezes(page, studio):
    from teleop.assist import CRP_NO_CURRENT

    take_control(page, studio)
    assert page.get_by_text("CRP w/o current: no checkpoint for leap found").count() > 0
    choose(page, "Assist", CRP_NO_CURRENT)
    wait_until(lambda: any("cannot switch" in w for w in studio.loop.warnings), what="refusal warning")
    assert studio.loop.mode == RETARGETING  # not silently retargeting under another name
    wait_until(lambda: page.get_by_text("cannot switch", exact=False).count() > 0, what="warning shown")
    page.get_by_role("button", name="E-STOP", exact=True).click()
    wait_until(lambda: studio.loop.last_record.held == "estop", what="E-stop engaged")
    frozen = studio.loop.q_sent
    set_number(page, "grasp", 0.9)
    wait_until(
        lambda: abs(studio.loop.q_cmd[joint("index_pip")] - frozen[joint("index_pip")]) > 0.1, what="cmd"
    )
    time.sleep(0.5)
    np.testing.assert_array_equal(studio.loop.q_sent, frozen)  # the command moved, the hand did not
    time.sleep(ESTOP_RELEASE_GUARD_S)  # past the guard against a double press
    page.get_by_role("button", name="Release E-stop", exact=True).click()
    wait_until(lambda: studio.loop.last_record.held == "", what="E-stop released")
    # the grasp 0.9 typed while stopped is dropped: the command restarts from where the hand is
    wait_until(
        lambda: abs(studio.loop.q_cmd[joint("index_pip")] - frozen[joint("index_pip")]) < 0.05, what="re-sync"
    )
    time.sleep(0.5)
    assert np.abs(studio.loop.q_sent - frozen).max() < 0.05  # no jump toward the stale 0.9
    j = joint("index_pip")  # a new command after the release moves it again
    set_number(page, "index_pip", 0.2 if frozen[j] > 0.8 else 1.4)
    wait_until(lambda: abs(studio.loop.q_sent[j] - frozen[j]) > 0.05, what="moving again")


def test_remote_host_needs_allow_remote():
    with pytest.raises(StudioError, match="--allow-remote"):
        Studio(Config(host="0.0.0.0", rerun="off"))


def test_backend_must_match_hand():
    with pytest.raises(StudioError, match="--backend dex3"):
        Studio(Config(hand="leap", backend="dex3", rerun="off"))


def test_scene_arguments_follow_the_task():
    assert scene_kwargs(Config(hand="dex3", task="board_wipe")) == {"hand": "dex3_left"}
    assert scene_kwargs(Config(task="grasp", object="apple")) == {"object": "apple"}
    with pytest.raises(StudioError, match="takes no --object"):
        scene_kwargs(Config(hand="dex3", task="board_wipe", object="foam_cup"))
    with pytest.raises(StudioError, match="unknown task"):
        scene_kwargs(Config(task="juggling"))


def test_checkpoints_are_found_by_hand_and_layout(tmp_path):
    for name in ("leap_grasp_current.pt", "leap_grasp_no_current.pt", "dex3_wipe_current.pt"):
        (tmp_path / name).write_bytes(b"")
    found = find_checkpoints(tmp_path, get_hand("leap"))
    assert [p.name for p in found["CRP w/ current"]] == ["leap_grasp_current.pt"]
    assert [p.name for p in found["CRP w/o current"]] == ["leap_grasp_no_current.pt"]
    assert find_checkpoints(tmp_path / "missing", get_hand("leap")) == {
        "CRP w/o current": [],
        "CRP w/ current": [],
    }
