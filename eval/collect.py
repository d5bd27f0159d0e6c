"""`cat-studio collect`: scripted demonstrations in sim, written as episode files.

Each job (task, object, seed) runs `eval.rollout.run_episode` with the task's
scripted operator and writes through `crp.recorder.Recorder`, on an engine
(eval.engines): `--engine local` runs `--workers` spawned processes (every worker
builds its own MuJoCo scenes and recorder once), `--engine ray` one Ray task per demo,
whose worker records into a scratch folder of its own (`$CAT_STUDIO_SCRATCH` on that node,
default the system temp dir) and returns the file, which this process (the driver) writes
into `--out`: on a cluster the demos land on the driver's disk, no shared storage needed. Presets
are the paper's dataset compositions (appendix "Dataset Details"), the same
recipes `cat-studio eval` collects (eval.datasets):
  paper:  50 `grasp` demos for each of the 10 objects + 50 `free_space` (550)
  bottle: 100 `bottle_hold` demos, about 250 g poured at a near-constant rate (TRAINING_POUR)
  card:   150 `card_pick` demos
File names are `<task>[_<object>]_s<seed>.h5`, so parallel workers never collide.
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from eval.datasets import PRESETS, Job, demo_jobs, make_jobs
from eval.engines import Engine, LocalEngine, Task, check_flags, make_engine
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
    workers: int = 1  # worker processes (1: run in this process); --engine ray: a private Ray's CPUs
    seed: int = 0  # first seed; job i uses seed + i
    # scripted operator (scenes.make_operator); None: a preset's own (the grasp recipe's is
    # "corrective_split"), else "demonstrator"
    operator: str | None = None
    engine: Literal["local", "ray"] = "local"  # where demos run: local processes, or Ray tasks (.[cluster])
    # a running Ray cluster: "auto" (the one `ray start` began on this machine) or HOST:PORT; none: a
    # private Ray with --workers CPUs. Every node needs this checkout installed (same code)
    ray_address: str | None = None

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
        check_flags(self)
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


def _init_worker(out: str) -> None:
    from crp.recorder import Recorder

    _WORKER.clear()
    _WORKER["recorder"] = Recorder(out)
    _WORKER["scenes"] = {}


SCRATCH_ENV = "CAT_STUDIO_SCRATCH"  # where a Ray worker records before it returns the file


def _init_gather_worker() -> None:
    """A Ray worker's setup: a recorder into a scratch folder of its own on its node."""
    import atexit
    import shutil

    base = os.environ.get(SCRATCH_ENV) or None
    if base is not None:
        Path(base).mkdir(parents=True, exist_ok=True)
    scratch = tempfile.mkdtemp(prefix=f"cat-collect-{os.getpid()}-", dir=base)
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)  # a killed worker leaves it behind
    _init_worker(scratch)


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


def _run_job_gathered(job: Job) -> dict:
    """`_run_job` on a worker that may be on another machine: the demo's file comes back as
    `data` = (file name, bytes) and leaves the worker's scratch folder."""
    result = _run_job(job)
    if result["error"] is None:
        path = Path(result.pop("path"))
        result["data"] = (path.name, path.read_bytes())
        path.unlink()
    return result


def _land(result: dict, out: Path) -> dict:
    """Write a gathered demo into `out` under the name a local worker's recorder would have given
    it (`<name>-2.h5` beside an existing file), atomically (a killed driver leaves no half file
    under a final name), and give the result its path there."""
    data = result.pop("data", None)
    if data is None:
        return result
    name, content = data
    stem, k = name.removesuffix(".h5"), 1
    path = out / name
    while path.exists() or path.with_name(path.name + ".partial").exists():
        k += 1
        path = out / f"{stem}-{k}.h5"
    tmp = out / f".{path.name}.landing"
    tmp.write_bytes(content)
    tmp.replace(path)
    result["path"] = str(path)
    return result


def collect(
    jobs: list[Job], out: Path, workers: int = 1, progress: bool = True, engine: Engine | None = None
) -> list[dict]:
    """Run the jobs on `engine` (default: a local pool of `workers` processes); returns one result
    dict per job, in the order they finished."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    engine = engine or LocalEngine(workers)
    if engine.remote:
        task = Task(_run_job_gathered, setup=_init_gather_worker)
    else:
        task = Task(_run_job, setup=_init_worker, setup_args=(str(out),))
    bar = tqdm(total=len(jobs), desc="collect", unit="ep", disable=not progress)
    results, failed = [], 0
    try:
        for res in engine.map_unordered(task, jobs):
            results.append(_land(res, out))
            failed += res["error"] is not None
            bar.set_postfix(ok=len(results) - failed, failed=failed, refresh=False)
            bar.update()
    finally:
        bar.close()
        if _WORKER.get("recorder") is not None:  # the in-process worker of a 1-worker local engine
            _WORKER["recorder"].close()
            _WORKER.clear()
    # pool workers' recorders are daemon threads: every job already waited for its file
    return results


def main(cfg: Config) -> int:
    jobs = plan_jobs(cfg)
    with make_engine(cfg.engine, cfg.workers, cfg.ray_address) as engine:
        results = collect(jobs, Path(cfg.out), engine=engine)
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
