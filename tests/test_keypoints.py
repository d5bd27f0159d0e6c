"""The keypoint stream: protocol checks, the WebSocket server and the reference client, on a real socket."""

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from hands.models import build_hand_mjspec
from hands.spec import get_hand
from teleop.keypoint_client import (
    Config,
    KeypointClientError,
    load_sequence,
    main,
    save_sequence,
    stream,
    synthetic_messages,
)
from teleop.keypoint_protocol import (
    KeypointMessage,
    KeypointProtocolError,
    SenderClock,
    handshake_refusal,
    parse,
)
from teleop.keypoint_server import KeypointServer, KeypointServerError
from teleop.retarget import KeypointRetargeter, human_hand_keypoints

TOKEN = "s3cret-token"
STUDIO_ORIGIN = "http://127.0.0.1:8080"


@pytest.fixture(scope="module")
def retargeter():
    spec = get_hand("leap")
    return KeypointRetargeter(spec, build_hand_mjspec(spec).compile())


@pytest.fixture(scope="module")
def server(retargeter):
    """One server for the tests that only stream to it (starting one takes a few seconds)."""
    with KeypointServer(retargeter, port=0, token=TOKEN, allowed_origins=(STUDIO_ORIGIN,)) as srv:
        yield srv


def eventually(condition, timeout: float = 10.0) -> bool:
    """True once `condition()` is (the server's counters reach us through its process)."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def settle(server, received: int, timeout: float = 20.0):
    """Wait until the server has read `received` messages in all and taken each of them (solved,
    superseded or rejected); returns its stats."""
    deadline = time.monotonic() + timeout
    while True:
        s = server.stats()
        done = s.accepted + s.superseded + s.malformed + s.dropped
        if (s.received >= received and done >= s.received) or time.monotonic() > deadline:
            return s
        time.sleep(0.02)


def _wire(**overrides) -> str:
    msg = {"type": "keypoints", "t": 0.0, "frame": "mediapipe_world"}
    msg["points"] = human_hand_keypoints(0.3, "right").tolist()
    msg.update(overrides)
    return json.dumps({k: v for k, v in msg.items() if v is not None})


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"type": "pose"}, "type"),
        ({"t": "soon"}, "t"),
        ({"frame": "camera"}, "frame"),
        ({"points": [[0, 0, 0]] * 20}, "points"),
        ({"points": [[0, 0, 0]] * 3 + [[0, 0]] + [[0, 0, 0]] * 17}, "points[3]"),
        ({"points": [[0, 0, 0]] * 5 + [[0, True, 0]] + [[0, 0, 0]] * 15}, "points[5][1]"),
        ({"handedness": "both"}, "handedness"),
        ({"extra": 1}, "extra"),
    ],
)
def test_bad_messages_name_the_field(overrides, field):
    with pytest.raises(KeypointProtocolError) as err:
        parse(_wire(**overrides))
    assert err.value.field == field
    reply = json.loads(err.value.to_reply())
    assert reply["type"] == "error" and reply["field"] == field


def test_message_round_trips_through_json():
    pts = human_hand_keypoints(0.6, "left")
    msg = parse(KeypointMessage(t=1.5, points=pts, handedness="left").to_json())
    assert msg.t == 1.5 and msg.handedness == "left"
    np.testing.assert_allclose(msg.points, pts, atol=1e-6)


def test_stream_drives_joint_targets_and_errors_come_back(retargeter):
    spec = retargeter.spec
    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    with KeypointServer(retargeter, port=0, token=None) as server:
        assert server.latest() is None
        # an open hand, then a fist: the targets follow, within the limits
        opened = [KeypointMessage(t=i / 30, points=human_hand_keypoints(0.0, "right")) for i in range(10)]
        stats = stream(server.url, iter(opened), paced=True)
        assert stats.sent == 10 and stats.errors == ()
        settle(server, 10)
        _, q_open = server.latest()
        fist = [KeypointMessage(t=1 + i / 30, points=human_hand_keypoints(1.0, "right")) for i in range(30)]
        t_sent = time.monotonic()
        stream(server.url, iter(fist), paced=True)
        s = settle(server, 40)
        stamp, q_fist = server.latest()
        assert t_sent < stamp < time.monotonic()  # the arrival of a message of this stream
        assert server.latest_message().t == pytest.approx(1 + 29 / 30)  # the last message is never lost
        assert np.all(q_fist >= lo - 1e-9) and np.all(q_fist <= hi + 1e-9)
        closing = np.asarray(spec.closed_pose) - np.asarray(spec.open_pose)
        assert float(np.dot(q_fist - q_open, closing)) > 0.2 * float(np.dot(closing, closing))
        assert s.received == 40 and s.accepted + s.superseded == 40 and s.malformed == 0
        # a left hand on a right robot is rejected with the field named; the last good target stays
        left = KeypointMessage(t=3.0, points=human_hand_keypoints(0.5, "left"), handedness="left")
        stats = stream(server.url, iter([left]), paced=False)
        assert len(stats.errors) == 1 and stats.errors[0].startswith("handedness:")
        s = settle(server, 41)
        assert s.malformed == 1 and s.last_error.startswith("handedness:") and server.latest()[0] == stamp


def test_server_refuses_a_remote_bind_without_the_flag(retargeter):
    with pytest.raises(KeypointServerError, match="not a loopback address"):
        KeypointServer(retargeter, host="0.0.0.0", port=0, token=None)


def test_port_in_use_is_a_clear_error(retargeter, server):
    with pytest.raises(KeypointServerError, match=f"cannot listen on 127.0.0.1:{server.port}"):
        KeypointServer(retargeter, port=server.port, token=None).start()


def test_a_retargeter_that_cannot_reach_the_keypoint_process_is_a_clear_error():
    with pytest.raises(KeypointServerError, match="cannot hand the retargeter to the keypoint process"):
        KeypointServer(lambda points: points[:16, 0], port=0, token=None).start()


def test_client_replays_a_saved_sequence(tmp_path, server):
    path = tmp_path / "seq.json"
    save_sequence(path, list(synthetic_messages(rate_hz=60, period_s=0.5, duration_s=0.5)))
    assert len(load_sequence(path)) == 30
    before = server.stats().received
    # the address and --token, as a user who copied only the token would run it
    rc = main(Config(url=server.address, token=TOKEN, file=path))
    s = settle(server, before + 30)
    assert rc == 0 and s.received == before + 30 and s.malformed == 0


def test_client_reports_bad_files_and_sources(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([json.loads(_wire()), json.loads(_wire(t=-1.0, frame="camera"))]))
    with pytest.raises(KeypointClientError, match=r"bad.json: message \[1\] frame"):
        load_sequence(bad)
    assert main(Config(synthetic=True, file=bad)) == 2  # two sources at once
    with pytest.raises(KeypointClientError, match="cannot connect"):
        stream("ws://127.0.0.1:9", iter([]), paced=False)


# --- who may connect: origin, token, one sender at a time --------------------------------------
@pytest.mark.parametrize(
    ("path", "headers", "refused"),
    [
        ("/", {}, "missing session token"),
        ("/?token=nope", {}, "wrong session token"),
        ("/", {"Authorization": "Bearer nope"}, "wrong session token"),
        (f"/?token={TOKEN}", {"Origin": "http://evil.example"}, "origin 'http://evil.example' may not"),
        (f"/?token={TOKEN}", {"Origin": "null"}, "origin 'null' may not"),
        (f"/?token={TOKEN}", {}, None),
        ("/", {"Authorization": f"Bearer {TOKEN}"}, None),
        (f"/?token={TOKEN}", {"Origin": STUDIO_ORIGIN}, None),
    ],
)
def test_handshake_checks_origin_and_token(path, headers, refused):
    out = handshake_refusal(path, headers, token=TOKEN, allowed_origins=(STUDIO_ORIGIN,))
    if refused is None:
        assert out is None
    else:
        status, reason = out
        assert status == 403 and refused in reason


def test_without_a_token_only_the_origin_is_checked():
    assert handshake_refusal("/", {}, token=None, allowed_origins=()) is None
    status, reason = handshake_refusal("/", {"Origin": STUDIO_ORIGIN}, token=None, allowed_origins=())
    assert status == 403 and "allowed origins: none" in reason and "--allow-origin" in reason


def refusal(url: str, **connect_kw) -> tuple[int, str]:
    """(HTTP status, body) of a handshake the server refuses."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with pytest.raises(InvalidStatus) as err:
        connect(url, open_timeout=10, **connect_kw).close()
    return err.value.response.status_code, err.value.response.body.decode()


