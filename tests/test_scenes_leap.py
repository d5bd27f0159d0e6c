"""LEAP scenes (grasp, free_space, cup_stack) and their scripted operators, in simulation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from eval.rollout import run_episode
from hands.errors import CatStudioError
from scenes import make_operator, make_scene
from scenes.base import SceneCommand
from scenes.contacts import RED
from scenes.cup_stack import CupStackError
from scenes.scene_utils import SceneUnstableError, quat_from_axis_angle, quat_mul, quat_to_mat

CUP_STACK_KEYS = {
    "success",
    "time_s",
    "n_cups",
    "n_deformed",
    "deformed",
    "n_grasp_failures",
    "grasp_failure",
    "n_stacked",
}


def random_commands(scene, seconds: float, seed: int) -> None:
    """Drive `scene` with random joint targets and wrist jitter for `seconds` of sim time."""
    rng = np.random.default_rng(seed)
    spec = scene.hand.spec
    lo, hi = spec.lower_array, spec.upper_array
    pos0, quat0 = scene.hand.wrist_target()
    q = np.asarray(spec.open_pose, dtype=np.float64)
    for k in range(int(round(seconds * spec.control_hz))):
        if k % 10 == 0:
            q = rng.uniform(lo, hi)
        wrist = pos0 + rng.uniform([-0.08, -0.08, -0.15], [0.08, 0.08, 0.05])
        scene.step(SceneCommand(q_ref=q, wrist_pos=wrist, wrist_quat=quat0))


@pytest.mark.parametrize(
    "task,kwargs",
    [
        ("grasp", {"object": "foam_cup"}),
        ("grasp", {"object": "steel_ruler"}),
        ("free_space", {}),
        ("cup_stack", {}),
    ],
)
def test_scene_simulates_10s_stably_under_random_commands(task, kwargs):
    scene = make_scene(task, 3, **kwargs)
    random_commands(scene, 10.0, seed=3)
    assert np.all(np.isfinite(scene.data.qpos)) and np.all(np.isfinite(scene.data.qvel))
    assert np.abs(scene.data.qvel).max() < 1e3  # no blow-up
    metrics = scene.metrics()
    assert isinstance(metrics["success"], bool)
    if task == "cup_stack":
        assert CUP_STACK_KEYS <= set(metrics)


# 10 seeds on 5 objects here (a fragile small one, a heavy one, tall ones, a box) to keep the suite
# fast; benchmarks/bench_scenes.py measures all ten objects over 20 seeds.
@pytest.mark.parametrize("obj", ["foam_cup", "grape", "apple", "water_sprayer_2", "band_aid", "water_bottle"])
def test_grasp_demonstrator_lifts_objects(obj):
    scene = make_scene("grasp", 0, object=obj)
    op = make_operator("demonstrator", scene)
    results = [run_episode(scene, op, seed=s) for s in range(10)]
    wins = sum(bool(r["success"]) for r in results)
    assert wins >= 9, [r["metrics"] for r in results if not r["success"]]
    assert not any(r["metrics"]["deformed"] for r in results)
    assert all(abs(r["duration_s"] - 10.0) < 1.0 or r["success"] for r in results)


def test_novice_deforms_foam_cups_demonstrator_does_not():
    scene = make_scene("grasp", 0, object="foam_cup")
    share = {}
    for kind in ("novice", "demonstrator"):
        op = make_operator(kind, scene)
        share[kind] = np.mean([run_episode(scene, op, seed=s)["metrics"]["deformed"] for s in range(6)])
    assert share["novice"] >= 0.5, share
    assert share["demonstrator"] <= 1 / 6, share


def test_fragile_deformation_is_visible_and_permanent():
    scene = make_scene("grasp", 0, object="foam_cup")
    op = make_operator("novice", scene)
    for seed in range(6):
        r = run_episode(scene, op, seed=seed)
        if r["metrics"]["deformed"]:
            break
    else:
        pytest.fail("the novice never deformed the foam cup in 6 episodes")
    d = scene.deformation["foam_cup"]
    b = scene.bound
    assert r["metrics"]["deformation_mm"] == pytest.approx(1000 * d.set)
    # the pads' spring rest moved inward by the permanent set, and the cup turned toward red
    np.testing.assert_allclose(scene.model.qpos_spring[b.pad_qpos], -d.set)
    rgba = scene.model.geom_rgba[b.geoms]
    assert np.all(np.linalg.norm(rgba - RED, axis=1) < np.linalg.norm(d.base_rgba - RED, axis=1))
    scene.reset(0)  # a new episode starts with an intact cup
    assert not scene.deformation["foam_cup"].deformed
    np.testing.assert_allclose(scene.model.geom_rgba[b.geoms], d.base_rgba)


# The foam cup's wall is padded (soft) but its rim is the rigid core. The demonstrator lifts the cup
# with CUP_SHIFT, where the index's proximal link lies on the rim: pressing there measures the rim.
# So the press grasps the cup 1 cm lower than the lift grasp, where the index meets the padded wall
# only, and the test checks that the pressed finger's force lands on the pads. (water_sprayer_1 is
# pressed in its lift grasp, where the index meets mostly its core: ~4 % of the force on its pads.)
WALL_PRESS_SHIFT = {"foam_cup": (0.0, 0.0, -0.01)}


def index_force_on(scene, obj: str) -> tuple[float, float]:
    """N: normal force of the index finger's links on the object's (pads, core), from sim contacts."""
    m, d = scene.model, scene.data
    b = scene.bound
    pads = set(b.geoms.tolist()) - {b.core_geom}
    index = {
        g
        for g in range(m.ngeom)
        if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("index")
    }
    f6 = np.zeros(6)
    on = [0.0, 0.0]
    for i in range(d.ncon):
        g1, g2 = (int(g) for g in d.contact.geom[i])
        other = g2 if g1 in index else g1 if g2 in index else None
        if other is None or other not in b.geoms:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        on[0 if other in pads else 1] += f6[0]
    return on[0], on[1]


def press_slope(obj: str) -> tuple[float, float]:
    """(mA/rad, pad share): index MCP current vs measured position while pressing deeper into a
    held object, and the share of the index's contact force on the object's pads during the press."""
    scene = make_scene("grasp", 0, object=obj, noise=False)
    op = make_operator("demonstrator", scene)
    op.reset(scene, 0)
    if obj in WALL_PRESS_SHIFT:
        op.impl.shifts = WALL_PRESS_SHIFT
    spec = scene.hand.spec
    cmd = None
    for _ in range(int(6.0 * spec.control_hz)):
        cmd = op.act(scene)
        scene.step(SceneCommand(spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
        if op.impl.phase is not None and op.impl.phase.name == "carry_lift":
            break
    else:
        raise AssertionError(f"{obj}: the demonstrator never settled its grasp")
    j = spec.joint_index("index_mcp_fwd")
    qs, currents, pad_n, core_n = [], [], 0.0, 0.0
    for k in range(5):
        q = np.asarray(cmd.q_cmd, dtype=np.float64).copy()
        q[j] += 0.04 * k
        samples = []
        for t in range(12):
            scene.step(SceneCommand(spec.clip(q), cmd.wrist_pos, cmd.wrist_quat))
            if t >= 8:
                st = scene.hand.read()
                samples.append((st.q[j], st.current[j]))
                on_pads, on_core = index_force_on(scene, obj)
                pad_n, core_n = pad_n + on_pads, core_n + on_core
        qs.append(np.mean([s[0] for s in samples]))
        currents.append(np.mean([s[1] for s in samples]))
    share = pad_n / (pad_n + core_n) if pad_n + core_n > 0 else 0.0
    return float(np.polyfit(qs, currents, 1)[0]), share


def test_measured_current_position_slopes_order_as_stiffness():
    objs = ["foam_cup", "water_sprayer_1", "steel_ruler"]  # 150, 800 N/m, rigid
    measured = {o: press_slope(o) for o in objs}
    slopes = [measured[o][0] for o in objs]
    assert slopes[0] < slopes[1] < slopes[2], measured
    # the cup's slope is its padded wall's, not its rigid rim's
    assert measured["foam_cup"][1] > 0.9, measured


def test_grasp_success_comes_from_sim_state_not_intent():
    """The demonstrator runs its full script, but the object is too heavy to lift: no success."""
    scene = make_scene("grasp", 0, object="apple")
    op = make_operator("demonstrator", scene)
    scene.bound.set_core_mass(scene.model, 20.0)
    r = run_episode(scene, op, seed=0)
    assert r["success"] is False
    assert r["metrics"]["lift_height_m"] < 0.02
    assert r["duration_s"] >= scene.time_limit - 1e-6


def test_cup_stack_metrics_from_sim_state():
    scene = make_scene("cup_stack", 0)
    m = scene.metrics()
    assert CUP_STACK_KEYS <= set(m)
    assert m["n_cups"] == scene.n_cups and m["n_stacked"] == 1 and not m["success"]
    _, quat = scene.hand.wrist_target()
    away = np.array([0.0, -0.45, 0.3])  # the open hand's thumb sticks out sideways: keep clear
    hold = SceneCommand(np.asarray(scene.hand.spec.open_pose, float), away, quat)
    for _ in range(15):
        scene.step(hold)
    # put the cups on the tower by hand (teleport): the scene must see a complete stack
    base = scene.objects["cup0"].pos(scene.data)
    for k, name in enumerate(scene.names[1:], start=1):
        scene.objects[name].set_pose(scene.data, base + [0, 0, 2 * scene.cup.half_height * k + 0.001])
    for _ in range(30):
        scene.step(hold)
    m = scene.metrics()
    assert m["n_stacked"] == scene.n_cups and m["success"] and scene.done
    assert m["n_deformed"] == 0 and m["n_grasp_failures"] == 0


def test_the_foam_cups_force_read_is_the_per_contact_number():
    """`Deformation` reads the hand force from the constraint rows in one pass; on a fragile object
    (whose set grows from that number) it equals the per-contact scan on every tick."""
    from scenes.contacts import contact_normal_forces

    scene = make_scene("grasp", 0, object="foam_cup")
    op = make_operator("demonstrator", scene)
    scene.reset(1)
    op.reset(scene, 1)
    d, touching = scene.deformation["foam_cup"], 0
    while not scene.done:
        cmd = op.act(scene)
        scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
        f = contact_normal_forces(scene.model, scene.data, d.hand_bodies, d.bound.bodies)
        assert scene.contact_force("foam_cup") == (float(f.max()) if f.size else 0.0), scene.time
        touching += f.size > 1
    assert touching > 30


def test_the_one_pass_force_reads_are_the_per_contact_numbers():
    """`HandObjectScene.step` reads every object's hand force in one pass over the contacts
    (`max_normal_force_per_group`) and `digit_forces` from geom masks; on cup_stack (four cups,
    the hand on one while cups touch their stands and each other) both equal the per-contact scan
    on every tick, and the one-pass read equals it with pyramidal cones too."""
    from scenes.contacts import contact_normal_forces, max_normal_force_per_group

    scene = make_scene("cup_stack", 0)
    op = make_operator("demonstrator", scene)
    scene.reset(0)
    op.reset(scene, 0)
    m, d = scene.model, scene.data
    groups = scene.hand.finger_bodies()
    thumb = groups.pop("thumb")
    fingers = np.concatenate(list(groups.values()))

    def scan(a, b) -> float:
        f = contact_normal_forces(m, d, a, b)
        return float(f.max()) if f.size else 0.0

    touching = 0
    while touching <= 30 or scene.contact_force("cup1") == 0.0:  # on to a tick in contact
        assert scene.time < 20.0, "the demonstrator never held cup1"
        cmd = op.act(scene)
        scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
        for name, b in scene.objects.items():
            assert scene.contact_force(name) == scan(scene.hand_bodies, b.bodies), (name, scene.time)
        bodies = scene.objects["cup1"].bodies
        assert scene.digit_forces("cup1") == (scan(fingers, bodies), scan(thumb, bodies)), scene.time
        touching += scene.contact_force("cup1") > 0
    m.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    mujoco.mj_forward(m, d)
    got = max_normal_force_per_group(m, d, scene._hand_geoms, scene._object_of_geom, len(scene.objects))
    want = [scan(scene.hand_bodies, b.bodies) for b in scene.objects.values()]
    assert got.tolist() == want and max(want) > 0


def test_an_unstable_simulation_is_an_error_not_a_silent_reset():
    """MuJoCo answers a huge acceleration by resetting the state and printing a warning; the scene
    must raise instead, naming the body, so no metric is read from a state that jumped."""
    scene = make_scene("cup_stack", 0)
    pos, quat = scene.hand.wrist_target()
    scene.data.qfrc_applied[scene.objects["cup1"].dof_adr] = 1e40
    with pytest.raises(SceneUnstableError, match="unstable.*'cup1'") as err:
        scene.step(SceneCommand(np.asarray(scene.hand.spec.open_pose, float), pos, quat))
    # one of the project's errors, and still the FloatingPointError that older callers catch
    assert isinstance(err.value, CatStudioError) and isinstance(err.value, FloatingPointError)
    with pytest.raises(CupStackError, match="n_cups must be in 2..4, got 5"):
        make_scene("cup_stack", 0, n_cups=5)


def _carrying(seed: int):
    """The demonstrator's cup_stack episode `seed`, stopped while it carries cup1 over to the tower."""
    scene = make_scene("cup_stack", 0)
    op = make_operator("demonstrator", scene)
    scene.reset(seed)
    op.reset(scene, seed)
    while not (scene.carry["cup1"] is not None and op.phase is not None and op.phase.name == "carry_move"):
        assert not scene.done, "the demonstrator never carried cup1"
        cmd = op.act(scene)
        scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
    return scene, op


