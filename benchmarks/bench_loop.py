"""The studio's control loop with everything on: sim LEAP hand in the grasp scene, "CRP w/ current",
Rerun telemetry (saved to a file), an episode being recorded (with its .rrd) and the viser UI running.

Figures:
- `loop_tick_ms_p50`, `loop_tick_ms_p99`: time of one tick (all stages) while paced at 30 Hz;
- `loop_stage_ms_<stage>`: median per stage (physics, policy, telemetry, recording, ui, input);
- `loop_rate_hz_paced`: the rate the paced loop achieved (its own estimate, median);
- `loop_max_hz`: ticks/s of the unpaced loop, everything still on (goal >= 100).

The policy is the shipped leap "CRP w/ current" checkpoint when crp/checkpoints/ has one, else an
untrained model of the paper's size (inference cost does not depend on the weights).
"""

from __future__ import annotations

import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PACED_S = 6.0
UNPACED_TICKS = 600


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint(spec, tmp: Path) -> tuple[Path, str]:
    from app.studio import CHECKPOINT_DIR, find_checkpoints
    from crp.checkpoint import untrained_checkpoint
    from teleop.assist import CRP_CURRENT

    shipped = find_checkpoints(CHECKPOINT_DIR, spec)[CRP_CURRENT]
    if shipped:
        return shipped[0], shipped[0].name
    return untrained_checkpoint(tmp / "leap_untrained_current.pt", spec), "untrained"


def _motion(loop, spec, k: int) -> None:
    """A slow open/close of the whole hand, so the policy and the contacts have work to do."""
    g = 0.5 - 0.5 * np.cos(2 * np.pi * k / 90)
    lo, hi = np.asarray(spec.open_pose), np.asarray(spec.closed_pose)
    loop.set_command(lo + g * (hi - lo))


def _studio(tmp: Path, **extra):
    """The benchmarks' studio: sim LEAP in the default scene, Rerun saved to a file in `tmp`, no
    shipped checkpoints (the caller loads its own), UI on a free port."""
    from app.studio import Config, Studio

    cfg = Config(
        rerun="save",
        rerun_path=tmp / "live.rrd",
        http_port=_free_port(),
        out=tmp / "recordings",
        checkpoints=tmp / "none",
        **extra,
    )
    return Studio(cfg).start()


def run() -> dict:
    from teleop.assist import CRP_CURRENT, load_crp_assist

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        studio = _studio(tmp, episode_rrd=True)
        try:
            spec = studio.spec
            ckpt, ckpt_name = _checkpoint(spec, tmp)
            studio.loop.set_assist(CRP_CURRENT, load_crp_assist(ckpt, CRP_CURRENT, spec))
            studio.loop.set_mode(CRP_CURRENT)
            studio.session.start()
            timings: list[dict] = []
            studio.loop.sinks.append(lambda rec: timings.append(rec.timings))  # completed after the sinks
            time.sleep(1.0)  # warm-up (torch's first calls)
            timings.clear()
            rates = []
            t_end = time.perf_counter() + PACED_S
            k = 0
            while time.perf_counter() < t_end:
                _motion(studio.loop, spec, k)
                k += 1
                time.sleep(1 / 30)
                rates.append(studio.loop.stats.rate_hz)
            paced = [dict(t) for t in timings]
            studio.loop.stop()  # unpaced from here on, on this thread; the UI thread keeps running
            assert studio.loop.mode == CRP_CURRENT, f"the loop fell back to {studio.loop.mode}"
            t0 = time.perf_counter()
            for i in range(UNPACED_TICKS):
                _motion(studio.loop, spec, k + i)
                studio.loop.step_once()
            max_hz = UNPACED_TICKS / (time.perf_counter() - t0)
            frames = studio.session.stop()
            studio.session.finish(False)
            dropped = studio.telemetry.dropped
        finally:
            studio.close()
    totals = np.array([sum(t.values()) for t in paced])
    out = {
        "loop_tick_ms_p50": round(float(np.percentile(totals, 50)), 3),
        "loop_tick_ms_p99": round(float(np.percentile(totals, 99)), 3),
        "loop_rate_hz_paced": round(float(np.median(rates[len(rates) // 4 :])), 2),
        "loop_max_hz": round(float(max_hz), 1),
        "loop_ticks_measured_paced": len(paced),
        "loop_frames_recorded": int(frames),
        "loop_telemetry_dropped": int(dropped),
        "loop_checkpoint": ckpt_name,
    }
    for stage in ("physics", "policy", "telemetry", "recording", "ui", "input"):
        vals = [t[stage] for t in paced if stage in t]
        out[f"loop_stage_ms_{stage}"] = round(float(np.median(vals)), 3)
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key} = {value}")
