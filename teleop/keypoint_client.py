"""`cat-studio keypoints`: the reference client of the studio's keypoint stream.

Streams 21 MediaPipe hand keypoints per message (teleop/keypoint_protocol.py,
docs/keypoints.md) to a keypoint server, from one source:

    cat-studio keypoints --synthetic                 # a hand opening and closing
    cat-studio keypoints --file seq.json             # a recorded sequence, at its own pace
    cat-studio keypoints --webcam                    # needs `mediapipe` and `opencv-python`

A sequence file is a JSON array of keypoint messages with increasing `t`;
`--save PATH` writes what was streamed in that format.

The studio prints its keypoint URL with the session token in it
(ws://127.0.0.1:8765/?token=...); pass that URL, or the address and
`--token`. A refused connection (wrong token, another sender connected)
is reported with the server's reason.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from hands.errors import CatStudioError
from teleop.keypoint_protocol import (
    ERROR_TYPE,
    TOKEN_QUERY,
    KeypointMessage,
    KeypointProtocolError,
    token_from_path,
    validate,
)
from teleop.retarget import human_hand_keypoints


class KeypointClientError(CatStudioError):
    """The client cannot run: bad source options, unreadable file, missing webcam packages."""


@dataclass(frozen=True)
class Config:
    """Stream hand keypoints to the studio.

    url:        keypoint server, ws://host:port (or the studio's ws://host:port/?token=...)
    token:      the studio's session token, when the URL does not carry it
    file:       a JSON array of keypoint messages to replay at its own timing
    synthetic:  stream a synthetic hand opening and closing
    webcam:     track the hand in a webcam with MediaPipe (needs mediapipe, opencv-python)
    rate_hz:    send rate for --synthetic
    duration_s: stop after this many seconds (0: a file plays once, the others run until Ctrl-C)
    loop:       replay --file until stopped (or until duration_s)
    period_s:   open-close period of the synthetic hand
    handedness: the operator's hand ("left" | "right"); must match the studio's hand
    camera:     webcam index for --webcam
    save:       also write the streamed messages to this JSON file
    """

    url: str = "ws://127.0.0.1:8765"
    token: str | None = None
    file: Path | None = None
    synthetic: bool = False
    webcam: bool = False
    rate_hz: float = 30.0
    duration_s: float = 0.0
    loop: bool = False
    period_s: float = 4.0
    handedness: str = "right"
    camera: int = 0
    save: Path | None = None

    def validate(self) -> None:
        """Parse-time checks (`hands.argcheck`), run by `cat-studio` before anything is sent."""
        from urllib.parse import urlsplit

        from hands import argcheck as a

        try:
            url = urlsplit(self.url)
            ok = url.scheme in ("ws", "wss") and bool(url.hostname) and url.port != 0
        except ValueError:  # a port outside 0..65535
            ok = False
        if not ok:
            raise a.fail(self, "url", "ws://HOST:PORT (or wss://), a port in 1..65535")
        sources = [name for name, on in (("--file", self.file), ("--synthetic", self.synthetic),
                                         ("--webcam", self.webcam)) if on]  # fmt: skip
        if len(sources) != 1:
            found = ", ".join(sources) if sources else "none"
            raise a.ConfigError(
                f"choose exactly one source: --file PATH, --synthetic or --webcam (found {found})"
            )
        a.existing_file(self, "file")
        a.one_of(self, "handedness", ("left", "right"))
        a.positive(self, "rate_hz", 1000, unit="Hz")
        a.positive(self, "period_s", unit="s")
        a.at_least(self, "duration_s", 0.0)
        a.at_least(self, "camera", 0)
        a.out_file(self, "save")


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def synthetic_messages(
    rate_hz: float = 30.0, period_s: float = 4.0, duration_s: float = 0.0, side: str = "right"
) -> Iterator[KeypointMessage]:
    """A hand opening and closing (closure 0.5 - 0.5 cos(2 pi t / period)), seen by a camera.

    The hand sways a little so that receivers cannot rely on a fixed frame.
    Points are in a camera-like frame centred near the palm (as MediaPipe's
    world landmarks are); duration_s 0 streams forever.
    """
    n = None if duration_s <= 0 else max(1, int(round(duration_s * rate_hz)))
    k = 0
    while n is None or k < n:
        t = k / rate_hz
        closure = 0.5 - 0.5 * math.cos(2.0 * math.pi * t / period_s)
        # palm toward the camera, fingers up in the image (MediaPipe: x right, y down)
        sway = 0.15 * math.sin(2.0 * math.pi * t / (2.3 * period_s))
        rot = _rotation(math.pi / 2 + sway, 0.0, -math.pi / 2 + 0.5 * sway)
        pts = human_hand_keypoints(closure, side) @ rot.T
        yield KeypointMessage(t=t, points=pts - pts.mean(axis=0), handedness=side)
        k += 1


# --- recorded sequences ---------------------------------------------------------
def load_sequence(path: Path) -> list[KeypointMessage]:
    """Read a JSON array of keypoint messages; errors name the file and the message index."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise KeypointClientError(f"{path}: cannot read a keypoint sequence ({exc})") from None
    if not isinstance(raw, list) or not raw:
        raise KeypointClientError(f"{path}: expected a non-empty JSON array of keypoint messages")
    out = []
    for i, item in enumerate(raw):
        try:
            msg = validate(item)
        except KeypointProtocolError as exc:
            raise KeypointClientError(f"{path}: message [{i}] {exc}") from None
        if out and not msg.t > out[-1].t:
            raise KeypointClientError(
                f"{path}: message [{i}] t={msg.t} does not increase (previous {out[-1].t})"
            )
        out.append(msg)
    return out