def _step(scene, op, n: int = 1) -> None:
    for _ in range(n):
        cmd = op.act(scene)
        scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))


@pytest.mark.parametrize("move", ["spin", "slide"])
def test_cup_stack_counts_a_slide_through_the_fingers_as_a_slip_and_a_spin_not(move):
    """A round cup turning about its own axis in the hand is invisible and harmless; one sliding
    down through the fingers is a grasp failure. The metric reads sim state, not the operator."""
    scene, op = _carrying(seed=1)
    cup = scene.objects["cup1"]
    pos, quat = cup.pos(scene.data), cup.quat(scene.data)
    axis = quat_to_mat(quat)[:, 2]
    if move == "spin":
        cup.set_pose(scene.data, pos, quat_mul(quat, quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 1.2)))
    else:
        cup.set_pose(scene.data, pos - 0.025 * axis, quat)
    mujoco.mj_forward(scene.model, scene.data)
    assert (abs(scene.grip_shift("cup1")) > 0.02) == (move == "slide")
    _step(scene, op)
    assert scene.metrics()["n_grasp_failures"] == (1 if move == "slide" else 0)


def test_cup_stack_operators_exist_and_run():
    scene = make_scene("cup_stack", 0)
    for kind in ("demonstrator", "novice", "skilled"):
        op = make_operator(kind, scene)
        op.reset(scene, 1)
        for _ in range(60):
            cmd = op.act(scene)
            scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
        assert np.all(np.isfinite(scene.data.qpos))


