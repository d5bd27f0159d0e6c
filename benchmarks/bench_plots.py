"""What the live plots cost the control loop: tick time at 30 Hz with the studio's plots on vs off.

The studio as `bench_loop.py` runs it (sim LEAP, grasp scene, "CRP w/ current", Rerun saved to a
file, the viser UI thread redrawing), no browser connected, no recording. The plots are switched
on and off in alternating phases of one run (so drift on a shared machine falls on both), the
hand opening and closing throughout.

Figures:
- `plots_on_tick_ms_p50` / `_p99`, `plots_off_tick_ms_p50` / `_p99`: one tick's work (all stages);
- `plots_on_ui_stage_ms_p50`, `plots_off_ui_stage_ms_p50`: the UI sinks' share of it (the plot
  sink's row copy is in it when on);
- `plots_redraws_per_s`: the plots' redraw rate while on (goal: `app.ui_plots.PLOT_HZ`).

On a shared 2-core machine the on / off difference of the tick figures moves from run to run by
more than the plots cost (four runs gave -0.3 to +4.7 ms at p50, -3.7 to +9.4 ms at p99); the
ui-stage figures (the sink's own copy, ~0.1 ms a tick) are the steadier ones.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_loop import _checkpoint, _motion, _studio  # noqa: E402

PHASE_S = 3.0
PHASES = 6  # on, off, on, off, ...


def run() -> dict:
    from teleop.assist import CRP_CURRENT, load_crp_assist

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        studio = _studio(tmp)
        try:
            spec, ui = studio.spec, studio.ui
            ckpt, _ = _checkpoint(spec, tmp)
            studio.loop.set_assist(CRP_CURRENT, load_crp_assist(ckpt, CRP_CURRENT, spec))
            studio.loop.set_mode(CRP_CURRENT)
            state = {"on": True}
            ticks: list[tuple[bool, dict]] = []
            studio.loop.sinks.append(lambda rec: ticks.append((state["on"], rec.timings)))
            time.sleep(1.0)  # warm-up (torch's first calls)
            ticks.clear()
            k, on_s, redraws = 0, 0.0, 0
            for phase in range(PHASES):
                state["on"] = phase % 2 == 0
                ui.plots.set_on(state["on"])
                r0, t0 = ui.plots.redraws, time.perf_counter()
                t_end = t0 + PHASE_S
                while time.perf_counter() < t_end:
                    _motion(studio.loop, spec, k)
                    k += 1
                    time.sleep(1 / 30)
                if state["on"]:
                    on_s += time.perf_counter() - t0
                    redraws += ui.plots.redraws - r0
            assert studio.loop.mode == CRP_CURRENT, f"the loop fell back to {studio.loop.mode}"
            rows = [(on, dict(t)) for on, t in ticks]
        finally:
            studio.close()
    out = {}
    for on, name in ((True, "on"), (False, "off")):
        sel = [t for o, t in rows if o == on]
        totals = np.array([sum(t.values()) for t in sel])
        out[f"plots_{name}_tick_ms_p50"] = round(float(np.percentile(totals, 50)), 3)
        out[f"plots_{name}_tick_ms_p99"] = round(float(np.percentile(totals, 99)), 3)
        out[f"plots_{name}_ui_stage_ms_p50"] = round(float(np.median([t.get("ui", 0.0) for t in sel])), 3)
        out[f"plots_{name}_ticks"] = len(sel)
    out["plots_redraws_per_s"] = round(redraws / on_s, 2)
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key} = {value}")