def save_sequence(path: Path, messages: list[KeypointMessage]) -> None:
    """Write messages as a JSON array (the `--file` format)."""
    Path(path).write_text("[\n" + ",\n".join(m.to_json() for m in messages) + "\n]\n")


def _replay(messages: list[KeypointMessage], loop: bool, duration_s: float) -> Iterator[KeypointMessage]:
    """Messages re-stamped on one continuous clock, paced later by their t."""
    offset, span = 0.0, messages[-1].t - messages[0].t
    gap = span / max(1, len(messages) - 1)  # between the last message of a pass and the next first one
    while True:
        for m in messages:
            t = offset + m.t - messages[0].t
            if duration_s > 0 and t > duration_s:
                return
            yield KeypointMessage(t=t, points=m.points, frame=m.frame, handedness=m.handedness)
        if not loop:
            return
        offset += span + gap


# --- webcam -----------------------------------------------------------------------
def webcam_messages(camera: int = 0) -> Iterator[KeypointMessage]:
    """MediaPipe Hands world landmarks of the first detected hand, one message per camera frame.

    Checks for the packages and the camera before returning, so a missing
    `mediapipe` is reported before anything connects.
    """
    try:
        import cv2
        import mediapipe as mp
    except ImportError as exc:
        raise KeypointClientError(
            f"--webcam needs the `mediapipe` and `opencv-python` packages ({exc.name} is missing); "
            "install them, or stream --synthetic or --file instead"
        ) from None
    if not hasattr(mp, "solutions"):
        raise KeypointClientError(
            f"--webcam uses MediaPipe's Hands solution (mediapipe.solutions.hands), which mediapipe "
            f"{getattr(mp, '__version__', '?')} lacks; install a mediapipe that still ships it"
        )
    cap = cv2.VideoCapture(camera)
    if not cap.isOpened():
        raise KeypointClientError(f"cannot open webcam {camera}")

    def frames() -> Iterator[KeypointMessage]:
        t0 = time.monotonic()
        with mp.solutions.hands.Hands(max_num_hands=1, model_complexity=1) as tracker:
            try:
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        raise KeypointClientError(f"webcam {camera} stopped delivering frames")
                    result = tracker.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
                    if not result.multi_hand_world_landmarks:
                        continue
                    marks = result.multi_hand_world_landmarks[0].landmark
                    # MediaPipe labels handedness as if the image were mirrored; this one is not
                    label = result.multi_handedness[0].classification[0].label.lower()
                    side = {"left": "right", "right": "left"}.get(label)
                    pts = np.array([[m.x, m.y, m.z] for m in marks], dtype=np.float64)
                    yield KeypointMessage(t=time.monotonic() - t0, points=pts, handedness=side)
            finally:
                cap.release()

    return frames()


