"""Draw docs/img/studio_grasp.png: the studio on the foam cup under CRP w/ current, after Approach
and a grasp, live plots on (run from the repository root: `.venv/bin/python docs/screenshot_grasp.py`).

Drives the real studio through headless Chromium as the browser tests do (tests/test_studio_browser.py
helpers), so the picture is what a user sees; prints the simulation ground truth it was taken at.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_studio_browser import ARGS, CHROMIUM, free_port, set_number, take_control, wait_until  # noqa: E402

from app.studio import Config, Studio  # noqa: E402
from teleop.assist import CRP_CURRENT  # noqa: E402


def main(out: Path = ROOT / "docs" / "img" / "studio_grasp.png") -> None:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config(rerun="off", http_port=free_port(), out=Path(tmp), object="foam_cup")
        st = Studio(cfg).start()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 1050})
                page.goto(st.url)
                page.wait_for_selector("text=index_pip", timeout=60000)
                wait_until(lambda: st.ui.controller is not None, timeout=30)
                take_control(page, st)
                page.keyboard.press("3")  # CRP w/ current
                wait_until(lambda: st.loop.mode == CRP_CURRENT, timeout=60, what="mode")
                page.get_by_role("button", name="Approach object", exact=True).click()
                time.sleep(4)
                for g in (0.2, 0.4, 0.6, 0.8):  # a steady close, as a careful operator would
                    set_number(page, "grasp", g)
                    time.sleep(0.5)
                time.sleep(3)
                for i in range(page.locator(".mantine-Notification-root button").count()):
                    page.locator(".mantine-Notification-root button").first.click()
                page.get_by_text("Simulation ground truth", exact=False).first.scroll_into_view_if_needed()
                time.sleep(1)
                page.screenshot(path=str(out))
                browser.close()
            print(f"wrote {out}; mode {st.loop.mode}; ground truth {st.scene.ground_truth()}")
        finally:
            st.close()


if __name__ == "__main__":
    main()
