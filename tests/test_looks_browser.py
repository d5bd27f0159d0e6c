"""What the studio's 3D view shows at first load, in real headless Chromium.

One studio (sim LEAP, the grasp scene with the foam cup, Rerun off). The browser's camera (as
viser reports it back from the page) looks at a point between the hand and the cup, from the side
and above, with both the hand and the cup inside the picture; the cup's pixels are the cup's
(light foam against the brown table), not the hand's shadow or the hand. A screenshot lands in
tests/artifacts/looks_grasp.png (or $CAT_STUDIO_SCREENSHOTS).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_studio_browser import IMG, dismiss_notices, foam_cup_studio, own_browser_page, wait_until

from scenes.scene_utils import quat_to_mat

pytestmark = pytest.mark.browser
WIDTH, HEIGHT = 1280, 800


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    st = foam_cup_studio(tmp_path_factory.mktemp("recordings"))
    yield st
    st.close()


@pytest.fixture(scope="module")
def page(studio):
    with own_browser_page(studio, "index_pip", height=HEIGHT) as pg:  # 1280 wide: WIDTH
        yield pg


def project(camera, point: np.ndarray, aspect: float) -> tuple[float, float, float]:
    """(u, v) in [0, 1] from the top left, and depth m, of a world `point` seen by viser's camera
    (OpenCV convention: +z forward, +y down)."""
    rot = quat_to_mat(np.asarray(camera.wxyz))
    p = rot.T @ (np.asarray(point) - np.asarray(camera.position))
    t = np.tan(camera.fov / 2)  # vertical half field of view
    return 0.5 + p[0] / (p[2] * t * aspect) / 2, 0.5 + p[1] / (p[2] * t) / 2, float(p[2])


def test_first_view_frames_hand_and_cup_and_the_cup_shows(page, studio):
    snap = studio.snapshots.latest
    hand, cup = studio.ui.view.focus(snap)
    client = next(iter(studio.server.get_clients().values()))
    wait_until(lambda: client.camera.position is not None and np.linalg.norm(client.camera.look_at) > 0,
               timeout=30, what="the page reports its camera")  # fmt: skip
    cam = client.camera
    look_at = np.asarray(cam.look_at)
    # the look-at point lies on the segment between the hand and the cup (within 2 cm)
    seg = cup - hand
    s = float(np.clip((look_at - hand) @ seg / (seg @ seg), 0, 1))
    assert 0.2 < s < 0.8 and np.linalg.norm(hand + s * seg - look_at) < 0.02, (look_at, hand, cup)
    # from the side and slightly above: elevation between 10 and 45 degrees
    eye = np.asarray(cam.position) - look_at
    elevation = np.degrees(np.arcsin(eye[2] / np.linalg.norm(eye)))
    assert 10 < elevation < 45, elevation
    # hand, fingertips and cup are all in the picture
    tips = studio.hand.sim.fingertip_positions()
    cup_pos = cup  # the mean of the cup's core and pads: its centre
    for name, point in [("hand", hand), ("cup", cup_pos), *[(f"tip{i}", t) for i, t in enumerate(tips)]]:
        u, v, depth = project(cam, point, WIDTH / HEIGHT)
        assert depth > 0 and 0.05 < u < 0.95 and 0.05 < v < 0.95, (name, u, v)
    page.wait_for_timeout(3000)  # a few frames of the software renderer
    IMG.mkdir(parents=True, exist_ok=True)
    dismiss_notices(page)
    path = IMG / "looks_grasp.png"
    page.screenshot(path=str(path))
    from PIL import Image

    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    u, v, _ = project(cam, cup_pos, WIDTH / HEIGHT)
    x, y = int(u * rgb.shape[1]), int(v * rgb.shape[0])
    patch = rgb[y - 3 : y + 4, x - 3 : x + 4].reshape(-1, 3).mean(axis=0)
    # the foam cup is near white; the table brown and the hand dark grey: the cup shows, unshadowed
    assert patch.min() > 150, f"cup pixel {patch.round()} at ({x}, {y}) is not the light cup"
