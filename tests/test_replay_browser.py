"""The Recordings panel through a real browser: list a take, play it back, re-run it under another mode.

One studio (sim LEAP on the grasp scene with the foam cup, seed 3, Rerun off) whose recording
folder holds a take of the scripted novice crushing the cup (a real rollout, recorded by the
project's recorder), and headless Chromium. What the page shows is asserted: the take in the
list, the playback line and playhead moving while the 3D hand moves to the recorded poses, and
the re-run's table beside the take as recorded.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_rerun import collect
from test_studio_browser import IMG, choose, dismiss_notices, foam_cup_studio, own_browser_page, wait_until

from crp.episode import SIM_MJ_QPOS, read_episode
from teleop.assist import RETARGETING

pytestmark = pytest.mark.browser
PLAYING = re.compile(r"playing · ([\d.]+) / 10\.00 s · frame (\d+)/300")


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    out = tmp_path_factory.mktemp("recordings")
    take = collect(out)
    st = foam_cup_studio(out, seed=3)
    st.take = take
    yield st
    st.close()


@pytest.fixture(scope="module")
def page(studio):
    with own_browser_page(studio, "index_pip", height=900) as pg:
        pg.get_by_text("Recordings", exact=True).click()  # the folder starts closed
        yield pg


def test_the_take_is_listed_and_plays_back_in_the_3d_view(page, studio):
    ui = studio.ui
    name = studio.take.stem
    page.wait_for_selector(f"text={name}", timeout=10000)
    assert page.locator("td", has_text="failure, deformed").count() >= 1  # outcome column
    page.get_by_role("button", name="Open take", exact=True).click()
    wait_until(lambda: page.get_by_text("the live view is paused", exact=False).count() > 0, what="opened")
    assert page.get_by_text("PLAYBACK: the 3D view shows", exact=False).count() == 1  # the status says it
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: PLAYING.search(page.content()) is not None, timeout=15, what="playing")
    t0 = float(PLAYING.search(page.content()).group(1))
    wait_until(lambda: float(PLAYING.search(page.content()).group(1)) > t0 + 0.5, timeout=15, what="playhead")
    page.get_by_role("button", name="Pause", exact=True).click()
    wait_until(lambda: "paused ·" in page.content(), what="paused")
    # the hand drawn is the recorded one at the playhead
    play = ui.recordings.active
    i = play.index
    ep = read_episode(studio.take)
    snap = play.snapshot()
    np.testing.assert_array_equal(snap.qpos, ep.sim[SIM_MJ_QPOS][i])
    wait_until(lambda: ui.view.updates > 0, what="a view update")
    body = max(ui.view.frames)  # a fingertip-side body: its drawn pose is the recorded one
    pos = np.asarray(ui.view.frames[body].position)
    expected = ui.view.body_pose(snap, body)[0]
    np.testing.assert_allclose(pos, expected, atol=1e-6)
    page.get_by_role("button", name="Back to live", exact=True).click()
    wait_until(lambda: ui.recordings.active is None, what="back to live")
    wait_until(
        lambda: page.get_by_text("PLAYBACK: the 3D view shows", exact=False).count() == 0, what="status"
    )
    # Record during playback goes back to the live hand first (a take records what is live)
    page.get_by_role("button", name="Open take", exact=True).click()
    wait_until(lambda: ui.recordings.active is not None, what="opened again")
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: ui.recordings.active is None and ui.ctx.session.state == "recording", what="recording")
    page.get_by_role("button", name="Stop", exact=True).click()
    page.get_by_role("button", name="Discard", exact=True).click()
    wait_until(lambda: ui.ctx.session.state == "idle", what="take discarded")


def test_rerun_under_another_mode_shows_both_outcomes(page, studio):
    choose(page, "Re-run under", RETARGETING)
    page.get_by_role("button", name="Re-run in sim", exact=True).click()
    wait_until(
        lambda: page.get_by_text("recorded vs re-run", exact=False).count() > 0,
        timeout=120,
        what="re-run result",
    )
    table = page.locator("table", has_text="re-run: Retargeting")
    assert table.count() == 1
    header = [c.inner_text().strip() for c in table.locator("tr").first.locator("th").all()]
    assert header == ["", "recorded", "re-run: Retargeting"]  # the take and its re-run side by side
    deformed = table.locator("tr", has_text="deformed").first.locator("td")
    # the novice's stream under the same mode crushes the cup again: both columns say deformed
    assert [deformed.nth(k).inner_text() for k in (1, 2)] == ["yes", "yes"]
    table.scroll_into_view_if_needed()
    dismiss_notices(page)
    page.screenshot(path=str(IMG / "recordings.png"))  # the README's picture of the panel
    reruns = list((studio.take.parent / "reruns").glob("*.h5"))
    assert len(reruns) == 1
    wait_until(lambda: page.get_by_text(f"reruns/{reruns[0].stem}", exact=False).count() > 0, what="listed")
