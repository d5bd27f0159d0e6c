"""`grasp`: grasp-and-lift of one object (the paper's 550-demo teleop set), and `free_space`.

GraspScene(object="foam_cup"): the object stands on the table near the
origin (reset(seed) shifts it by up to +-2 cm and turns it); the LEAP hand
starts above it on its 6-DoF wrist. Success (from sim state): the object is
at least `lift_height` * 0.8 above its rest height while the hand touches it,
for `hold_time` s. `done` at success + the hold or at `time_limit`.

FreeSpaceScene: no object; the operators make random free hand and wrist
motions (free-space demos expose the model to actuation-only current).
"""

from __future__ import annotations

import numpy as np

from scenes.base import Operator, Scene
from scenes.objects import ObjectSpec, get_object
from scenes.operators import Phase, PhaseOperator, TaskOperator, min_jerk
from scenes.scene_utils import HandObjectScene, PlacedObject, add_object, pose9, quat_to_mat, yaw_quat

G = 9.81
# Top grasp geometry (LEAP wrap synergy, palm down): where the object's axis sits in the
# wrist frame, and how far above the object's top the wrist is (the thumb must clear the table).
TOP_OFFSET = (0.10, 0.02)  # m, wrist frame x (along the fingers), y (thumb side)
TOP_WRIST_ABOVE = 0.052  # m, wrist above the object's top
MIN_WRIST_Z = 0.14  # m, the swung-under thumb hangs ~0.125 m below the wrist


def grip_target(obj: ObjectSpec) -> float:
    """N: the contact force a careful operator aims for on `obj` (below yield; enough for its weight)."""
    hold = float(np.clip(1.5 * obj.mass * G / obj.friction, 0.5, 2.5))
    if obj.yield_force is not None:
        return min(hold, 0.45 * obj.yield_force)
    return hold


