"""`cat-studio studio`: the browser teleoperation studio.

Opens viser on http://127.0.0.1:8080 (the 3D view, inputs, Assist control,
recording, status) and, with `--rerun serve`, Rerun's web viewer for the
live plots. The control loop runs on its own thread at `--hz`; in sim each
tick advances the scene by one control period.

Who may connect (app/security.py): the UI and keypoint sockets require the
per-session token printed inside the studio's URL (`--no-token` drops it) and
refuse pages from origins other than the studio's own (`--allow-origin` adds
some); Rerun's viewer and gRPC server listen on 127.0.0.1 only.

`Studio(cfg)` builds everything in-process (tests use it with free ports);
`main(cfg)` runs it until Ctrl-C.
"""

from __future__ import annotations

import collections
import os
import signal
import sys
import threading
import webbrowser
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from app.loop import ControlLoop, LoopConfig
from app.security import (
    Access,
    SecurityError,
    default_origins,
    guard_viser,
    is_loopback,
    is_wildcard,
    new_token,
    parse_origin,
    viser_url,
)
from app.telemetry import Telemetry, TelemetryConfig
from app.ui import SnapshotSink, StudioUI, UIContext
from app.ui_record import RecordingSession
from hands.errors import CatStudioError
from hands.spec import HandSpec, get_hand
from scenes import OBJECT_HELP, TASK_HELP
from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT

CHECKPOINT_DIR = Path(__file__).resolve().parents[1] / "crp" / "checkpoints"


class StudioError(CatStudioError):
    """The studio could not start (bad flags, missing backend)."""


@dataclass(frozen=True)
class Config:
    """Browser teleoperation studio."""

    hand: Literal["leap", "dex3"] = "leap"
    """which hand"""
    task: Annotated[str, tyro.conf.arg(help=TASK_HELP)] = "grasp"
    object: Annotated[str | None, tyro.conf.arg(help=OBJECT_HELP)] = None
    backend: Literal["sim", "leap", "dex3"] = "sim"
    """sim, or a real hand"""
    model: Literal["builtin", "menagerie"] = "builtin"
    """hand model: builtin, or menagerie (the official LEAP / Dex3 meshes, from the mujoco-menagerie
    package or MENAGERIE_ROOT; where neither has them, a one-line note and the built-in model)"""
    port: str = "/dev/ttyUSB0"
    """LEAP: serial port of the Dynamixel bus"""
    side: Literal["left", "right"] = "left"
    """Dex3: which hand"""
    iface: str = "eth0"
    """Dex3: network interface for DDS"""
    rerun: Literal["serve", "spawn", "save", "off"] = "serve"
    """Rerun telemetry: local web viewer, native viewer, save to --rerun-path, or off"""
    rerun_path: Path | None = None
    """.rrd file for --rerun save"""
    rerun_web_port: int = 9090
    rerun_grpc_port: int = 9876
    host: str = "127.0.0.1"
    """bind address of the UI; anything but loopback needs --allow-remote"""
    allow_remote: bool = False
    http_port: int = 8080
    """UI port"""
    token: bool = True
    """require the per-session token (printed inside the URL) on the UI and keypoint sockets"""
    allow_origin: tuple[str, ...] = ()
    """more web origins (scheme://host:port) whose pages may open the studio's sockets"""
    open_browser: bool = True
    """open the studio's URL in a browser (where a desktop session runs; it is printed either way)"""
    hz: float = 30.0
    """control rate, ticks/s"""
    out: Path = Path("recordings")
    """folder for recorded episodes"""
    checkpoints: Path = CHECKPOINT_DIR
    """folder searched for CRP checkpoints (*.pt)"""
    episode_rrd: bool = True
    """also save each kept episode's telemetry as .rrd beside its HDF5 file (not with --rerun off)"""
    view_hz: float = 30.0
    """3D view and ghost update rate in the browser"""
    live_plots: bool = True
    """the live plots start on (the panel's "Show plots" switches them)"""
    keypoint_port: int = 0
    """WebSocket port for the keypoint stream on 127.0.0.1 (0: off)"""
    seed: int = 0
    replay: Path | None = None
    """a take (.h5) to open in the Recordings panel at start (`cat-studio replay` sets it)"""

    def validate(self) -> None:
        """Parse-time checks (`hands.argcheck`), run by `cat-studio` before anything starts."""
        import os

        from hands import argcheck as a
        from scenes import SCENES
        from scenes.objects import OBJECTS

        if self.backend != "sim" and self.backend != self.hand:
            raise a.ConfigError(
                f"--backend {self.backend} drives the {self.backend} hand, not --hand {self.hand}"
            )
        if self.backend == "sim":
            a.one_of(self, "task", SCENES)
            a.one_of(self, "object", OBJECTS)
            try:
                scene_kwargs(self)  # --object only for a task that takes one
            except StudioError as exc:
                raise a.ConfigError(str(exc)) from None
        elif self.backend == "leap" and not os.path.exists(self.port):
            raise a.fail(self, "port", "the serial port of the Dynamixel bus (no such device)")
        elif self.backend == "dex3":
            a.interface(self, "iface")
        if self.rerun == "save" and self.rerun_path is None:
            raise a.ConfigError("--rerun save: expected --rerun-path PATH.rrd as well")
        if self.rerun != "save" and self.rerun_path is not None:
            raise a.fail(self, "rerun_path", "nothing, unless --rerun save (it is not used otherwise)")
        a.out_file(self, "rerun_path", ".rrd")
        a.host(self, "host")
        a.port(self, "http_port", zero="any free port")
        a.port(self, "keypoint_port", zero="off")
        a.port(self, "rerun_web_port")
        a.port(self, "rerun_grpc_port")
        rerun_ports = {"serve": ["rerun_web_port", "rerun_grpc_port"], "spawn": ["rerun_grpc_port"]}
        a.distinct_ports(self, ["http_port", "keypoint_port", *rerun_ports.get(self.rerun, [])])
        a.positive(self, "hz", 1000, unit="Hz")
        a.positive(self, "view_hz", 1000, unit="Hz")
        a.out_dir(self, "out")
        a.existing_dir(self, "checkpoints")
        a.at_least(self, "seed", 0)
        a.existing_file(self, "replay")
        # last: they bind sockets for a moment; a busy port is an error, never a silent move
        a.port_free(self, "http_port", self.host, zero="any free port")
        a.port_free(self, "keypoint_port", "127.0.0.1")
        if self.rerun == "serve":
            a.port_free(self, "rerun_web_port")
            a.port_free(self, "rerun_grpc_port")


