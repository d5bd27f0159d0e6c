"""`cat-studio studio --model builtin|menagerie`: which hand model the studio builds and draws.

With Menagerie's files (tests/menagerie_files.py: MENAGERIE_ROOT or ../shared/menagerie) the grasp
scene's LEAP is the official model and the 3D view draws its meshes; without them (an empty
MENAGERIE_ROOT, the package hidden) the studio says so in one line, in the terminal and in the
status panel's warnings, and runs the built-in model. The built-in view draws the visual shells
(hands.visuals), not the collision primitives under them.
"""

from __future__ import annotations

import sys

import mujoco
import numpy as np
import pytest
from menagerie_files import PRESENT, REASON, use_menagerie_root
from test_ui_scene import StubServer

from app.studio import Config, Studio, model_source, scene_kwargs
from app.ui_scene import SceneView, drawn_geoms, is_visual_only
from hands.spec import get_hand


def _studio(tmp_path, **kw) -> Studio:
    return Studio(Config(rerun="off", open_browser=False, out=tmp_path, http_port=0, **kw))


def _view(studio: Studio) -> tuple[SceneView, StubServer]:
    server = StubServer()
    return SceneView(server, studio.model, studio._qpos_idx), server


def _hand_meshes(view: SceneView, server: StubServer) -> list[int]:
    """Geom ids of the solid copy's nodes that belong to the hand and are MuJoCo meshes."""
    hand = set(view.hand)
    out = []
    for name, _ in server.scene.meshes:
        if name.startswith("/sim/"):
            g = int(name.rsplit("/g", 1)[1])
            if view.model.geom_bodyid[g] in hand and view.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                out.append(g)
    return out


@pytest.mark.skipif(not PRESENT, reason=REASON)
def test_menagerie_studio_draws_the_official_meshes(tmp_path, monkeypatch, capsys):
    use_menagerie_root(monkeypatch)
    studio = _studio(tmp_path, task="grasp", model="menagerie")
    try:
        assert studio.source == "menagerie" and studio.model_note is None
        assert studio.scene.source == "menagerie"
        assert "note:" not in capsys.readouterr().err
        view, server = _view(studio)
        meshes = _hand_meshes(view, server)
        # LEAP: a mesh on the palm and on every finger link (Menagerie's visuals and rubber tips)
        bodies = {int(view.model.geom_bodyid[g]) for g in meshes}
        assert len(meshes) >= 17 and len(bodies) >= 13, (len(meshes), len(bodies))
        verts = sum(
            len(kw["vertices"]) for name, kw in server.scene.meshes if name.startswith("/sim/")
        )  # the meshes' real vertices went to the browser
        assert verts > 50_000
        # Menagerie's collision boxes stand in for the meshes: not drawn over them
        m = view.model
        for b in bodies:
            drawn = drawn_geoms(m, b)
            assert all(is_visual_only(m, g) or m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH for g in drawn)
    finally:
        studio.close()


def test_menagerie_without_the_files_says_so_once_and_runs_the_builtin_model(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mujoco_menagerie", None)  # the package absent
    empty = tmp_path / "no_menagerie"
    empty.mkdir()
    monkeypatch.setenv("MENAGERIE_ROOT", str(empty))
    source, note = model_source(Config(model="menagerie"), get_hand("leap"))
    assert source == "builtin" and "\n" not in note
    assert note.startswith("--model menagerie unavailable, showing the built-in model:")
    assert str(empty) in note and "right_hand.xml" in note
    studio = _studio(tmp_path, task="grasp", model="menagerie")
    try:
        assert studio.source == "builtin" and studio.scene.source == "builtin"
        assert studio.model.mesh("palm_shell").id >= 0  # the built-in hand's visuals (hands.visuals)
        err = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
        assert err == [f"cat-studio studio: note: {note}"]
        assert [w for w in studio.loop.warnings if note in w]  # the status panel's warnings
    finally:
        studio.close()


def test_builtin_studio_draws_shells_not_collision_primitives(tmp_path):
    studio = _studio(tmp_path, task="grasp")
    try:
        assert studio.source == "builtin" and studio.model_note is None
        view, server = _view(studio)
        m = view.model
        drawn = {int(name.rsplit("/g", 1)[1]) for name, _ in server.scene.meshes if name.startswith("/sim/")}
        hand_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] in set(view.hand)]
        colliding = [g for g in hand_geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
        assert colliding and not drawn & set(colliding)
        assert len(drawn & set(hand_geoms)) > 2 * len(colliding)
        # the table and the cup are drawn too, the table with legs and the floor under them
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table") in drawn
        assert server.scene.grid["position"][2] < -0.5
        assert view.objects and all(m.body(b).name.startswith("foam_cup") for b in view.objects)
    finally:
        studio.close()


def test_model_reaches_every_scene_that_takes_it():
    for task in ("grasp", "cup_stack", "bottle_hold", "board_wipe", "card_pick", "free_space"):
        hand = "dex3" if task in ("board_wipe", "card_pick") else "leap"
        assert scene_kwargs(Config(task=task, hand=hand, model="menagerie"))["source"] == "menagerie"


def test_first_camera_looks_between_hand_and_cup_from_the_side(tmp_path):
    from app.ui import camera_pose

    hand, cup = np.array([0.09, -0.12, 0.3]), np.array([0.0, 0.0, 0.07])
    look_at, eye = camera_pose(hand, cup, np.eye(3))
    np.testing.assert_allclose(look_at, 0.5 * (hand + cup))
    view = eye - look_at
    assert view[1] < 0 and abs(view[1]) > abs(view[0])  # from the side (-y), away from the thumb
    assert 10 < np.degrees(np.arcsin(view[2] / np.linalg.norm(view))) < 45  # slightly above
    look_at, eye = camera_pose(hand, None, np.eye(3))  # no object: the hand alone
    np.testing.assert_allclose(look_at, hand)
