"""Re-run a recorded take in simulation under another assist mode, and compare the outcomes.

The take's operator command stream (q_cmd and the wrist target, frame by frame) is fed into the
take's sim scene (task, object and seed from its attributes) by `RecordedOperator`, through the
tick every rollout runs (`eval.rollout.run_episode`), under the assist asked for: one mode (and
checkpoint) for the whole take, or `AS_RECORDED`, the take's own per-frame modes. Only the assist
differs between the re-runs of one take, so their outcomes (peak fingertip force, deformed,
lifted) say what the assist did for the same operator. Each re-run is recorded as an episode next
to the take (`reruns/`), so it can be played back like the take.

Lead-in. A studio take starts wherever the operator pressed Record, in a scene that has run since
its last reset; a re-run starts from the scene's reset. When the take's first frame did not measure
the hand where the reset leaves it (the wrist more than `LEAD_IN_TOL_M` away, or a joint more than
`LEAD_IN_TOL_RAD`), a scripted lead-in under plain
retargeting goes there first: the wrist to `LEAD_IN_ABOVE_M` above the first wrist target and down
to it with the hand as reset, then the hand to the first command. Every re-run of one take has the
same lead-in; `lead_in_s` reports it, and the outcome covers it (the scene's metrics run from its
reset), while the peak fingertip force covers the take's frames only. An episode collected by
`collect` starts at the scene's reset, so it needs none and its re-run under its own mode
reproduces it.

A take of a real hand has no wrist target and no scene: its re-run runs in the sim scene the
caller names, with the wrist held at that scene's grasp pose (the studio's "Approach"), and says
it is a sim re-run of a real take. The studio's control loop also rate-limits each tick's target;
the re-run's tick (the evaluation's) does not, which the limits never bound in our measurements.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crp.episode import (
    ASSIST_MODES,
    CRP_CURRENT,
    CRP_NO_CURRENT,
    CURRENT_GUARD,
    RETARGETING,
    SIM_FINGERTIP_FORCES,
    Episode,
    EpisodeMeta,
    read_episode,
)
from hands.errors import CatStudioError
from scenes.base import Operator, OperatorCommand, Scene

AS_RECORDED = "as recorded"  # the take's own per-frame modes and checkpoints
LEAD_IN_TOL_M = 0.005
LEAD_IN_TOL_RAD = 0.05
LEAD_IN_ABOVE_M = 0.08
LEAD_IN_S = (1.0, 0.8, 0.5)  # wrist over the first target, down to it, hand to the first command
RERUN_DIR = "reruns"
# re-run file names: <take>__<slug>.h5 (the checkpoint is in the file's attributes)
MODE_SLUG = {
    AS_RECORDED: "as_recorded",
    RETARGETING: "retargeting",
    CRP_NO_CURRENT: "crp_no_current",
    CRP_CURRENT: "crp_current",
    CURRENT_GUARD: "current_guard",
}
# the outcome columns of a comparison, in this order where a scene reports them
OUTCOME_KEYS = (
    "success",
    "deformed",
    "n_deformed",
    "deformation_mm",
    "peak_force_n",
    "lift_height_m",
    "dropped",
    "n_stacked",
    "outcome",
    "slip_mm",
)


class RerunError(CatStudioError):
    """A take cannot be re-run (no sim scene, a hand the scene lacks, a checkpoint that is missing)."""


@dataclass(frozen=True)
class Method:
    """What assists a re-run: `mode` one of ASSIST_MODES or AS_RECORDED; `checkpoint` the file of a
    CRP mode ("" for a mode without one)."""

    mode: str
    checkpoint: str = ""

    def __post_init__(self) -> None:
        if self.mode != AS_RECORDED and self.mode not in ASSIST_MODES:
            raise RerunError(f"re-run mode {self.mode!r} is not one of {[AS_RECORDED, *ASSIST_MODES]}")
        if self.mode in (CRP_CURRENT, CRP_NO_CURRENT) and not self.checkpoint:
            raise RerunError(f"re-run mode {self.mode!r} needs a checkpoint")

    @property
    def label(self) -> str:
        if not self.checkpoint or self.mode == AS_RECORDED:
            return self.mode
        return f"{self.mode} ({Path(self.checkpoint).name})"


@dataclass(frozen=True)
class RerunResult:
    """One re-run (or, with `rerun` False, the take as recorded): its metrics, the peak fingertip
    force over the take's frames (N, sim ground truth), frames run, the lead-in and where it was
    recorded."""

    label: str
    metrics: dict
    peak_tip_force_n: float | None
    frames: int
    lead_in_frames: int = 0
    path: str | None = None
    rerun: bool = True
    control_hz: float = 30.0
    note: str = ""

    @property
    def lead_in_s(self) -> float:
        return self.lead_in_frames / self.control_hz

    def outcome(self) -> dict:
        """The comparison's columns: peak tip force, then `OUTCOME_KEYS` the metrics have."""
        out: dict = {"peak_tip_force_n": self.peak_tip_force_n}
        out.update({k: self.metrics[k] for k in OUTCOME_KEYS if k in self.metrics})
        return out


