"""scenes/bottle_hold.py (LEAP) and scenes/card_pick.py (Dex3): the paper's two policy tasks.

Episodes are short and few (the suite runs on two shared cores): the
demonstrator's >= 90 % success is checked on 8 bottle episodes (two seeds at
each of the paper's four loads) and 8 card episodes rather than 20.
"""

import numpy as np
import pytest

from hands.errors import CatStudioError
from scenes import make_operator, make_scene
from scenes.base import SceneCommand
from scenes.bottle_hold import BOTTLE, BottleHoldError, BottleHoldScene, abduction_indices
from scenes.card_pick import CardPickConfig, CardPickError, CardPickScene
from scenes.contacts import contact_normal_forces


def run_episode(scene, kind: str, seed: int, until: float | None = None):
    scene.reset(seed)
    op = make_operator(kind, scene)
    op.reset(scene, seed)
    while not scene.done and (until is None or scene.time < until - 1e-9):
        c = op.act(scene)
        scene.step(SceneCommand(c.q_cmd, c.wrist_pos, c.wrist_quat))
    return op


def random_commands(scene, seconds: float, seed: int, wrist_range: float = 0.03):
    """Random joint targets (new every 0.3 s) and a random wrist wobble around the start pose."""
    rng = np.random.default_rng(seed)
    spec = scene.hand.spec
    pos0, quat0 = scene.hand.wrist_target()
    lo, hi = spec.lower_array, spec.upper_array
    q = rng.uniform(lo, hi)
    n = int(round(seconds / scene.hand.dt))
    worst = 0.0
    for k in range(n):
        if k % 9 == 0:
            q = rng.uniform(lo, hi)
        pos = pos0 + rng.uniform(-wrist_range, wrist_range, 3)
        scene.step(SceneCommand(q, pos, quat0))
        d = scene.hand.data
        assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)), f"diverged at step {k}"
        worst = max(worst, float(np.abs(d.qpos[:3]).max()))
    return worst


# --- bottle_hold -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def bottle():
    return BottleHoldScene(load_g=250.0)


@pytest.fixture(scope="module")
def bottle_demos():
    """Demonstrator episodes at the paper's four loads, two seeds each."""
    out = []
    for load in (0.0, 150.0, 250.0, 350.0):
        # the default schedule, shortened: pours of 3-5 s and 1.5 s of holding after
        scene = BottleHoldScene(load_g=load, duration_range=(3.0, 5.0), hold_after=1.5, time_limit=11.0)
        for seed in (0, 1):
            run_episode(scene, "demonstrator", seed)
            out.append(scene.metrics())
    return out


def test_bottle_metrics_keys_and_types(bottle_demos):
    m = bottle_demos[0]
    for key in ("outcome", "success", "grasped", "slip_mm", "load_g", "poured_g", "time_s"):
        assert key in m
    assert m["outcome"] in ("stable", "slipped", "fell")
    assert m["success"] == (m["outcome"] == "stable")


def test_bottle_demonstrator_holds(bottle_demos):
    stable = [m["success"] for m in bottle_demos]
    assert np.mean(stable) >= 0.9, bottle_demos
    assert all(m["grasped"] for m in bottle_demos)
    for m in bottle_demos:  # the whole load went in
        assert m["poured_g"] == pytest.approx(m["load_g"], abs=1e-6)


def test_bottle_random_commands_stay_stable(bottle):
    bottle.reset(3)
    worst = random_commands(bottle, 10.0, seed=3)
    assert worst < 2.0
    assert np.all(np.isfinite(bottle.metrics()["slip_mm"]))