def hand_name(cfg: Config) -> str:
    return "leap" if cfg.hand == "leap" else f"dex3_{cfg.side}"


def find_checkpoints(folder: Path, spec: HandSpec, has_wrist: bool = False) -> dict[str, list[Path]]:
    """CRP mode -> checkpoints in `folder` for this hand, by name: `<hand>_*.pt` (the spec's full name,
    so a right Dex3 does not list the left one's), `<hand>_..._no_current.pt` is w/o current, and a
    name with `_wrist` observes the wrist pose (a `teleop_wrist*` layout).

    has_wrist: the hand measures a wrist pose (a simulated hand on its arm). Then the wrist models
    come first (the default of each mode's list); a hand without one does not list them.
    Hand, joint order and layout are checked again when one is loaded (a mismatch is an error).
    """
    prefix = f"{spec.name}_"
    out: dict[str, list[Path]] = {CRP_NO_CURRENT: [], CRP_CURRENT: []}
    if not Path(folder).is_dir():
        return out
    for path in sorted(Path(folder).glob("*.pt"), key=lambda p: (has_wrist != ("_wrist" in p.stem), p.name)):
        if not path.name.startswith(prefix) or (not has_wrist and "_wrist" in path.stem):
            continue
        out[CRP_NO_CURRENT if "no_current" in path.stem else CRP_CURRENT].append(path)
    return out


def scene_kwargs(cfg: Config, source: str | None = None) -> dict:
    """Constructor arguments of the task scene: the hand, the object and the hand model's source
    (`source`, default cfg.model; the built-in one is every scene's default, so it is not passed),
    where the scene takes them."""
    from scenes import scene_kwargs as kwargs_of

    source = cfg.model if source is None else source
    try:
        return kwargs_of(cfg.task, hand_name(cfg), cfg.object, None if source == "builtin" else source)
    except CatStudioError as exc:
        raise StudioError(str(exc)) from None


def model_source(cfg: Config, spec: HandSpec) -> tuple[str, str | None]:
    """(source to build, note): `--model menagerie` where Menagerie has `spec`'s files; otherwise
    "builtin" and a one-line note saying why (never a silent fallback)."""
    if cfg.model == "builtin":
        return "builtin", None
    from hands.menagerie import menagerie_xml

    try:
        menagerie_xml(spec)
    except CatStudioError as exc:
        reason = " ".join(str(exc).split())
        return "builtin", f"--model menagerie unavailable, showing the built-in model: {reason}"
    return cfg.model, None


