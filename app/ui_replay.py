"""The studio's Recordings panel: list the takes, play one back, re-run it under another mode.

- The list: the takes in the recording folder and its `reruns/` (task, object, modes, outcome,
  length, date), newest first (`app.playback.list_takes`).
- Playback: "Open take" loads one, then the 3D view and the live plots show it instead of the
  live hand (recorded q as the hand, q_cmd as the blue ghost, the q_ref sent as the orange one),
  with Play/Pause and a playhead slider; "Back to live" returns. Only the client in control may
  open a take (the view is shared by every page). In sim the hand keeps its last command while a
  take plays; on a real hand, opening a take engages the E-stop first, so nothing moves unseen.
- "Re-run in sim": the take's operator commands fed into its sim scene and seed under the mode
  chosen ("as recorded": the take's own), with the checkpoint selected in the Assist panel, in a
  separate process (`cat-studio rerun --json`, so the control loop keeps its CPU), then the take
  and the re-run side by side (peak force, deformed, lifted, ...). The re-run is recorded in
  `reruns/` and can be opened like a take. A real hand's take re-runs in the studio's own scene
  and says that it is a sim re-run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from app.playback import Playback, list_takes, takes_markdown
from app.ui_record import IDLE
from crp.episode import read_episode, read_meta
from eval.rerun import AS_RECORDED, RERUN_DIR
from teleop.assist import MODE_USES_CURRENT, MODES

NO_TAKE = "(no takes yet)"
RERUN_TIMEOUT_S = 600.0


def wrist_qadr(model) -> int | None:
    """qpos address of the wrist's free joint in `model` (hand-only playback), None if it has none."""
    from hands.mjcf import WRIST_JOINT

    try:
        return int(model.jnt_qposadr[model.joint(WRIST_JOINT).id])
    except KeyError:
        return None


