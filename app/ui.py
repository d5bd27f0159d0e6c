"""The studio's viser GUI: inputs, the Assist control, recording, retraining, status, control hand-over.

Rules (STYLE.md, viser): a callback only records the operator's wish into the
loop (`set_command`, `set_mode`, ...); the control loop owns the hand. A
callback's errors become visible warnings. Several browsers may watch: one
holds control, the others' input is ignored and their widgets reverted.
Callbacks with no client (our own programmatic updates) are ignored.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from app.feel import INTACT, ObjectWatch, latency_summary
from app.loop import ControlLoop, TickRecord
from app.security import OutsideRootError, inside_root
from app.ui_control import ControlPanel, Handoff
from app.ui_help import LEGEND, shortcuts_html
from app.ui_plots import FeelSink, LivePlots
from app.ui_record import IDLE, RECORDING, STOPPED, RecordingSession
from app.ui_replay import RecordingsPanel, wrist_qadr
from app.ui_retrain import RetrainPanel
from app.ui_scene import SceneView, SimSnapshot
from app.ui_wrist import WristFields
from crp.errors import EpisodeError
from hands.mjcf import WRIST_BODY
from hands.spec import HandSpec
from scenes.operators import min_jerk
from teleop.assist import MODE_USES_CURRENT, MODES, RETARGETING, load_crp_assist

NO_CHECKPOINT = "(none found)"
WRIST_TYPED_MOVE_S = 0.8  # s, the wrist's move to a typed pose (minimum jerk)
# s after engaging the E-stop during which its button does not release it: the E-STOP key (Esc) and
# a double click can reach the button again before its label reads "Release E-stop"
ESTOP_RELEASE_GUARD_S = 1.0
OUTCOMES = ("unmarked", "success", "failure")


@dataclass
class UIContext:
    """What the GUI shows and drives besides the loop."""

    spec: HandSpec
    backend: str
    model: object  # mujoco.MjModel for the 3D view
    qpos_idx: np.ndarray
    session: RecordingSession
    model_source: str = "builtin"  # where that model's hand comes from (hands.models.SOURCES)
    checkpoints: dict[str, list[Path]] = field(default_factory=dict)  # CRP mode -> candidates
    rerun_url: str | None = None
    telemetry: object | None = None
    retrain: object | None = None  # app.retrain.RetrainManager
    ik: object | None = None  # teleop.retarget.FingertipIK
    palm_body: int | None = None
    site_ids: np.ndarray | None = None
    wrist_target: tuple[np.ndarray, np.ndarray] | None = None
    view_hz: float = 30.0
    live_plots: bool = True  # the plots start on
    recordings_root: Path | None = None  # the browser's output folder stays inside (None: session.out_dir)
    token_check: object | None = None  # typed text -> bool (Access.token_matches); None: no token
    access_summary: object | None = None  # () -> str: what the sockets require and expose (status panel)
    keypoints: object | None = None  # teleop.keypoint_server.KeypointServer, when streaming
    grasp_aid: object | None = None  # () -> scenes.base.GraspAid in a grasp scene (the Task panel)
    seed: int = 0  # the scene's seed at start ("Reset scene" puts it back as that seed has it)
    scene_id: tuple[str, str | None] | None = None  # (task, object) of the sim scene shown, or None
    replay: Path | None = None  # a take to open in the Recordings panel at start (`cat-studio replay`)


def camera_pose(hand: np.ndarray, objects: np.ndarray | None, wrist_axes: np.ndarray):
    """(look_at (3,), position (3,)) m, world: the first view of the hand and what it will touch.

    hand, objects: centres (3,) m of the hand's bodies and of the scene's objects (None: none);
    wrist_axes (3, 3): the wrist frame's axes as columns (x along the fingers, y toward the index
    side of a right hand). The camera looks at the point halfway between hand and objects, from
    the side of the fingers' closing plane away from the LEAP thumb (wrist -y, a little ahead of
    the fingers) and slightly above, far enough back to hold both.
    """
    look_at = hand if objects is None else 0.5 * (hand + objects)
    span = 0.0 if objects is None else float(np.linalg.norm(hand - objects))

    def horizontal(v):
        v = np.array([v[0], v[1], 0.0])
        n = np.linalg.norm(v)
        return v / n if n > 1e-6 else None

    side = horizontal(-wrist_axes[:, 1])
    ahead = horizontal(wrist_axes[:, 0])
    if side is None:  # the fingers' closing plane lies flat: look along the fingers instead
        side, ahead = ahead if ahead is not None else np.array([0.0, -1.0, 0.0]), np.zeros(3)
    elif ahead is None:
        ahead = np.zeros(3)
    view = side + 0.35 * ahead + np.array([0.0, 0.0, 0.45])
    return look_at, look_at + (0.35 + 0.6 * span) * view / np.linalg.norm(view)


class SnapshotSink:
    """Tick sink (loop thread): copies the sim state the view needs; the UI thread draws it."""

    stage = "ui"

    def __init__(self, hand, model, qpos_idx):
        self.hand = hand
        self.data = None if hand.sim is None else hand.sim.data  # sim: the live MjData; real: state.q
        self.qpos0 = model.qpos0.copy()
        self.mocap_pos = np.zeros((model.nmocap, 3))
        self.mocap_quat = np.tile([1.0, 0, 0, 0], (model.nmocap, 1))
        self.qpos_idx = qpos_idx
        self.latest: SimSnapshot | None = None

    def __call__(self, record: TickRecord) -> None:
        if self.data is not None:
            qpos, mpos, mquat = self.data.qpos.copy(), self.data.mocap_pos.copy(), self.data.mocap_quat.copy()
        else:
            qpos = self.qpos0.copy()
            qpos[self.qpos_idx] = record.state.q
            mpos, mquat = self.mocap_pos, self.mocap_quat
        self.latest = SimSnapshot(
            qpos, mpos, mquat, record.q_cmd, record.q_ref, record.mode in MODE_USES_CURRENT
        )


LINK_COUNTERS = (
    "timeouts",
    "crc_errors",
    "retries",
    "late_packets",
    "stale_joints",
    "stale_reads",
    "watchdog_trips",
    "motor_retries",
    "motor_recoveries",
    "hardware_errors",
)


def link_summary(stats: dict | None) -> str:
    """A real backend's communication counters ("timeouts 3 · crc_errors 1"), or "" for the sim."""
    if not stats:
        return ""
    return " · ".join(f"{k.replace('_', ' ')} {stats[k]}" for k in LINK_COUNTERS if k in stats)