def test_bottle_mass_follows_the_pour():
    scene = BottleHoldScene(
        load_g=150.0,
        pour_start=0.5,
        time_limit=3.0,
        duration_range=(1.0, 1.5),
        nominal_duration=1.2,
        hold_after=0.5,
    )
    rates = []
    for seed in (0, 1):
        scene.reset(seed)
        body = scene.bound.body
        empty = float(scene.model.body_mass[body])
        hold = scene.hand.spec.open_pose
        pos, quat = scene.hand.wrist_target()
        seen = []
        while not scene.done:
            scene.step(SceneCommand(np.asarray(hold), pos, quat))
            expect = empty + 1e-3 * scene.poured_g_at(scene.time)
            assert scene.model.body_mass[body] == pytest.approx(expect, abs=1e-12)
            seen.append(scene.water_g())
        assert seen[0] == 0.0 and max(seen) == pytest.approx(150.0)
        assert np.all(np.diff(seen) >= 0)
        rates.append(scene.rate_gps)
    assert rates[0] != rates[1]  # drawn per seed
    fixed = BottleHoldScene(load_g=150.0, random_rate=False)
    fixed.reset(0)
    r0 = fixed.rate_gps
    fixed.reset(1)
    assert fixed.rate_gps == r0 == pytest.approx(150.0 / fixed.nominal_duration)


def test_a_squeeze_that_ignores_the_load_fails_under_it():
    """The novice (no force, no load adaptation) holds the empty bottle but loses the full one."""
    kw = dict(duration_range=(3.0, 5.0), hold_after=1.5, time_limit=11.0)
    empty, full = BottleHoldScene(load_g=0.0, **kw), BottleHoldScene(load_g=350.0, **kw)
    run_episode(empty, "novice", 0)
    run_episode(full, "novice", 0)
    assert empty.metrics()["outcome"] == "stable"
    assert full.metrics()["outcome"] in ("slipped", "fell") and full.metrics()["grasped"]


def _abduction_shift(load_g: float) -> float:
    """The demonstrator grasps, firms up its grip and freezes the hand command; then `load_g` is
    poured in. Returns the signed change (mA, summed over the three fingers) of the abduction
    currents from just before the pour to after it."""
    scene = BottleHoldScene(
        load_g=load_g,
        random_rate=False,
        pour_start=5.5,
        nominal_duration=2.0,
        duration_range=(1.0, 2.0),
        time_limit=10.0,
        noise=False,
    )
    op = run_episode(scene, "demonstrator", 0, until=4.4)
    ab = abduction_indices(scene.spec)
    wrist = op.act(scene)
    cmd = SceneCommand(op.synergy(scene.spec, op.closure.s + 0.5), wrist.wrist_pos, wrist.wrist_quat)

    def window():
        out = []
        for _ in range(9):
            scene.step(cmd)
            out.append(scene.hand.read().current[ab])
        return np.mean(out, axis=0)

    while scene.time < scene.pour_start - 0.3 - 1e-9:
        scene.step(cmd)
    before = window()
    y0 = scene.in_wrist_frame(BOTTLE)[1]
    while scene.time < scene.pour_start + scene.nominal_duration + 0.5:
        scene.step(cmd)
    after = window()
    assert scene.held(), "the frozen grasp must still hold the bottle for this check"
    assert abs(scene.in_wrist_frame(BOTTLE)[1] - y0) < 0.005, "the bottle must not slip through the grip"
    return float((after - before).sum())


def test_abduction_motors_feel_the_load():
    """Same grasp, same protocol: only the water differs, so the difference is the load's."""
    base = _abduction_shift(0.0)
    d150 = _abduction_shift(150.0) - base
    d350 = _abduction_shift(350.0) - base
    assert d350 < d150 < 0, (base, d150, d350)
    # 350 g at >= 3 mm of moment arm over the fingers, on XC330s (0.33 mN*m per mA)
    k_t = 0.33e-3
    assert abs(d350) > 0.35 * 9.81 * 0.003 / k_t, d350


def test_bottle_outcome_comes_from_sim_state():
    scene = BottleHoldScene(load_g=0.0)
    run_episode(scene, "demonstrator", 0, until=scene.pour_start + 0.5)
    assert scene.held()
    # take the bottle out of the hand and stand it back on the table: the operator still "holds"
    x, y, _ = scene.bound.pos(scene.data)
    scene.bound.set_pose(scene.data, [x + 0.25, y, scene.rest_z])
    op = make_operator("demonstrator", scene)
    op.reset(scene, 0)
    for _ in range(30):
        c = op.act(scene)
        scene.step(SceneCommand(c.q_cmd, c.wrist_pos, c.wrist_quat))
    m = scene.metrics()
    assert m["outcome"] == "fell" and not m["success"]