# --- streaming ----------------------------------------------------------------------
def redact(url: str) -> str:
    """The URL with its token replaced by "..." (for messages and logs)."""
    parts = urlsplit(url)
    if token_from_path(url) is None:
        return url
    key = f"{TOKEN_QUERY}="
    query = "&".join(f"{key}..." if q.startswith(key) else q for q in parts.query.split("&"))
    return urlunsplit(parts._replace(query=query))


@dataclass(frozen=True)
class StreamStats:
    sent: int
    errors: tuple[str, ...]  # the server's error replies, "field: message"


def stream(
    url: str,
    messages: Iterator[KeypointMessage],
    *,
    paced: bool = True,
    sent_log: list[KeypointMessage] | None = None,
    token: str | None = None,
    stop: threading.Event | None = None,
) -> StreamStats:
    """Send messages to `url`, sleeping to honour their t when `paced`; collects error replies.

    sent_log: if given, every sent message is appended (kept on Ctrl-C too).
    stop:     once set, no further message is sent and the connection is closed normally (the
              pacing sleep wakes on it); `main` sets it from Ctrl-C.
    token:    the session token, sent as `Authorization: Bearer`; a token in the URL's query
              (`?token=`) is used as it is (giving both, different, is an error).
    """
    from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI
    from websockets.sync.client import connect

    sent, errors = 0, []

    def drain(ws, timeout: float) -> None:
        while True:
            try:
                reply = ws.recv(timeout=timeout)
            except TimeoutError:
                return
            msg = json.loads(reply)
            if msg.get("type") == ERROR_TYPE:
                text = f"{msg.get('field')}: {msg.get('message')}"
                errors.append(text)
                print(f"keypoints: server rejected a message: {text}", file=sys.stderr)
            timeout = 0

    in_url = token_from_path(url)
    if token is not None and in_url is not None and token != in_url:
        raise KeypointClientError(f"--token differs from the token in the URL {redact(url)}; give one")
    headers = {"Authorization": f"Bearer {token}"} if token is not None and in_url is None else None
    try:
        ws = connect(url, open_timeout=5, additional_headers=headers, compression=None)
    except InvalidStatus as exc:
        status = exc.response.status_code
        reason = exc.response.body.decode(errors="replace").strip() or exc.response.reason_phrase
        raise KeypointClientError(
            f"keypoint server {redact(url)} refused the connection (HTTP {status}): {reason}"
        ) from None
    except (OSError, InvalidURI, TimeoutError) as exc:
        raise KeypointClientError(f"cannot connect to keypoint server {redact(url)}: {exc}") from None
    with ws:
        t_start, t_first = time.monotonic(), None
        try:
            for msg in messages:
                if stop is not None and stop.is_set():
                    break
                if paced:
                    t_first = msg.t if t_first is None else t_first
                    delay = t_start + (msg.t - t_first) - time.monotonic()
                    if delay > 0:
                        if stop is None:
                            time.sleep(delay)
                        elif stop.wait(delay):
                            break
                ws.send(msg.to_json())
                sent += 1
                if sent_log is not None:
                    sent_log.append(msg)
                drain(ws, 0)
            drain(ws, 0.2)  # replies to the last messages
        except ConnectionClosed as exc:
            raise KeypointClientError(f"keypoint server {redact(url)} closed the connection: {exc}") from None
    return StreamStats(sent=sent, errors=tuple(errors))


