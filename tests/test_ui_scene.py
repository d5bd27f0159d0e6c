"""app.ui_scene.SceneView: forward kinematics of a given pose, safe from several threads at once."""

from __future__ import annotations

import contextlib
import sys
import threading
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from app.ui_scene import SceneView, SimSnapshot
from hands.sim import SimHand
from hands.spec import get_hand


class StubScene:
    """The part of viser's scene API SceneView uses; nodes are plain attribute holders, and
    `meshes` keeps each add_mesh_simple call's (name, kwargs)."""

    def __init__(self):
        self.meshes: list[tuple[str, dict]] = []
        self.grid: dict = {}

    def add_grid(self, *a, **kw):
        self.grid = kw
        return SimpleNamespace()

    def add_box(self, *a, **kw):
        return SimpleNamespace()

    def configure_default_lights(self, *a, **kw):
        pass

    def add_frame(self, *a, **kw):
        return SimpleNamespace(position=None, wxyz=None, visible=True)

    def add_mesh_simple(self, name, **kw):
        self.meshes.append((name, kw))
        return SimpleNamespace()


class StubServer:
    def __init__(self):
        self.scene = StubScene()

    def atomic(self):
        return contextlib.nullcontext()


@pytest.fixture(scope="module")
def world():
    spec = get_hand("leap")
    hand = SimHand(spec, noise=False)
    model = hand.model
    qpos_idx = np.array([model.jnt_qposadr[model.joint(n).id] for n in spec.joint_names])
    sites = np.array([model.site(s).id for s in spec.fingertip_sites])
    snap = SimSnapshot(
        hand.data.qpos.copy(), hand.data.mocap_pos.copy(), hand.data.mocap_quat.copy(),
        np.zeros(spec.n_joints), np.zeros(spec.n_joints), False,
    )  # fmt: skip
    view = SceneView(StubServer(), model, qpos_idx)
    return SimpleNamespace(spec=spec, model=model, qpos_idx=qpos_idx, sites=sites, snap=snap, view=view)


def fresh_fk(w, q) -> mujoco.MjData:
    d = mujoco.MjData(w.model)
    d.qpos[:] = w.snap.qpos
    d.mocap_pos[:] = w.snap.mocap_pos
    d.mocap_quat[:] = w.snap.mocap_quat
    d.qpos[w.qpos_idx] = q
    mujoco.mj_kinematics(w.model, d)
    return d


def random_q(w, rng) -> np.ndarray:
    return rng.uniform(w.spec.lower_array, w.spec.upper_array)


def test_results_are_copies_of_an_fk_of_the_given_pose(world):
    w, rng = world, np.random.default_rng(0)
    q = random_q(w, rng)
    tips = w.view.site_positions(w.snap, w.sites, q)
    ref = fresh_fk(w, q)
    np.testing.assert_array_equal(tips, ref.site_xpos[w.sites])
    palm = w.view.hand[-1]  # a distal body of the hand: moves with q
    origin, rot = w.view.body_frame(w.snap, palm, q)
    np.testing.assert_array_equal(origin, ref.xpos[palm])
    np.testing.assert_array_equal(rot, ref.xmat[palm].reshape(3, 3))
    tips[:] = 0.0  # a copy: the view's next answer is untouched
    np.testing.assert_array_equal(w.view.site_positions(w.snap, w.sites, q), ref.site_xpos[w.sites])
    other = w.view.site_positions(w.snap, w.sites, random_q(w, rng))
    assert np.abs(other - ref.site_xpos[w.sites]).max() > 1e-3  # the pose given matters


def test_two_threads_hammering_the_view_each_get_their_own_pose(world):
    """A drag callback (tips of the operator's q) and the refresh thread (ghosts at other poses) share
    one scratch MjData; each answer must equal a fresh FK of its own input."""
    w = world
    errors: list[str] = []
    start = threading.Barrier(2)

    def callback_thread(seed: int) -> None:
        rng = np.random.default_rng(seed)
        start.wait()
        for _ in range(300):
            q = random_q(w, rng)
            tips = w.view.site_positions(w.snap, w.sites, q)
            origin, _ = w.view.body_frame(w.snap, w.view.hand[-1], q)
            ref = fresh_fk(w, q)
            if not (
                np.array_equal(tips, ref.site_xpos[w.sites])
                and np.array_equal(origin, ref.xpos[w.view.hand[-1]])
            ):
                errors.append("site_positions/body_frame answered for another pose")

    def refresh_thread(seed: int) -> None:
        rng = np.random.default_rng(seed)
        start.wait()
        for _ in range(300):
            snap = SimSnapshot(w.snap.qpos, w.snap.mocap_pos, w.snap.mocap_quat,
                               random_q(w, rng), random_q(w, rng), True)  # fmt: skip
            w.view.update(snap)
            q = random_q(w, rng)
            if not np.array_equal(
                w.view.site_positions(w.snap, w.sites, q), fresh_fk(w, q).site_xpos[w.sites]
            ):
                errors.append("refresh thread got another pose")

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: a race shows up within a few calls
    try:
        threads = [
            threading.Thread(target=callback_thread, args=(1,)),
            threading.Thread(target=refresh_thread, args=(2,)),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        sys.setswitchinterval(old)
    assert not any(t.is_alive() for t in threads)
    assert errors == []