class RerunJob:
    """One `cat-studio rerun --json` subprocess; `result` (its JSON) or `error` once it ends."""

    def __init__(self, args: list[str]):
        self.args = args
        self.started = time.monotonic()
        self.result: dict | None = None
        self.error: str | None = None
        self.done = threading.Event()
        self._proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        threading.Thread(target=self._wait, name="studio-rerun", daemon=True).start()

    def _wait(self) -> None:
        try:
            out, err = self._proc.communicate(timeout=RERUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, err = self._proc.communicate()
            err = f"no result after {RERUN_TIMEOUT_S:.0f} s\n{err}"
        if self._proc.returncode == 0:
            try:
                self.result = json.loads(out)
            except json.JSONDecodeError as exc:
                self.error = f"unreadable result ({exc})"
        else:
            lines = [x for x in (err or "").strip().splitlines() if x.strip()]
            self.error = lines[-1] if lines else f"exit {self._proc.returncode}"
        self.done.set()

    def cancel(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.started


class RecordingsPanel:
    """The Recordings folder of the panel; `ui` is the `app.ui.StudioUI` it belongs to.

    folder: () -> the recording folder now; scene: (task, object) of the studio's sim scene, or
    None for a real hand (then re-runs need a scene: `rerun_scene`); wrist_qadr: the model's wrist
    joint qpos address (hand-only playback), or None."""

    def __init__(self, ui, folder, scene, wrist_qadr, rerun_scene=None, order=None):
        self.ui = ui
        self.folder = folder
        self.scene = scene
        self.rerun_scene = rerun_scene or scene
        self.wrist_qadr = wrist_qadr
        self.active: Playback | None = None
        self.opened: Path | None = None
        self.job: RerunJob | None = None
        self._rows = []
        self._paths: dict[str, Path] = {}
        gui = ui.server.gui
        with gui.add_folder("Recordings", expand_by_default=False, order=order):
            self.table = gui.add_markdown("")
            self.take = gui.add_dropdown("Take", (NO_TAKE,))
            self.refresh_btn = gui.add_button("Refresh list", color="gray")
            self.refresh_btn.on_click(lambda e: self.refresh())
            self.open_btn = gui.add_button("Open take")
            self.open_btn.on_click(self._on_open)
            self.play_btn = gui.add_button("Play", disabled=True)
            self.play_btn.on_click(self._on_play)
            self.playhead = gui.add_slider("Playhead (s)", 0.0, 1.0, 0.05, 0.0, disabled=True)
            self.playhead.on_update(self._on_seek)
            self.back = gui.add_button("Back to live", color="green", visible=False)
            self.back.on_click(self._on_back)
            self.play_md = gui.add_markdown("")
            self.mode = gui.add_dropdown("Re-run under", (AS_RECORDED, *MODES), initial_value=MODES[2])
            self.rerun_btn = gui.add_button("Re-run in sim")
            self.rerun_btn.on_click(self._on_rerun)
            self.rerun_md = gui.add_markdown("")
        self.refresh()

    # --- the list ---------------------------------------------------------------------------
    def refresh(self, select: Path | None = None) -> None:
        self._rows = list_takes(self.folder())
        self.table.content = takes_markdown(self._rows)
        self._paths = {r.label: r.path for r in self._rows}
        options = tuple(self._paths) or (NO_TAKE,)
        self.take.options = options
        want = next((k for k, p in self._paths.items() if select is not None and p == select), None)
        if want is not None:
            self.take.value = want
        elif self.take.value not in options:
            self.take.value = options[0]

    def chosen(self) -> Path:
        path = self._paths.get(self.take.value)
        if path is None:
            raise RuntimeError("no take chosen: record one, or press Refresh list")
        return path

    # --- playback ---------------------------------------------------------------------------
    def _on_open(self, event) -> None:
        if not self.ui._controls(event):
            return
        try:
            self.open(self.chosen())
        except Exception as exc:
            self.play_md.content = f"**Cannot open:** {exc}"
            self.ui._warn(f"recordings: {exc}")

    def open(self, path: Path) -> Playback:
        """Load `path` and show it instead of the live hand (paused at its start)."""
        if self.ui.ctx.session.state != IDLE:
            raise RuntimeError("a take is being recorded (or waits for Keep / Discard): finish it first")
        ep = read_episode(path, hand=self.ui.spec.name)
        same = self.scene is not None and (ep.meta.task, ep.meta.object or None) == self.scene
        play = Playback(ep, self.ui.ctx.model, self.ui.ctx.qpos_idx, self.wrist_qadr, self.ui.feel, full=same)
        if self.ui.loop.hand.sim is None and not self.ui.loop.estop:
            self.ui.engage_estop("playback of a take on a real hand")
        self.active, self.opened = play, path
        self.ui.plots.source = play.plot_rows
        self.playhead.max = max(play.duration - 1.0 / play.hz, 0.05)
        self.playhead.value = 0.0
        self.playhead.disabled = False
        self.play_btn.disabled = False
        self.play_btn.label = "Play"
        self.back.visible = True
        drawn = "the whole scene" if play.full else "the hand only (another scene, or no sim state)"
        self.play_md.content = f"**PLAYBACK of {path.name}** ({drawn}); the live view is paused."
        return play

    def _on_play(self, event) -> None:
        if not self.ui._controls(event) or self.active is None:
            return
        if self.active.playing:
            self.active.pause()
        else:
            self.active.play()
        self.play_btn.label = "Pause" if self.active.playing else "Play"

    def _on_seek(self, event) -> None:
        if event.client_id is None or self.active is None or not self.ui._controls(event):
            return  # our own playhead updates, or a viewer
        self.active.pause()
        self.active.seek(float(event.target.value))
        self.play_btn.label = "Play"

    def _on_back(self, event) -> None:
        if self.ui._controls(event):
            self.close_playback()

    def close_playback(self) -> None:
        self.active = None
        self.ui.plots.source = None
        self.playhead.disabled = self.play_btn.disabled = True
        self.play_btn.label = "Play"
        self.back.visible = False
        self.play_md.content = ""

    def tick(self, now: float) -> None:
        """Refresh thread, every view update: move the playhead."""
        if self.active is not None:
            self.active.advance(now)

    def update(self) -> None:
        """Status rate: the playhead slider and line, a finished re-run."""
        play = self.active
        if play is not None:
            if play.playing:
                self.playhead.value = round(play.t, 2)
            elif self.play_btn.label == "Pause":
                self.play_btn.label = "Play"
            head = self.play_md.content.split("\n\n")[0]
            self.play_md.content = f"{head}\n\n{play.status()}"
        self._update_rerun()

    # --- re-run -----------------------------------------------------------------------------
    def rerun_args(self, path: Path, mode: str) -> list[str]:
        args = [sys.executable, "-m", "app.cli", "rerun", str(path), "--json", "--mode", mode]
        if mode in MODE_USES_CURRENT:
            args += ["--checkpoint", str(self.ui._checkpoint_path(mode))]
        if not read_meta(path).task:
            if self.rerun_scene is None:
                raise RuntimeError(
                    f"{path.name} is a real hand's take: start the studio on a sim scene to re-run it"
                )
            task, obj = self.rerun_scene
            args += ["--task", task] + (["--object", obj] if obj else [])
        return args

    def _on_rerun(self, event) -> None:
        if not self.ui._controls(event):
            return
        if self.job is not None and not self.job.done.is_set():
            self.rerun_md.content = "A re-run is still running."
            return
        try:
            path = self.chosen()
            self.job = RerunJob(self.rerun_args(path, self.mode.value))
        except Exception as exc:
            self.rerun_md.content = f"**Cannot re-run:** {exc}"
            return
        self._job_take = path
        self.rerun_btn.disabled = True
        self.rerun_md.content = f"Re-running {path.name} under {self.mode.value}..."

    def _update_rerun(self) -> None:
        job = self.job
        if job is None:
            return
        if not job.done.is_set():
            self.rerun_md.content = f"Re-running {self._job_take.name} in sim... {job.elapsed:.0f} s"
            return
        self.job = None
        self.rerun_btn.disabled = False
        if job.error is not None:
            self.rerun_md.content = f"**Re-run failed:** {job.error}"
            self.ui._warn(f"re-run of {self._job_take.name}: {job.error}")
            return
        res = job.result
        note = f"\n\n_{res['note']}_" if res.get("note") else ""
        lead = res["results"][-1].get("lead_in_s", 0.0)
        lead_txt = f" Lead-in {lead:.1f} s from the scene's reset to the take's first pose." if lead else ""
        table = res["table_by_outcome"]
        self.rerun_md.content = (
            f"**{self._job_take.name}: recorded vs re-run** (sim ground truth){note}\n\n{table}\n\n"
            f"Re-run saved in {RERUN_DIR}/: open it above to play it.{lead_txt}"
        )
        rerun_path = res["results"][-1].get("path")
        self.refresh(select=Path(rerun_path) if rerun_path else None)

    def close(self) -> None:
        if self.job is not None:
            self.job.cancel()


__all__ = ["RecordingsPanel", "RerunJob", "wrist_qadr"]
