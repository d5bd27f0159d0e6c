"""`cat-studio collect` on the local pool and on Ray (eval/engines.py), in one run on this machine.

The same EPISODES `board_wipe` demos (the scripted demonstrator, seeds 0.., recorded to HDF5 in a
temporary folder) through `eval.collect.collect` on each engine; every figure's wall time
includes what a run pays besides the episodes: the local pool's spawn and imports, the Ray
workers' imports and first scenes (Ray's own start, `ray_init_s`, is apart: on a cluster it is
already running). The engines take TURNS turns (local 1, local 2, Ray 1, Ray 2, again; a fresh
Ray each time) and a figure is the best of its turns, so a burst of other load on the shared
machine hurts one turn, not a figure.

Figures (<engine>: local_1w, one worker in this process; local_2w, the local pool of 2 worker
processes; ray_1cpu / ray_2cpu, a private Ray with 1 / 2 CPUs, RayEngine(num_cpus=N), what
`--engine ray --workers N` starts):
  collect_episodes_per_s_<engine>         demos per wall s of the whole collect call
  collect_steady_episodes_per_s_<engine>  from the first demo back to the last (start-up left out)
  collect_first_demo_s_<engine>           until the first demo is back (start-up + one demo)
  collect_ray_vs_local_2w                 ray_2cpu / local_2w, whole calls (goal: >= 0.9)
  collect_episode_s_1w                    wall s per demo on one worker, steady
  ray_task_overhead_ms                    per task: RAY_TASKS empty tasks through
                                          RayEngine.map_unordered on those 2 CPUs (submit, schedule,
                                          run, return, get), best turn
  ray_init_s                              starting a private Ray (the quickest)
  engines_bench_load_avg_1min             the machine's load while measuring
`BENCH_ENGINES_EPISODES` overrides EPISODES (and is reported).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from eval.collect import collect
from eval.datasets import make_jobs
from eval.engines import LocalEngine, RayEngine, Task

EPISODES = int(os.environ.get("BENCH_ENGINES_EPISODES", "30"))
RAY_TASKS = 200
TURNS = 2
ENGINES = {"local_1w": 1, "local_2w": 2, "ray_1cpu": 1, "ray_2cpu": 2}  # name: workers (Ray: CPUs)


def _noop(item: int) -> int:
    return item


class _Timed:
    """An engine that notes when each result comes back (to part start-up from the steady rate)."""

    def __init__(self, engine):
        self.engine, self.remote, self.parallel, self.stamps = engine, engine.remote, engine.parallel, []

    def map_unordered(self, task, items):
        for result in self.engine.map_unordered(task, items):
            self.stamps.append(time.perf_counter())
            yield result


def _measure(engine) -> dict:
    """{"rate": demos per s over the whole call, "steady": per s from the first demo back to the
    last, "first_s": s until the first demo came back}."""
    jobs = make_jobs([("board_wipe", None, EPISODES)], 0, "demonstrator")
    timed = _Timed(engine)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        results = collect(jobs, Path(tmp), progress=False, engine=timed)
        wall = time.perf_counter() - t0
        errors = [r["error"] for r in results if r["error"]]
        if errors:
            raise RuntimeError(f"bench_engines: {len(errors)} demos failed; first: {errors[0]}")
        assert len(list(Path(tmp).glob("*.h5"))) == EPISODES
    first, last = timed.stamps[0], timed.stamps[-1]
    return {"rate": EPISODES / wall, "steady": (EPISODES - 1) / (last - first), "first_s": first - t0}


def _best(runs: list[dict]) -> dict:
    return {
        "rate": max(r["rate"] for r in runs),
        "steady": max(r["steady"] for r in runs),
        "first_s": min(r["first_s"] for r in runs),
    }


def run() -> dict:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    out: dict = {"engines_bench_episodes": EPISODES}
    runs: dict[str, list[dict]] = {name: [] for name in ENGINES}
    inits, overhead = [], None
    for _ in range(TURNS):
        for name, workers in ENGINES.items():
            if name.startswith("local"):
                runs[name].append(_measure(LocalEngine(workers)))
                continue
            # a fresh Ray each turn: its workers are new processes (as for each job on a cluster),
            # so they pay their imports and first scenes in the timed call, as the local pool's do
            t0 = time.perf_counter()
            engine = RayEngine(num_cpus=workers)  # what --engine ray --workers N starts
            inits.append(time.perf_counter() - t0)
            try:
                runs[name].append(_measure(engine))
                if workers == 2:
                    list(engine.map_unordered(Task(_noop), range(20)))  # warm
                    t0 = time.perf_counter()
                    done = sorted(engine.map_unordered(Task(_noop), range(RAY_TASKS)))
                    assert done == list(range(RAY_TASKS))
                    took = 1000 * (time.perf_counter() - t0) / RAY_TASKS
                    overhead = took if overhead is None else min(overhead, took)
            finally:
                engine.close()
    out["ray_init_s"] = round(min(inits), 2)
    out["ray_task_overhead_ms"] = round(overhead, 2)
    for name, measured in runs.items():
        m = _best(measured)
        out[f"collect_episodes_per_s_{name}"] = round(m["rate"], 3)
        out[f"collect_steady_episodes_per_s_{name}"] = round(m["steady"], 3)
        out[f"collect_first_demo_s_{name}"] = round(m["first_s"], 2)
    out["collect_ray_vs_local_2w"] = round(
        out["collect_episodes_per_s_ray_2cpu"] / out["collect_episodes_per_s_local_2w"], 3
    )
    out["collect_episode_s_1w"] = round(1.0 / _best(runs["local_1w"])["steady"], 3)
    out["engines_bench_load_avg_1min"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key} = {value}")