@dataclass
class RecordedOperator(Operator):
    """Plays a command stream back, one row per tick; after the last row it holds it.

    q_cmd (N, n) rad; wrist (N, 7) position (m) + quaternion (wxyz) of the wrist target."""

    q_cmd: np.ndarray
    wrist: np.ndarray
    name: str = "recorded"
    k: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.q_cmd = np.asarray(self.q_cmd, dtype=np.float64)
        self.wrist = np.asarray(self.wrist, dtype=np.float64)
        if len(self.q_cmd) == 0 or len(self.q_cmd) != len(self.wrist):
            raise RerunError(
                f"recorded stream: {len(self.q_cmd)} commands and {len(self.wrist)} wrist targets"
            )

    def reset(self, scene: Scene, seed: int) -> None:
        self.k = 0

    def act(self, scene: Scene) -> OperatorCommand:
        i = min(self.k, len(self.q_cmd) - 1)
        self.k += 1
        return OperatorCommand(
            q_cmd=self.q_cmd[i].copy(),
            wrist_pos=self.wrist[i, :3].copy(),
            wrist_quat=self.wrist[i, 3:].copy(),
        )


class SwitchingAssist:
    """Runs `assists[k]` from frame `starts[k]` on (starts ascending, the first 0); `pairs[k]` is
    its (mode, checkpoint) as frames record it. The next one is reset when it takes over."""

    def __init__(self, starts: Sequence[int], assists: Sequence, pairs: Sequence[tuple[str, str]]):
        if (
            not starts
            or starts[0] != 0
            or list(starts) != sorted(starts)
            or not len(starts) == len(assists) == len(pairs)
        ):
            raise RerunError(
                f"switching assist: segment starts {list(starts)} must ascend from 0, one per assist"
            )
        self.starts, self.assists, self.pairs = list(starts), list(assists), list(pairs)
        self.name = pairs[0][0]
        self.checkpoint = pairs[0][1] or None
        self.reset()

    def reset(self) -> None:
        self.k, self.seg = 0, 0
        self.assists[0].reset()

    def frame_assist(self) -> tuple[str, str]:
        """(mode, checkpoint) of the last call."""
        return self.pairs[self.seg]

    def __call__(self, state, q_cmd, wrist=None):
        nxt = self.seg + 1
        if nxt < len(self.starts) and self.k >= self.starts[nxt]:
            self.seg = nxt
            self.assists[nxt].reset()
        self.k += 1
        return self.assists[self.seg](state, q_cmd, wrist=wrist)


def build_assist(mode: str, checkpoint: str, spec, cache: dict | None = None):
    """The assist of `mode` for hand `spec`: Retargeting, the current guard, or a CRP mode loaded
    from `checkpoint` (a missing file is a RerunError naming it). `cache`: loaded ones by key."""
    from teleop.assist import Retargeting, load_crp_assist
    from teleop.current_guard import CURRENT_GUARD, CurrentGuard

    key = (mode, checkpoint)
    if cache is not None and key in cache:
        return cache[key]
    if mode == RETARGETING:
        assist = Retargeting()
    elif mode == CURRENT_GUARD:
        assist = CurrentGuard(spec, hz=spec.control_hz)
    else:
        if not Path(checkpoint).is_file():
            raise RerunError(f"checkpoint {checkpoint!r} of mode {mode!r} is not a file")
        assist = load_crp_assist(checkpoint, mode, spec, threads=None)
    if cache is not None:
        cache[key] = assist
    return assist