def keypoint_summary(server, loop_stats) -> str:
    """The keypoint stream's counters and input-to-command latency for the status panel, or ""."""
    if server is None:
        return ""
    s = server.stats()
    parts = [f"sender {s.sender}" if s.sender else "no sender"]
    parts += [f"accepted {s.accepted}", f"superseded {s.superseded}", f"malformed {s.malformed}"]
    parts.append(f"dropped {loop_stats.stream_dropped} stale + {s.dropped} at flood cut-offs")
    if s.refused or s.floods:
        parts.append(f"refused {s.refused} · cut off for flooding {s.floods}")
    if loop_stats.stream_latency_ms is not None:
        parts.append(
            f"latency {loop_stats.stream_latency_ms:.0f} ms (p99 {loop_stats.stream_latency_p99_ms:.0f})"
        )
    if server.error:
        parts.append(f"**{server.error}**")
    return " · ".join(parts)


GROUND_TRUTH_TITLE = "Simulation ground truth"


def ground_truth_summary(record, spec: HandSpec, states: dict[str, tuple[str, str]] | None = None) -> str:
    """The sim-only readout: fingertip contact forces and each object's state, from a tick record
    (`forces`, `objects`), as markdown; "" on a real hand. Display only: no model and no operator
    sees these. states: {object: (state, motion)} from `app.feel.ObjectWatch` (FeelSink.object_states);
    an object not in it reads DEFORMED or intact from its own flag."""
    if record is None or (record.forces is None and not record.objects):
        return ""
    lines = [f"**{GROUND_TRUTH_TITLE}** (not seen by any model)"]
    if record.forces is not None:
        tips = " · ".join(f"{finger} {f:.2f}" for (finger, _), f in zip(spec.fingers, record.forces))
        lines.append(f"Fingertip force (N): {tips}")
    for name, o in (record.objects or {}).items():
        state, motion = (states or {}).get(name) or (ObjectWatch.state(o), "")
        text = f"**{state}**" if state != INTACT else state
        text += f" ({o['set_mm']:.1f} mm set) · contact {o['force_n']:.2f} N"
        if "lift_mm" in o:
            text += f" · height {o['lift_mm']:.0f} mm"
        if "peak_force_n" in o:
            text += f" · peak {o['peak_force_n']:.2f} N"
        if motion:
            text += f" · **{motion}**"
        lines.append(f"{name}: {text}")
    return "\n\n".join(lines)


OVERRIDE_TITLE = "ASSIST OVERRIDING YOUR COMMAND"


def override_summary(feel: FeelSink) -> tuple[str, str]:
    """(per-finger q_ref - q_cmd line, the fingers overridden past the hold time or "")."""
    w = feel.overrides
    per = " · ".join(f"{n} {d:+.2f}" for n, d in zip(w.names, w.delta))
    line = f"**Assist vs command** (q_ref - q_cmd, rad, + = more closed than commanded): {per}"
    active = w.active()
    if not active:
        return line, ""
    return line, ", ".join(f"{o.finger} {o.delta_rad:+.2f} rad for {o.seconds:.1f} s" for o in active)


def latency_line(samples: dict[str, np.ndarray]) -> str:
    """Input-to-command latency (arrival -> command sent) per input, or "" before any."""
    parts = []
    for key, label in (("ui", "sliders / drags"), ("stream", "keypoints")):
        text = latency_summary(samples.get(key, np.zeros(0)))
        if text:
            parts.append(f"{label} {text}")
    return f"**Input → command:** {' · '.join(parts)}" if parts else ""