def _real_hand(cfg: Config, spec: HandSpec):
    try:
        if cfg.backend == "leap":
            from hands.real.leap import LeapHand

            return LeapHand(spec, port=cfg.port)
        from hands.real.dex3 import Dex3Hand

        return Dex3Hand(spec, iface=cfg.iface)
    except ImportError as exc:
        raise StudioError(f"backend {cfg.backend!r} is not available: {exc}") from None


def _qpos_idx(model, spec: HandSpec) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in spec.joint_names])


def extra_origins(cfg: Config) -> tuple[str, ...]:
    """--allow-origin values, normalised; a malformed one is a StudioError naming it."""
    try:
        return tuple(parse_origin(o) for o in cfg.allow_origin)
    except SecurityError as exc:
        raise StudioError(f"--allow-origin: {exc}") from None


class Studio:
    """Everything the studio runs, started in-process. `hand`/`scene` override what cfg would build.

    `token`: this session's token (None with --no-token); `access`: what both sockets check,
    set by `start()` (the UI's origin needs the port viser actually bound).
    """

    def __init__(self, cfg: Config, *, hand=None, scene=None):
        if not is_loopback(cfg.host) and not cfg.allow_remote:
            raise StudioError(
                f"--host {cfg.host} exposes the hand controls to the network; add --allow-remote to do so"
            )
        self._extra_origins = extra_origins(cfg)
        self.token = new_token() if cfg.token else None
        self.access: Access | None = None
        self.refused: collections.Counter[str] = collections.Counter()  # refusal reason -> count
        self._refused_lock = threading.Lock()  # written on viser's event loop, read by the UI thread
        if cfg.hand == "leap" and cfg.backend == "dex3" or cfg.hand == "dex3" and cfg.backend == "leap":
            raise StudioError(f"--backend {cfg.backend} drives the {cfg.backend} hand, not --hand {cfg.hand}")
        self.cfg = cfg
        self.spec = get_hand(hand_name(cfg)) if hand is None else hand.spec
        self.scene = scene
        # the hand model: what --model asks for where it can be had (a note says when it cannot)
        self.source, self.model_note = (
            model_source(cfg, self.spec) if hand is None else (getattr(scene, "source", "builtin"), None)
        )
        if self.model_note is not None:
            print(f"cat-studio studio: note: {self.model_note}", file=sys.stderr, flush=True)
        if hand is None:
            if cfg.backend == "sim":
                from scenes import make_scene

                self.scene = make_scene(cfg.task, seed=cfg.seed, **scene_kwargs(cfg, self.source))
                hand = self.scene.hand
                if hand.spec.name != self.spec.name:
                    raise StudioError(f"task {cfg.task!r} uses hand {hand.spec.name}, not {self.spec.name}")
            else:
                hand = _real_hand(cfg, self.spec)
        self.hand = hand
        if hand.sim is not None:
            self.model = hand.sim.model
        else:  # a real hand: the 3D view draws the built-in model at the measured joints
            from hands.models import build_hand_mjspec

            self.model = build_hand_mjspec(self.spec, self.source).compile()
        self.loop = ControlLoop(hand, LoopConfig(hz=cfg.hz), scene=self.scene)
        if self.model_note is not None:
            self.loop.warn(self.model_note)  # the status panel's warnings
        self.telemetry: Telemetry | None = None
        if cfg.rerun != "off":  # off is no Rerun at all: no take .rrd either (~1.4 MB per s of take)
            self.telemetry = Telemetry(
                self.spec,
                TelemetryConfig(
                    mode=cfg.rerun,
                    path=cfg.rerun_path,
                    web_port=cfg.rerun_web_port,
                    grpc_port=cfg.rerun_grpc_port,
                ),
            )
            self.loop.sinks.append(self.telemetry)
        qpos_idx = _qpos_idx(self.model, self.spec)
        self.snapshots = SnapshotSink(hand, self.model, qpos_idx)
        self.loop.sinks.append(self.snapshots)
        self.session = RecordingSession(
            self.loop, cfg.out, self._meta, telemetry=self.telemetry if cfg.episode_rrd else None
        )
        self.server = None
        self.ui: StudioUI | None = None
        self.keypoints = None
        self._qpos_idx = qpos_idx

    def _meta(self):
        from crp.episode import EpisodeMeta

        assist = self.loop.active_assist()
        return EpisodeMeta.for_hand(
            self.spec,
            task=self.cfg.task if self.scene is not None else "",
            object=self._object_name(),
            operator="human",
            seed=self.cfg.seed if self.ui is None else self.ui.scene_seed,  # after "Reset scene, new seed"
            assist_mode=assist.name,
            checkpoint=assist.checkpoint or "",
        )

    def _object_name(self) -> str:
        """The scene's object as `eval.rollout` names it too ("" with no scene or no object)."""
        return "" if self.scene is None else self.scene.object_name or ""

    def _ik(self):
        try:
            from teleop.retarget import FingertipIK
        except ImportError:
            return None, None, None
        ik = FingertipIK(self.spec, self.model)
        palm = self.model.body(ik.frame_body).id
        sites = np.array([self.model.site(s).id for s in self.spec.fingertip_sites])
        return ik, palm, sites

    def start(self) -> Studio:
        import viser

        from app.retrain import RetrainManager

        cfg = self.cfg
        self.snapshots(self.loop.step_once())  # a first state for the view before the browser connects
        self.server = viser.ViserServer(host=cfg.host, port=cfg.http_port, verbose=False)
        self.access = Access(
            self.token, default_origins(cfg.host, self.server.get_port()) + self._extra_origins
        )
        try:
            guard_viser(self.server, self.access, self._on_refuse)
        except SecurityError as exc:
            self.server.stop()
            raise StudioError(str(exc)) from None
        ik, palm, sites = self._ik()
        wrist = self.hand.sim.wrist_target() if self.hand.sim is not None else None
        self._start_keypoints()  # needs self.access
        ctx = UIContext(
            spec=self.spec,
            backend=cfg.backend if cfg.backend != "sim" else f"sim ({cfg.task})" if self.scene else "sim",
            model_source=self.source,
            model=self.model,
            qpos_idx=self._qpos_idx,
            session=self.session,
            checkpoints=find_checkpoints(cfg.checkpoints, self.spec, has_wrist=self.hand.sim is not None),
            rerun_url=None if self.telemetry is None else self.telemetry.url,
            telemetry=self.telemetry,
            retrain=RetrainManager(self.spec, Path(cfg.out) / "retrain"),
            ik=ik,
            palm_body=palm,
            site_ids=sites,
            wrist_target=wrist,
            view_hz=cfg.view_hz,
            live_plots=cfg.live_plots,
            recordings_root=Path(cfg.out),
            token_check=self.access.token_matches if self.token is not None else None,
            access_summary=self.access_summary,
            keypoints=self.keypoints,
            grasp_aid=self._grasp_aid(),
            seed=cfg.seed,
            scene_id=None if self.scene is None else (cfg.task, self._object_name() or None),
            replay=cfg.replay,
        )
        self.ui = StudioUI(self.server, self.loop, ctx, self.snapshots)
        self.loop.start()
        return self

    def _start_keypoints(self) -> None:
        if not self.cfg.keypoint_port:
            return
        from teleop.keypoint_server import KeypointServer
        from teleop.retarget import KeypointRetargeter

        # the scene model holds the hand's bodies under the same names as the bare hand model
        retargeter = KeypointRetargeter(self.spec, self.model)
        self.keypoints = KeypointServer(
            retargeter,
            "127.0.0.1",
            self.cfg.keypoint_port,
            token=self.token,  # the session's token (None with --no-token)
            allowed_origins=self.access.allowed_origins,  # the studio's own page, plus --allow-origin
            max_solve_hz=2 * self.cfg.hz,
        )
        self.keypoints.start()
        self.loop.add_stream(self.keypoints)

    def _grasp_aid(self):
        """The scene's GraspAid getter for the Task panel, or None (no scene, or not a grasp)."""
        if self.scene is None or self.scene.grasp_aid() is None:
            return None
        return self.scene.grasp_aid

    @property
    def keypoint_url(self) -> str | None:
        """The keypoint stream's URL with the token, or None when the stream is off."""
        if self.keypoints is None:
            return None
        url = self.keypoints.url
        if self.token is None or "token=" in url:
            return url
        return f"{url.rstrip('/')}/?token={self.token}"

    def _on_refuse(self, client_id: int, reason: str) -> None:
        """A UI socket handshake was refused (viser's event loop): count it, log it, say it once.

        A refused page retries every second while it has focus (a tab left open from the last
        session holds the old token), so the event log gets the first three of each reason and
        then every 60th, with its count."""
        with self._refused_lock:
            self.refused[reason] += 1
            n = self.refused[reason]
        if n <= 3 or n % 60 == 0:
            self.loop.log_event(f"refused UI client {client_id} ({n}x so far): {reason}")
        if n == 1:
            print(f"cat-studio: refused a UI connection: {reason}", file=sys.stderr, flush=True)

    def access_summary(self) -> str:
        """One line for the status panel: what the sockets require and what is open."""
        if self.access is None:
            return ""
        token = "token required" if self.token is not None else "NO TOKEN (--no-token)"
        origins = len(self.access.allowed_origins)
        parts = [f"UI {self.cfg.host}:{self.server.get_port()}, {token}, {origins} origins"]
        if self.telemetry is not None and self.telemetry.url:
            parts.append(
                f"Rerun viewer :{self.telemetry.viewer_port} and gRPC :{self.cfg.rerun_grpc_port} "
                "on 127.0.0.1, no token (any local program can read the telemetry)"
            )
        with self._refused_lock:
            n, reasons = sum(self.refused.values()), list(self.refused)
        if n:
            parts.append(f"refused {n} connections (first: {reasons[0]})")
        return " · ".join(parts)

    @property
    def url(self) -> str:
        """The page to open, with the token (a wildcard bind is opened through 127.0.0.1)."""
        host = "127.0.0.1" if is_wildcard(self.cfg.host) else self.cfg.host
        return viser_url(host, self.server.get_port(), self.token)

    def close(self) -> None:
        """Stop everything; a take in progress is kept (unmarked). The hand is closed whatever fails."""
        try:
            self.loop.stop()
            if self.ui is not None:
                self.ui.close()
            if self.keypoints is not None:
                self.keypoints.close()
            self.session.close()
            if self.ctx_retrain is not None:
                self.ctx_retrain.close()
            if self.telemetry is not None:
                self.telemetry.close()
            if self.server is not None:
                self.server.stop()
        finally:
            self.hand.close()

    @property
    def ctx_retrain(self):
        return None if self.ui is None else self.ui.ctx.retrain