def _slerp_like(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    from scenes.operators import min_jerk

    if float(np.dot(a, b)) < 0:
        b = -b
    q = min_jerk(a, b, u)
    return q / np.linalg.norm(q)


def starts_at_reset(scene: Scene, q_meas: np.ndarray, wrist_meas: np.ndarray | None) -> bool:
    """The take's first frame measured the hand (q (n,), wrist position (3,) or None) where the
    scene's reset leaves it."""
    q = np.asarray(scene.hand.read().q, dtype=np.float64)
    if np.max(np.abs(q - q_meas)) > LEAD_IN_TOL_RAD:
        return False
    if wrist_meas is None:
        return True
    return bool(np.linalg.norm(scene.hand.sim.wrist_pose()[0] - wrist_meas) <= LEAD_IN_TOL_M)


def lead_in(scene: Scene, q0: np.ndarray, w0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scripted lead-in from the scene as reset to the first command q0 (n,), wrist target
    w0 (7,) (module docstring): (q_cmd (L, n), wrist (L, 7))."""
    from scenes.operators import min_jerk

    pos, quat = (np.asarray(x, dtype=np.float64) for x in scene.hand.sim.wrist_target())
    q = np.asarray(scene.hand.read().q, dtype=np.float64)
    hz = scene.hand.spec.control_hz
    above = w0[:3] + np.array([0.0, 0.0, LEAD_IN_ABOVE_M])
    legs = [  # (from wrist, to wrist, from q, to q, seconds)
        (np.r_[pos, quat], np.r_[above, w0[3:]], q, q, LEAD_IN_S[0]),
        (np.r_[above, w0[3:]], w0, q, q, LEAD_IN_S[1]),
        (w0, w0, q, q0, LEAD_IN_S[2]),
    ]
    qs, ws = [], []
    for wa, wb, qa, qb, seconds in legs:
        n = max(1, math.ceil(seconds * hz))
        for i in range(1, n + 1):
            u = i / n
            qs.append(min_jerk(qa, qb, u))
            ws.append(np.r_[min_jerk(wa[:3], wb[:3], u), _slerp_like(wa[3:], wb[3:], u)])
    return np.asarray(qs), np.asarray(ws)


def peak_tip_force(ep: Episode, start: int = 0) -> float | None:
    """N, the largest fingertip force of frames [start:] (None where the file has no forces)."""
    forces = ep.sim.get(SIM_FINGERTIP_FORCES)
    if forces is None or len(forces) <= start:
        return None
    return float(np.max(np.asarray(forces)[start:]))


def recorded_result(ep: Episode) -> RerunResult:
    """The take itself as a row of the comparison (its stored metrics)."""
    return RerunResult(
        label=f"recorded ({', '.join(dict.fromkeys(s.mode for s in ep.assist_segments()))})",
        metrics=dict(ep.meta.metrics),
        peak_tip_force_n=peak_tip_force(ep),
        frames=ep.n_frames,
        path=str(ep.path),
        rerun=False,
        control_hz=ep.meta.control_hz,
    )


class TakeRerun:
    """Re-runs of one take: load once, then `run(method)` per assist (each builds its scene fresh).

    path: the take (.h5); task / object: the sim scene for a take without one (a real hand's);
    out_dir: where re-runs are recorded (default `<take folder>/reruns`), None in `run(record=False)`.
    """

    def __init__(self, path: str | Path, task: str | None = None, object: str | None = None, out_dir=None):
        self.path = Path(path)
        self.ep = read_episode(self.path)
        meta = self.ep.meta
        self.task = task or meta.task
        if not self.task:
            raise RerunError(
                f"{self.path}: the take names no sim task (a real hand's take): pick a sim scene"
            )
        self.object = object if object is not None else (meta.object or None)
        self.sim_take = bool(meta.task) and self.ep.sim.get(SIM_FINGERTIP_FORCES) is not None
        self.out_dir = Path(out_dir) if out_dir is not None else self.path.parent / RERUN_DIR
        self._assists: dict = {}
        self._scene = None

    @property
    def note(self) -> str:
        if self.sim_take:
            return ""
        return f"sim re-run of a real-hand take in the {self.task} scene (wrist held at its grasp pose)"

    def scene(self):
        from scenes import make_scene, scene_kwargs

        if self._scene is None:
            meta = self.ep.meta
            try:
                self._scene = make_scene(
                    self.task, seed=meta.seed, **scene_kwargs(self.task, meta.hand, self.object)
                )
            except CatStudioError as exc:
                raise RerunError(
                    f"{self.path}: cannot build scene {self.task!r} for hand {meta.hand}: {exc}"
                ) from None
            spec = self._scene.hand.spec
            if tuple(spec.joint_names) != tuple(meta.joint_names):
                raise RerunError(
                    f"{self.path}: the take's joints {list(meta.joint_names)} are not scene {self.task!r}'s "
                    f"{list(spec.joint_names)}"
                )
        return self._scene

    def _stream(self, scene) -> tuple[np.ndarray, np.ndarray]:
        """The take's (q_cmd (T, n), wrist (T, 7)); a take without wrist targets holds the grasp pose."""
        q = self.ep.action
        if self.ep.wrist_target is not None and self.sim_take:
            return q, self.ep.wrist_target
        aid = scene.grasp_aid()
        if aid is None:
            raise RerunError(
                f"{self.path}: the take has no wrist targets and scene {self.task!r} no grasp pose"
            )
        pose = np.r_[aid.grasp[0], aid.grasp[1]]
        return q, np.tile(pose, (len(q), 1))

    def _assist(self, method: Method, lead: int, spec):
        segs = self.ep.assist_segments()
        if method.mode == AS_RECORDED:
            pairs = [(s.mode, s.checkpoint) for s in segs]
            starts = [lead + s.start for s in segs]
        else:
            pairs, starts = [(method.mode, method.checkpoint)], [lead]
        if lead:
            pairs, starts = [(RETARGETING, ""), *pairs], [0, *starts]
        assists = [build_assist(m, c, spec, self._assists) for m, c in pairs]
        return SwitchingAssist(starts, assists, pairs)

    def run(self, method: Method, record: bool = True) -> RerunResult:
        """Re-run the take under `method`; recorded into `out_dir` unless record=False."""
        from crp.recorder import Recorder
        from eval.rollout import run_episode

        scene = self.scene()
        seed = self.ep.meta.seed
        scene.reset(seed)
        q, wrist = self._stream(scene)
        wrist_meas = self.ep.wrist_pos[0] if self.ep.wrist_pos is not None and self.sim_take else None
        if starts_at_reset(scene, self.ep.qpos[0], wrist_meas):
            lq, lw = np.zeros((0, q.shape[1])), np.zeros((0, 7))
        else:
            lq, lw = lead_in(scene, q[0], wrist[0])
        lead = len(lq)
        operator = RecordedOperator(np.concatenate([lq, q]), np.concatenate([lw, wrist]))
        assist = self._assist(method, lead, scene.hand.spec)
        recorder = Recorder(self.out_dir) if record else None
        meta = EpisodeMeta.for_hand(
            scene.hand.spec,
            task=scene.name,
            object=scene.object_name or "",
            operator=f"re-run of {self.path.name}",
            seed=int(seed),
            assist_mode=assist.pairs[0][0],
            checkpoint=assist.pairs[0][1],
            note=f"re-run of {self.path.name} under {method.label}; lead-in {lead} frames",
        )
        name = f"{self.path.stem}__{MODE_SLUG.get(method.mode, 'rerun')}"
        try:
            out = run_episode(
                scene,
                operator,
                assist,
                recorder=recorder,
                seed=seed,
                meta=meta,
                name=name,
                frames=len(operator.q_cmd),
            )
            if recorder is not None:
                recorder.wait(60.0)
        finally:
            if recorder is not None:
                recorder.close()
        peak = None
        if out["path"] is not None:
            peak = peak_tip_force(read_episode(out["path"]), start=lead)
        return RerunResult(
            label=method.label,
            metrics=out["metrics"],
            peak_tip_force_n=peak,
            frames=out["frames"],
            lead_in_frames=lead,
            path=out["path"],
            control_hz=scene.hand.spec.control_hz,
            note=self.note,
        )

    def compare(self, methods: Sequence[Method], record: bool = True) -> list[RerunResult]:
        """The take as recorded, then one re-run per method."""
        return [recorded_result(self.ep), *(self.run(m, record=record) for m in methods)]


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}"
    if isinstance(value, list):
        return "/".join(_cell(v) for v in value)
    return str(value)


# column headers of the comparison, where the metric's own name would not say it
HEADERS = {
    "peak_tip_force_n": "peak fingertip N (any contact)",
    "peak_force_n": "peak N on object",
    "deformation_mm": "dent mm",
    "lift_height_m": "lifted m",
}


def comparison_table(results: Sequence[RerunResult]) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of a side-by-side comparison: one row per result, the outcome columns any has."""
    keys: list[str] = []
    for r in results:
        keys += [k for k in r.outcome() if k not in keys]
    header = ["run", *(HEADERS.get(k, k) for k in keys), "lead-in s"]
    rows = [
        [r.label, *(_cell(r.outcome().get(k)) for k in keys), f"{r.lead_in_s:.1f}" if r.rerun else "-"]
        for r in results
    ]
    return header, rows


def markdown_table(results: Sequence[RerunResult], by_outcome: bool = False) -> str:
    """The comparison as a markdown table: a row per run, or (by_outcome) a row per outcome and a
    column per run, which fits a narrow panel (the studio's Recordings panel)."""
    header, rows = comparison_table(results)
    if by_outcome:
        cols = ["recorded" if not r.rerun else f"re-run: {r.label}" for r in results]
        rows = [[name, *(row[i] for row in rows)] for i, name in enumerate(header) if i > 0]
        header = ["", *cols]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


__all__ = [
    "AS_RECORDED",
    "Method",
    "RecordedOperator",
    "RerunError",
    "RerunResult",
    "SwitchingAssist",
    "TakeRerun",
    "build_assist",
    "comparison_table",
    "lead_in",
    "markdown_table",
    "peak_tip_force",
    "recorded_result",
    "starts_at_reset",
]