def test_foreign_origins_and_missing_tokens_are_refused_at_the_handshake(server):
    refused = server.stats().refused
    status, body = refusal(server.url, origin="http://evil.example")  # a page on another site
    assert status == 403 and "origin 'http://evil.example' may not drive the hand" in body
    status, body = refusal(server.address)
    assert status == 403 and "missing session token" in body
    with pytest.raises(
        KeypointClientError, match=r"refused the connection \(HTTP 403\): wrong session token"
    ):
        stream(server.address, iter([]), paced=False, token="guess")
    assert eventually(lambda: server.stats().refused == refused + 3)
    # the studio's own page may connect
    from websockets.sync.client import connect

    connect(server.url, open_timeout=10, origin=STUDIO_ORIGIN).close()


def test_a_second_sender_is_refused_while_one_is_connected(server, capsys):
    from websockets.sync.client import connect

    def sender_is(connected: bool) -> bool:
        return eventually(lambda: (server.stats().sender is not None) == connected)

    with connect(server.url, open_timeout=10) as first:
        assert sender_is(True)
        status, body = refusal(server.url)
        assert status == 409 and "one sender at a time" in body
        assert main(Config(url=server.url, synthetic=True, duration_s=0.1)) == 2
        assert "refused the connection (HTTP 409): another keypoint sender" in capsys.readouterr().err
        first.send(KeypointMessage(t=0.0, points=human_hand_keypoints(0.2, "right")).to_json())
    assert sender_is(False)  # once it left, the next one may drive the hand
    assert stream(server.url, iter([KeypointMessage(t=1.0, points=human_hand_keypoints(0.3))])).sent == 1