def top_grasp_wrist(obj_pos: np.ndarray, obj: ObjectSpec, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Wrist pose (pos (3,) m, quat wxyz) for a palm-down wrap of an upright object at obj_pos."""
    quat = yaw_quat(yaw)
    r = quat_to_mat(quat)
    off = r @ np.array([TOP_OFFSET[0], TOP_OFFSET[1], 0.0])
    top = obj_pos[2] + obj.half_height
    pos = np.array([obj_pos[0] - off[0], obj_pos[1] - off[1], max(top + TOP_WRIST_ABOVE, MIN_WRIST_Z)])
    return pos, quat


def pick_phases(obj_name: str, obj: ObjectSpec, obj_pos: np.ndarray, yaw: float, lift: float) -> list[Phase]:
    """Approach from above, descend, close, lift by `lift` m (world)."""
    grasp, quat = top_grasp_wrist(obj_pos, obj, yaw)
    above = grasp + [0, 0, 0.08]
    return [
        Phase("approach", 1.2, above, quat, hand="pre"),
        Phase("descend", 1.0, grasp, quat, hand="pre"),
        Phase("close", 2.5, grasp, quat, hand="close", obj=obj_name, target=grip_target(obj)),
        Phase("carry_lift", 1.2, grasp + [0, 0, lift], quat, hand="hold", obj=obj_name),
    ]


class GraspScene(HandObjectScene, Scene):
    """Grasp-and-lift of one object of scenes.objects.OBJECTS."""

    name = "grasp"
    hand_name = "leap"
    time_limit = 10.0

    def __init__(
        self,
        object: str = "foam_cup",  # noqa: A002 - the constructor argument the CLI passes
        lift_height: float = 0.05,
        hold_time: float = 1.5,
        physics_hz: float = 600.0,
        noise: bool = True,
    ):
        self.obj = get_object(object)
        self.object_name = object
        self.lift_height = lift_height
        self.hold_time = hold_time
        self._build(physics_hz=physics_hz, noise=noise)
        self.bound = self.objects[object]

    def _add_objects(self, mjspec) -> list[PlacedObject]:
        return [
            add_object(
                mjspec, self.obj, self.object_name, [0, 0, self.obj.half_height], physics_hz=self.physics_hz
            )
        ]

    def _place(self, rng: np.random.Generator) -> None:
        xy = rng.uniform(-0.02, 0.02, 2)
        self.rest_z = self.obj.half_height + 0.0005
        self.bound.set_pose(self.data, [xy[0], xy[1], self.rest_z], yaw_quat(rng.uniform(-np.pi, np.pi)))
        self.held = 0.0
        self.max_height = 0.0
        self.lifted_once = False
        self.dropped = False

    def _update(self) -> None:
        self._check_finite()
        height = float(self.bound.pos(self.data)[2] - self.rest_z)
        self.max_height = max(self.max_height, height)
        up = height >= 0.8 * self.lift_height and self.in_hand(self.object_name)
        self.held = self.held + self.hand.dt if up else 0.0
        if up:
            self.lifted_once = True
        if self.lifted_once and not self.in_hand(self.object_name) and height < 0.5 * self.lift_height:
            self.dropped = True

    def _finished(self) -> bool:
        return self.held >= self.hold_time

    def metrics(self) -> dict:
        d = self.deformation[self.object_name]
        return {
            "success": bool(self.held >= min(1.0, self.hold_time)),
            "object": self.object_name,
            "lift_height_m": self.max_height,
            "held_s": self.held,
            "dropped": self.dropped,
            "deformed": d.deformed,
            "deformation_mm": 1000.0 * d.set,
            "peak_force_n": d.peak_force,
            "time_s": self.time,
        }

    def goal_pose(self) -> np.ndarray:
        return self.bound.pose9(self.data)


class GraspOperator(PhaseOperator):
    """Top wrap grasp of the scene's object, lift and hold."""

    def plan(self, scene: GraspScene, view: dict):
        if getattr(self, "_planned", False):
            return [Phase("carry_hold", 4.0, hand="hold", obj=scene.object_name)] if not self._held else None
        self._planned, self._held = True, False
        pos = np.asarray(view[f"{scene.object_name}_pos"])
        yaw = float(self.rng.uniform(-0.15, 0.15))
        lift = scene.lift_height * self.rng.uniform(1.1, 1.4)
        return pick_phases(scene.object_name, scene.obj, pos, yaw, lift)

    def setup(self, scene) -> None:
        super().setup(scene)
        self._planned = False


class GraspDemonstrator(GraspOperator):
    name = "demonstrator"


class GraspNovice(GraspOperator):
    name = "novice"


class GraspSkilled(GraspOperator):
    name = "skilled"


class FreeSpaceScene(HandObjectScene, Scene):
    """No object: random free motions of the hand and the wrist."""

    name = "free_space"
    hand_name = "leap"
    time_limit = 10.0

    def __init__(self, physics_hz: float = 600.0, noise: bool = True):
        self._build(physics_hz=physics_hz, noise=noise)

    def _add_objects(self, mjspec) -> list[PlacedObject]:
        return []

    def _place(self, rng: np.random.Generator) -> None:
        self.max_speed = 0.0

    def _update(self) -> None:
        self._check_finite()
        self.max_speed = max(self.max_speed, float(np.abs(self.hand.read().dq).max()))

    def metrics(self) -> dict:
        return {"success": True, "time_s": self.time, "max_joint_speed": self.max_speed}

    def goal_pose(self) -> np.ndarray:
        pos, quat = self.hand.wrist_pose()
        return pose9(pos, quat)


class FreeMotion(TaskOperator):
    """Random joint-space waypoints (between limits, biased to the grasp range) and wrist drift."""

    def setup(self, scene) -> None:
        self.spec = scene.hand.spec
        self.home = np.array(scene.wrist_start_pos)
        self._new_leg()

    def _new_leg(self) -> None:
        spec, rng = self.spec, self.rng
        lo, hi = spec.lower_array, spec.upper_array
        mid = 0.5 * (lo + hi)
        self.q_a = self.q_cmd.copy()
        self.q_b = np.clip(mid + (hi - lo) * rng.uniform(-0.35, 0.35, spec.n_joints), lo, hi)
        self.w_a = self.wrist_pos.copy()
        self.w_b = self.home + rng.uniform([-0.1, -0.1, -0.1], [0.1, 0.1, 0.05])
        self.leg_t, self.leg_T = 0.0, rng.uniform(0.6, 1.6) / self.p["speed"]

    def script(self, scene, view):
        self.leg_t += self.dt
        if self.leg_t > self.leg_T:
            self._new_leg()
        u = self.leg_t / self.leg_T
        return min_jerk(self.q_a, self.q_b, u), min_jerk(self.w_a, self.w_b, u), self.wrist_quat


class FreeDemonstrator(FreeMotion):
    name = "demonstrator"


class FreeNovice(FreeMotion):
    name = "novice"


class FreeSkilled(FreeMotion):
    name = "skilled"


GraspScene.OPERATORS = {"demonstrator": GraspDemonstrator, "novice": GraspNovice, "skilled": GraspSkilled}
FreeSpaceScene.OPERATORS = {"demonstrator": FreeDemonstrator, "novice": FreeNovice, "skilled": FreeSkilled}


class _PerScene(Operator):
    """Both scenes of this module share `OPERATORS`; pick the scene's own script at reset."""

    def reset(self, scene, seed: int) -> None:
        self.impl = type(scene).OPERATORS[self.name]()
        self.impl.reset(scene, seed)
        self.privileged = self.impl.privileged

    def act(self, scene):
        return self.impl.act(scene)


class Demonstrator(_PerScene):
    name = "demonstrator"
    privileged = True


class Novice(_PerScene):
    name = "novice"


class Skilled(_PerScene):
    name = "skilled"


OPERATORS = {"demonstrator": Demonstrator, "novice": Novice, "skilled": Skilled}
