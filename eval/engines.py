"""Where batch work runs: worker processes on this machine (`local`) or a Ray cluster (`ray`).

`cat-studio collect` and `eval` hand their units of work (a demo, a model training, an episode)
to an engine as a `Task` (a function of one item, and what a worker sets up once) and a list of
items; `Engine.map_unordered` yields one result per item as they finish. The caller keeps all
that outlives a run (files, episodes.jsonl, the progress bar), so the items and their keys are
the same whichever engine runs them, and either engine resumes the other's run.

- `LocalEngine(workers)`: the spawn process pool the commands always had. workers <= 1 runs in
  this process; more are workers that die with this process (eval.workers.die_with_parent).
- `RayEngine(address)`: every item is a Ray task (`Task.cpus`/`Task.gpus` are its resource
  request). address None starts a private Ray on this machine with `num_cpus` CPUs that ends with
  the engine; "auto" or HOST:PORT joins a running cluster (`ray start`). A task lost with its
  worker or node is run again by Ray (`max_retries`); a killed driver takes its tasks with it
  (Ray ends a job's workers when its driver goes; a private Ray's processes end with the driver).
  Ray keeps its worker processes between tasks, and a Task's setup runs once per worker process,
  so what a worker builds (MuJoCo scenes, loaded policies, torch) is paid once per worker.

On a cluster a task may run on another machine: `Engine.remote` says so, and then results come
back as data (collect returns each demo's file as bytes, which the driver writes), never as paths
on a worker's disk. What workers *read* (a dataset to train on, a checkpoint to roll out) must be
at the same path on every node: `RayEngine.check_shared(folder)` checks that before `eval` runs.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hands.errors import CatStudioError

ENGINES = ("local", "ray")
RAY_INSTALL = 'pip install -e ".[cluster]"'  # the optional extra that brings Ray (pyproject.toml)


class EngineError(CatStudioError):
    """An engine could not start, or a task failed in a way that stops the run."""


class WorkerLost(EngineError):
    """A worker process (or a node) died and its work could not be finished."""


@dataclass(frozen=True)
class Task:
    """One kind of work.

    fn:         item -> result, at module level (workers import it by name). It should not raise
                for a bad item (put the error in the result): an exception stops the whole map.
    setup:      run once in each worker process before its first item (imports, thread counts,
                caches); None: nothing.
    setup_args: its arguments (hashable: a worker runs each distinct setup once).
    cpus, gpus: what one item reserves on a Ray node (the local engine runs one item per worker).
    """

    fn: Callable[[Any], Any]
    setup: Callable[..., None] | None = None
    setup_args: tuple = ()
    cpus: float = 1.0
    gpus: float = 0.0


class Engine:
    """What LocalEngine and RayEngine share."""

    name: str = ""
    remote: bool = False  # whether a task may run on another machine than the driver
    parallel: bool = True  # whether items run in other processes, several at once

    def map_unordered(self, task: Task, items: Sequence) -> Iterator[Any]:
        """Run task.fn on every item; yield the results in the order they finish."""
        raise NotImplementedError

    def check_shared(self, folder: Path) -> None:
        """Raise EngineError unless every worker sees `folder` at the same path (local: they do)."""

    def close(self) -> None:
        """Release the workers (and a cluster this engine started)."""

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- local -----------------------------------------------------------------------------------


def _local_setup(parent: int, setup: Callable[..., None] | None, args: tuple) -> None:
    from eval.workers import die_with_parent

    die_with_parent(parent)
    if setup is not None:
        setup(*args)


class LocalEngine(Engine):
    """`workers` spawn processes on this machine (workers <= 1: in this process, no pool)."""

    name = "local"

    def __init__(self, workers: int = 1):
        self.workers = int(workers)
        self.parallel = self.workers > 1

    def map_unordered(self, task: Task, items: Sequence) -> Iterator[Any]:
        items = list(items)
        if not items:
            return
        if not self.parallel:
            if task.setup is not None:  # once per map, as a fresh pool's workers would
                task.setup(*task.setup_args)
            for item in items:
                yield task.fn(item)
            return
        yield from self._pool(task, items)

    def _pool(self, task: Task, items: list) -> Iterator[Any]:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        pool = ProcessPoolExecutor(
            min(self.workers, len(items)),
            mp_context=mp.get_context("spawn"),  # every worker builds its own MuJoCo models
            initializer=_local_setup,
            initargs=(os.getpid(), task.setup, task.setup_args),
        )
        try:
            futures = [pool.submit(task.fn, item) for item in items]
            for fut in as_completed(futures):
                yield fut.result()
        except BrokenProcessPool as exc:
            raise WorkerLost(f"a worker process died ({exc})") from None
        finally:
            # a consumer that stops early (an error, Ctrl-C) must not wait for the items not begun
            pool.shutdown(wait=True, cancel_futures=True)


# --- ray -------------------------------------------------------------------------------------

_DONE_SETUPS: set = set()  # in a Ray worker process: the setups it has run


def _ray_run(fn: Callable[[Any], Any], setup: Callable[..., None] | None, setup_args: tuple, item: Any):
    """What a Ray task runs: the Task's setup once per worker process, then fn(item)."""
    key = (setup, setup_args)
    if setup is not None and key not in _DONE_SETUPS:
        setup(*setup_args)
        _DONE_SETUPS.add(key)
    return fn(item)