def test_bottle_hand_force_matches_the_contact_scan():
    """The scenes' vectorised hand-force read (`Deformation`) gives the per-contact number, tick by
    tick, through the bottle's approach, the wrap (~30 contacts) and the first of the pour."""
    scene = BottleHoldScene(load_g=250.0)
    scene.reset(2)
    op = make_operator("demonstrator", scene)
    op.reset(scene, 2)
    d = scene.deformation[BOTTLE]
    touching = 0
    while scene.time < scene.pour_start + 1.0:
        c = op.act(scene)
        scene.step(SceneCommand(c.q_cmd, c.wrist_pos, c.wrist_quat))
        f = contact_normal_forces(scene.model, scene.data, d.hand_bodies, d.bound.bodies)
        assert scene.contact_force(BOTTLE) == (float(f.max()) if f.size else 0.0), scene.time
        touching += f.size > 1
    assert touching > 30  # the comparison covered the wrapped grasp, not just free motion
    assert d.peak_force >= scene.contact_force(BOTTLE) > 0


def test_bottle_goal_pose_and_config_errors(bottle):
    bottle.reset(0)
    g = bottle.goal_pose()
    assert g.shape == (9,)
    assert np.allclose(g[:3], bottle.bound.pos(bottle.data))
    assert np.linalg.norm(g[3:6]) == pytest.approx(1.0) and np.linalg.norm(g[6:9]) == pytest.approx(1.0)
    assert BOTTLE in bottle.objects
    with pytest.raises(BottleHoldError, match="load_g"):
        BottleHoldScene(load_g=-1.0)
    with pytest.raises(BottleHoldError, match="time_limit"):
        BottleHoldScene(time_limit=5.0)
    with pytest.raises(CatStudioError, match="duration_range"):  # the project's base
        BottleHoldScene(duration_range=(5.0, 4.0))


def test_bottle_demonstrator_moves_from_the_first_tick(bottle):
    """No idle wait at the start: a policy sees nothing that says when a wait would end, so a
    demonstration that waits on a clock teaches it to stand still (traced: it stood or swung)."""
    bottle.reset(3)
    op = make_operator("demonstrator", bottle)
    op.reset(bottle, 3)
    start = bottle.hand.wrist_pose()[0]
    for _ in range(6):  # 0.2 s
        c = op.act(bottle)
        bottle.step(SceneCommand(c.q_cmd, c.wrist_pos, c.wrist_quat))
    assert c.wrist_pos[1] - start[1] > 2e-3  # toward the bottle (world +y), not standing by


# --- card_pick ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cards():
    # the default episode, with a shorter rest after the draw (the script is over by ~4.5 s)
    return CardPickScene(config=CardPickConfig(time_limit=5.5))


def test_card_pick_uses_a_dex3(cards):
    assert cards.hand.spec.name == "dex3_left"
    with pytest.raises(CardPickError, match="Dex3"):
        CardPickScene(hand="leap")
    with pytest.raises(CardPickError, match="n_cards"):
        CardPickConfig(n_cards=(1, 3))
    with pytest.raises(CatStudioError, match="card_thickness"):  # the project's base
        CardPickConfig(card_thickness=0.0)
    right = CardPickScene(hand="dex3_right", config=CardPickConfig(time_limit=5.5))
    run_episode(right, "demonstrator", 0)  # the mirrored hand presses with the same script
    assert right.metrics()["n_cards"] == 1


def test_card_demonstrator_draws_exactly_one(cards):
    results = []
    for seed in range(8):
        run_episode(cards, "demonstrator", seed)
        results.append(cards.metrics())
    strict = [m["success"] for m in results]
    assert np.mean(strict) >= 0.9, results
    for m in results:
        assert m["success"] == (m["n_cards"] == 1)
        assert m["tolerant"] == (m["n_cards"] in (1, 2))
        assert m["multi"] == (m["n_cards"] >= 2)
        assert m["missed"] == (m["n_cards"] == 0)


