"""One episode of a scene driven by an operator, optionally assisted and recorded.

Shared by `collect`, `eval` and the tests so that every consumer runs the
exact same tick: measure -> operator command -> assist -> `scene.step` (which
returns the q_sent the hand got) -> frame. A recorded frame pairs what the
tick measured before its command with what it sent (`crp.episode.make_frame`);
the studio records its takes of a scene with the same `measure_scene`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from crp.episode import RETARGETING, EpisodeMeta, Measurement, make_frame
from crp.recorder import Recorder, RecorderError
from hands.errors import CatStudioError
from scenes.base import Operator, Scene, SceneCommand


class RolloutError(CatStudioError):
    """A scene never reported done, or its hand is not simulated."""


def scene_goal(scene: Scene) -> np.ndarray | None:
    """(9,) the scene's task-level goal pose, or None for a task without one."""
    try:
        return np.asarray(scene.goal_pose(), dtype=np.float64)
    except NotImplementedError:
        return None


def measure_scene(scene: Scene) -> Measurement:
    """Everything a frame records as measured, now: the hand state, the wrist pose, the privileged
    fingertip forces (N), the goal pose (tasks with one), the scene's observation and the whole
    simulation state (for replay)."""
    sim = scene.hand.sim
    if sim is None:
        raise RolloutError(f"scene {scene.name}: its hand {scene.hand.spec.name} is not simulated")
    d = sim.data
    return Measurement(
        state=scene.hand.read(),
        wrist_pose=sim.wrist_pose(),
        fingertip_forces=np.asarray(sim.fingertip_forces(), dtype=np.float64),
        goal=scene_goal(scene),
        observation=scene.observation(),
        mj_state=(d.qpos.copy(), np.concatenate([d.mocap_pos, d.mocap_quat], axis=1)),
    )


def default_meta(scene: Scene, operator: Operator, assist, seed: int) -> EpisodeMeta:
    """The episode attributes of a rollout; `assist` None is plain retargeting."""
    return EpisodeMeta.for_hand(
        scene.hand.spec,
        task=scene.name,
        object=scene.object_name or "",
        operator=operator.name,
        seed=int(seed),
        assist_mode=RETARGETING if assist is None else assist.name,
        checkpoint="" if assist is None else str(assist.checkpoint or ""),
    )


def run_episode(
    scene: Scene,
    operator: Operator,
    assist=None,
    recorder: Recorder | None = None,
    seed: int = 0,
    meta: EpisodeMeta | None = None,
    name: str | None = None,
    max_time_factor: float = 1.5,
    frames: int | None = None,
) -> dict:
    """Reset everything with `seed`, run until `scene.done`, return the outcome.

    assist:   a `teleop.assist.Assist` ((HandState, q_cmd) -> q_ref, `reset()`, `name`,
              `checkpoint`), or None (plain retargeting). One that changes mode within the episode
              (`eval.rerun.SwitchingAssist`) has `frame_assist()`: the (mode, checkpoint) of its
              last call, recorded per frame.
    recorder: when given, the episode is recorded and stopped with keep=True and the metrics.
    frames:   run exactly this many ticks whatever `scene.done` says (a recorded command stream
              replayed: `eval.rerun`); None: until `scene.done`.
    Returns {"metrics", "success", "frames", "duration_s", "wall_s", "path"}.
    Raises RolloutError if the scene is not done after max_time_factor * time_limit.
    """
    scene.reset(seed)
    operator.reset(scene, seed)
    if assist is not None:
        assist.reset()
    dt = 1.0 / scene.hand.spec.control_hz
    max_frames = math.ceil(max_time_factor * scene.time_limit / dt) + 1 if frames is None else int(frames)
    path = None
    if recorder is not None:
        meta = meta or default_meta(scene, operator, assist, seed)
        path = recorder.start(meta, name=name)
        mode = (meta.assist_mode, meta.checkpoint)  # one mode for the whole rollout, stored per frame
        frame_assist = getattr(assist, "frame_assist", None)  # an assist that switches says per frame
    n_ticks, t0 = frames, time.perf_counter()
    frames = 0
    try:
        while (not scene.done) if n_ticks is None else frames < n_ticks:
            if frames >= max_frames:
                raise RolloutError(
                    f"scene {scene.name} not done after {frames} frames ({frames * dt:.1f} s, "
                    f"time_limit {scene.time_limit} s)"
                )
            # the privileged extras cost time: measured only when they are recorded, and the hand
            # state only read where the assist or the recorder takes it
            measured = measure_scene(scene) if recorder is not None else None
            if assist is not None:
                state = measured.state if measured is not None else scene.hand.read()
            cmd = operator.act(scene)
            if assist is not None:
                q_ref = assist(state, cmd.q_cmd, wrist=scene.hand.wrist_pose())
            else:  # a demonstrator may execute a perturbed command and keep q_cmd as the label
                q_ref = cmd.q_cmd if cmd.q_exec is None else cmd.q_exec
            q_sent = scene.step(
                SceneCommand(
                    q_ref=np.asarray(q_ref, dtype=np.float64),
                    wrist_pos=cmd.wrist_pos,
                    wrist_quat=cmd.wrist_quat,
                )
            )
            if recorder is not None:
                recorder.add_frame(
                    make_frame(
                        measured,
                        q_cmd=cmd.q_cmd,
                        q_sent=q_sent,
                        wrist_target=(cmd.wrist_pos, cmd.wrist_quat),
                        intent=cmd.intent,
                        assist=mode if frame_assist is None else frame_assist(),
                    )
                )
            frames += 1
    except BaseException:
        if recorder is not None and recorder.active is not None:
            try:
                recorder.stop(keep=False)
            except RecorderError:
                pass  # the recorder's own failure is already in recorder.error; re-raise the cause
        raise
    metrics = scene.metrics()
    if recorder is not None:
        recorder.stop(keep=True, metrics=metrics)
    return {
        "metrics": metrics,
        "success": metrics.get("success"),
        "frames": frames,
        "duration_s": frames * dt,
        "wall_s": time.perf_counter() - t0,
        "path": str(path) if path is not None else None,
    }


__all__ = ["RolloutError", "default_meta", "measure_scene", "run_episode", "scene_goal"]