def _probe_file(path: str, token: str) -> bool:
    """On a node: whether `path` exists there with `token` in it (RayEngine.check_shared)."""
    try:
        return Path(path).read_text() == token
    except OSError:
        return False


def import_ray():
    """The ray module, or an EngineError that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise EngineError(f"--engine ray needs Ray, which is not installed ({exc}): {RAY_INSTALL}") from None
    return ray


class RayEngine(Engine):
    """Tasks on a Ray cluster: a running one (`address`: "auto" or HOST:PORT) or, with address None,
    a private one on this machine with `num_cpus` CPUs, shut down by `close()`. In a process that
    has already called `ray.init`, it uses that Ray and leaves it running.

    max_retries: how often Ray runs a task again whose worker or node died (Ray's default: 3).
    object_store_mb: a private Ray's object store (results are small: outcome records, demo files).
    A cluster's nodes set their workers' priority themselves: `RAY_worker_niceness=0 ray start ...`
    on a machine shared with other work (Ray's default, 15, lowers it).
    """

    name = "ray"
    remote = True

    def __init__(
        self,
        address: str | None = None,
        num_cpus: int | None = None,
        max_retries: int = 3,
        object_store_mb: int = 256,
    ):
        ray = import_ray()
        self.address = address
        self.max_retries = int(max_retries)
        self._owns = False  # whether close() ends this process's Ray connection (and a private Ray)
        if not ray.is_initialized():  # else: the Ray this process already joined (a notebook, a test)
            kwargs: dict = dict(include_dashboard=False, logging_level="warning")
            if address is None:
                kwargs.update(num_cpus=num_cpus, object_store_memory=object_store_mb * 2**20)
                # Ray lowers its workers' priority by 15 by default (to keep its own daemons
                # responsive on a node that runs nothing else); on a shared machine that starves
                # them (measured here: 2.5x slower demos than the local pool's workers at load 5),
                # so a private Ray's workers keep this process's priority, as the local pool's do
                kwargs.update(_system_config={"worker_niceness": 0})
            elif num_cpus is not None:
                raise EngineError(
                    f"num_cpus={num_cpus} sizes a private Ray only; the cluster at {address!r} has its own"
                )
            try:
                # "local": always a new Ray, never one that `ray start` left running here
                ray.init(address=address or "local", **kwargs)
            except ConnectionError as exc:
                raise EngineError(
                    f"cannot reach a Ray cluster at --ray-address {address!r} ({exc}): start one with "
                    "`ray start --head` (then --ray-address auto), or leave --ray-address out (a private Ray)"
                ) from None
            self._owns = True
        self._remote_run = ray.remote(_ray_run)

    def map_unordered(self, task: Task, items: Sequence) -> Iterator[Any]:
        import ray

        for kind, want in (("CPU", task.cpus), ("GPU", task.gpus)):
            have = float(ray.cluster_resources().get(kind, 0.0))
            if want > have:  # Ray would keep such a task pending for ever
                raise EngineError(
                    f"each {getattr(task.fn, '__qualname__', task.fn)} task asks for {want:g} {kind}(s); "
                    f"the Ray cluster has {have:g} (ray start --num-cpus/--num-gpus on a bigger node)"
                )
        run = self._remote_run.options(
            num_cpus=task.cpus, num_gpus=task.gpus, max_retries=self.max_retries, retry_exceptions=False
        )
        pending = [run.remote(task.fn, task.setup, task.setup_args, item) for item in items]
        try:
            while pending:
                (ready,), pending = ray.wait(pending, num_returns=1)
                yield self._get(ready, task)
        finally:
            for ref in pending:  # a consumer that stops early leaves nothing running on the cluster
                ray.cancel(ref, force=True)

    @staticmethod
    def _get(ref, task: Task):
        import ray
        from ray import exceptions as rx

        name = getattr(task.fn, "__qualname__", repr(task.fn))
        try:
            return ray.get(ref)
        except rx.RayTaskError as exc:  # the task's own code raised (fn should not; setup may)
            raise EngineError(f"a {name} task raised on the cluster: {exc.cause!r}") from None
        except rx.RayError as exc:  # its worker or node died more often than max_retries
            why = f"{type(exc).__name__}: {exc}"
            raise WorkerLost(f"a {name} task was lost with its worker or node ({why})") from None

    def check_shared(self, folder: Path) -> None:
        """Raise EngineError unless every alive node sees `folder` at the same path (what eval's
        models and episodes read: datasets and checkpoints)."""
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        folder = Path(folder).resolve()
        probe = folder / f".engine_probe_{uuid.uuid4().hex}"
        token = uuid.uuid4().hex
        probe.write_text(token)
        try:
            nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]
            check = ray.remote(_probe_file)
            refs = {
                f"{n['NodeManagerAddress']} {n['NodeID'][:8]}": check.options(
                    num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
                ).remote(str(probe), token)
                for n in nodes
            }
            blind = [node for node, ref in refs.items() if not ray.get(ref)]
        finally:
            probe.unlink(missing_ok=True)
        if blind:
            raise EngineError(
                f"{folder} is not visible at the same path on Ray node(s) {', '.join(blind)}: eval's "
                "models and episodes read datasets and checkpoints from --out, so put it on storage "
                "every node mounts at that path (or run on one machine)"
            )

    def close(self) -> None:
        if self._owns:
            import ray

            ray.shutdown()  # a private Ray ends; on a running cluster, this job's workers do
            self._owns = False


def make_engine(engine: str, workers: int = 1, ray_address: str | None = None) -> Engine:
    """The engine a command's flags ask for (`--engine`, `--workers`, `--ray-address`).

    With --engine ray, `workers` sizes the private Ray that no --ray-address asks for; a cluster
    runs as many tasks at once as it has CPUs.
    """
    if engine == "local":
        if ray_address is not None:
            raise EngineError("--ray-address needs --engine ray")
        return LocalEngine(workers)
    if engine == "ray":
        return RayEngine(ray_address, num_cpus=None if ray_address is not None else max(1, workers))
    raise EngineError(f"unknown engine {engine!r}; engines: {', '.join(ENGINES)}")


def check_flags(cfg) -> None:
    """Parse-time checks of a config's `engine` and `ray_address` fields (collect's and eval's)."""
    import importlib.util

    from hands import argcheck as a

    if cfg.engine == "local" and cfg.ray_address is not None:
        raise a.fail(cfg, "ray_address", "none with --engine local (--ray-address needs --engine ray)")
    if cfg.engine == "ray" and importlib.util.find_spec("ray") is None:
        raise a.fail(cfg, "engine", f"local: Ray is not installed ({RAY_INSTALL})")