def can_open_browser() -> bool:
    """True where webbrowser.open shows a window (a desktop session), not a text browser in this terminal."""
    return sys.platform in ("darwin", "win32") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


def ready_lines(studio: Studio, cfg: Config, opened: bool) -> list[str]:
    """What the studio prints once it serves: where to point a browser, what else listens, how to stop."""
    lines = [
        f"CAT Studio ({studio.spec.display_name}, backend {cfg.backend}, {cfg.hz:g} Hz) is serving.",
        "Open this URL in a browser" + (" (opening it now):" if opened else ":"),
        "",
        f"    {studio.url}",
        "",
    ]
    if studio.token is not None:
        lines.append(
            "  (the token in that URL is the key to the hand: share it only with whoever may drive it)"
        )
    tel = studio.telemetry
    if tel is not None and tel.url:
        lines.append(
            f"Rerun web viewer on 127.0.0.1:{tel.viewer_port}, fed by Rerun's gRPC server on "
            f"127.0.0.1:{cfg.rerun_grpc_port}: {tel.url}"
        )
    if studio.keypoint_url is not None:
        lines.append(f"keypoint stream: {studio.keypoint_url} (see docs/keypoints.md)")
    lines.append("Ctrl-C stops the studio (a take being recorded is kept).")
    return lines


