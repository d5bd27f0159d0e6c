"""The foam cup in the studio, through a real browser: the Task panel and the ground-truth readout.

One studio (sim LEAP on the grasp scene with the foam cup, the shipped checkpoints, Rerun off)
and headless Chromium. The page resets the scene, presses "Approach object", slams the grasp
slider to 1.0 (a novice with no regard for the cup; the loop's rate limit ramps it over a few
ticks), presses "Lift" and reads the
"Simulation ground truth" readout: under Retargeting the cup is crushed (its peak force above the
yield force) while the fingertip marker of the finger pressing hardest turns red, and Lift raises
the wrist; Reset scene brings the cup back intact and the markers grey. Whether a crushed cup is
then carried or squeezed out of the grip is not asserted: on a loaded machine both happen. Which mode
keeps the cup whole on this same input is measured by
`benchmarks/bench_foam.py` (`slider_*` figures: the same loop, scene and Task-panel motions,
deterministic), not here: on a loaded machine the browser's slider updates land on other ticks
from run to run, and a grasp at the cup's yield force decides on a tick.
"""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from test_studio_browser import choose, foam_cup_studio, own_browser_page, set_number, wait_until

from app.feel import IDLE_RGB
from teleop.assist import RETARGETING

pytestmark = pytest.mark.browser
TRUTH = re.compile(
    r"foam_cup: (DEFORMED|DEFORMING|intact) \(([\d.]+) mm set\) · contact ([\d.]+) N · height (-?\d+) mm"
    r" · peak ([\d.]+) N"
)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    st = foam_cup_studio(tmp_path_factory.mktemp("recordings"))
    yield st
    st.close()


@pytest.fixture(scope="module")
def page(studio):
    with own_browser_page(studio, "Approach object", height=900) as pg:
        yield pg


def ticks_later(studio, n: int, timeout: float = 60.0) -> None:
    """Wait for n more control ticks (pace by the loop, not by wall time, on a loaded machine)."""
    start = studio.loop.stats.ticks
    wait_until(lambda: studio.loop.stats.ticks >= start + n, timeout=timeout, what=f"{n} ticks")


def readout(page) -> tuple[str, float, int]:
    """(DEFORMED | DEFORMING | intact, contact force N, height mm) as the page shows them."""
    text = page.get_by_text("foam_cup:", exact=False).first.inner_text()
    m = TRUTH.search(text)
    assert m, text
    return m.group(1), float(m.group(3)), int(m.group(4))


def peak(page) -> float:
    return float(TRUTH.search(page.get_by_text("foam_cup:", exact=False).first.inner_text()).group(5))


def novice_grasp_and_lift(page, studio, mode: str) -> tuple[str, float, int]:
    page.get_by_role("button", name="Reset scene", exact=True).click()
    ticks_later(studio, 15)
    choose(page, "Assist", mode)
    wait_until(lambda: studio.loop.mode == mode, timeout=60, what=f"{mode} running")
    assert readout(page)[0] == "intact"
    page.get_by_role("button", name="Approach object", exact=True).click()
    ticks_later(studio, 80)  # 2.2 s of wrist motion and a moment to settle
    # a novice slams the grasp to 1.0 in one go: the loop's per-tick rate limit makes the squeeze
    # (a fixed number of ticks, so the outcome does not depend on how fast the browser types)
    set_number(page, "grasp", 1.0)
    wait_until(lambda: studio.ui._grasp_value >= 0.99, timeout=60, what="grasp slider at 1.0")
    ticks_later(studio, 30)
    # the fingertip markers of the fingers pressing the cup turn red (contact force, sim)
    forces = studio.loop.last_record.forces
    pressing = int(forces.argmax())
    assert forces[pressing] > 0.2, forces
    wait_until(lambda: studio.ui.view.tip_rgb[pressing] != IDLE_RGB, what="marker coloured by the press")
    wrist_z = float(studio.hand.sim.wrist_pose()[0][2])
    page.get_by_role("button", name="Lift", exact=True).click()
    ticks_later(studio, 75)  # 1.5 s up, 1 s held
    assert studio.hand.sim.wrist_pose()[0][2] >= wrist_z + 0.04  # Lift raised the hand 4 cm or more
    time.sleep(0.5)  # the readout refreshes at view_hz
    return readout(page)


def test_retargeting_crushes_the_cup_and_reset_scene_brings_it_back(page, studio):
    state, _, _ = novice_grasp_and_lift(page, studio, RETARGETING)
    # crushed (DEFORMING: a tick at a new peak force, crushed further still)
    assert state in ("DEFORMED", "DEFORMING"), state
    assert peak(page) > 1.5  # above the cup's yield force at some point
    page.get_by_role("button", name="Reset scene", exact=True).click()
    ticks_later(studio, 15)
    time.sleep(0.5)  # the readout refreshes at view_hz
    state, force, height = readout(page)
    assert (state, force, abs(height) <= 1, peak(page)) == ("intact", 0.0, True, 0.0)
    wait_until(lambda: all(rgb == IDLE_RGB for rgb in studio.ui.view.tip_rgb), what="markers grey again")
    assert studio.loop.mode == RETARGETING and studio.ui.grasp.value == 0.0


def test_typed_wrist_pose_moves_the_wrist_and_a_new_seed_resets_the_scene(page, studio):
    from test_studio_browser import row

    page.get_by_role("button", name="Reset scene", exact=True).click()
    ticks_later(studio, 15)
    sim = studio.hand.sim
    start = np.asarray(sim.wrist_target()[0]).copy()
    shown = [
        float(x)
        for x in (row(page, "Wrist position (m)").locator("input").nth(k).input_value() for k in range(3))
    ]
    np.testing.assert_allclose(shown, start, atol=6e-4)  # the fields show the wrist target
    box = row(page, "Wrist position (m)").locator("input").nth(2)
    box.fill(f"{start[2] - 0.03:.4f}")
    box.press("Enter")
    wait_until(
        lambda: abs(sim.wrist_target()[0][2] - (start[2] - 0.03)) < 1e-3, timeout=30, what="wrist down 3 cm"
    )
    np.testing.assert_allclose(sim.wrist_target()[0][:2], start[:2], atol=1e-6)  # only z changed
    yaw = row(page, "Wrist roll/pitch/yaw (deg)").locator("input").nth(2)
    before = np.asarray(sim.wrist_target()[1]).copy()
    yaw.fill(f"{float(yaw.input_value()) + 20.0:.1f}")
    yaw.press("Enter")
    wait_until(
        lambda: abs(np.dot(sim.wrist_target()[1], before)) < np.cos(np.radians(9.0)),
        timeout=30,
        what="turned",
    )
    page.get_by_role("button", name="Start pose", exact=True).click()
    wait_until(lambda: np.linalg.norm(sim.wrist_target()[0] - start) < 1e-3, timeout=30, what="back at start")
    # a new seed: the next take is recorded with it (a re-run rebuilds the same scene)
    page.get_by_role("button", name="Reset scene, new seed", exact=True).click()
    wait_until(lambda: studio.ui.scene_seed == 1, what="seed 1")
    assert studio._meta().seed == 1
    page.get_by_role("button", name="Reset scene", exact=True).click()  # same seed again
    ticks_later(studio, 5)
    assert studio.ui.scene_seed == 1