def _source(cfg: Config) -> tuple[Iterator[KeypointMessage], bool]:
    chosen = [name for name, on in (("--file", cfg.file is not None), ("--synthetic", cfg.synthetic),
                                    ("--webcam", cfg.webcam)) if on]  # fmt: skip
    if len(chosen) != 1:
        found = ", ".join(chosen) if chosen else "none"
        raise KeypointClientError(
            f"choose exactly one source: --file PATH, --synthetic or --webcam (found {found})"
        )
    if cfg.handedness not in ("left", "right"):
        raise KeypointClientError(f"--handedness must be 'left' or 'right', got {cfg.handedness!r}")
    if cfg.synthetic:
        if not cfg.rate_hz > 0 or not cfg.period_s > 0:
            raise KeypointClientError(
                f"--rate-hz and --period-s must be > 0 (got {cfg.rate_hz}, {cfg.period_s})"
            )
        return synthetic_messages(cfg.rate_hz, cfg.period_s, cfg.duration_s, cfg.handedness), True
    if cfg.file is not None:
        return _replay(load_sequence(cfg.file), cfg.loop, cfg.duration_s), True
    messages = webcam_messages(cfg.camera)
    if cfg.duration_s > 0:
        messages = itertools.takewhile(lambda m: m.t <= cfg.duration_s, messages)
    return messages, False  # the camera sets the pace


def describe(cfg: Config) -> str:
    """What `main` streams, in words: the source, its rate and for how long."""
    until = f"for {cfg.duration_s:g} s" if cfg.duration_s > 0 else "until Ctrl-C"
    if cfg.synthetic:
        what = (
            f"a synthetic {cfg.handedness} hand opening and closing every {cfg.period_s:g} s, "
            f"{cfg.rate_hz:g} messages/s, {until}"
        )
    elif cfg.file is not None:
        once = (
            "looped " + until if cfg.loop else ("once" if cfg.duration_s <= 0 else f"once, at most {until}")
        )
        what = f"the keypoint sequence {cfg.file}, at its own timing, {once}"
    else:
        what = f"the hand MediaPipe tracks in webcam {cfg.camera}, as fast as it delivers, {until}"
    return f"21 hand keypoints per message (MediaPipe world frame, m) from {what}"


def main(cfg: Config) -> int:
    """Exit status: 0 when everything was sent (or Ctrl-C stopped it), 1 when the server rejected
    messages, 2 when the client could not run or connect.

    Ctrl-C sets a stop flag that the send loop checks between messages, so the websocket is closed
    by its own handshake rather than interrupted inside the library (an interrupt there could leave
    its lock held and the close waiting forever); a second Ctrl-C interrupts at once."""
    sent: list[KeypointMessage] = []
    stats = None
    stop = threading.Event()

    def on_sigint(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        messages, paced = _source(cfg)
        print(f"keypoints: streaming {describe(cfg)} to {redact(cfg.url)}", flush=True)
        stats = stream(cfg.url, messages, paced=paced, sent_log=sent, token=cfg.token, stop=stop)
    except KeypointClientError as exc:
        print(f"keypoints: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a second Ctrl-C (stats stays None)
        stop.set()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        if cfg.save is not None and sent:
            save_sequence(cfg.save, sent)
            print(f"keypoints: saved {len(sent)} messages to {cfg.save}")
    if stop.is_set():  # the studio holds the hand once the stream goes quiet
        print(
            f"keypoints: stopped by Ctrl-C after sending {len(sent)} messages to {redact(cfg.url)}",
            flush=True,
        )
        return 1 if stats is not None and stats.errors else 0
    if stats is None:
        return 0
    print(f"keypoints: sent {stats.sent} messages to {redact(cfg.url)}, {len(stats.errors)} rejected")
    return 1 if stats.errors else 0