def test_cup_stack_demonstrator_completes_the_tower():
    """>= 90 % of 10 seeded episodes (the default four-cup tower), deforming at most one cup."""
    scene = make_scene("cup_stack", 0)
    op = make_operator("demonstrator", scene)
    results = [run_episode(scene, op, seed=s)["metrics"] for s in range(10)]
    wins = sum(m["success"] for m in results)
    assert wins >= 9, [(m["n_stacked"], m["n_grasp_failures"]) for m in results]
    assert all(m["n_stacked"] == m["n_cups"] for m in results if m["success"])
    assert sum(m["deformed"] for m in results) <= 1


def test_cup_stack_novice_picks_cups_up_and_deforms_them():
    """Plain retargeting: the novice is competent at moving (lifts cups) but squeezes too hard."""
    scene = make_scene("cup_stack", 0)
    op = make_operator("novice", scene)
    lifted, deformed = [], []
    for seed in range(3):
        scene.reset(seed)
        op.reset(scene, seed)
        top = 0.0
        while not scene.done:
            cmd = op.act(scene)
            scene.step(SceneCommand(scene.hand.spec.clip(cmd.q_cmd), cmd.wrist_pos, cmd.wrist_quat))
            for n in scene.names[1:]:  # sim state: how high above its post a cup has been
                top = max(top, float(scene.objects[n].pos(scene.data)[2] - scene.start[n][2]))
        lifted.append(top > 0.03)
        deformed.append(scene.metrics()["deformed"])
    assert sum(lifted) >= 2, lifted
    assert sum(deformed) >= 2, deformed