def test_card_random_commands_stay_stable(cards):
    cards.reset(5)
    worst = random_commands(cards, 10.0, seed=5)
    assert worst < 2.0


def _static_press(scene: CardPickScene, margin: float) -> int:
    """Hold the tip on the top card and flex `margin` rad past contact: cards the tip reaches."""
    scene.reset(0)
    top = np.r_[scene.deck_xy, scene.n_cards * scene.cfg.card_thickness]
    f0 = scene.cfg.contact_flex
    pos, quat = scene.wrist_for(top, scene.deck_yaw, f0)
    touched = []
    for k in range(45):
        scene.step(SceneCommand(scene.press_pose(f0 + margin * min(1.0, k / 20)), pos, quat))
        touched.append(scene.cards_touched())
    return max(touched[-10:])


def test_pressing_harder_reaches_the_card_below(cards):
    assert _static_press(cards, 0.08) == 1
    assert _static_press(cards, 0.45) >= 2


def test_card_count_comes_from_sim_state(cards):
    cards.reset(2)
    assert cards.metrics()["n_cards"] == 0 and cards.metrics()["missed"]
    # slide two cards out by hand (no operator): the metrics see two drawn cards
    d = cards.hand.data
    for k in (cards.n_cards - 1, cards.n_cards - 2):
        a = cards._card_qadr[k]
        d.qpos[a : a + 3] += [0.0, 0.0, 0.0]
        d.qpos[a] += 0.05 * (1 if k % 2 else -1)
    m = cards.metrics()
    assert m["n_cards"] == 2 and m["multi"] and m["tolerant"] and not m["success"]
    g = cards.goal_pose()
    assert g.shape == (9,) and np.allclose(g[:3], cards.card_positions()[-1])


def test_scene_registry_builds_both():
    for name, hand in (("bottle_hold", "leap"), ("card_pick", "dex3_left")):
        scene = make_scene(name, seed=1)
        assert scene.name == name and scene.hand.spec.name == hand
        for kind in ("demonstrator", "novice", "skilled"):
            op = make_operator(kind, scene)
            op.reset(scene, 1)
            c = op.act(scene)
            assert c.q_cmd.shape == (scene.hand.spec.n_joints,)


def _demo_grip(load_g: float, seed: int) -> dict:
    """One demonstrator bottle demo: its force target's slip raises, and the hand's grip (N) at the
    pour's start and at the end."""
    scene = BottleHoldScene(load_g=load_g, duration_range=(3.0, 5.0), hold_after=1.5, time_limit=11.0)
    scene.reset(seed)
    op = make_operator("demonstrator", scene)
    op.reset(scene, seed)
    at_pour = None
    while not scene.done:
        cmd = op.act(scene)
        scene.step(SceneCommand(q_ref=cmd.q_cmd, wrist_pos=cmd.wrist_pos, wrist_quat=cmd.wrist_quat))
        if at_pour is None and scene.data.time >= scene.pour_start:
            at_pour = scene.contact_force(BOTTLE)
    return {"tighten": op.closure.tighten, "at_pour": at_pour, "end": scene.contact_force(BOTTLE)}


def test_bottle_demonstrator_grip_follows_the_load_not_false_slips():
    """The wrap drawing the bottle toward the palm is not slip: the demonstrator's force target is
    not raised over and over (it once was, to 4.25-5x, squeezing at the current limit whatever the
    load), so it holds the empty bottle lightly and grips the filled one harder."""
    empty, full = _demo_grip(0.0, 2), _demo_grip(250.0, 2)
    assert empty["tighten"] <= 0.5 and full["tighten"] <= 0.5
    assert empty["end"] < 2.5  # a light grip on the empty bottle (was 4.2-4.8 N)
    assert full["end"] > empty["end"] + 2.0  # and a firmer one once 250 g went in
    assert full["end"] > full["at_pour"] + 2.0