class StudioUI:
    """Builds the GUI on `server` and keeps the view and the status up to date."""

    def __init__(self, server, loop: ControlLoop, ctx: UIContext, snapshots: SnapshotSink):
        self.server = server
        self.loop = loop
        self.ctx = ctx
        self.spec = ctx.spec
        self.snapshots = snapshots
        self.handoff = Handoff(self._log_control, token_check=ctx.token_check)
        self.control = ControlPanel(self.handoff)
        self.recordings_root = Path(ctx.recordings_root or ctx.session.out_dir).resolve()
        self._stop = threading.Event()
        self._estop_at = -float("inf")  # monotonic s when the E-stop button last engaged it
        self._dragging = False
        # Value callbacks run here, one at a time and in arrival order, with the value the client
        # sent (captured on viser's event loop before the refresh thread can overwrite the handle).
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="studio-ui-cb")
        self._shown_mode = loop.mode
        self._arrival: float | None = None  # the value callback running now: its message's arrival
        self._loading: tuple[str, str, float] | None = None  # (mode, checkpoint, since) while one loads
        self._load_lock = threading.Lock()
        self._override_warned = False
        self.scene_seed = int(ctx.seed)  # the seed of the scene's last reset ("Reset scene, new seed" adds 1)
        # what the hand feels (plots, override and object watches, fingertip markers): a cheap sink
        self.feel = FeelSink(self.spec, loop.cfg.hz, sim=loop.hand.sim is not None)
        loop.sinks.append(self.feel)
        self.view = SceneView(server, ctx.model, ctx.qpos_idx)
        if ctx.site_ids is not None:
            self.view.add_tip_markers(ctx.site_ids)
        self._aim_camera()
        self._build()
        if ctx.replay is not None:  # `cat-studio replay`: the take opens, paused at its start
            try:
                self.recordings.open(Path(ctx.replay))
            except Exception as exc:
                self._warn(f"replay of {ctx.replay}: {exc}")
        server.on_client_connect(self.control.connect)
        server.on_client_disconnect(self.control.disconnect)
        self._thread = threading.Thread(target=self._refresh, name="studio-ui", daemon=True)
        self._thread.start()

    def _aim_camera(self) -> None:
        """Start the view on the hand and the scene's objects (the default camera sits metres away)."""
        snap = self.snapshots.latest
        if snap is None or not self.view.hand:
            return
        hand, objects = self.view.focus(snap)
        wrist = mujoco.mj_name2id(self.ctx.model, mujoco.mjtObj.mjOBJ_BODY, WRIST_BODY)  # the wrist frame
        axes = self.view.body_frame(snap, wrist if wrist >= 0 else self.view.hand[0])[1]
        look_at, position = camera_pose(hand, objects, axes)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.position = tuple(position)

    # --- control hand-over (app/ui_control.py) ----------------------------------------------
    @property
    def controller(self) -> int | None:
        """The client holding control, or None."""
        return self.handoff.controller

    def _controls(self, event) -> bool:
        """True if the event comes from the client holding control."""
        return self.handoff.controls(event.client_id)

    def _log_control(self, text: str) -> None:
        self.loop.log_event(text)  # telemetry's event log
        print(text, flush=True)  # and the terminal that started the studio

    # --- building the panel --------------------------------------------------------------
    def _build(self) -> None:
        gui, spec = self.server.gui, self.spec
        self.estop = gui.add_button("E-STOP", color="red", order=-98)
        self.estop.on_click(self._on_estop)
        # shown while the hand is lost (the loop holds); only the controller may press it
        self.reconnect = gui.add_button("Reconnect hand", color="orange", visible=False, order=-97.5)
        self.reconnect.on_click(self._on_reconnect)
        self.status = gui.add_markdown("starting...", order=-97)
        # sim only: what the simulation knows and no model sees (contact forces, deformation)
        self.truth = gui.add_markdown("", order=-96.5, visible=self.loop.hand.sim is not None)
        self.override = gui.add_markdown("", order=-96.4)
        with gui.add_folder("Assist"):
            self.assist = gui.add_dropdown("Assist", MODES, initial_value=RETARGETING)
            self._on_value(self.assist, self._on_assist)
            # shown while a checkpoint loads (seconds: torch, the model, its first call)
            self.loading_bar = gui.add_progress_bar(100.0, animated=True, visible=False)
            self.loading_md = gui.add_markdown("", visible=False)
            self.ckpt: dict[str, object] = {}
            self._ckpt_paths: dict[str, dict[str, Path]] = {}  # mode -> shown name -> file
            for mode in MODE_USES_CURRENT:
                paths = {p.name: Path(p) for p in self.ctx.checkpoints.get(mode, [])}
                self._ckpt_paths[mode] = paths
                names = list(paths)
                dd = gui.add_dropdown(
                    f"{mode} checkpoint", names or [NO_CHECKPOINT], disabled=not names, initial_value=None
                )
                dd.on_update(lambda e, m=mode: self._on_checkpoint(e, m))
                self.ckpt[mode] = dd
            reasons = [
                f"*{m}: no checkpoint for {spec.name} found; the option is off.*"
                for m in MODE_USES_CURRENT
                if not self.ctx.checkpoints.get(m)
            ]
            self.assist_note = gui.add_markdown("\n\n".join(reasons))
        # right under the Assist control: what the assist does to the command, and what the hand feels
        self.plots = LivePlots(gui, self.feel, spec, refresh_hz=self.ctx.view_hz)
        self.plots.set_on(self.ctx.live_plots)
        with gui.add_folder("Legend and shortcuts", expand_by_default=False):
            self.legend = gui.add_html(f'<div style="font-size:0.85em">{LEGEND}</div>')
            self.shortcuts = gui.add_html(shortcuts_html())
        with gui.add_folder("Recording"):
            self.record = gui.add_button("Record", icon=None)
            self.record.on_click(self._on_record)
            self.outcome = gui.add_dropdown("Outcome", OUTCOMES, initial_value="unmarked")
            self.outcome.on_update(self._revert_if_viewer(lambda: None, self.outcome, lambda: self._outcome))
            self._outcome = "unmarked"
            # stored in the take's file at Keep (attributes `tags`, `note`); kept for the next take
            self.tags = gui.add_text("Tags", initial_value="", hint="comma-separated, e.g. slip, retry")
            self.note = gui.add_text("Note", initial_value="", multiline=True, hint="what happened")
            self.keep = gui.add_button("Keep", color="green", visible=False)
            self.keep.on_click(lambda e: self._on_finish(e, True))
            self.discard = gui.add_button("Discard", color="gray", visible=False)
            self.discard.on_click(lambda e: self._on_finish(e, False))
            self.out_dir = gui.add_text(
                "Output folder",
                initial_value=str(self.ctx.session.out_dir),
                hint=f"a folder inside {self.recordings_root}",
            )
            self.out_dir.on_update(self._on_out_dir)
            self.episodes = gui.add_markdown("Episodes kept: 0")
            # the takes a crash left in the output folder: recover or discard them (app.recover_cmd)
            self.unfinished = gui.add_markdown("", visible=False)
            self.unfinished_recover = gui.add_button("Recover unfinished takes", visible=False)
            self.unfinished_recover.on_click(lambda e: self._on_unfinished(e, discard=False))
            self.unfinished_discard = gui.add_button("Discard unfinished takes", color="red", visible=False)
            self.unfinished_discard.on_click(lambda e: self._on_unfinished(e, discard=True))
            self._show_unfinished()
        self.recordings = RecordingsPanel(
            self, lambda: self.ctx.session.out_dir, self.ctx.scene_id, wrist_qadr(self.ctx.model)
        )
        with gui.add_folder("Retrain", expand_by_default=False):  # app/ui_retrain.py
            self.retrain = RetrainPanel(
                gui,
                self.ctx.retrain,
                lambda: list(self.ctx.session.kept),
                self._controls,
                self._warn,
                self._on_use_retrained,
            )
        self._grasp_poses = (np.asarray(spec.open_pose), np.asarray(spec.closed_pose))
        aid = self.ctx.grasp_aid() if self.ctx.grasp_aid is not None else None
        if aid is not None:
            self._grasp_poses = (np.asarray(aid.open), np.asarray(aid.closed))  # the demos' pinch
        self.wrist_fields = None
        if self.ctx.wrist_target is not None:  # a simulated hand on its arm
            with gui.add_folder("Task"):
                help_lines = []
                if aid is not None:
                    self.approach = gui.add_button("Approach object")
                    self.approach.on_click(lambda e: self._on_task(e, "approach"))
                    self.lift = gui.add_button("Lift")
                    self.lift.on_click(lambda e: self._on_task(e, "lift"))
                    help_lines.append(
                        "Approach opens the hand to the grasp's pre-shape and moves the wrist over the "
                        "object and down to the grasp pose; close with the grasp slider (the "
                        f"demonstrators' pinch); Lift raises the wrist {100 * aid.lift_m:.0f} cm."
                    )
                self.start_pose = gui.add_button("Start pose", color="gray")
                self.start_pose.on_click(lambda e: self._on_task(e, "start"))
                help_lines.append(
                    "Start pose moves the wrist back to where the scene (and its scripted operators) start."
                )
                if self.loop.scene is not None:
                    self.reset_scene = gui.add_button("Reset scene", color="gray")
                    self.reset_scene.on_click(lambda e: self._on_task(e, "reset"))
                    self.reset_new = gui.add_button("Reset scene, new seed", color="gray")
                    self.reset_new.on_click(lambda e: self._on_task(e, "reset_new"))
                    help_lines.append(
                        "Reset scene puts the objects and the hand back as the scene's seed has them; "
                        "with a new seed, the next seed's scene (object placement, noise)."
                    )
                self.wrist_fields = WristFields(gui, self.ctx.wrist_target, self._on_wrist_typed)
                gui.add_markdown(" ".join(help_lines))
        with gui.add_folder("Joints"):
            q0 = self.loop.q_cmd
            self.grasp = gui.add_slider("grasp", 0.0, 1.0, 0.01, 0.0)
            self._on_value(self.grasp, self._on_grasp)
            self.sliders = []
            for finger, idx in spec.fingers:
                with gui.add_folder(finger):
                    for j in idx:
                        s = gui.add_slider(
                            spec.joint_names[j],
                            float(spec.lower[j]),
                            float(spec.upper[j]),
                            0.01,
                            float(q0[j]),
                        )
                        self._on_value(s, lambda e, v, j=j: self._on_slider(e, v, j))
                        self.sliders.append((j, s))
        if self.ctx.telemetry is not None or self.ctx.rerun_url:
            link = f"[Open the Rerun viewer]({self.ctx.rerun_url})" if self.ctx.rerun_url else "Rerun: on"
            gui.add_markdown(link)
        self._build_targets()

    def _build_targets(self) -> None:
        self.tips = []
        snap = self.snapshots.latest
        if self.ctx.ik is not None and self.ctx.site_ids is not None and snap is not None:
            tips = self.view.site_positions(snap, self.ctx.site_ids, snap.q_cmd)
            for i in range(len(self.ctx.site_ids)):
                tc = self.server.scene.add_transform_controls(
                    f"/targets/tip{i}",
                    scale=0.045,
                    line_width=4.0,
                    disable_rotations=True,
                    position=tips[i],
                    depth_test=False,
                )
                tc.on_update(lambda e, i=i: self._on_tip(e, i))
                self.tips.append(tc)
        self.wrist_gizmo = None
        if self.ctx.wrist_target is not None:
            pos, quat = self.ctx.wrist_target
            self.wrist_gizmo = self.server.scene.add_transform_controls(
                "/targets/wrist", scale=0.16, line_width=5.0, position=pos, wxyz=quat, depth_test=False
            )
            self._wrist_pose = (np.asarray(pos), np.asarray(quat))
            self.wrist_gizmo.on_update(self._on_wrist)

    # --- callbacks (viser's thread pool): record the wish, nothing more ----------------------
    def _on_value(self, handle, fn) -> None:
        """Call `fn(event, value)` on update, `value` being what the client sent."""

        async def cb(event) -> None:
            value, arrival = event.target.value, self.loop.clock()

            def run() -> None:
                self._arrival = arrival  # only this executor's one thread reads it
                fn(event, value)

            fut = asyncio.get_running_loop().run_in_executor(self._executor, run)
            fut.add_done_callback(self._report)

        handle.on_update(cb)

    def _report(self, fut) -> None:
        exc = fut.exception()
        if exc is not None:
            self._warn(f"UI callback failed: {type(exc).__name__}: {exc}")

    def _warn(self, text: str) -> None:
        self.loop.warn(text)

    def _revert_if_viewer(self, apply, handle, value_fn):
        def cb(event) -> None:
            if event.client_id is None:
                return
            if not self._controls(event):
                handle.value = value_fn()
                return
            self._outcome = handle.value
            apply()

        return cb

    def _on_slider(self, event, value, j: int) -> None:
        if event.client_id is None:
            return
        if not self._controls(event):
            event.target.value = float(self.loop.q_cmd[j])
            return
        q = self.loop.q_cmd
        q[j] = float(value)
        self.loop.set_command(q, source="ui", arrival=self._arrival)

    def _on_grasp(self, event, value) -> None:
        if event.client_id is None:
            return
        if not self._controls(event):
            event.target.value = self._grasp_value
            return
        g = float(value)
        self._grasp_value = g
        lo, hi = self._grasp_poses
        q = lo + g * (hi - lo)
        self.loop.set_command(q, source="ui", arrival=self._arrival)
        self._sync_sliders(q)

    _grasp_value = 0.0

    def _sync_sliders(self, q: np.ndarray) -> None:
        for j, s in self.sliders:
            if abs(s.value - q[j]) > 5e-3:
                s.value = float(np.clip(round(float(q[j]), 2), s.min, s.max))

    def _on_assist(self, event, value) -> None:
        if event.client_id is None:
            return
        mode = value
        if not self._controls(event):
            event.target.value = self.loop.mode
            return
        self._wanted_mode = mode
        try:
            if mode not in self.loop.available_modes():
                self._load_in_background(mode, switch=True)
                return
            self.loop.set_mode(mode)
        except Exception as exc:
            self._warn(f"cannot switch to {mode!r}: {exc}")
            event.target.value = self.loop.mode

    _wanted_mode: str | None = None  # the operator's latest Assist choice

    def _checkpoint_path(self, mode: str) -> Path:
        dd = self.ckpt[mode]
        if dd.disabled or dd.value == NO_CHECKPOINT:
            raise RuntimeError(f"no checkpoint for {mode!r} ({self.spec.name})")
        path = self._ckpt_paths[mode].get(dd.value)
        if path is None:
            raise RuntimeError(f"checkpoint {dd.value!r} is not one of those listed for {mode!r}")
        return path

    def _begin_load(self, mode: str) -> Path:
        path = self._checkpoint_path(mode)
        with self._load_lock:
            if self._loading is not None:
                raise RuntimeError(f"still loading {self._loading[1]} for {self._loading[0]}")
            self._loading = (mode, path.name, time.monotonic())
        self._show_loading()
        return path

    def _end_load(self) -> None:
        with self._load_lock:
            self._loading = None
        self._show_loading()

    def _load(self, mode: str) -> None:
        """Load `mode`'s chosen checkpoint and register it with the loop (seconds; the indicator shows)."""
        path = self._begin_load(mode)
        try:
            self.loop.set_assist(mode, self._make_assist(path, mode))
        finally:
            self._end_load()

    def _make_assist(self, path: Path, mode: str):
        has_wrist = self.loop.hand.sim is not None  # the real hands here have no arm
        return load_crp_assist(path, mode, self.spec, has_wrist=has_wrist)

    def _load_in_background(self, mode: str, switch: bool) -> None:
        """Load on a worker thread, so the value callbacks behind this one (sliders, the grasp)
        are not held up for the seconds it takes; then switch to it if `switch` and it is still
        the operator's latest choice. A failure is a warning, and the dropdown shows the mode
        that runs."""
        path = self._begin_load(mode)  # raises (synchronously) for no checkpoint or a load running

        def work() -> None:
            try:
                self.loop.set_assist(mode, self._make_assist(path, mode))
                if switch and self._wanted_mode == mode:
                    self.loop.set_mode(mode)
            except Exception as exc:
                what = f"cannot switch to {mode!r}" if switch else f"checkpoint {path.name} for {mode!r}"
                self._warn(f"{what}: failed to load: {exc}")
                if switch and self._wanted_mode == mode:
                    self.assist.value = self.loop.mode  # the dropdown shows what runs
            finally:
                self._end_load()

        threading.Thread(target=work, name="studio-checkpoint-load", daemon=True).start()

    def _loading_text(self) -> str:
        """ "**Loading NAME for MODE...** N s" while a checkpoint loads, else "" (one read of
        `_loading`: the load's thread may clear it at any moment)."""
        loading = self._loading
        if loading is None:
            return ""
        mode, name, since = loading
        return f"**Loading {name} for {mode}...** {time.monotonic() - since:.0f} s"

    def _show_loading(self) -> None:
        """The Assist folder's loading indicator (callback thread at start / end, refresh thread between)."""
        text = self._loading_text()
        if text:
            self.loading_md.content = text
        self.loading_bar.visible = self.loading_md.visible = bool(text)

    def _on_checkpoint(self, event, mode: str) -> None:
        if event.client_id is None:
            return
        if not self._controls(event):
            return
        try:
            self._load_in_background(mode, switch=False)
        except Exception as exc:
            self._warn(f"checkpoint {event.target.value} for {mode!r} failed to load: {exc}")

    def _on_estop(self, event) -> None:
        if event.client_id is None:
            return
        engaged = self.loop.estop
        if engaged and not self._controls(event):
            return  # anyone may stop the hand; only the controller releases it
        if engaged and time.monotonic() - self._estop_at < ESTOP_RELEASE_GUARD_S:
            return  # a double press (or Esc pressed again before the label changed) does not release
        if not engaged:
            self._estop_at = time.monotonic()
        self.loop.set_estop(not engaged)
        self.estop.label = "Release E-stop" if not engaged else "E-STOP"

    def engage_estop(self, why: str) -> None:
        """Engage the E-stop from the studio itself (not a button press), saying why."""
        if not self.loop.estop:
            self._estop_at = time.monotonic()
            self.loop.set_estop(True)
            self.estop.label = "Release E-stop"
            self._warn(f"E-stop engaged: {why}")

    def _on_reconnect(self, event) -> None:
        if self._controls(event):
            self.loop.request_reconnect()

    def _on_record(self, event) -> None:
        if not self._controls(event):
            return
        session = self.ctx.session
        try:
            if session.state == IDLE:
                if self.recordings.active is not None:
                    self.recordings.close_playback()  # a take records the live hand: show it
                session.start()
                self.record.label = "Stop"
            elif session.state == RECORDING:
                session.stop()
                self.record.label = "Record"
                self.record.disabled = True
                self.keep.visible = self.discard.visible = True
        except Exception as exc:
            self._warn(f"recording: {exc}")

    def _on_finish(self, event, keep: bool) -> None:
        if not self._controls(event):
            return
        try:
            outcome = self._outcome
            success = None if outcome == "unmarked" else outcome == "success"
            self.ctx.session.finish(keep, success, tags=self.tags.value, note=self.note.value)
        except EpisodeError as exc:  # bad tags or note: the take stays stopped, to be kept once fixed
            self._warn(f"recording: {exc}")
            return
        except Exception as exc:
            self._warn(f"recording: {exc}")
        self.keep.visible = self.discard.visible = False
        self.record.disabled = False
        self.recordings.refresh()

    def _on_out_dir(self, event) -> None:
        if event.client_id is None:
            return
        if not self._controls(event) or self.ctx.session.state != IDLE:
            event.target.value = str(self.ctx.session.out_dir)
            return
        try:
            self.ctx.session.out_dir = inside_root(self.recordings_root, event.target.value)
        except OutsideRootError as exc:
            self._warn(f"recording: {exc}; kept {self.ctx.session.out_dir}")
            event.target.value = str(self.ctx.session.out_dir)
        self._show_unfinished()

    def _show_unfinished(self, done: list[str] = ()) -> None:
        takes = [t for t in self.ctx.session.unfinished() if not t.in_use]
        lines = [f"- {line}" for line in done] + [f"- {t.describe()}" for t in takes]
        if takes:
            lines.insert(len(done), f"**{len(takes)} unfinished take(s) from a crash in this folder:**")
        self.unfinished.content = "\n".join(lines)
        self.unfinished.visible = bool(lines)
        self.unfinished_recover.visible = self.unfinished_discard.visible = bool(takes)

    def _on_unfinished(self, event, discard: bool) -> None:
        if not self._controls(event):
            return
        try:
            self._show_unfinished(self.ctx.session.resolve_unfinished(discard))
        except Exception as exc:
            self._warn(f"unfinished takes: {exc}")

    def _on_tip(self, event, i: int) -> None:
        if event.client_id is None or self.snapshots.latest is None:
            return
        self._dragging = getattr(event, "phase", "update") != "end"
        snap = self.snapshots.latest
        if not self._controls(event):
            (tip,) = self.view.site_positions(snap, self.ctx.site_ids[i : i + 1], snap.q_cmd)
            event.target.position = tip  # a viewer's drag snaps back to the controller's command
            return
        try:
            arrival = self.loop.clock()
            q_now = self.loop.q_cmd
            # both from an FK of q_now itself (SceneView locks its scratch data; a ghost never leaks in)
            world = self.view.site_positions(snap, self.ctx.site_ids, q_now)
            origin, rot = self.view.body_frame(snap, self.ctx.palm_body, q_now)
            world[i] = np.asarray(event.target.position)
            targets = (world - origin) @ rot  # world -> palm frame
            weights = np.zeros(len(world))
            weights[i] = 1.0
            q = self.ctx.ik.solve(targets, q_init=q_now, weights=weights)
            self.loop.set_command(q, source="ui", arrival=arrival)
            self._sync_sliders(q)
        except Exception as exc:
            self._warn(f"fingertip target: {exc}")

    def _on_wrist(self, event) -> None:
        if event.client_id is None:
            return
        if not self._controls(event):
            event.target.position, event.target.wxyz = self._wrist_pose
            return
        try:
            self._move_id += 1  # the operator's drag ends a Task-panel move
            self.loop.set_wrist(event.target.position, event.target.wxyz)
            self._wrist_pose = (np.asarray(event.target.position), np.asarray(event.target.wxyz))
        except Exception as exc:
            self._warn(f"wrist target: {exc}")

    # --- the Task panel (grasp scenes) ------------------------------------------------------
    def _on_task(self, event, what: str) -> None:
        if event.client_id is None or not self._controls(event):
            return
        try:
            if what in ("reset", "reset_new"):
                if self.ctx.session.state == RECORDING:
                    raise RuntimeError("stop the take before resetting the scene")
                self._move_id += 1  # a move in progress stops
                if what == "reset_new":
                    self.scene_seed += 1
                self.loop.request_scene_reset(self.scene_seed)
                self._grasp_value = 0.0
                self.grasp.value = 0.0
                if self.wrist_gizmo is not None and self.ctx.wrist_target is not None:
                    pos, quat = self.ctx.wrist_target
                    self.wrist_gizmo.position, self.wrist_gizmo.wxyz = pos, quat
                    self._wrist_pose = (np.asarray(pos), np.asarray(quat))
                return
            if what == "start":
                self._go_wrist([(self.ctx.wrist_target, 1.5)])
                return
            aid = self.ctx.grasp_aid()
            if what == "approach":
                legs = [(aid.above, 1.2), (aid.grasp, 1.0)]
                # the hand takes the grasp's pre-shape (slider at 0) on the way, as the demos' does:
                # the thumb swings under the palm above the object, not beside it
                self.loop.set_command(np.asarray(aid.open), source="ui")
                self._grasp_value = 0.0
                self.grasp.value = 0.0
                self._sync_sliders(np.asarray(aid.open))
            else:
                pos, quat = self._wrist_pose
                legs = [((np.asarray(pos) + [0.0, 0.0, aid.lift_m], np.asarray(quat)), 1.5)]
            self._go_wrist(legs)
        except Exception as exc:
            self._warn(f"{what}: {exc}")

    def _go_wrist(self, legs) -> None:
        """Start a wrist move along `legs` (`_move_wrist`) on its own thread; it ends any other."""
        self._move_id += 1
        threading.Thread(
            target=self._move_wrist, args=(legs, self._move_id), name="studio-wrist-move", daemon=True
        ).start()

    def _on_wrist_typed(self, event, pose) -> None:
        """A value typed into the wrist fields: move there (the client in control only)."""
        if not self._controls(event):
            if self.wrist_fields is not None:
                self.wrist_fields.show(self._wrist_pose)  # a viewer's typing is undone
            return
        self._go_wrist([(pose, WRIST_TYPED_MOVE_S)])

    _move_id = 0

    def _move_wrist(self, legs, move_id: int) -> None:
        """Drive the wrist target along `legs` [((pos, quat), seconds)] with minimum-jerk timing,
        one waypoint per control tick (seconds of the loop's clock: a slow machine moves slower, the
        sim sees the same motion); a newer move, a reset or a drag of the wrist gizmo ends it."""
        try:
            for (pos1, quat1), seconds in legs:
                pos0, quat0 = (np.asarray(v, dtype=np.float64) for v in self._wrist_pose)
                steps = max(1, int(round(seconds * self.loop.cfg.hz)))
                for k in range(1, steps + 1):
                    if move_id != self._move_id or self._stop.is_set():
                        return
                    pos = min_jerk(pos0, np.asarray(pos1), k / steps)
                    quat = min_jerk(quat0, np.asarray(quat1), k / steps)
                    quat = quat / np.linalg.norm(quat)
                    self.loop.set_wrist(pos, quat)
                    self._wrist_pose = (pos, quat)
                    tick = self.loop.stats.ticks
                    while self.loop.stats.ticks == tick and not self._stop.is_set() and self.loop.running:
                        time.sleep(0.25 / self.loop.cfg.hz)
        except Exception as exc:
            self._warn(f"wrist move: {exc}")
        finally:
            # the gizmo jumps to where the move ended (moved per tick, a browser's echo of it would
            # read as the operator's drag and end the move)
            if self.wrist_gizmo is not None and move_id == self._move_id:
                self.wrist_gizmo.position, self.wrist_gizmo.wxyz = self._wrist_pose

    def _on_use_retrained(self, event) -> None:
        offer = self.retrain.offer
        if not self._controls(event) or offer is None:
            return
        path, mode = offer.path, self.ctx.retrain.mode
        dd = self.ckpt[mode]
        name = f"{path.parent.name}/{path.name}"  # retrain runs all write best.pt
        self._ckpt_paths[mode][name] = path
        dd.options = tuple(o for o in dd.options if o != NO_CHECKPOINT) + (name,)
        dd.disabled = False
        dd.value = name

        def load() -> None:  # seconds (torch, the model): not on viser's callback thread
            try:
                self._load(mode)
                self.retrain.loaded(f"Loaded {name} (epoch {offer.epoch}) for {mode}.")
            except Exception as exc:
                self._warn(f"new checkpoint {path}: {exc}")
                self.retrain.loaded(f"Could not load {name}: {exc}")

        threading.Thread(target=load, name="studio-retrained-load", daemon=True).start()

    # --- the refresh thread -----------------------------------------------------------------
    def _refresh(self) -> None:
        period = 1.0 / self.ctx.view_hz
        last_status = 0.0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            snap = self.snapshots.latest
            try:
                self.recordings.tick(time.monotonic())
                play = self.recordings.active
                if play is not None:  # a take plays back in place of the live hand
                    self.view.update(play.snapshot())
                    self.view.set_tip_colors(play.levels[play.index])
                elif snap is not None:
                    self.view.update(snap)
                    self.view.set_tip_colors(self.feel.levels)
                self.plots.refresh(t0)
                if t0 - last_status > 0.25:
                    last_status = t0
                    self.control.refresh()  # lapse hand-over requests nobody answered
                    self._update_status(snap)
            except Exception as exc:  # the view must not die silently; the loop keeps running
                self.loop.warn(f"UI refresh: {type(exc).__name__}: {exc}")
                self._stop.wait(1.0)
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def _update_status(self, snap) -> None:
        loop, stats = self.loop, self.loop.stats
        timings = " · ".join(f"{k} {v:.1f}" for k, v in stats.timings_ms.items())
        dropped = getattr(self.ctx.telemetry, "dropped", 0)
        warnings = "\n".join(f"- {w}" for w in list(loop.warnings)[-4:]) or "- none"
        lines = [
            f"**Backend:** {self.ctx.backend} · **Hand:** {self.spec.display_name} "
            f"({self.ctx.model_source} model)",
            f"**Mode:** {loop.mode}{' · **E-STOP ENGAGED**' if loop.estop else ''}",
            f"**Loop:** {stats.rate_hz:.1f} Hz (target {loop.cfg.hz:g}) · tick {stats.ticks}",
            f"**Last tick (ms):** {timings}",
            f"**Control:** client {self.controller}" + (f" · telemetry dropped {dropped}" if dropped else ""),
            f"**Warnings:**\n{warnings}",
        ]
        link = link_summary(getattr(loop.hand, "stats", None))
        if link:
            lines.insert(4, f"**Link:** {link}")
        if loop.hand_error is not None:
            lines.insert(0, f"**HAND LOST (holding): {loop.hand_error}** Fix it, then press Reconnect hand.")
        self.reconnect.visible = loop.hand_error is not None
        if self.ctx.access_summary is not None:
            lines.insert(-1, f"**Access:** {self.ctx.access_summary()}")
        keypoints = keypoint_summary(self.ctx.keypoints, stats)
        if keypoints:
            lines.insert(-1, f"**Keypoints:** {keypoints}")
        latency = latency_line(loop.latency_samples())
        if latency:
            lines.insert(3, latency)
        loading = self._loading_text()
        if loading:
            lines.insert(2, loading)
            self._show_loading()
        per_finger, overriding = override_summary(self.feel)
        if overriding:
            lines.insert(2, f"**{OVERRIDE_TITLE}:** {overriding}")
            if not self._override_warned:  # once per override episode, into the warnings and the log
                self._override_warned = True
                self.loop.warn(f"the assist held the hand away from the command: {overriding}")
        else:
            self._override_warned = False
        if self.recordings.active is not None:
            lines.insert(
                0, f"**PLAYBACK: the 3D view shows {self.recordings.opened.name}, not the live hand**"
            )
        if loop.error is not None:
            lines.insert(0, f"**LOOP STOPPED: {loop.error}**")
        self.status.content = "\n\n".join(lines)
        self.override.content = per_finger
        if self.truth.visible:
            states = dict(self.feel.object_states)
            self.truth.content = ground_truth_summary(loop.last_record, self.spec, states)
        if loop.mode != self._shown_mode:  # the loop switched (a request, or a fallback after an error)
            self._shown_mode = loop.mode
            self.assist.value = loop.mode
        session = self.ctx.session
        rec = f" · recording {loop.stats.frames_recorded} frames" if session.state == RECORDING else ""
        stopped = (
            f" · take stopped ({session.frames} frames): keep or discard" if session.state == STOPPED else ""
        )
        failed = f"\n\n**Recording failed:** {session.error}" if session.error is not None else ""
        self.episodes.content = (
            f"Episodes kept: {len(session.kept)} · discarded: {session.discarded}{rec}{stopped}{failed}"
        )
        q_cmd = loop.q_cmd
        if loop.last_record is not None and not self._dragging:
            self._sync_sliders(q_cmd)
            if snap is not None and self.tips:
                tips = self.view.site_positions(snap, self.ctx.site_ids, q_cmd)
                for tc, pos in zip(self.tips, tips):
                    tc.position = pos
        if self.wrist_fields is not None and not self._dragging:
            self.wrist_fields.show(self._wrist_pose)
        self.recordings.update()
        self.retrain.refresh()  # the Retrain folder (app/ui_retrain.py)

    def close(self) -> None:
        if self.feel in self.loop.sinks:
            self.loop.sinks.remove(self.feel)
        self._stop.set()
        self.recordings.close()
        self._thread.join(2.0)
        self._executor.shutdown(wait=False, cancel_futures=True)
