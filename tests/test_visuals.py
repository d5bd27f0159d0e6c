"""hands.visuals: the built-in hands' visual-only geoms draw and change nothing in the physics.

The golden demonstrator episodes (tests/test_scenes_golden.py) pin the physics end to end; here
the model itself: without its visual geoms, the built-in model compiles to the same masses,
inertias, collision geoms and gravity balance, bit for bit.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hands.models import build_hand_mjspec
from hands.spec import get_hand
from hands.visuals import VISUAL_GROUP, rounded_box

HANDS = ["leap", "dex3_left", "dex3_right"]
PHYSICS = ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_subtreemass", "body_gravcomp")


def _without_visuals(mjspec: mujoco.MjSpec) -> mujoco.MjSpec:
    for geom in list(mjspec.geoms):
        if geom.group == VISUAL_GROUP and not geom.contype and not geom.conaffinity:
            mjspec.delete(geom)
    for mesh in list(mjspec.meshes):
        mjspec.delete(mesh)
    return mjspec


@pytest.mark.parametrize("name", HANDS)
def test_visual_geoms_never_touch_and_weigh_nothing(name):
    spec = get_hand(name)
    model = build_hand_mjspec(spec).compile()
    bare = _without_visuals(build_hand_mjspec(spec)).compile()
    visual = [g for g in range(model.ngeom) if model.geom_group[g] == VISUAL_GROUP]
    assert len(visual) >= 3 * len(spec.fingers)  # a shell and a knuckle per link, a pad per tip
    assert not model.geom_contype[visual].any() and not model.geom_conaffinity[visual].any()
    for field in PHYSICS:
        np.testing.assert_array_equal(getattr(model, field), getattr(bare, field), err_msg=field)
    colliding = [g for g in range(model.ngeom) if g not in visual]
    assert len(colliding) == bare.ngeom
    for field in ("geom_type", "geom_size", "geom_pos", "geom_quat", "geom_friction", "geom_bodyid"):
        np.testing.assert_array_equal(getattr(model, field)[colliding], getattr(bare, field), err_msg=field)


@pytest.mark.parametrize("name", HANDS)
def test_every_fingertip_has_a_pad_on_its_closing_side(name):
    """The pad of each last link sits on the side its fingertip moves toward when the finger closes."""
    spec = get_hand(name)
    model = build_hand_mjspec(spec).compile()
    data = mujoco.MjData(model)
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in spec.joint_names]
    mujoco.mj_kinematics(model, data)
    sites = [model.site(s).id for s in spec.fingertip_sites]
    open_tips = data.site_xpos[sites].copy()
    pads = {model.geom_bodyid[g]: g for g in range(model.ngeom) if model.geom(g).name.endswith("_pad")}
    data.qpos[qadr] = np.asarray(spec.open_pose) + 0.2 * (np.asarray(spec.closed_pose) - spec.open_pose)
    mujoco.mj_kinematics(model, data)
    move = data.site_xpos[sites] - open_tips
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    for f, site in enumerate(sites):
        pad = pads[model.site_bodyid[site]]
        toward = data.geom_xpos[pad] - data.site_xpos[site]
        assert toward @ move[f] > 0, f"{spec.fingers[f][0]}: the pad faces away from the closing motion"


def test_rounded_box_keeps_the_box_extents():
    mesh = rounded_box([0.05, 0.06, 0.013], 0.008)
    np.testing.assert_allclose(mesh.bounds, [[-0.05, -0.06, -0.013], [0.05, 0.06, 0.013]], atol=2e-4)
    assert mesh.is_watertight
