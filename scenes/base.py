"""The contracts every task scene and scripted operator follows.

A scene owns one `SimHand` (with the objects of its task in the same MuJoCo
model) and advances one control period per `step`. Its metrics come from
simulation state only, never from what an operator intended.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneCommand:
    """What goes to the hardware this tick.

    q_ref:      (n,) rad, hand joint target actually sent (the CRP when assisted)
    wrist_pos:  (3,) m, wrist target in the world frame
    wrist_quat: (4,) wxyz, wrist target orientation
    """

    q_ref: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray


@dataclass(frozen=True)
class GraspAid:
    """What the studio's Task panel drives in a grasp scene (`Scene.grasp_aid`): the grasp slider's
    hand poses and the wrist waypoints of the demonstrators' top grasp of the object as it stands.

    open / closed: (n,) rad, the grasp slider at 0 and at 1 (the demonstrators' pinch synergy);
    above / grasp: (pos (3,) m, quat (4,) wxyz) wrist poses over the object and at the grasp;
    lift_m: m, how far "Lift" raises the wrist from the grasp pose.
    """

    open: np.ndarray
    closed: np.ndarray
    above: tuple[np.ndarray, np.ndarray]
    grasp: tuple[np.ndarray, np.ndarray]
    lift_m: float


@dataclass(frozen=True)
class OperatorCommand:
    """What the (scripted or human) operator asks for this tick: `q_cmd` is the CRP label.

    intent: (n,) rad, the operator's own uncorrected command where a demonstrator records one apart
    from q_cmd (scenes.corrective, recipe "split"); None: the intent is q_cmd itself.
    q_exec: (n,) rad, what an unassisted rollout sends the hand instead of q_cmd, where a demonstrator
    perturbs its own execution and keeps q_cmd as the label (scenes.corrective, recipe "push");
    None: q_cmd is sent. An assist, when one runs, maps q_cmd and q_exec is not used.
    """

    q_cmd: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    intent: np.ndarray | None = None
    q_exec: np.ndarray | None = None


class Scene(abc.ABC):
    """One task in simulation. Subclasses set `name`, `hand_name`, `time_limit` (s)."""

    name: str
    hand_name: str
    time_limit: float
    object_name: str | None = None

    @abc.abstractmethod
    def reset(self, seed: int) -> None:
        """Rebuild the initial state for this seed (deterministic)."""

    @abc.abstractmethod
    def step(self, cmd: SceneCommand) -> np.ndarray:
        """Send `cmd` and advance one control period; returns q_sent (n,) rad, the hand target
        actually sent (`Hand.command`'s return: cmd.q_ref clipped to the joint limits)."""

    @property
    @abc.abstractmethod
    def done(self) -> bool:
        """True once the task succeeded, failed for good, or ran past `time_limit`."""

    @abc.abstractmethod
    def metrics(self) -> dict:
        """Task metrics from simulation state (JSON-serialisable)."""

    @abc.abstractmethod
    def observation(self) -> dict:
        """What a person watching could see: object poses, deformation, hand state."""

    def ground_truth(self) -> dict[str, dict[str, float | bool]]:
        """Simulation ground truth, for display only (the studio's readout, Rerun; never a model's
        input nor an operator's): {object: {"force_n": hand contact force now (N), "set_mm":
        permanent set (mm), "deformed": bool, optionally "peak_force_n" (N, largest since reset),
        "deforming" (bool, above its yield force now), "lift_mm", "dropped"}}. Empty for a scene
        without objects."""
        return {}

    def grasp_aid(self) -> GraspAid | None:
        """The studio's approach / grasp / lift helpers for this scene (GraspAid), None if it has none."""
        return None

    def goal_pose(self) -> np.ndarray:
        """(9,) task-level goal / object pose: position + 6D rotation (policy tasks)."""
        raise NotImplementedError(f"scene {self.name} has no task-level goal pose")


class Operator(abc.ABC):
    """A scripted operator: produces the command stream at the control rate.

    `privileged` operators (the demonstrator) may read sim-only data such as
    contact forces, standing in for a person's visual judgement; evaluation
    operators (novice, skilled) must not.
    """

    name: str
    privileged: bool = False

    @abc.abstractmethod
    def reset(self, scene: Scene, seed: int) -> None: ...

    @abc.abstractmethod
    def act(self, scene: Scene) -> OperatorCommand: ...