def main(cfg: Config) -> int:
    if not is_loopback(cfg.host) and cfg.allow_remote:
        who = "anyone who reaches it" + (" and has the token" if cfg.token else "")
        print(f"WARNING: the studio listens on {cfg.host}: {who} can drive the hand")
        if is_wildcard(cfg.host):
            print("  a browser on another machine needs its origin added: --allow-origin http://HOST:PORT")
    if not cfg.token:
        print(
            "WARNING: --no-token: any page from an allowed origin and any program on this machine "
            "can drive the hand"
        )
    try:
        studio = Studio(cfg)
    except CatStudioError as exc:
        print(f"cat-studio studio: {exc}")
        return 2
    from app.recover_cmd import offer_in_terminal

    try:
        offer_in_terminal(cfg.out, ask=input if sys.stdin.isatty() else None)  # the UI offers the rest
        studio.start()
    except BaseException as exc:  # the hand is open already: close it on every way out
        studio.close()
        if isinstance(exc, (KeyboardInterrupt, EOFError)):
            return 130
        if not isinstance(exc, CatStudioError):
            raise
        print(f"cat-studio studio: {exc}")
        return 2
    # Handlers before the ready line: a Ctrl-C right after it must still close the hand.
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    opened = cfg.open_browser and can_open_browser()
    print("\n".join(ready_lines(studio, cfg, opened)), flush=True)
    if opened:
        webbrowser.open(studio.url)
    try:
        while not done.wait(0.5):
            if studio.loop.error is not None:
                print(f"control loop stopped: {studio.loop.error}")
                return 1
    finally:
        studio.close()
    return 0
