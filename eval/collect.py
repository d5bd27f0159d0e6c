"""`cat-studio collect`: scripted demonstrations in sim, written as episode files.

Each job (task, object, seed) runs `eval.rollout.run_episode` with the task's
scripted operator and writes through `crp.recorder.Recorder`, in parallel
worker processes (spawn: every worker builds its own MuJoCo scenes). Presets
are the paper's dataset compositions (appendix "Dataset Details"), the same
recipes `cat-studio eval` collects (eval.datasets):
  paper:  50 `grasp` demos for each of the 10 objects + 50 `free_space` (550)
  bottle: 100 `bottle_hold` demos, about 250 g poured at a near-constant rate (TRAINING_POUR)
  card:   150 `card_pick` demos
File names are `<task>[_<object>]_s<seed>.h5`, so parallel workers never collide.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from eval.datasets import PRESETS, Job, demo_jobs, make_jobs
from hands.errors import CatStudioError
from scenes import OBJECT_HELP, TASK_HELP


@dataclass(frozen=True)
class Config:
    """Record scripted demonstrations in sim to HDF5 episode files."""

    task: Annotated[str | None, tyro.conf.arg(help=TASK_HELP + "; not needed with --preset")] = None
    episodes: int = 10  # number of demos for --task
    out: Path = Path("recordings/sim")  # output folder
    object: Annotated[str | None, tyro.conf.arg(help=OBJECT_HELP)] = None
    preset: Literal["paper", "bottle", "card"] | None = None  # a paper dataset composition
    workers: int = 1  # worker processes (1: run in this process)
    seed: int = 0  # first seed; job i uses seed + i
    # scripted operator (scenes.make_operator); None: a preset's own (the grasp recipe's is
    # "corrective_split"), else "demonstrator"
    operator: str | None = None

    def validate(self) -> None:
        """Parse-time checks (`hands.argcheck`), run by `cat-studio` before anything is written."""
        import importlib
        import inspect

        from hands import argcheck as a
        from scenes import SCENES, scene_class
        from scenes.objects import OBJECTS

        a.one_of(self, "task", SCENES)
        a.one_of(self, "object", OBJECTS)
        a.at_least(self, "episodes", 1)
        a.at_least(self, "workers", 1, 4 * (os.cpu_count() or 1))
        a.at_least(self, "seed", 0)
        a.out_dir(self, "out")
        try:
            jobs = plan_jobs(self)
        except CatStudioError as exc:
            raise a.ConfigError(str(exc)) from None
        for task in sorted({j.task for j in jobs}):
            if (
                self.object is not None
                and "object" not in inspect.signature(scene_class(task).__init__).parameters
            ):
                raise a.ConfigError(f"--object {self.object!r}: task {task!r} takes no object")
            operators = importlib.import_module(SCENES[task].split(":")[0]).OPERATORS
            if self.operator is not None and self.operator not in operators:
                raise a.ConfigError(
                    f"--operator {self.operator!r}: expected one of {', '.join(operators)} (task {task})"
                )


class CollectError(CatStudioError):
    """Bad collect arguments (unknown task or object, nothing to do)."""


def plan_jobs(cfg: Config) -> list[Job]:
    """The (task, object, seed) list for a config; seeds are unique within a run."""
    if cfg.preset is not None:
        if cfg.task is not None or cfg.object is not None:
            raise CollectError("--preset sets the tasks and objects itself; drop --task/--object")
        if cfg.preset not in PRESETS:
            raise CollectError(f"unknown preset {cfg.preset!r}; presets: {', '.join(PRESETS)}")
        return demo_jobs(PRESETS[cfg.preset], first_seed=cfg.seed, operator=cfg.operator)
    if cfg.task is None:
        raise CollectError(f"give --task TASK (or --preset {'|'.join(PRESETS)})")
    if cfg.episodes < 1:
        raise CollectError(f"--episodes must be >= 1, got {cfg.episodes}")
    if cfg.object is not None:
        from scenes.objects import get_object

        get_object(cfg.object)  # a clear error listing the objects
    return make_jobs([(cfg.task, cfg.object, cfg.episodes)], cfg.seed, cfg.operator or "demonstrator")


# --- worker side ------------------------------------------------------------------------
_WORKER: dict = {}  # per process: out dir, recorder, scenes by (task, object)


def _init_worker(out: str, parent: int | None = None) -> None:
    from crp.recorder import Recorder
    from eval.workers import die_with_parent

    if parent is not None:
        die_with_parent(parent)
    _WORKER.clear()
    _WORKER["recorder"] = Recorder(out)
    _WORKER["scenes"] = {}


def _run_job(job: Job) -> dict:
    """Run one job in this process; never raises (the error goes back in the result)."""
    from eval.rollout import run_episode
    from scenes import SCENES, make_operator, make_scene

    result = {"task": job.task, "object": job.object, "seed": job.seed, "error": None}
    try:
        SCENES.setdefault(job.task, job.scene_target)
        key = (job.task, job.object, job.scene_kwargs)
        if key not in _WORKER["scenes"]:
            kwargs = {"object": job.object} if job.object else {}
            kwargs.update(dict(job.scene_kwargs))
            scene = make_scene(job.task, seed=job.seed, **kwargs)
            _WORKER["scenes"][key] = (scene, make_operator(job.operator, scene))
        scene, operator = _WORKER["scenes"][key]
        rec = _WORKER["recorder"]
        out = run_episode(scene, operator, recorder=rec, seed=job.seed, name=job.name)
        rec.wait()
        if rec.error is not None:
            raise rec.error
        result.update(success=out["success"], frames=out["frames"], path=out["path"])
    except Exception as exc:  # noqa: BLE001 - one failed job must not end the collection
        result["error"] = f"{type(exc).__name__}: {exc}"
    return result


def collect(jobs: list[Job], out: Path, workers: int = 1, progress: bool = True) -> list[dict]:
    """Run the jobs, `workers` processes at a time; returns one result dict per job."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(jobs), desc="collect", unit="ep", disable=not progress)
    results = []
    if workers <= 1:
        _init_worker(str(out))
        try:
            for job in jobs:
                results.append(_run_job(job))
                bar.update()
        finally:
            _WORKER["recorder"].close()
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(str(out), os.getpid())) as pool:
            for res in pool.imap_unordered(_run_job, jobs):
                results.append(res)
                bar.update()
            pool.close()
            pool.join()  # workers' recorders are daemon threads: every job already waited for its file
    bar.close()
    return results


def main(cfg: Config) -> int:
    jobs = plan_jobs(cfg)
    results = collect(jobs, Path(cfg.out), workers=cfg.workers)
    failed = [r for r in results if r["error"]]
    done = [r for r in results if not r["error"]]
    flags = [bool(r["success"]) for r in done if r.get("success") is not None]
    rate = f"{100.0 * sum(flags) / len(flags):.1f} %" if flags else "n/a"
    frames = sum(r["frames"] for r in done)
    print(f"collect: {len(done)} episodes in {cfg.out} ({frames} frames), success {rate}")
    for r in failed[:10]:
        print(f"  failed: {r['task']} {r['object'] or ''} seed {r['seed']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


__all__ = ["Config", "Job", "collect", "main", "plan_jobs"]
