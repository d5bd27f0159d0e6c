"""Takes on disk for the studio's Recordings panel: list them, and play one back.

`list_takes` reads only the attributes of each episode file in a folder (and its `reruns/`), so a
folder of hundreds of takes lists in a moment; an unreadable file is listed with its reason,
never skipped silently.

`Playback` turns one episode into what the 3D view and the live plots draw, frame by frame: the
recorded q as the hand, q_cmd as the ghost, q_ref (the CRP a CRP mode sent) as the second ghost,
the fingertip markers from the recorded forces (sim) or currents, and the plot rows of the last
`WINDOW_S` seconds up to the playhead. A take recorded in the scene the studio shows (same task,
object and model size) is drawn whole from its `sim/mj_qpos` and `sim/mj_mocap` (objects, dents);
any other take of this hand is drawn hand-only, the wrist where it was measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.ui_plots import WINDOW_S
from app.ui_scene import SimSnapshot
from crp.episode import (
    CRP_CURRENT,
    CRP_NO_CURRENT,
    SIM_FINGERTIP_FORCES,
    SIM_MJ_MOCAP,
    SIM_MJ_QPOS,
    SIM_OBS_PREFIX,
    Episode,
    EpisodeMeta,
    read_meta,
)
from crp.errors import EpisodeError
from eval.rerun import RERUN_DIR


@dataclass(frozen=True)
class TakeRow:
    """One file of the list: its meta, or the reason it cannot be read (meta None)."""

    path: Path
    meta: EpisodeMeta | None
    error: str = ""

    @property
    def label(self) -> str:
        where = f"{RERUN_DIR}/" if self.path.parent.name == RERUN_DIR else ""
        return f"{where}{self.path.stem}"

    @property
    def is_rerun(self) -> bool:
        return self.path.parent.name == RERUN_DIR


def outcome_text(meta: EpisodeMeta) -> str:
    """success / failure / unmarked, and "deformed" where the scene said so."""
    m = meta.metrics
    text = {True: "success", False: "failure", None: "unmarked"}[meta.success]
    if m.get("deformed"):
        text += ", deformed"
    if m.get("dropped"):
        text += ", dropped"
    return text


def list_takes(folder: str | Path) -> list[TakeRow]:
    """The takes in `folder` and its `reruns/`, newest first (by the `created` attribute)."""
    folder = Path(folder)
    files = sorted(folder.glob("*.h5")) + sorted((folder / RERUN_DIR).glob("*.h5"))
    rows = []
    for path in files:
        try:
            rows.append(TakeRow(path, read_meta(path)))
        except EpisodeError as exc:
            rows.append(TakeRow(path, None, str(exc)))
    return sorted(rows, key=lambda r: (r.meta.created if r.meta else "", r.path.name), reverse=True)


def takes_markdown(rows: list[TakeRow], limit: int = 12) -> str:
    """A table of the newest `limit` takes: name, task/object, mode, outcome, length, date."""
    if not rows:
        return "No takes in this folder yet."
    lines = ["| take | task | mode | outcome | s | date |", "|---|---|---|---|---|---|"]
    for r in rows[:limit]:
        if r.meta is None:
            lines.append(f"| {r.label} | INVALID: {r.error} | | | | |")
            continue
        m = r.meta
        task = "/".join(x for x in (m.task, m.object) if x) or "(no scene)"
        modes = dict.fromkeys(x[0] for x in m.assist_table) or {m.assist_mode: None}
        seconds = m.metrics.get("duration_s", m.metrics.get("time_s"))
        length = f"{seconds:.1f}" if isinstance(seconds, (int, float)) else "-"
        lines.append(
            f"| {r.label} | {task} | {', '.join(modes)} | {outcome_text(m)} | {length} | {m.created[:16]} |"
        )
    if len(rows) > limit:
        lines.append(f"\n{len(rows) - limit} older takes not shown (pick them in the list).")
    return "\n".join(lines)


class Playback:
    """One episode as the view and the plots draw it (module docstring).

    ep: the episode; model: the studio's MjModel; qpos_idx (n,): the hand's qpos addresses;
    wrist_qadr: qpos address of the wrist's free joint (None: the model has none); sink: the
    studio's `FeelSink` (its row layout and press levels); full: draw the whole recorded scene
    (the caller checked it is the scene shown).
    """

    def __init__(self, ep: Episode, model, qpos_idx, wrist_qadr: int | None, sink, full: bool):
        self.ep = ep
        self.hz = float(ep.meta.control_hz)
        self.n = ep.n_frames
        if self.n == 0:
            raise EpisodeError(f"{ep.path}: no frames to play")
        self.full = bool(full and SIM_MJ_QPOS in ep.sim and SIM_MJ_MOCAP in ep.sim)
        if self.full:
            self.qpos = np.asarray(ep.sim[SIM_MJ_QPOS], dtype=np.float64)
            mocap = np.asarray(ep.sim[SIM_MJ_MOCAP], dtype=np.float64)
            self.mocap_pos, self.mocap_quat = mocap[..., :3], mocap[..., 3:]
        else:
            self.qpos = np.tile(np.asarray(model.qpos0, dtype=np.float64), (self.n, 1))
            self.qpos[:, np.asarray(qpos_idx)] = ep.qpos
            if wrist_qadr is not None and ep.wrist_pos is not None:
                self.qpos[:, wrist_qadr : wrist_qadr + 3] = ep.wrist_pos
                self.qpos[:, wrist_qadr + 3 : wrist_qadr + 7] = ep.wrist_quat
            self.mocap_pos = np.zeros((self.n, model.nmocap, 3))
            self.mocap_quat = np.tile([1.0, 0.0, 0.0, 0.0], (self.n, model.nmocap, 1))
        forces = ep.sim.get(SIM_FINGERTIP_FORCES)
        forces = None if forces is None else np.asarray(forces, dtype=np.float64)
        deform = ep.sim.get(f"{SIM_OBS_PREFIX}deformation")
        set_mm = np.zeros(self.n) if deform is None else 1e3 * np.asarray(deform).reshape(self.n, -1)[:, 0]
        contact = np.zeros(self.n) if forces is None else forces.sum(axis=1)
        t = np.arange(self.n) / self.hz
        self.rows = np.stack(
            [
                sink.row(
                    t[i],
                    ep.action[i],
                    ep.q_ref[i],
                    ep.qpos[i],
                    ep.current[i],
                    None if forces is None else forces[i],
                    set_mm[i],
                    contact[i],
                )  # fmt: skip
                for i in range(self.n)
            ]
        )
        self.levels = np.stack(
            [sink.press_levels(None if forces is None else forces[i], ep.current[i]) for i in range(self.n)]
        )
        modes = ep.mode_per_frame()
        self.crp = np.array([m in (CRP_CURRENT, CRP_NO_CURRENT) for m in modes])
        self.window = int(WINDOW_S * self.hz) + 1
        self.t = 0.0
        self.playing = False
        self.speed = 1.0
        self._last: float | None = None

    @property
    def duration(self) -> float:
        return self.n / self.hz

    @property
    def index(self) -> int:
        return min(self.n - 1, max(0, int(round(self.t * self.hz))))

    def play(self) -> None:
        if self.index >= self.n - 1:
            self.t = 0.0  # play again from the start
        self.playing, self._last = True, None

    def pause(self) -> None:
        self.playing, self._last = False, None

    def seek(self, t: float) -> None:
        self.t = float(np.clip(t, 0.0, (self.n - 1) / self.hz))

    def advance(self, now: float | None = None) -> None:
        """Move the playhead by the wall time since the last call while playing; stop at the end."""
        now = time.monotonic() if now is None else now
        if self.playing:
            if self._last is not None:
                self.seek(self.t + (now - self._last) * self.speed)
            self._last = now
            if self.index >= self.n - 1:
                self.pause()

    def snapshot(self) -> SimSnapshot:
        i = self.index
        ep = self.ep
        return SimSnapshot(
            self.qpos[i], self.mocap_pos[i], self.mocap_quat[i], ep.action[i], ep.q_ref[i], bool(self.crp[i])
        )

    def plot_rows(self) -> np.ndarray:
        """The rows of the last `WINDOW_S` s up to the playhead (at least two)."""
        i = max(self.index, 1)
        return self.rows[max(0, i + 1 - self.window) : i + 1]

    def status(self) -> str:
        i = self.index
        seg = next(s for s in self.ep.assist_segments() if s.start <= i < s.stop)
        state = "playing" if self.playing else "paused"
        return f"{state} · {self.t:.2f} / {self.duration:.2f} s · frame {i + 1}/{self.n} · {seg.mode}"


__all__ = ["Playback", "TakeRow", "list_takes", "outcome_text", "takes_markdown"]