@pytest.mark.parametrize("kind", ["novice", "skilled"])
def test_visual_operators_lift_objects_under_plain_retargeting(kind):
    """They see no force, but they can pick things up: they lift the apple and the foam cup."""
    for obj in ("apple", "foam_cup"):
        scene = make_scene("grasp", 0, object=obj)
        op = make_operator(kind, scene)
        lifts = [run_episode(scene, op, seed=s)["metrics"]["lift_height_m"] for s in range(3)]
        assert sum(h > 0.04 for h in lifts) >= 2, (obj, lifts)


def test_the_holds_operator_mostly_holds_still_and_never_drives_the_grasp_slider():
    """free_space's corrective_split_holds (the idle-drift study's demos): 70 % of its legs are
    holds of 1-5 s at zero scripted intent, the rest joint-space moves; the default operator's
    grasp-slider legs (the whole hand between open and closed) never come."""
    scene = make_scene("free_space", 0)
    kinds = {}
    for kind in ("corrective_split", "corrective_split_holds"):
        op = make_operator(kind, scene)
        op.reset(scene, 4)
        op = op.impl  # the free_space script behind the module's per-scene operator
        holds, slider, moves = [], 0, 0
        spec = scene.hand.spec
        open_q, closed_q = np.asarray(spec.open_pose), np.asarray(spec.closed_pose)
        for _ in range(400):
            op.q_cmd = op.q_b  # the leg's end is where the next one starts
            op._new_leg()
            if np.array_equal(op.q_a, op.q_b):
                holds.append(op.leg_T)
                continue
            # a grasp-slider leg ends on the open-closed line
            u = np.clip((op.q_b - open_q) @ (closed_q - open_q) / np.sum((closed_q - open_q) ** 2), 0, 1)
            on_line = np.allclose(
                op.q_b, np.clip(open_q + u * (closed_q - open_q), spec.lower_array, spec.upper_array)
            )
            slider, moves = slider + on_line, moves + (not on_line)
        kinds[kind] = (holds, slider, moves)
    holds, slider, moves = kinds["corrective_split_holds"]
    assert slider == 0 and 0.6 < len(holds) / 400 < 0.8
    assert min(holds) >= 1.0 and max(holds) <= 5.0
    base_holds, base_slider, _ = kinds["corrective_split"]
    assert base_slider > 100 and len(base_holds) < 100 and max(base_holds) <= 1.5  # the default mix
    grasp = make_scene("grasp", 0, object="foam_cup")
    with pytest.raises(KeyError, match="task grasp has no operator 'corrective_split_holds'"):
        make_operator("corrective_split_holds", grasp).reset(grasp, 0)
