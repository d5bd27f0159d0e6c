"""The studio's Retrain folder through a real browser: the take filter's count, a refusal with
nothing selected, live losses and their plot, Cancel, and the checkpoint it offers, loaded.

One studio (sim LEAP hand, Rerun off) whose session has six synthetic kept takes (outcomes, modes
and tags as in tests/test_retrain.py) and a RetrainManager with a tiny model, so an epoch takes
a fraction of a second and a 5000-epoch run is cancelled after a few.
"""

from __future__ import annotations

import re

import pytest
from test_retrain import TAKES, TINY, synthetic_episodes
from test_studio_browser import IMG, free_port, own_browser_page, row, take_control, wait_until

from app.retrain import RetrainManager
from app.studio import Config, Studio
from teleop.assist import CRP_CURRENT

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    out = tmp_path_factory.mktemp("recordings")
    cfg = Config(
        rerun="off", http_port=free_port(), out=out, view_hz=10.0, open_browser=False, live_plots=False
    )
    st = Studio(cfg).start()
    job = RetrainManager(st.spec, out / "retrain", epochs=5000, extra_args=TINY)
    st.ui.ctx.retrain = st.ui.retrain.job = job  # the tiny model instead of the quick preset's
    st.session.kept.extend(synthetic_episodes(out / "takes", n=6, metas=[*TAKES, {}, {}]))
    yield st
    st.close()


@pytest.fixture(scope="module")
def page(studio):
    with own_browser_page(studio, "index_pip", height=1000) as pg:
        yield pg


def tick(page, label: str, on: bool) -> None:
    box = row(page, label).locator("input[type=checkbox]")
    if box.is_checked() != on:
        box.click()


def shown(page, pattern: str, timeout: float = 20.0) -> str:
    """The first text on the page that matches `pattern` (waits for it)."""
    rx = re.compile(pattern)
    found: list[str] = []

    def look() -> bool:
        found[:] = [t for t in page.locator("p, button").all_inner_texts() if rx.search(t)]
        return bool(found)

    wait_until(look, timeout=timeout, what=f"text {pattern!r}")
    return found[0]


def test_filter_count_losses_cancel_and_the_offered_checkpoint(page, studio):
    take_control(page, studio)
    page.get_by_text("Retrain", exact=True).first.click()  # the folder starts closed
    shown(page, r"^5 of 6 kept takes selected$")  # failures are left out by default
    tick(page, "success", False)
    tick(page, "unmarked", False)
    shown(page, r"0 of 6 kept takes selected: nothing to train on; widen the filter")
    page.get_by_role("button", name="Retrain", exact=True).click()
    shown(page, r"not started: the filter selects none of the 6 kept takes \(outcome none ticked")
    assert studio.ui.retrain.job.proc is None
    tick(page, "unmarked", True)
    tags = row(page, "Without tags").locator("input")
    tags.fill("retry")
    tags.press("Tab")
    shown(page, r"^3 of 6 kept takes selected$")  # unmarked, but not take 3 (tagged retry)
    page.get_by_role("button", name="Retrain", exact=True).click()
    line = shown(page, r"training on 3 takes · epoch \d+/5000 · train \S+ · held-out \S+ · ETA", 120)
    assert "estimating" not in line
    title = page.get_by_text("Loss per epoch (CRP chunk MSE, normalized)")
    title.wait_for(timeout=10000)
    assert page.locator(".uplot canvas").count() >= 1 and page.get_by_text("held-out").count() >= 1
    IMG.mkdir(parents=True, exist_ok=True)
    title.scroll_into_view_if_needed()
    page.screenshot(path=str(IMG / "retrain_running.png"))
    page.get_by_role("button", name="Cancel training", exact=True).click()
    shown(page, r"^cancelled after \d+ of 5000 epochs; the best checkpoint so far is offered: epoch \d+", 30)
    label = shown(page, r"^Use checkpoint from epoch \d+ \(held-out loss [\d.e-]+\)$")
    page.screenshot(path=str(IMG / "retrain_cancelled.png"))
    offer = studio.ui.retrain.offer
    assert label == offer.label and offer.path.parent == studio.ui.retrain.job.run_dir
    page.get_by_role("button", name=label, exact=True).click()
    name = f"{offer.path.parent.name}/best.pt"
    shown(page, rf"Loaded {re.escape(name)} \(epoch {offer.epoch}\) for {re.escape(CRP_CURRENT)}\.", 60)
    assert studio.ui.ckpt[CRP_CURRENT].value == name