def test_the_client_takes_the_token_from_the_url_or_the_flag_not_two_different_ones(server):
    with pytest.raises(
        KeypointClientError, match=r"--token differs from the token in the URL ws://.*token=\.\.\."
    ):
        stream(server.url, iter([]), paced=False, token="other")
    assert TOKEN not in str(server.address)


def test_sender_clock_ages_messages_that_waited_in_transit():
    clock = SenderClock(drift=0.0)
    # a sender at 30 Hz whose clock is 1000 s behind ours, 2 ms transit: nothing waited
    ages = [clock.age(1000.0 + k / 30 + 0.002, k / 30) for k in range(30)]
    assert max(ages) == pytest.approx(0.0, abs=1e-9)
    # then a stall: the next 10 messages arrive together 0.5 s late; each is as old as it waited
    arrival = 1000.0 + 40 / 30 + 0.002
    ages = [clock.age(arrival, k / 30) for k in range(30, 40)]
    np.testing.assert_allclose(ages, [(40 - k) / 30 for k in range(30, 40)], atol=1e-9)
    # a t that stops increasing carries no information
    assert clock.age(arrival + 1.0, 39 / 30) == 0.0
    # a t that runs faster than our clock only ever lowers the estimate: messages age from arrival
    fast = SenderClock()
    assert all(fast.age(5.0 + k * 0.01, k * 1.0) == 0.0 for k in range(20))


def test_studio_follows_the_stream_and_holds_when_it_goes_quiet(tmp_path):
    import socket
    import time

    from app.studio import Config as StudioConfig
    from app.studio import Studio

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    kp = free_port()
    studio = Studio(StudioConfig(keypoint_port=kp, rerun="off", http_port=free_port(), out=tmp_path))
    # the wiring is under test here, not the 250 ms rule (tests/test_keypoint_flood.py): a longer
    # watchdog lets the slow solves of a loaded machine still count as fresh
    studio.loop.cfg = replace(studio.loop.cfg, stream_timeout_s=1.0)
    studio.start()
    try:
        spec = studio.spec
        q0 = studio.loop.q_cmd
        # 2 s of a fist: once warm-started on it, solves are quick even on a loaded machine
        fist = [KeypointMessage(t=i / 30, points=human_hand_keypoints(1.0, "right")) for i in range(60)]
        with pytest.raises(KeypointClientError, match="HTTP 403"):  # the token is on by default
            stream(f"ws://127.0.0.1:{kp}", iter(fist), paced=True)
        assert studio.keypoints.url.startswith(f"ws://127.0.0.1:{kp}/?token=")
        assert stream(studio.keypoints.url, iter(fist), paced=True).errors == ()
        closing = np.asarray(spec.closed_pose) - np.asarray(spec.open_pose)
        closed = float(np.dot(studio.loop.q_cmd - q0, closing)) / float(np.dot(closing, closing))
        assert closed > 0.2, (studio.keypoints.stats(), studio.loop.stats)
        # the status panel counts what the stream did
        assert eventually(lambda: "**Keypoints:** no sender · accepted" in studio.ui.status.content)
        assert "superseded" in studio.ui.status.content and "latency" in studio.ui.status.content
        deadline = time.monotonic() + 5.0  # the watchdog fires 1 s after the last message
        while not any("quiet" in w for w in studio.loop.warnings) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any("holding target" in w for w in studio.loop.warnings)
    finally:
        studio.close()


def test_the_client_says_what_it_streams_and_stops_cleanly_on_ctrl_c(server):
    """SIGINT while streaming: exit status 0, no traceback, one line saying how much was sent."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    before = server.stats().received
    args = [sys.executable, "-m", "app.cli", "keypoints", "--synthetic", "--url", server.url]
    proc = subprocess.Popen(args, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("keypoints: streaming 21 hand keypoints per message"), first
        assert "a synthetic right hand opening and closing every 4 s, 30 messages/s, until Ctrl-C" in first
        assert TOKEN not in first and "token=..." in first  # the key to the hand is not printed
        assert eventually(lambda: server.stats().received >= before + 5, timeout=30)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    (line,) = [x for x in out.splitlines() if x.startswith("keypoints: stopped by Ctrl-C")]
    sent = int(line.split("after sending ")[1].split()[0])
    assert sent >= 5 and line.endswith("token=...")
